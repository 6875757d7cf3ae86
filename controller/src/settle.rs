//! When has the IMU stream settled on a step? Deciding it from the data, not from the clock.
//!
//! The table's "at target" reply and the IMU samples travel different links with different delays. Over a
//! pseudo-terminal at a high simulator time scale the IMU pipeline easily holds a thousand samples, so
//! samples that arrive after the table reported its target may still show the move, or even the previous
//! step. A step's data have therefore settled only when, after the table reported its target,
//!
//! 1. the stream has shown the move (a departure from the previous step's mean), if the table had to move,
//! 2. and then `window` consecutive samples agree with the prediction for the new step: the previous step's
//!    measured mean plus the change of the reference inputs, within tolerances that cover the scale-factor,
//!    misalignment and g-sensitivity errors of an uncalibrated MEMS IMU and the measured noise.
//!
//! The settle count of the step starts after that.

use ratectl_drivers::bridge::ImuSample;

/// Relative scale-factor error the prediction tolerates on the changed channel.
const SCALE_TOL: f64 = 0.03;
/// Cross-axis coupling (misalignment) tolerated, relative to the largest change.
const CROSS_TOL: f64 = 0.02;
/// g-sensitivity tolerated, deg/s per g of change.
const GSENS_TOL_DPS_PER_G: f64 = 0.1;
/// Drift between two steps tolerated: gyro deg/s, accel g.
const GYRO_FLOOR_DPS: f64 = 0.05;
const ACCEL_FLOOR_G: f64 = 0.005;
/// Noise multiple: a sample further than this many σ is not noise.
const NOISE_K: f64 = 6.0;
/// Consecutive agreeing samples that make the stream settled.
pub const WINDOW: u64 = 50;

/// Six channels: gyro x, y, z (deg/s), then accel x, y, z (g).
pub type Channels = [f64; 6];

pub fn channels(s: &ImuSample) -> Channels {
    [
        s.gyro_dps[0],
        s.gyro_dps[1],
        s.gyro_dps[2],
        s.accel_g[0],
        s.accel_g[1],
        s.accel_g[2],
    ]
}

/// What the stream looked like on the previous step: its mean, its per-sample spread, and its reference.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Baseline {
    pub mean: Channels,
    pub sigma: Channels,
    pub reference: Channels,
}

impl Baseline {
    /// Mean and sample standard deviation of `samples` (at least one).
    pub fn from_samples(samples: impl Iterator<Item = Channels>, reference: Channels) -> Baseline {
        let (mut n, mut mean, mut m2) = (0.0, [0.0; 6], [0.0; 6]);
        for x in samples {
            n += 1.0;
            for k in 0..6 {
                let d = x[k] - mean[k];
                mean[k] += d / n;
                m2[k] += d * (x[k] - mean[k]);
            }
        }
        let sigma = m2.map(|v| if n > 1.0 { (v / (n - 1.0)).sqrt() } else { 0.0 });
        Baseline { mean, sigma, reference }
    }
}

#[derive(Debug, Clone)]
pub struct SettleDetector {
    baseline_mean: Channels,
    prediction: Channels,
    tol: Channels,
    departure_tol: Channels,
    departed: bool,
    table_at_target: bool,
    agreeing: u64,
}

fn max_abs(v: &[f64]) -> f64 {
    v.iter().fold(0.0, |m, x| m.max(x.abs()))
}

impl SettleDetector {
    /// `needs_departure`: the table had to move for this step, so data that still look like the previous
    /// step are stale.
    pub fn new(prev: &Baseline, reference: Channels, needs_departure: bool) -> Self {
        let delta: Channels = std::array::from_fn(|k| reference[k] - prev.reference[k]);
        let (dw, df) = (max_abs(&delta[..3]), max_abs(&delta[3..]));
        let tol = std::array::from_fn(|k| {
            let noise = NOISE_K * prev.sigma[k];
            if k < 3 {
                SCALE_TOL * delta[k].abs() + CROSS_TOL * dw + GSENS_TOL_DPS_PER_G * df + GYRO_FLOOR_DPS + noise
            } else {
                SCALE_TOL * delta[k].abs() + CROSS_TOL * df + ACCEL_FLOOR_G + noise
            }
        });
        let departure_tol =
            std::array::from_fn(|k| NOISE_K * prev.sigma[k] + if k < 3 { GYRO_FLOOR_DPS } else { ACCEL_FLOOR_G });
        SettleDetector {
            baseline_mean: prev.mean,
            prediction: std::array::from_fn(|k| prev.mean[k] + delta[k]),
            tol,
            departure_tol,
            departed: !needs_departure,
            table_at_target: false,
            agreeing: 0,
        }
    }

