//! The site of the table: latitude, height, heading of the table base, local gravity, Earth rate and the
//! Earth's magnetic field.

use crate::geometry::frames::enu;
use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

/// Earth's rotation rate relative to inertial space (WGS 84), rad/s.
pub const EARTH_RATE_RADPS: f64 = 7.292_115e-5;

/// Where the table stands. Shared by the simulator (to make the truth) and the controller (to make the
/// reference inputs), so both must be given the same site.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Site {
    /// Geodetic latitude, degrees, north positive.
    pub latitude_deg: f64,
    /// Height above the ellipsoid, metres (only used for normal gravity).
    pub height_m: f64,
    /// Azimuth of the table base x axis, degrees clockwise from true North.
    pub heading_deg: f64,
    /// Local gravity, m/s². `None`: WGS 84 normal gravity at the latitude and height.
    pub gravity_mps2: Option<f64>,
    /// The Earth's magnetic field at the table (what a magnetometer fit is referenced to).
    pub magnetic: EarthField,
}

/// The geomagnetic field at the site, as a magnetic model (WMM, IGRF) or a survey gives it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EarthField {
    /// Declination: the angle from true North to magnetic North, degrees, east positive.
    pub declination_deg: f64,
    /// Inclination (dip): the angle of the field below the horizontal, degrees, down positive.
    pub inclination_deg: f64,
    /// Total intensity, µT.
    pub intensity_ut: f64,
}

impl Default for EarthField {
    /// Ankara, about 2025 (WMM): D ≈ +6°, I ≈ +57.5°, F ≈ 48 µT.
    fn default() -> Self {
        EarthField {
            declination_deg: 6.0,
            inclination_deg: 57.5,
            intensity_ut: 48.0,
        }
    }
}

impl EarthField {
    /// The field vector in the local level frame (ENU), µT: horizontal part towards magnetic North, and
    /// pointing down (negative Up) where the inclination is positive (the northern hemisphere).
    pub fn enu_ut(&self) -> Vector3<f64> {
        let (d, i) = (self.declination_deg.to_radians(), self.inclination_deg.to_radians());
        let h = self.intensity_ut * i.cos();
        Vector3::new(h * d.sin(), h * d.cos(), -self.intensity_ut * i.sin())
    }

    pub fn validate(&self) -> Result<(), String> {
        if !(-180.0..=180.0).contains(&self.declination_deg) {
            return Err(format!(
                "magnetic.declination_deg {} is outside -180..180",
                self.declination_deg
            ));
        }
        if !(-90.0..=90.0).contains(&self.inclination_deg) {
            return Err(format!(
                "magnetic.inclination_deg {} is outside -90..90",
                self.inclination_deg
            ));
        }
        // The geomagnetic field is 22..67 µT everywhere on the surface; allow for local anomalies and shields.
        if !(self.intensity_ut.is_finite() && self.intensity_ut > 0.0 && self.intensity_ut <= 1000.0) {
            return Err(format!(
                "magnetic.intensity_ut {} must be in (0, 1000]",
                self.intensity_ut
            ));
        }
        Ok(())
    }
}

impl Default for Site {
    /// Ankara (METU), where the thesis was written.
    fn default() -> Self {
        Site {
            latitude_deg: 39.89,
            height_m: 1000.0,
            heading_deg: 0.0,
            gravity_mps2: None,
            magnetic: EarthField::default(),
        }
    }
}

impl Site {
    /// Local gravity magnitude, m/s²: the override, or Somigliana's normal gravity with the free-air term.
    pub fn gravity_mps2(&self) -> f64 {
        if let Some(g) = self.gravity_mps2 {
            return g;
        }
        let s2 = self.latitude_deg.to_radians().sin().powi(2);
        let g0 = 9.780_325_335_9 * (1.0 + 0.001_931_852_652_41 * s2) / (1.0 - 0.006_694_379_990_13 * s2).sqrt();
        g0 - 3.086e-6 * self.height_m
    }

    /// Earth rate in the local level frame (ENU), rad/s.
    pub fn earth_rate_enu_radps(&self) -> Vector3<f64> {
        let lat = self.latitude_deg.to_radians();
        Vector3::new(0.0, lat.cos(), lat.sin()) * EARTH_RATE_RADPS
    }

    /// The specific force of a body at rest, in ENU, in g (standard gravity units): straight up.
    pub fn specific_force_enu_g(&self) -> Vector3<f64> {
        enu::UP * (self.gravity_mps2() / crate::G0_MPS2)
    }

    /// Checks the values are physical.
    pub fn validate(&self) -> Result<(), String> {
        if !(-90.0..=90.0).contains(&self.latitude_deg) {
            return Err(format!("latitude_deg {} is outside -90..90", self.latitude_deg));
        }
        if !self.heading_deg.is_finite() || !self.height_m.is_finite() {
            return Err("heading_deg and height_m must be finite".into());
        }
        if let Some(g) = self.gravity_mps2 {
            if !(9.7..=9.9).contains(&g) {
                return Err(format!("gravity_mps2 {g} is not an Earth gravity (9.7..9.9)"));
            }
        }
        self.magnetic.validate()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn normal_gravity_matches_published_values() {
        // WGS 84 normal gravity on the ellipsoid: 9.7803253 at the equator, 9.8321849 at the poles.
        let eq = Site {
            latitude_deg: 0.0,
            height_m: 0.0,
            ..Site::default()
        };
        let pole = Site {
            latitude_deg: 90.0,
            height_m: 0.0,
            ..Site::default()
        };
        assert!((eq.gravity_mps2() - 9.780_325_3).abs() < 1e-6);
        assert!((pole.gravity_mps2() - 9.832_184_9).abs() < 1e-6);
    }

    #[test]
    fn earth_rate_splits_into_north_and_up() {
        let s = Site {
            latitude_deg: 30.0,
            ..Site::default()
        };
        let w = s.earth_rate_enu_radps();
        assert_eq!(w.x, 0.0);
        assert!((w.y - EARTH_RATE_RADPS * 3f64.sqrt() / 2.0).abs() < 1e-15);
        assert!((w.z - EARTH_RATE_RADPS * 0.5).abs() < 1e-15);
    }

    #[test]
    fn earth_field_points_to_magnetic_north_and_dips() {
        // Declination 90° E with 60° dip: the horizontal part points East, the field is half horizontal.
        let f = EarthField {
            declination_deg: 90.0,
            inclination_deg: 60.0,
            intensity_ut: 50.0,
        };
        let v = f.enu_ut();
        assert!((v.x - 25.0).abs() < 1e-12 && v.y.abs() < 1e-12);
        assert!((v.z + 50.0 * 0.75f64.sqrt()).abs() < 1e-12);
        assert!((v.norm() - 50.0).abs() < 1e-12);
        let bad = EarthField {
            intensity_ut: -1.0,
            ..f
        };
        assert!(bad.validate().unwrap_err().contains("intensity_ut"));
    }
}
