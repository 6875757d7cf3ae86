//! What people read: the tables of a calibration and a verification, the progress of a running run and its
//! events, the calibration certificate, and the figures.

pub mod certificate;
pub mod plot;
pub mod progress;
pub mod report;
