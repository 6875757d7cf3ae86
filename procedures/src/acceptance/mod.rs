//! Acceptance: a product's limits on the fitted parameters and residuals, and the verdict on a calibration.

pub mod spec;
