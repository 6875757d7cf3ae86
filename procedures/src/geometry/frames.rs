//! Frame conventions: the one place where they are defined. Everything else calls these functions.
//!
//! **Local level frame L** is East-North-Up (ENU): x East, y North, z Up.
//!
//! **Table base frame B** is fixed to the floor. Its z axis points up along the outer gimbal axis; its x axis
//! is horizontal at azimuth `heading_deg`, measured clockwise from true North: x_B = (sin h, cos h, 0) in ENU,
//! and y_B = z_B × x_B.
//!
//! **Gimbal order.** Axis 3 is the outer axis, axis 2 the middle, axis 1 the inner (ACL numbering). The
//! orientation of the inner platform P in B is
//!
//! ```text
//! R_BP = Rz(θ3 outer) · Ry(θ2 middle) · Rx(θ1 inner)
//! ```
//!
//! so the outer axis turns about the vertical z_B, the middle about the outer gimbal's y axis, and the inner
//! about the middle gimbal's x axis. With all angles zero, P coincides with B. Every rotation is right-handed:
//! a positive angle or rate turns counter-clockwise when seen from the tip of its axis (outer: seen from
//! above).
//!
//! **A table with fewer axes** has the outermost ones (see [`gimbal_axis`]): a single-axis table's axis is
//! the outer, vertical one, and the inner axes it has not are locked at 0°.
//!
//! **Mounting.** The IMU frame I is fixed to the inner platform: `R_PI = Rz(yaw) · Ry(pitch) · Rx(roll)` from
//! the mounting angles `[roll, pitch, yaw]` in degrees. The identity mount puts IMU x, y, z along P x, y, z.
//!
//! **IMU inputs.** The IMU is at the centre of rotation (no lever arm), so at any instant
//!
//! ```text
//! f_I = R_LIᵀ · (0, 0, g_local)                  specific force, reported in g = g_local / 9.80665 units
//! ω_I = R_LIᵀ · ω_ie^L  +  R_PIᵀ · ω_BP^P        angular rate, ω_ie^L = Ω (0, cos φ, sin φ)
//! ω_BP^P = θ̇1 x + Rx(θ1)ᵀ θ̇2 y + Rx(θ1)ᵀ Ry(θ2)ᵀ θ̇3 z
//! ```
//!
//! where R_LI = R_LB · R_BP · R_PI. An accelerometer at rest with its axis up reads +1 g (local).

use crate::geometry::site::Site;
use nalgebra::{Matrix3, Rotation3, Vector3};
use serde::{Deserialize, Serialize};

/// Unit vectors of the ENU local level frame.
pub mod enu {
    use nalgebra::Vector3;
    pub const EAST: Vector3<f64> = Vector3::new(1.0, 0.0, 0.0);
    pub const NORTH: Vector3<f64> = Vector3::new(0.0, 1.0, 0.0);
    pub const UP: Vector3<f64> = Vector3::new(0.0, 0.0, 1.0);
}

/// The three gimbal angles (degrees) or rates (deg/s), in ACL axis order: index 0 = axis 1 = inner.
pub type AxisTriple = [f64; 3];

/// Axis names by ACL number, 1 = inner.
pub const AXIS_NAMES: [&str; 3] = ["inner", "middle", "outer"];

/// How the IMU sits on the inner platform: `[roll, pitch, yaw]` degrees, R_PI = Rz(yaw)·Ry(pitch)·Rx(roll).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(transparent)]
pub struct Mount {
    pub rpy_deg: [f64; 3],
}

impl Mount {
    pub fn rotation(&self) -> Rotation3<f64> {
        let [r, p, y] = self.rpy_deg.map(f64::to_radians);
        rz(y) * ry(p) * rx(r)
    }
}

