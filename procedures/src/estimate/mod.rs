//! Estimation from step data: the calibration fit and its uncertainty, compensation and verification, the
//! thermal models of a thermal run, and the magnetometer calibration.

pub mod dwell;
pub mod fit;
pub mod mag;
pub mod run_noise;
pub mod thermal;
pub mod uncertainty;
pub mod verify;
