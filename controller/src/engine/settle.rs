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
//!    misalignment and g-sensitivity errors of an uncalibrated MEMS IMU and the measured noise,
//! 3. and those samples are stationary: no channel's least-squares slope over the window is beyond what the
//!    noise explains. The tolerances of (2) must be wide (3 % of a 200 deg/s change is 6 deg/s, 60 ms of a
//!    100 deg/s² ramp), so (2) alone can agree while a ramp is still ending; the slope of a ramp (0.1 deg/s
//!    per sample at 100 deg/s² and 1 kHz) is hundreds of times its noise bound, so (3) waits for its end.
//!
//! With (3) the data that follow are the new step's, and the step's settle count (0 by default) starts.

use ratectl_drivers::bridge::ImuSample;
use ratectl_procedures::estimate::dwell::DwellStats;

/// Relative scale-factor error the prediction tolerates on the changed channel.
const SCALE_TOL: f64 = 0.03;
/// Cross-axis coupling (misalignment) tolerated, relative to the largest change.
const CROSS_TOL: f64 = 0.02;
/// g-sensitivity tolerated, deg/s per g of change.
const GSENS_TOL_DPS_PER_G: f64 = 0.1;
/// Drift between two steps tolerated: gyro deg/s, accel g.
const GYRO_FLOOR_DPS: f64 = 0.05;
const ACCEL_FLOOR_G: f64 = 0.005;
/// The largest offset of the accelerometers from the rotation centre the prediction tolerates, m: its
/// centripetal acceleration is not in the reference inputs (the lever arm is what the fit may estimate).
pub const MAX_LEVER_ARM_M: f64 = 0.15;
/// Noise multiple: a sample further than this many σ is not noise.
const NOISE_K: f64 = 6.0;
/// Consecutive agreeing samples that make the stream settled.
pub const WINDOW: u64 = 50;
/// A window is stationary when every channel's slope is within this many of its noise σ.
const SLOPE_K: f64 = 5.0;
/// The per-sample noise assumed at least, for the slope test of a noise-free (simulated) stream: about a
/// quantisation step (gyro deg/s, accel g).
const SLOPE_NOISE_FLOOR: [f64; 2] = [0.005, 0.0005];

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
        let mut stats = DwellStats::new(0);
        for x in samples {
            stats.push([x[0], x[1], x[2]], [x[3], x[4], x[5]]);
        }
        Baseline::from_stats(&stats, reference)
    }

    /// Mean and sample standard deviation of a dwell (whose channels are in the same order).
    pub fn from_stats(stats: &DwellStats, reference: Channels) -> Baseline {
        Baseline {
            mean: stats.mean().into(),
            sigma: stats.sigma().into(),
            reference,
        }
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
    /// The largest slope per sample each channel's window may have and be stationary.
    slope_tol: Channels,
    /// The last `WINDOW` samples, oldest first from `next`.
    recent: Vec<Channels>,
    next: usize,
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
        let omega2 = |c: &Channels| (c[0] * c[0] + c[1] * c[1] + c[2] * c[2]) * (std::f64::consts::PI / 180.0).powi(2);
        let centripetal_g =
            MAX_LEVER_ARM_M * (omega2(&reference) - omega2(&prev.reference)).abs() / ratectl_procedures::G0_MPS2;
        let tol = std::array::from_fn(|k| {
            let noise = NOISE_K * prev.sigma[k];
            if k < 3 {
                SCALE_TOL * delta[k].abs() + CROSS_TOL * dw + GSENS_TOL_DPS_PER_G * df + GYRO_FLOOR_DPS + noise
            } else {
                SCALE_TOL * delta[k].abs() + CROSS_TOL * df + ACCEL_FLOOR_G + centripetal_g + noise
            }
        });
        let departure_tol =
            std::array::from_fn(|k| NOISE_K * prev.sigma[k] + if k < 3 { GYRO_FLOOR_DPS } else { ACCEL_FLOOR_G });
        // σ of the least-squares slope of n white samples of σ: σ·√(12 / (n (n² − 1))).
        let n = WINDOW as f64;
        let slope_sigma = (12.0 / (n * (n * n - 1.0))).sqrt();
        let slope_tol =
            std::array::from_fn(|k| SLOPE_K * slope_sigma * prev.sigma[k].max(SLOPE_NOISE_FLOOR[usize::from(k >= 3)]));
        SettleDetector {
            baseline_mean: prev.mean,
            prediction: std::array::from_fn(|k| prev.mean[k] + delta[k]),
            tol,
            departure_tol,
            departed: !needs_departure,
            table_at_target: false,
            agreeing: 0,
            slope_tol,
            recent: Vec::with_capacity(WINDOW as usize),
            next: 0,
        }
    }

    /// The window holds no trend: every channel's least-squares slope is within the noise.
    fn stationary(&self) -> bool {
        let n = self.recent.len();
        let xm = (n as f64 - 1.0) / 2.0;
        let sxx = (n * (n * n - 1)) as f64 / 12.0;
        (0..6).all(|k| {
            let ym = self.recent.iter().map(|x| x[k]).sum::<f64>() / n as f64;
            let sxy: f64 = (0..n)
                .map(|i| (i as f64 - xm) * (self.recent[(self.next + i) % n][k] - ym))
                .sum();
            (sxy / sxx).abs() <= self.slope_tol[k]
        })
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
        if self.recent.len() < WINDOW as usize {
            self.recent.push(*x);
        } else {
            self.recent[self.next] = *x;
            self.next = (self.next + 1) % self.recent.len();
        }
        self.agreeing >= WINDOW && self.stationary()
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
    fn an_imu_off_centre_settles_on_a_fast_rate_step() {
        // 100 mm off centre at 200 deg/s: 0.124 g towards the centre that no reference carries.
        let b = base([1.1, 1.1, 1.7, 0.35, 0.35, 1.25], [0.0, 0.0, 0.0, 0.0, 0.0, 1.0]);
        let new_ref = [0.0, 0.0, 200.0, 0.0, 0.0, 1.0];
        let mut d = SettleDetector::new(&b, new_ref, true);
        d.table_at_target(true);
        let w = 200f64.to_radians();
        let c = 0.1 * w * w / ratectl_procedures::G0_MPS2;
        assert!(!d.push(&[100.0, 1.1, 1.7, 0.35, 0.35, 1.25]));
        let at_rate = [1.1, 1.1, 201.7, 0.35 - c, 0.35, 1.25];
        let n = (0..1000).position(|_| d.push(&at_rate)).expect("settles") as u64;
        assert_eq!(n + 1, WINDOW);
    }

    /// Deterministic Gaussian noise (xorshift and Box-Muller), so the tests need no RNG crate.
    struct Noise(u64);
    impl Noise {
        fn uniform(&mut self) -> f64 {
            self.0 ^= self.0 << 13;
            self.0 ^= self.0 >> 7;
            self.0 ^= self.0 << 17;
            ((self.0 >> 11) as f64 + 0.5) / (1u64 << 53) as f64
        }
        fn gauss(&mut self) -> f64 {
            let (u, v) = (self.uniform(), self.uniform());
            (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
        }
    }

    #[test]
    fn a_spin_up_is_not_settled_until_its_ramp_has_ended() {
        // 0 → 200 deg/s at 100 deg/s²: the agreement tolerance on z is 3 % + 2 % of 200 plus noise, over
        // 10 deg/s, i.e. the last 100 samples of the ramp agree: more than a window. The noisy ramp must
        // still not settle before it ends, and must settle soon after.
        let b = base([1.1, 1.1, 1.7, 0.35, 0.35, 1.25], [0.0, 0.0, 0.0, 0.0, 0.0, 1.0]);
        let sigma = b.sigma;
        let mut d = SettleDetector::new(&b, [0.0, 0.0, 200.0, 0.0, 0.0, 1.0], true);
        d.table_at_target(true);
        let mut noise = Noise(0x9e37_79b9_7f4a_7c15);
        let ramp_end = 2000;
        let settled_at = (0..10_000)
            .find(|&i| {
                let rate = (0.1 * i as f64).min(200.0);
                let x: Channels =
                    std::array::from_fn(|k| b.mean[k] + if k == 2 { rate } else { 0.0 } + sigma[k] * noise.gauss());
                d.push(&x)
            })
            .unwrap();
        assert!(
            settled_at >= ramp_end,
            "settled at sample {settled_at}, before the ramp ends at {ramp_end}"
        );
        assert!(
            settled_at <= ramp_end + WINDOW as usize + 10,
            "settled only at sample {settled_at}"
        );
    }

    #[test]
    fn white_noise_at_rest_settles_after_one_window() {
        // The slope test must not hold up a stationary stream: over many windows of pure noise (σ as the
        // baseline measured it), each settles within a few samples of the window.
        let b = base([1.1, 1.1, 1.7, 0.35, 0.35, 1.25], [0.0, 0.0, 0.0, 0.0, 0.0, 1.0]);
        let mut noise = Noise(12345);
        for _ in 0..200 {
            let mut d = SettleDetector::new(&b, b.reference, false);
            d.table_at_target(true);
            let n = 1
                + (0..1000)
                    .position(|_| {
                        let x: Channels = std::array::from_fn(|k| b.mean[k] + b.sigma[k] * noise.gauss());
                        d.push(&x)
                    })
                    .unwrap() as u64;
            assert!(n <= WINDOW + 5, "settled after {n} samples");
        }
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
