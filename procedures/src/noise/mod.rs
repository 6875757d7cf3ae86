//! Stochastic characterisation of IMU data: the other half of a calibration (thesis chapter 6, section 7.4;
//! `static-mems-stochastic-analysis` and `rotating-mems-imu` seeds).
//!
//! - [`allan`]: Allan, modified and Hadamard deviations (IEEE Std 952, NIST SP 1065) with confidence intervals.
//! - [`terms`]: the noise parameters (quantisation, random walk, bias instability, rate random walk, rate
//!   ramp, Gauss-Markov) from a weighted fit of the standard terms to an Allan curve.
//! - [`kalman`]: Kalman estimation of the Gauss-Markov bias instability (thesis eq. 6.1–6.7).
//! - [`stats`]: normality, stationarity (ADF), equal variances (Bartlett) and whiteness (Ljung–Box) tests.
//! - [`psd`]: Welch power spectral density and its log-log slope.
//! - [`document`]: the analysis as `allan --json` and a noise run's `noise.json` write it and readers take it.
//! - [`strapdown`]: how a static segment's errors grow into attitude, velocity and position.
//!
//! Every function takes rate data in the channel's own units: gyroscopes in deg/s, accelerometers in g.

pub mod allan;
pub mod document;
pub mod kalman;
pub mod psd;
pub mod stats;
pub mod strapdown;
pub mod terms;

use serde::{Deserialize, Serialize};

/// The six IMU channels, in the order of the CSV columns and of every `[f64; 6]` in this module.
///
/// Read from its name as a string (not as a serde enum), so that a document's errors can name the channel a
/// bad value is under (serde_path_to_error records string keys only).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase", try_from = "String")]
pub enum Channel {
    Gx,
    Gy,
    Gz,
    Ax,
    Ay,
    Az,
}

impl Channel {
    pub const ALL: [Channel; 6] = [
        Channel::Gx,
        Channel::Gy,
        Channel::Gz,
        Channel::Ax,
        Channel::Ay,
        Channel::Az,
    ];

    /// The channels in the order of the fit's rows and per-channel results: accelerometers first.
    pub const ACCEL_FIRST: [Channel; 6] = [
        Channel::Ax,
        Channel::Ay,
        Channel::Az,
        Channel::Gx,
        Channel::Gy,
        Channel::Gz,
    ];

    /// The names of [`Channel::ALL`], in its order: the one spelling of the IMU's channels.
    pub const NAMES: [&'static str; 6] = ["gx", "gy", "gz", "ax", "ay", "az"];

    /// `gx` … `az`, as on the command line and in JSON.
    pub const fn name(self) -> &'static str {
        Self::NAMES[self as usize]
    }

    /// 0–5, the position in `[f64; 6]` arrays.
    pub fn index(self) -> usize {
        self as usize
    }

    /// 0–2, the IMU axis.
    pub fn axis(self) -> usize {
        self.index() % 3
    }

    pub fn is_gyro(self) -> bool {
        self.index() < 3
    }

    /// The unit of the channel's rate data.
    pub fn unit(self) -> &'static str {
        if self.is_gyro() {
            "deg/s"
        } else {
            "g"
        }
    }

    /// The channel of a name (`gx` … `az`); an unknown name is an error that names it.
    pub fn parse(name: &str) -> crate::Result<Channel> {
        Channel::ALL.into_iter().find(|c| c.name() == name).ok_or_else(|| {
            crate::Error::Analysis(format!("unknown channel '{name}': expected gx, gy, gz, ax, ay or az"))
        })
    }

    /// Parses a comma-separated list such as `gx,gy,az`; an unknown name is an error that names it.
    pub fn parse_list(list: &str) -> crate::Result<Vec<Channel>> {
        let mut out = Vec::new();
        for name in list.split(',').map(str::trim).filter(|s| !s.is_empty()) {
            let c = Channel::parse(name)?;
            if !out.contains(&c) {
                out.push(c);
            }
        }
        if out.is_empty() {
            return Err(crate::Error::Analysis("no channels given".into()));
        }
        Ok(out)
    }
}

impl TryFrom<String> for Channel {
    type Error = crate::Error;

    fn try_from(name: String) -> crate::Result<Channel> {
        Channel::parse(&name)
    }
}

/// Checks that every value is finite; the error names the channel and the 0-based sample index.
pub fn check_finite(name: &str, x: &[f64]) -> crate::Result<()> {
    match x.iter().position(|v| !v.is_finite()) {
        Some(i) => Err(crate::Error::Analysis(format!(
            "{name}: sample {i} is {}, not a finite number",
            x[i]
        ))),
        None => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn channel_lists_parse_and_unknown_names_are_named() {
        assert_eq!(
            Channel::parse_list("gx, az,gx").unwrap(),
            vec![Channel::Gx, Channel::Az]
        );
        let e = Channel::parse_list("gx,mz").unwrap_err().to_string();
        assert!(e.contains("'mz'"), "{e}");
        assert!(Channel::parse_list(" , ").is_err());
        assert_eq!(Channel::Ay.axis(), 1);
        assert!(!Channel::Ay.is_gyro() && Channel::Gz.is_gyro());
    }

    #[test]
    fn non_finite_values_are_found_by_index() {
        let e = check_finite("gx", &[0.0, 1.0, f64::NAN]).unwrap_err().to_string();
        assert!(e.contains("gx") && e.contains("sample 2"), "{e}");
        assert!(check_finite("gx", &[0.0, 1.0]).is_ok());
    }
}
