//! The ROS 2 messages of a recording, `sensor_msgs/msg/Imu`, `sensor_msgs/msg/MagneticField` and
//! `ratectl_msgs/msg/CanFrame`: their schema
//! text, as ros2 bags store it, and serde structs that the `cdr` crate turns into the XCDR1 little-endian
//! bytes ROS 2 uses.

use serde::{Deserialize, Serialize};

pub const IMU_SCHEMA_NAME: &str = "sensor_msgs/msg/Imu";

/// The definitions of `std_msgs/Header` and what it uses, appended to each schema that has a header.
macro_rules! header_definitions {
    () => {
        "
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id

================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
"
    };
}

/// The definition of `geometry_msgs/Vector3`, appended to each schema that uses one.
macro_rules! vector3_definition {
    () => {
        "
================================================================================
MSG: geometry_msgs/Vector3
float64 x
float64 y
float64 z
"
    };
}

/// `sensor_msgs/msg/Imu` with its dependencies appended, separated the way ros2 bags do it.
pub const IMU_SCHEMA: &str = concat!(
    "\
std_msgs/Header header
geometry_msgs/Quaternion orientation
float64[9] orientation_covariance
geometry_msgs/Vector3 angular_velocity
float64[9] angular_velocity_covariance
geometry_msgs/Vector3 linear_acceleration
float64[9] linear_acceleration_covariance
",
    header_definitions!(),
    "
================================================================================
MSG: geometry_msgs/Quaternion
float64 x 0
float64 y 0
float64 z 0
float64 w 1
",
    vector3_definition!()
);

pub const MAGNETIC_FIELD_SCHEMA_NAME: &str = "sensor_msgs/msg/MagneticField";

/// `sensor_msgs/msg/MagneticField` with its dependencies appended: the field in tesla, the covariance
/// all zero for "unknown", as the message's comments define.
pub const MAGNETIC_FIELD_SCHEMA: &str = concat!(
    "\
std_msgs/Header header
geometry_msgs/Vector3 magnetic_field
float64[9] magnetic_field_covariance
",
    header_definitions!(),
    vector3_definition!()
);

// The messages an IMU source reads too (a ROS 2 topic), defined once beside that driver.
pub use ratectl_drivers::ros2::msg::{Header, Imu, Quaternion, Time, Vector3};

/// Field order as in the .msg file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MagneticField {
    pub header: Header,
    /// Tesla.
    pub magnetic_field: Vector3,
    pub magnetic_field_covariance: [f64; 9],
}

pub const CAN_FRAME_SCHEMA_NAME: &str = "ratectl_msgs/msg/CanFrame";

/// One raw CAN frame, classical or FD. Our own message: `can_msgs/msg/Frame` has no room for FD payloads.
pub const CAN_FRAME_SCHEMA: &str = concat!(
    "\
std_msgs/Header header
uint32 id
bool is_extended
bool is_fd
uint8[] data
",
    header_definitions!()
);

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CanFrame {
    pub header: Header,
    pub id: u32,
    pub is_extended: bool,
    pub is_fd: bool,
    pub data: Vec<u8>,
}

#[cfg(test)]
mod tests {
    use super::*;

    const SEP: &str = "\n================================================================================\n";

    /// The dependency sections as ros2 bags write them, spelled out once here, not through the macros.
    fn deps(names: &[&str]) -> String {
        names
            .iter()
            .map(|n| match *n {
                "Header" => "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n",
                "Time" => "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n",
                "Quaternion" => "MSG: geometry_msgs/Quaternion\nfloat64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n",
                "Vector3" => "MSG: geometry_msgs/Vector3\nfloat64 x\nfloat64 y\nfloat64 z\n",
                _ => unreachable!(),
            })
            .map(|d| format!("{SEP}{d}"))
            .collect()
    }

    #[test]
    fn schemas_are_the_ros_definitions_with_their_dependencies() {
        let imu = "std_msgs/Header header\ngeometry_msgs/Quaternion orientation\nfloat64[9] orientation_covariance\n\
                   geometry_msgs/Vector3 angular_velocity\nfloat64[9] angular_velocity_covariance\n\
                   geometry_msgs/Vector3 linear_acceleration\nfloat64[9] linear_acceleration_covariance\n";
        assert_eq!(
            IMU_SCHEMA,
            imu.to_string() + &deps(&["Header", "Time", "Quaternion", "Vector3"])
        );
        let mag =
            "std_msgs/Header header\ngeometry_msgs/Vector3 magnetic_field\nfloat64[9] magnetic_field_covariance\n";
        assert_eq!(
            MAGNETIC_FIELD_SCHEMA,
            mag.to_string() + &deps(&["Header", "Time", "Vector3"])
        );
    }
}
