//! Monitoring a live dwell: the IMU health monitor.

pub mod health;
