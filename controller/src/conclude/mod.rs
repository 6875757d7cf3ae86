//! What a finished run concludes, one file per analysis kind: a thermal model per parameter, the
//! magnetometer calibration, the noise report, and the production verdict of every unit of a fixture.

pub mod magnetic;
pub mod noise;
pub mod production;
pub mod thermal;
