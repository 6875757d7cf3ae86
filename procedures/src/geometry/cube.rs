//! The cube fixture of a table with fewer axes: the IMU sits in a cube that the operator turns by hand
//! between steps, so that the table's own axes reach the orientations a procedure needs.
//!
//! **The cube frame** is the inner platform frame P with the cube as the run starts: its faces are
//! perpendicular to P's axes, and the station's `[imu] mount_rpy_deg` says how the IMU sits in it (a
//! multiple of 90° about each axis, so that each IMU axis leaves through a face). Turning the cube is one of
//! the 24 rotations that take the cube onto itself, applied in P: the IMU's mount becomes `Q · R_PI`.
//!
//! **An instruction** names the IMU axis that points up (perpendicular to the platter, through the top face)
//! and the IMU axis, or the connector, that points towards the platter's 0° mark (P's +x).
//!
//! **Squareness.** The cube's faces are square to within [`Cube::squareness_arcsec`] (1σ): each placement
//! tilts the IMU by an unknown small rotation of that size about each horizontal axis. With one placement
//! per gravity direction and the table turning only about the vertical, that tilt cannot be told apart from
//! the IMU's own misalignment, so it enters the fit as a stated uncertainty of the reference inputs
//! (see [`crate::estimate::fit::FitOptions::fixture`]), not as parameters.

use crate::geometry::frames::Mount;
use nalgebra::{Matrix3, Rotation3, Vector3};
use serde::Deserialize;
use std::fmt;
use std::str::FromStr;

/// A signed IMU (or platform) axis: `+x`, `-z`, ...
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SignedAxis {
    /// 0 = x, 1 = y, 2 = z.
    pub axis: usize,
    pub positive: bool,
}

impl SignedAxis {
    pub fn vector(&self) -> Vector3<f64> {
        let mut v = Vector3::zeros();
        v[self.axis] = if self.positive { 1.0 } else { -1.0 };
        v
    }

    /// The signed axis nearest to the direction `v` (its largest component).
    pub fn nearest(v: &Vector3<f64>) -> SignedAxis {
        let axis = v.iamax();
        SignedAxis {
            axis,
            positive: v[axis] >= 0.0,
        }
    }

    /// The signed axis `v` is along, if it is one (to 1e-6).
    pub fn exactly(v: &Vector3<f64>) -> Option<SignedAxis> {
        let a = SignedAxis::nearest(v);
        ((v - a.vector()).amax() < 1e-6).then_some(a)
    }
}

impl fmt::Display for SignedAxis {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{}{}",
            if self.positive { '+' } else { '-' },
            ["x", "y", "z"][self.axis]
        )
    }
}

impl FromStr for SignedAxis {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let t = s.trim();
        let (positive, name) = match t.as_bytes().first() {
            Some(b'+') => (true, &t[1..]),
            Some(b'-') => (false, &t[1..]),
            _ => (true, t),
        };
        let axis = match name {
            "x" | "X" => 0,
            "y" | "Y" => 1,
            "z" | "Z" => 2,
            _ => return Err(format!("`{s}` is not an axis: expected +x, -x, +y, -y, +z or -z")),
        };
        Ok(SignedAxis { axis, positive })
    }
}

impl<'de> Deserialize<'de> for SignedAxis {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        s.parse().map_err(serde::de::Error::custom)
    }
}

/// The station's cube fixture (`[cube]` in the station configuration).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Cube {
    /// How square the cube's faces are: the tilt of each placement from nominal, 1σ about each horizontal
    /// axis, arcseconds (from the fixture's inspection certificate).
    pub squareness_arcsec: f64,
    /// The IMU axis along which its connector leaves the cube, if instructions should name it.
    pub connector: Option<SignedAxis>,
    /// A re-mount is accepted when the gravity direction the IMU measures is within this of the expected
    /// one, degrees (default 5).
    #[serde(default = "default_check_deg")]
    pub check_deg: f64,
}

fn default_check_deg() -> f64 {
    DEFAULT_CHECK_DEG
}

/// The default [`Cube::check_deg`].
pub const DEFAULT_CHECK_DEG: f64 = 5.0;

impl Cube {
    /// A cube with no connector named and perfectly square faces: what a plan assumes without `[cube]`.
    pub const NOMINAL: Cube = Cube {
        squareness_arcsec: 0.0,
        connector: None,
        check_deg: DEFAULT_CHECK_DEG,
    };

    pub fn validate(&self) -> Result<(), String> {
        if !(self.squareness_arcsec.is_finite() && self.squareness_arcsec >= 0.0) {
            return Err(format!(
                "[cube] squareness_arcsec must be a non-negative number of arcseconds, got {}",
                self.squareness_arcsec
            ));
        }
        if !(self.check_deg.is_finite() && self.check_deg > 0.0 && self.check_deg < 45.0) {
            return Err(format!(
                "[cube] check_deg must be between 0 and 45 degrees (a wrong face is 90° off), got {}",
                self.check_deg
            ));
        }
        Ok(())
    }

    pub fn squareness_rad(&self) -> f64 {
        (self.squareness_arcsec / 3600.0).to_radians()
    }

