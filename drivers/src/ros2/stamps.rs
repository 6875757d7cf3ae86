//! `ros2://` messages to samples: stamps to counters, units converted, bad messages counted. No I/O.

use super::msg;
use crate::bridge::{BridgeStats, ImuSample};
use crate::imu::STANDARD_GRAVITY_MPS2;

/// Messages the rate is estimated from when the URI gives none.
pub(super) const RATE_WARMUP: usize = 32;

/// The rate of a stream from its first stamps, rounded to 1 Hz; `None` when they do not advance.
pub(super) fn estimate_rate_hz(stamps_ns: &[i64]) -> Option<f64> {
    let mut d: Vec<i64> = stamps_ns.windows(2).map(|w| w[1] - w[0]).filter(|d| *d > 0).collect();
    if d.len() < RATE_WARMUP / 2 {
        return None;
    }
    d.sort_unstable();
    // The median says roughly how long a period is, so how many periods the span holds (gaps included);
    // the span over that many periods is the period, with the jitter of two stamps only.
    let span = (stamps_ns[stamps_ns.len() - 1] - stamps_ns[0]) as f64;
    let periods = (span / d[d.len() / 2] as f64).round();
    let rate = (periods * 1e9 / span).round();
    (rate >= 1.0).then_some(rate)
}

pub(super) fn stamp_ns(m: &msg::Imu) -> i64 {
    i64::from(m.header.stamp.sec) * 1_000_000_000 + i64::from(m.header.stamp.nanosec)
}

#[derive(Debug)]
pub(super) struct Stamps {
    pub(super) rate_hz: f64,
    first_ns: Option<i64>,
    last: Option<u64>,
    pub(super) stats: BridgeStats,
}

impl Stamps {
    pub(super) fn new(rate_hz: f64) -> Stamps {
        Stamps {
            rate_hz,
            first_ns: None,
            last: None,
            stats: BridgeStats::default(),
        }
    }

    fn bad(&mut self) -> Option<ImuSample> {
        self.stats.bad_frames += 1;
        None
    }

    pub(super) fn accept(&mut self, m: &msg::Imu) -> Option<ImuSample> {
        let w: [f64; 3] = (&m.angular_velocity).into();
        let a: [f64; 3] = (&m.linear_acceleration).into();
        if !w.iter().chain(&a).all(|v| v.is_finite()) {
            return self.bad();
        }
        let t = stamp_ns(m);
        let first = *self.first_ns.get_or_insert(t);
        let dt_s = (t - first) as f64 * 1e-9;
        if dt_s < 0.0 {
            return self.bad();
        }
        let counter = (dt_s * self.rate_hz).round() as u64;
        match self.last {
            Some(last) if counter <= last => return self.bad(),
            Some(last) if counter > last + 1 => {
                self.stats.gaps += 1;
                self.stats.samples_missing += counter - last - 1;
            }
            _ => {}
        }
        self.last = Some(counter);
        self.stats.frames += 1;
        Some(ImuSample {
            counter,
            gyro_dps: w.map(f64::to_degrees),
            accel_g: a.map(|x| x / STANDARD_GRAVITY_MPS2),
            temp_c: 0.0,
            diag: 0,
            mag_ut: None,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use msg::{Header, Imu, Quaternion, Time, Vector3};

    fn imu(t_ns: i64, w: [f64; 3], a: [f64; 3]) -> Imu {
        Imu {
            header: Header {
                stamp: Time {
                    sec: (t_ns / 1_000_000_000) as i32,
                    nanosec: (t_ns % 1_000_000_000) as u32,
                },
                frame_id: "imu".into(),
            },
            orientation: Quaternion {
                x: 0.0,
                y: 0.0,
                z: 0.0,
                w: 1.0,
            },
            orientation_covariance: [0.0; 9],
            angular_velocity: Vector3::from(w),
            angular_velocity_covariance: [0.0; 9],
            linear_acceleration: Vector3::from(a),
            linear_acceleration_covariance: [0.0; 9],
        }
    }

    #[test]
    fn stamps_become_counters_and_units_are_converted_at_the_edge() {
        let mut s = Stamps::new(1000.0);
        let t0 = 1_700_000_000_000_000_000;
        let a = s.accept(&imu(t0, [1.0, 0.0, -0.5], [0.0, 0.0, 9.80665])).unwrap();
        assert_eq!(a.counter, 0);
        assert_eq!(a.gyro_dps, [1.0f64.to_degrees(), 0.0, (-0.5f64).to_degrees()]);
        assert_eq!(a.accel_g, [0.0, 0.0, 1.0]);
        // 1 ms later, then a skip of two samples, then 40 µs of jitter.
        assert_eq!(s.accept(&imu(t0 + 1_000_000, [0.0; 3], [0.0; 3])).unwrap().counter, 1);
        assert_eq!(s.accept(&imu(t0 + 4_000_000, [0.0; 3], [0.0; 3])).unwrap().counter, 4);
        assert_eq!(s.accept(&imu(t0 + 5_040_000, [0.0; 3], [0.0; 3])).unwrap().counter, 5);
        assert_eq!((s.stats.gaps, s.stats.samples_missing), (1, 2));
        // Reordered, repeated, before the first, NaN: each dropped and counted.
        assert!(s.accept(&imu(t0 + 3_000_000, [0.0; 3], [0.0; 3])).is_none());
        assert!(s.accept(&imu(t0 + 5_000_000, [0.0; 3], [0.0; 3])).is_none());
        assert!(s.accept(&imu(t0 - 1_000_000, [0.0; 3], [0.0; 3])).is_none());
        assert!(s.accept(&imu(t0 + 6_000_000, [f64::NAN, 0.0, 0.0], [0.0; 3])).is_none());
        assert!(s
            .accept(&imu(t0 + 6_000_000, [0.0; 3], [0.0, f64::INFINITY, 0.0]))
            .is_none());
        assert_eq!(s.stats.bad_frames, 5);
        assert_eq!(s.accept(&imu(t0 + 6_000_000, [0.0; 3], [0.0; 3])).unwrap().counter, 6);
        assert_eq!(s.stats.frames, 5);
    }

    #[test]
    fn the_rate_is_told_from_the_stamps_through_jitter_and_gaps() {
        let jitter = [0, 30_000, -20_000, 10_000];
        let stamps: Vec<i64> = (0..40).map(|i| i * 2_500_000 + jitter[i as usize % 4]).collect();
        assert_eq!(estimate_rate_hz(&stamps), Some(400.0));
        // Three samples lost in the middle.
        let gappy: Vec<i64> = stamps
            .iter()
            .enumerate()
            .filter(|(i, _)| !(10..13).contains(i))
            .map(|(_, t)| *t)
            .collect();
        assert_eq!(estimate_rate_hz(&gappy), Some(400.0));
        assert_eq!(estimate_rate_hz(&stamps[..5]), None);
    }
}