pub fn rx(a_rad: f64) -> Rotation3<f64> {
    Rotation3::from_axis_angle(&Vector3::x_axis(), a_rad)
}
pub fn ry(a_rad: f64) -> Rotation3<f64> {
    Rotation3::from_axis_angle(&Vector3::y_axis(), a_rad)
}
pub fn rz(a_rad: f64) -> Rotation3<f64> {
    Rotation3::from_axis_angle(&Vector3::z_axis(), a_rad)
}

/// R_LB: the table base in the local level frame, from the site heading.
pub fn base_in_level(site: &Site) -> Rotation3<f64> {
    let h = site.heading_deg.to_radians();
    let x = Vector3::new(h.sin(), h.cos(), 0.0);
    let z = enu::UP;
    let y = z.cross(&x);
    Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[x, y, z]))
}

/// R_BP: the inner platform in the table base, from the gimbal angles (degrees, index 0 = inner).
pub fn platform_in_base(angles_deg: &AxisTriple) -> Rotation3<f64> {
    let [inner, middle, outer] = angles_deg.map(f64::to_radians);
    rz(outer) * ry(middle) * rx(inner)
}

/// R_LI: the IMU frame in the local level frame.
pub fn imu_in_level(site: &Site, mount: &Mount, angles_deg: &AxisTriple) -> Rotation3<f64> {
    base_in_level(site) * platform_in_base(angles_deg) * mount.rotation()
}

/// Angular rate of the platform relative to the base, in the platform frame, rad/s.
pub fn platform_rate_radps(angles_deg: &AxisTriple, rates_dps: &AxisTriple) -> Vector3<f64> {
    let [inner, middle, _] = angles_deg.map(f64::to_radians);
    let [d_inner, d_middle, d_outer] = rates_dps.map(f64::to_radians);
    let rx_t = rx(inner).inverse();
    let ry_t = ry(middle).inverse();
    Vector3::x() * d_inner + rx_t * (Vector3::y() * d_middle) + rx_t * (ry_t * (Vector3::z() * d_outer))
}

/// The true inputs an IMU sees at one instant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImuInputs {
    /// Specific force in the IMU frame, g (standard gravity units).
    pub specific_force_g: Vector3<f64>,
    /// Angular rate relative to inertial space in the IMU frame, deg/s, Earth rate included.
    pub angular_rate_dps: Vector3<f64>,
}

/// Exact kinematics: the IMU inputs from the gimbal angles and rates.
pub fn imu_inputs(site: &Site, mount: &Mount, angles_deg: &AxisTriple, rates_dps: &AxisTriple) -> ImuInputs {
    let r_li = imu_in_level(site, mount, angles_deg);
    let f = r_li.inverse() * site.specific_force_enu_g();
    let w_earth = r_li.inverse() * site.earth_rate_enu_radps();
    let w_table = mount.rotation().inverse() * platform_rate_radps(angles_deg, rates_dps);
    ImuInputs {
        specific_force_g: f,
        angular_rate_dps: (w_earth + w_table).map(f64::to_degrees),
    }
}

/// Inner and middle angles (degrees, outer = 0) that point the IMU-frame direction `up_imu` straight up.
///
/// With the outer axis vertical, turning the outer axis afterwards keeps that IMU direction vertical, so a
/// rate on the outer axis is a rate about it.
pub fn angles_pointing_up(mount: &Mount, up_imu: &Vector3<f64>) -> AxisTriple {
    let u = mount.rotation() * up_imu.normalize();
    // Up in P is Rx(i)ᵀ Ry(m)ᵀ z = (−sin m, sin i cos m, cos i cos m).
    let middle = (-u.x).clamp(-1.0, 1.0).asin();
    let inner = if middle.cos().abs() < 1e-12 {
        0.0
    } else {
        u.y.atan2(u.z)
    };
    [clean_deg(inner.to_degrees()), clean_deg(middle.to_degrees()), 0.0]
}

