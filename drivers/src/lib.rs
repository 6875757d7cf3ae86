//! Drivers for the hardware a ratectl run talks to: the rate table (ACUTROL Command Language over
//! serial or TCP) and the IMU (SPI-bridge frames over serial or TCP).
//!
//! - [`bridge`]: SPI-bridge frame codec and the streaming [`bridge::Decoder`].
//! - [`acl`]: line-level ACL client on any `AsyncRead + AsyncWrite`.
//! - [`actidyn`], [`aerosmith`]: the Actidyn and Ideal Aerosmith controllers' protocols as [`table::Table`]s,
//!   on the text-line link of [`line`].
//! - [`table`]: the object-safe [`table::Table`] trait and its ACL implementation.
//! - [`imu`]: the object-safe [`imu::ImuSource`] trait and its SPI-bridge implementation.
//! - [`chamber`]: the temperature chamber over Modbus TCP/RTU ([`chamber::open_chamber`], `modbus+tcp://…`).
//! - [`discover`]: the read-only probes of `ratectl discover`, for every protocol above.
//! - [`iio`]: IMUs through Linux IIO, on this machine (`iio:///NAME`) or through iiod (`iio+tcp://HOST/NAME`).
//! - [`ros2`]: an IMU's `sensor_msgs/msg/Imu` topic under ROS 2, over DDS (`ros2:///TOPIC?domain=D`).
//! - [`serial_imu`]: IMUs streaming their own protocol on a serial line (the STIM300's datagrams).
//! - [`spi`]: the IMU on SPI directly through Linux spidev ([`spi::open_spidev`]), sharing the bridge's decoding.
//! - [`transport`]: URI parsing and opening serial ports / TCP connections; [`open_table`] and
//!   [`open_imu`] build the boxed trait objects from a URI such as `acl+tcp://127.0.0.1:5025` or
//!   `spibridge+serial:///dev/ttyACM0?baud=921600`.
//!
//! The plain types and the protocols build with no feature; each transport is a cargo feature (`serial`,
//! `can`, `modbus`, `dbc`, `spidev`, all on by default). A URI whose transport a build leaves out is a
//! [`Error::Uri`] saying so.

pub mod acl;
pub mod actidyn;
pub mod aerosmith;
pub mod bridge;
pub mod can;
pub mod chamber;
pub mod discover;
mod error;
pub mod iio;
pub mod imu;
pub mod line;
pub mod ros2;
pub mod serial_imu;
pub mod spi;
pub mod table;
pub mod transport;

pub use error::{chain, CanError, Error, Result};
pub use imu::ImuSource;
pub use table::Table;
pub use transport::{open_imu, open_table};