    /// What the operator does to put the IMU into `mount`: which IMU axis up, which towards the 0° mark.
    /// `None` when `mount` does not put IMU axes along the platform's (no cube placement gives it).
    pub fn instruction(&self, mount: &Mount) -> Option<String> {
        let r = mount.rotation();
        let up = SignedAxis::exactly(&(r.inverse() * Vector3::z()))?;
        let mark = SignedAxis::exactly(&(r.inverse() * Vector3::x()))?;
        let towards = match self.connector {
            Some(c) if c.axis != up.axis => {
                // Where the connector points on the platter: 0°, 90°, 180° or 270°.
                let p = r * c.vector();
                let deg = (p.y.atan2(p.x).to_degrees().round() as i64).rem_euclid(360);
                format!("its connector ({c}) towards the platter's {deg}° mark")
            }
            _ => format!("its {mark} axis towards the platter's 0° mark"),
        };
        Some(format!(
            "turn the cube so that the IMU's {up} axis points up and {towards}"
        ))
    }
}

/// The 24 rotations that take a cube onto itself (the signed permutation matrices of determinant +1), the
/// identity first.
pub fn rotations() -> Vec<Rotation3<f64>> {
    const PERMS: [[usize; 3]; 6] = [[0, 1, 2], [0, 2, 1], [1, 0, 2], [1, 2, 0], [2, 0, 1], [2, 1, 0]];
    let mut out = Vec::with_capacity(24);
    for p in PERMS {
        for signs in 0..8u8 {
            let mut m = Matrix3::zeros();
            for (row, &col) in p.iter().enumerate() {
                m[(row, col)] = if signs & (1 << row) == 0 { 1.0 } else { -1.0 };
            }
            if m.determinant() > 0.0 {
                out.push(Rotation3::from_matrix_unchecked(m));
            }
        }
    }
    out
}

/// Whether `mount` puts every IMU axis along a platform axis, as a cube needs.
pub fn axis_aligned(mount: &Mount) -> bool {
    let m = mount.rotation();
    (0..3).all(|k| SignedAxis::exactly(&(m * Vector3::ith(k, 1.0))).is_some())
}

/// The mount as roll, pitch, yaw degrees (R = Rz(yaw)·Ry(pitch)·Rx(roll)), rounded to whole degrees where a
/// cube placement is meant.
pub fn mount_of(r: &Rotation3<f64>) -> Mount {
    let (roll, pitch, yaw) = r.euler_angles();
    let clean = |a: f64| {
        let d = a.to_degrees();
        let r = (d * 1e6).round() / 1e6;
        if r == 0.0 || r == -0.0 {
            0.0
        } else {
            r
        }
    };
    Mount {
        rpy_deg: [clean(roll), clean(pitch), clean(yaw)],
    }
}

/// Whether two mounts are the same rotation (their Euler angles may differ).
pub fn same(a: &Mount, b: &Mount) -> bool {
    angle_between_deg(a, b) < 1e-6
}

/// The angle between two mounts, degrees.
pub fn angle_between_deg(a: &Mount, b: &Mount) -> f64 {
    (a.rotation().inverse() * b.rotation()).angle().to_degrees()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn there_are_24_distinct_proper_cube_rotations_the_identity_first() {
        let r = rotations();
        assert_eq!(r.len(), 24);
        assert!(r[0].angle().abs() < 1e-12);
        for (i, a) in r.iter().enumerate() {
            assert!((a.matrix().determinant() - 1.0).abs() < 1e-12);
            for b in &r[i + 1..] {
                assert!((a.matrix() - b.matrix()).amax() > 0.5, "{a} and {b} repeat");
            }
        }
    }

    #[test]
    fn the_instruction_names_the_axis_up_and_the_one_at_the_0_degree_mark() {
        let cube = Cube::NOMINAL;
        assert_eq!(
            cube.instruction(&Mount::default()).unwrap(),
            "turn the cube so that the IMU's +z axis points up and its +x axis towards the platter's 0° mark"
        );
        // Pitch −90: IMU x along platform z, i.e. IMU +x up; IMU z along platform −x.
        let m = Mount {
            rpy_deg: [0.0, -90.0, 0.0],
        };
        let up = m.rotation().inverse() * Vector3::z();
        assert!((up - Vector3::x()).amax() < 1e-12, "{up}");
        assert_eq!(
            cube.instruction(&m).unwrap(),
            "turn the cube so that the IMU's +x axis points up and its -z axis towards the platter's 0° mark"
        );
        // With the connector named, its direction on the platter: a yaw of 90° puts IMU −x at 270°.
        let c = Cube {
            connector: Some("-x".parse().unwrap()),
            ..Cube::NOMINAL
        };
        let yaw = Mount {
            rpy_deg: [0.0, 0.0, 90.0],
        };
        assert_eq!(
            c.instruction(&yaw).unwrap(),
            "turn the cube so that the IMU's +z axis points up and its connector (-x) towards the platter's 270° mark"
        );
        assert!(Cube::NOMINAL
            .instruction(&Mount {
                rpy_deg: [0.0, 0.0, 30.0]
            })
            .is_none());
    }

    #[test]
    fn signed_axes_parse_print_and_refuse_what_is_not_one() {
        for s in ["+x", "-x", "+y", "-y", "+z", "-z"] {
            assert_eq!(s.parse::<SignedAxis>().unwrap().to_string(), s);
        }
        assert_eq!("z".parse::<SignedAxis>().unwrap().to_string(), "+z");
        assert!("w".parse::<SignedAxis>().unwrap_err().contains("`w` is not an axis"));
    }

    #[test]
    fn mount_of_inverts_mount_rotation_for_every_cube_rotation() {
        for q in rotations() {
            let m = mount_of(&q);
            assert!((m.rotation().matrix() - q.matrix()).amax() < 1e-9, "{m:?}");
            assert!(axis_aligned(&m));
        }
        assert!(!axis_aligned(&Mount {
            rpy_deg: [10.0, 0.0, 0.0]
        }));
    }
}