/// Like [`angles_pointing_up`], but of the two inner/middle solutions, the one nearest to `prev`, so that a
/// sequence of orientations does not flip the inner axis by 180° between neighbouring steps.
pub fn angles_pointing_up_near(mount: &Mount, up_imu: &Vector3<f64>, prev: &AxisTriple) -> AxisTriple {
    let a = angles_pointing_up(mount, up_imu);
    // (m, i) and (180° − m, i + 180°) point the same direction up.
    let b = [wrap_deg(a[0] + 180.0), wrap_deg(180.0 - a[1]), 0.0].map(clean_deg);
    let dist = |x: &AxisTriple| wrap_deg(x[0] - prev[0]).abs() + wrap_deg(x[1] - prev[1]).abs();
    if dist(&b) + 1e-9 < dist(&a) {
        b
    } else {
        a
    }
}

/// Rounds away floating dust (1e-12 deg) so that plans print as the angles a person would type.
fn clean_deg(a: f64) -> f64 {
    let r = (a * 1e9).round() / 1e9;
    if r == 0.0 {
        0.0
    } else {
        r
    }
}

/// The gimbal axis (1 inner, 2 middle, 3 outer) that axis `table_axis` (1..=`table_axes`) of a table
/// with `table_axes` axes is.
///
/// **A table with fewer axes has the outermost ones**: a single-axis rate table turns about the vertical,
/// which is the outer axis; a two-axis table's axes are the middle (horizontal) and the outer. Its own axis
/// `k` is gimbal axis `3 − n + k`, and the inner gimbal axes it has not are locked at 0°. `None` for an axis
/// the table has not.
pub fn gimbal_axis(table_axis: u8, table_axes: u8) -> Option<u8> {
    ((1..=3).contains(&table_axes) && (1..=table_axes).contains(&table_axis)).then(|| 3 - table_axes + table_axis)
}

/// The table's own axis number of gimbal axis `gimbal` on a table with `table_axes` axes; `None` for an
/// inner axis it has not (locked at 0°). The inverse of [`gimbal_axis`].
pub fn table_axis(gimbal: u8, table_axes: u8) -> Option<u8> {
    ((1..=3).contains(&gimbal) && (1..=3).contains(&table_axes) && gimbal > 3 - table_axes)
        .then(|| gimbal - (3 - table_axes))
}

