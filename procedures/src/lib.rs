//! Procedures, reference inputs, and the calibration fit of ratectl. The modules by role:
//!
//! - [`geometry`]: every frame convention of the project (site, table base, gimbal order, mounting), in one
//!   place ([`geometry::frames`]), and where the table stands ([`geometry::site`]: latitude, heading, local
//!   gravity, Earth rate).
//! - [`model`]: the thesis IMU error model (eq. 4.5 and 4.7) and the calibration JSON that carries it.
//! - [`procedure`]: built-in and TOML procedures, their steps and reference inputs; their timing
//!   ([`procedure::timing`]), the planner ([`procedure::plan`]) and the offline CSV input ([`procedure::csv`]).
//! - [`estimate`]: what is estimated from step data: the least-squares fit (thesis section 5.1.5,
//!   [`estimate::fit`]), its uncertainty, compensation and verification (thesis eq. 5.17, 5.18 and Tables 12,
//!   16, 17), the thermal models and the magnetometer calibration.
//! - [`noise`]: stochastic characterisation: Allan deviation, noise parameters, Kalman bias estimation, tests.
//! - [`acceptance`]: the product's acceptance limits and the verdict on a calibration.
//! - [`monitor`]: the IMU health monitor of a live dwell (CUSUM bias steps, stuck and saturated channels).

pub mod acceptance;
pub mod estimate;
pub mod geometry;
pub mod model;
pub mod monitor;
pub mod noise;
pub mod procedure;
pub use nalgebra::{Matrix3, Rotation3, Vector3};

/// Standard gravity, the unit "g" of accelerometer outputs and of every `*_g` value.
pub const G0_MPS2: f64 = 9.80665;

/// Errors of this crate.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("unknown procedure '{0}': expected a built-in name (thesis, six-position, noise, rotation-modulation) or a path to a .toml file")]
    UnknownProcedure(String),
    #[error("{path}: {message}")]
    Procedure { path: String, message: String },
    #[error("{path}:{line}: {message}")]
    Csv { path: String, line: usize, message: String },
    #[error("IMU profile: {0}")]
    Profile(String),
    #[error("fit: {0}")]
    Fit(String),
    /// Bad input to an analysis (noise, statistics): the message names the channel, sample or τ.
    #[error("{0}")]
    Analysis(String),
    /// An I/O failure; the text names the file and what was being done, the I/O error is the source.
    #[error("{0}")]
    Io(String, #[source] std::io::Error),
}

pub type Result<T, E = Error> = std::result::Result<T, E>;
