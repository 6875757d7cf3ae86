//! The files that other tools load: kalibr's imu.yaml and the C headers of `ratectl export`.

pub mod c_header;
pub mod kalibr;