/// Wraps an angle to (−180, 180].
pub fn wrap_deg(a: f64) -> f64 {
    let w = a.rem_euclid(360.0);
    if w > 180.0 {
        w - 360.0
    } else {
        w
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_table_with_fewer_axes_has_the_outermost_ones() {
        // One axis: the vertical one, the outer gimbal.
        assert_eq!(gimbal_axis(1, 1), Some(3));
        assert_eq!(
            (table_axis(3, 1), table_axis(2, 1), table_axis(1, 1)),
            (Some(1), None, None)
        );
        // Two: middle and outer. Three: as numbered.
        assert_eq!((gimbal_axis(1, 2), gimbal_axis(2, 2)), (Some(2), Some(3)));
        assert_eq!(
            (1..=3).map(|a| gimbal_axis(a, 3)).collect::<Vec<_>>(),
            [Some(1), Some(2), Some(3)]
        );
        assert_eq!(
            (gimbal_axis(2, 1), gimbal_axis(1, 0), gimbal_axis(4, 3)),
            (None, None, None)
        );
        for n in 1..=3 {
            for k in 1..=n {
                assert_eq!(table_axis(gimbal_axis(k, n).unwrap(), n), Some(k));
            }
        }
        // The single axis turns the platform about the vertical: a rate on it is a rate about z_B.
        let w = platform_rate_radps(&[0.0, 0.0, 0.0], &[0.0, 0.0, 10.0]);
        assert!((w - Vector3::new(0.0, 0.0, 10f64.to_radians())).norm() < EPS);
    }

    const EPS: f64 = 1e-12;

    fn pole() -> Site {
        Site {
            latitude_deg: 90.0,
            heading_deg: 0.0,
            height_m: 0.0,
            gravity_mps2: Some(crate::G0_MPS2),
            magnetic: Default::default(),
        }
    }

    fn close(a: Vector3<f64>, b: Vector3<f64>, tol: f64) {
        assert!((a - b).norm() < tol, "{a:?} != {b:?}");
    }

    #[test]
    fn at_zero_the_imu_z_axis_reads_plus_one_g() {
        let i = imu_inputs(&pole(), &Mount::default(), &[0.0; 3], &[0.0; 3]);
        close(i.specific_force_g, Vector3::new(0.0, 0.0, 1.0), EPS);
    }

    #[test]
    fn inner_axis_alone_tilts_about_x() {
        // Inner +90°: platform y goes to up, so up in the IMU frame is +y... Rx(90)ᵀ z = (0, 1, 0).
        let i = imu_inputs(&pole(), &Mount::default(), &[90.0, 0.0, 0.0], &[0.0; 3]);
        close(i.specific_force_g, Vector3::new(0.0, 1.0, 0.0), EPS);
        let i = imu_inputs(&pole(), &Mount::default(), &[30.0, 0.0, 0.0], &[0.0; 3]);
        close(i.specific_force_g, Vector3::new(0.0, 0.5, 3f64.sqrt() / 2.0), EPS);
        // A rate on the inner axis is a rate about IMU x, whatever the angle.
        let i = imu_inputs(&pole(), &Mount::default(), &[30.0, 0.0, 0.0], &[10.0, 0.0, 0.0]);
        let earth = 90f64.to_radians().sin() * crate::geometry::site::EARTH_RATE_RADPS;
        let expect_earth = Vector3::new(0.0, 0.5, 3f64.sqrt() / 2.0) * earth.to_degrees();
        close(i.angular_rate_dps, Vector3::new(10.0, 0.0, 0.0) + expect_earth, 1e-12);
    }

    #[test]
    fn middle_axis_alone_tilts_about_y() {
        // Middle +90°: Ry(90)ᵀ z = (−1, 0, 0): IMU x points down.
        let i = imu_inputs(&pole(), &Mount::default(), &[0.0, 90.0, 0.0], &[0.0, 5.0, 0.0]);
        close(i.specific_force_g, Vector3::new(-1.0, 0.0, 0.0), EPS);
        let earth_dps = crate::geometry::site::EARTH_RATE_RADPS.to_degrees();
        close(i.angular_rate_dps, Vector3::new(-earth_dps, 5.0, 0.0), 1e-12);
    }

    #[test]
    fn outer_axis_alone_turns_about_up() {
        let i = imu_inputs(&pole(), &Mount::default(), &[0.0, 0.0, 123.0], &[0.0, 0.0, -20.0]);
        close(i.specific_force_g, Vector3::new(0.0, 0.0, 1.0), EPS);
        let earth_dps = crate::geometry::site::EARTH_RATE_RADPS.to_degrees();
        close(i.angular_rate_dps, Vector3::new(0.0, 0.0, -20.0 + earth_dps), 1e-12);
    }

    #[test]
    fn outer_rate_is_about_vertical_after_the_middle_tilt() {
        // With the middle at 90°, the outer axis (vertical) is along IMU −x.
        let i = imu_inputs(&pole(), &Mount::default(), &[0.0, 90.0, 0.0], &[0.0, 0.0, 7.0]);
        let earth_dps = crate::geometry::site::EARTH_RATE_RADPS.to_degrees();
        close(i.angular_rate_dps, Vector3::new(-(7.0 + earth_dps), 0.0, 0.0), 1e-12);
    }

    #[test]
    fn earth_rate_at_known_latitude_and_heading() {
        // At 45° N with the base x axis pointing East (heading 90°): the base is ENU, North is base +y.
        let site = Site {
            latitude_deg: 45.0,
            heading_deg: 90.0,
            height_m: 0.0,
            gravity_mps2: None,
            magnetic: Default::default(),
        };
        let i = imu_inputs(&site, &Mount::default(), &[0.0; 3], &[0.0; 3]);
        let w = crate::geometry::site::EARTH_RATE_RADPS.to_degrees() / 2f64.sqrt();
        close(i.angular_rate_dps, Vector3::new(0.0, w, w), 1e-15);
        // Heading 0: base x points North.
        let site = Site {
            heading_deg: 0.0,
            ..site
        };
        let i = imu_inputs(&site, &Mount::default(), &[0.0; 3], &[0.0; 3]);
        close(i.angular_rate_dps, Vector3::new(w, 0.0, w), 1e-15);
        // Heading 180: base x points South, base y East... North is base −x.
        let site = Site {
            heading_deg: 180.0,
            ..site
        };
        let i = imu_inputs(&site, &Mount::default(), &[0.0; 3], &[0.0; 3]);
        close(i.angular_rate_dps, Vector3::new(-w, 0.0, w), 1e-15);
        // The magnitude of Earth rate is 15.041 deg/h.
        assert!((i.angular_rate_dps.norm() * 3600.0 - 15.041_067).abs() < 1e-5);
    }

    #[test]
    fn local_gravity_scales_the_specific_force() {
        let site = Site {
            latitude_deg: 0.0,
            height_m: 0.0,
            heading_deg: 0.0,
            gravity_mps2: None,
            magnetic: Default::default(),
        };
        let i = imu_inputs(&site, &Mount::default(), &[0.0; 3], &[0.0; 3]);
        assert!((i.specific_force_g.z - 9.780_325_335_9 / crate::G0_MPS2).abs() < 1e-12);
    }

    #[test]
    fn mount_rotation_is_applied_last() {
        // IMU yawed 90° on the platform: IMU x is platform y.
        let mount = Mount {
            rpy_deg: [0.0, 0.0, 90.0],
        };
        let i = imu_inputs(&pole(), &mount, &[0.0; 3], &[10.0, 0.0, 0.0]);
        let earth_dps = crate::geometry::site::EARTH_RATE_RADPS.to_degrees();
        // Inner rate is about platform x, which is IMU −y.
        close(i.angular_rate_dps, Vector3::new(0.0, -10.0, earth_dps), 1e-12);
    }

    #[test]
    fn pointing_up_solves_every_axis_and_mount() {
        let mounts = [
            Mount::default(),
            Mount {
                rpy_deg: [10.0, -35.0, 120.0],
            },
            Mount {
                rpy_deg: [180.0, 0.0, 90.0],
            },
        ];
        for m in mounts {
            for u in [
                Vector3::x(),
                -Vector3::x(),
                Vector3::y(),
                -Vector3::y(),
                Vector3::z(),
                -Vector3::z(),
                Vector3::new(1.0, 2.0, -3.0).normalize(),
            ] {
                let a = angles_pointing_up(&m, &u);
                let i = imu_inputs(&pole(), &m, &a, &[0.0; 3]);
                close(i.specific_force_g, u, 1e-9);
                // and a rate on the outer axis is then a rate about u.
                let i2 = imu_inputs(&pole(), &m, &a, &[0.0, 0.0, 3.0]);
                close(i2.angular_rate_dps - i.angular_rate_dps, u * 3.0, 1e-9);
            }
        }
    }

    #[test]
    fn the_near_solution_points_the_same_way_and_moves_less() {
        let m = Mount::default();
        let u = Vector3::new(0.9, 0.0, -0.4).normalize();
        let far = angles_pointing_up(&m, &u);
        let near = angles_pointing_up_near(&m, &u, &[0.0, -90.0, 0.0]);
        assert_ne!(far, near);
        assert_eq!(near[0], 0.0);
        let i = imu_inputs(&pole(), &m, &near, &[0.0; 3]);
        close(i.specific_force_g, u, 1e-9);
    }

    #[test]
    fn wrap_is_half_open() {
        assert_eq!(wrap_deg(180.0), 180.0);
        assert_eq!(wrap_deg(-180.0), 180.0);
        assert_eq!(wrap_deg(190.0), -170.0);
        assert_eq!(wrap_deg(-725.0), -5.0);
    }
}