    /// The latest table poll: at the step's target, or not (again).
    pub fn table_at_target(&mut self, at: bool) {
        self.table_at_target = at;
        if !at {
            self.agreeing = 0;
        }
    }

    /// Gives up waiting for the departure (a move too small to show in the data).
    pub fn assume_departed(&mut self) {
        self.departed = true;
    }

    pub fn departed(&self) -> bool {
        self.departed
    }

    /// Feeds one sample; true once the stream has settled.
    pub fn push(&mut self, x: &Channels) -> bool {
        if !self.departed {
            self.departed = (0..6).any(|k| (x[k] - self.baseline_mean[k]).abs() > self.departure_tol[k]);
            return false;
        }
        let agrees = (0..6).all(|k| (x[k] - self.prediction[k]).abs() <= self.tol[k]);
        if self.table_at_target && agrees {
            self.agreeing += 1;
        } else {
            self.agreeing = 0;
        }
        self.agreeing >= WINDOW
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn base(mean: Channels, reference: Channels) -> Baseline {
        Baseline {
            mean,
            sigma: [0.05, 0.05, 0.05, 0.008, 0.008, 0.008],
            reference,
        }
    }

    #[test]
    fn stale_data_of_the_previous_step_never_settle_a_moved_step() {
        // Previous: z up at rest. New: 22.5° about x. Stale samples equal the previous mean.
        let prev_ref = [0.0, 0.0, 0.0, 0.0, 0.0, 1.0];
        let new_ref = [0.0, 0.0, 0.0, 0.0, -0.3827, 0.9239];
        let b = base([1.1, 1.1, 1.7, 0.35, 0.35, 1.25], prev_ref);
        let mut d = SettleDetector::new(&b, new_ref, true);
        d.table_at_target(true);
        for _ in 0..10_000 {
            assert!(!d.push(&b.mean));
        }
        // The move shows (the gyro turns at 40 deg/s), then the new orientation holds.
        assert!(!d.push(&[41.0, 1.1, 1.7, 0.35, 0.1, 1.1]));
        let settled: Channels = std::array::from_fn(|k| b.mean[k] + new_ref[k] - prev_ref[k] + 0.002);
        let n = (0..1000).position(|_| d.push(&settled)).unwrap() as u64;
        assert_eq!(n + 1, WINDOW);
    }

    #[test]
    fn a_ramp_or_cruise_does_not_settle_a_rate_step() {
        let b = base([1.1, 1.1, 1.7, 0.35, 0.35, 1.25], [0.0, 0.0, 0.0, 0.0, 0.0, 1.0]);
        let new_ref = [0.0, 0.0, 100.0, 0.0, 0.0, 1.0];
        let mut d = SettleDetector::new(&b, new_ref, true);
        d.table_at_target(true);
        // Ramp at 100 deg/s² sampled at 1 kHz: 0.1 deg/s per sample.
        let mut i = 0;
        let settled_at = loop {
            let rate = (0.1 * i as f64).min(101.5);
            if d.push(&[1.1, 1.1, 1.7 + rate, 0.35, 0.35, 1.25]) {
                break i;
            }
            i += 1;
        };
        // It settles only within the last 3 % of the ramp, after the window.
        assert!(
            settled_at as f64 * 0.1 > 101.5 - 0.03 * 100.0 - 2.0 - 0.35,
            "settled at sample {settled_at}"
        );
        assert!(settled_at < 1015 + WINDOW as usize + 1);
    }

    #[test]
    fn no_move_needs_no_departure_and_waits_for_the_table() {
        let b = base([0.0; 6], [0.0; 6]);
        let mut d = SettleDetector::new(&b, [0.0; 6], false);
        for _ in 0..100 {
            assert!(!d.push(&[0.0; 6]), "settled before the table reported its target");
        }
        d.table_at_target(true);
        assert!((0..WINDOW).map(|_| d.push(&[0.0; 6])).last().unwrap());
    }

    #[test]
    fn baseline_statistics() {
        let b = Baseline::from_samples([[1.0; 6], [3.0; 6]].into_iter(), [0.0; 6]);
        assert_eq!(b.mean, [2.0; 6]);
        assert!((b.sigma[0] - 2f64.sqrt()).abs() < 1e-12);
    }
}
