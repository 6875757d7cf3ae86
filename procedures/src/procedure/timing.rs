//! Procedure timing: when each step's dwell starts and ends on a real run, and the physical minimum.
//!
//! The model follows what the sequencer (controller `sequencer.rs`) and the simulated table
//! (`sim-table/src/table.rs`) really do, step by step, in the order the steps are given:
//!
//! 1. After the previous dwell's last sample the sequencer sends the next step's demands; they take effect on
//!    the table [`SettleModel::command_latency_samples`] later (the IMU pipeline lag plus the command round
//!    trips). Before the first step the run has spent [`SettleModel::start_samples`] on preparing the table
//!    and taking the at-rest baseline.
//! 2. Every axis moves at once; the move lasts as long as its slowest axis:
//!    - a position axis takes the least path (continuous axes, −180..180°) with a time-optimal trapezoid, or a
//!      triangle when the peak rate stays below the position-mode rate limit. An axis that still turns (left
//!      by a rate step) keeps its rate into the move: it decelerates into the move if the target lies ahead
//!      and can be reached without overshooting, otherwise it brakes to rest and moves back;
//!    - a rate axis slews its rate from where it is (0 after a position step) to the demand at the rate-mode
//!      acceleration limit; it is never stopped between two rate steps.
//! 3. The settle detector confirms the step [`SettleModel::detect_samples`] after the table reached the
//!    target (its window of agreeing samples plus what detection loses at the end of the move), then the
//!    sequencer counts the step's `settle_samples` (at least one sample: the detector's last sample is not
//!    counted) and the dwell starts on the sample after.
//! 4. After the last dwell the table is brought to rest: rate axes decelerate at the rate-mode limit.
//!
//! The physical minimum is the dwells plus the time-optimal moves (same profiles, from the same states),
//! with no latency, detection or settle wait: what an ideal controller on the same table could do.

use crate::geometry::frames::{wrap_deg, AxisTriple};
use crate::procedure::{AxisDemand, Procedure};
use crate::{Error, Result};
use serde::{Deserialize, Serialize};

/// Per-axis motion limits (index 0 = axis 1 = inner), as the controller sets them on the table at the start
/// of a run. The station configuration's `[limits]` table.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MotionLimits {
    /// Rate limit while moving to a position, deg/s.
    pub position_rate_dps: [f64; 3],
    /// Acceleration limit while moving to a position, deg/s².
    pub position_accel_dps2: [f64; 3],
    /// Largest rate a rate demand may ask for, deg/s.
    pub rate_dps: [f64; 3],
    /// Acceleration limit in rate mode, deg/s².
    pub rate_accel_dps2: [f64; 3],
    /// The travel of an axis with end stops or a cable wrap, deg; `-inf` and `inf` (the default) for an axis
    /// that turns without end. An axis with a finite travel cannot be given a rate.
    pub position_min_deg: [f64; 3],
    pub position_max_deg: [f64; 3],
}

impl Default for MotionLimits {
    fn default() -> Self {
        MotionLimits {
            position_rate_dps: [100.0; 3],
            position_accel_dps2: [100.0; 3],
            rate_dps: [300.0; 3],
            rate_accel_dps2: [100.0; 3],
            position_min_deg: [f64::NEG_INFINITY; 3],
            position_max_deg: [f64::INFINITY; 3],
        }
    }
}

/// A script's own `[limits]`: each given one may only lower the station's (see [`MotionLimits::tightened`]).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LimitOverrides {
    pub position_rate_dps: Option<[f64; 3]>,
    pub position_accel_dps2: Option<[f64; 3]>,
    pub rate_dps: Option<[f64; 3]>,
    pub rate_accel_dps2: Option<[f64; 3]>,
}

impl MotionLimits {
    /// Every limit positive and finite; the error names the first that is not.
    pub fn validate(&self) -> std::result::Result<(), String> {
        for (name, v) in [
            ("position_rate_dps", self.position_rate_dps),
            ("position_accel_dps2", self.position_accel_dps2),
            ("rate_dps", self.rate_dps),
            ("rate_accel_dps2", self.rate_accel_dps2),
        ] {
            if v.iter().any(|x| !(x.is_finite() && *x > 0.0)) {
                return Err(format!("{name} must be three positive numbers, got {v:?}"));
            }
        }
        for i in 0..3 {
            let (lo, hi) = (self.position_min_deg[i], self.position_max_deg[i]);
            if lo.is_nan() || hi.is_nan() || lo >= hi {
                return Err(format!(
                    "axis {}: position_min_deg {lo} must be below position_max_deg {hi} (-inf and inf for an \
                     axis without end stops)",
                    i + 1
                ));
            }
        }
        Ok(())
    }

    /// Whether axis `i` (0-based) turns without end stops.
    pub fn continuous(&self, i: usize) -> bool {
        self.position_min_deg[i] == f64::NEG_INFINITY && self.position_max_deg[i] == f64::INFINITY
    }

    /// These limits lowered by a script's own: a script can ask for less than the station allows, never for
    /// more. The error names the script's key, the axis, its value and the station's limit.
    pub fn tightened(&self, by: &LimitOverrides) -> std::result::Result<MotionLimits, String> {
        let mut out = *self;
        for (name, mine, theirs) in [
            ("position_rate_dps", &mut out.position_rate_dps, by.position_rate_dps),
            (
                "position_accel_dps2",
                &mut out.position_accel_dps2,
                by.position_accel_dps2,
            ),
            ("rate_dps", &mut out.rate_dps, by.rate_dps),
            ("rate_accel_dps2", &mut out.rate_accel_dps2, by.rate_accel_dps2),
        ] {
            let Some(v) = theirs else { continue };
            for i in 0..3 {
                if !(v[i].is_finite() && v[i] > 0.0) {
                    return Err(format!(
                        "[limits] {name}: axis {} must be positive, got {}",
                        i + 1,
                        v[i]
                    ));
                }
                if v[i] > mine[i] {
                    return Err(format!(
                        "[limits] {name}: axis {} asks {} but the table's absolute limit is {}; a script can only \
                         lower the configured limits",
                        i + 1,
                        v[i],
                        mine[i]
                    ));
                }
                mine[i] = v[i];
            }
        }
        Ok(out)
    }
}

/// What a run spends around the moves, in IMU samples, beyond the step's own `settle_samples`.
///
/// Two parts. The settle detector's window is counted in samples. The controller's reaction is wall time: the
/// IMU samples reach the sequencer through a pipeline, and its commands go out as link round trips, so from a
/// dwell's last sample to the table moving a fixed wall time passes, which is `time_scale` times as many
/// samples on a simulator running `time_scale` times faster than real time. [`SettleModel::simulator`]
/// scales the wall-time parts measured on the simulator over pseudo-terminals; the default is its
/// `time_scale = 1` (real time). See docs/src/method/timing.md for the measurements.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SettleModel {
    /// From the run's first IMU sample to the first step's demands taking effect: limits, interlocks, the
    /// wait for rest and the 200-sample baseline.
    pub start_samples: u64,
    /// From a dwell's last sample to the next step's demands taking effect on the table.
    pub command_latency_samples: u64,
    /// From the table reaching the target to the settle detector confirming the step: its 50-sample window,
    /// less the few samples at the end of the move that already agree.
    pub detect_samples: u64,
}

/// Measured on the simulator (release build, pseudo-terminal links, 2 cores under load; time scales 10 and
/// 50): the wall time from a dwell's last sample to the next move starting.
pub const SIM_COMMAND_LATENCY_S: f64 = 0.0084;
/// The wall time from the first IMU sample to the first move starting (the baseline's 200 samples are
/// taken from the backlog of the stream meanwhile, so they add no time of their own at high time scales).
pub const SIM_START_LATENCY_S: f64 = 0.044;
/// Samples the sequencer's baseline takes before the first step, at least.
const BASELINE_SAMPLES: u64 = 200;
/// Measured: the detector confirms a median 45 samples after the modelled end of the move.
pub const SIM_DETECT_SAMPLES: u64 = 45;

impl SettleModel {
    /// The simulator at `time_scale` (1 = real time) with the IMU at `sample_rate_hz`.
    pub fn simulator(time_scale: f64, sample_rate_hz: f64) -> SettleModel {
        let samples = |wall_s: f64| (wall_s * time_scale * sample_rate_hz).round().max(0.0) as u64;
        SettleModel {
            start_samples: samples(SIM_START_LATENCY_S).max(BASELINE_SAMPLES) + 20,
            command_latency_samples: samples(SIM_COMMAND_LATENCY_S),
            detect_samples: SIM_DETECT_SAMPLES,
        }
    }
}

impl Default for SettleModel {
    fn default() -> Self {
        SettleModel::simulator(1.0, crate::procedure::DEFAULT_SAMPLE_RATE_HZ)
    }
}

/// When one step happens. Samples count from the run's first IMU sample at the procedure's sample rate.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct StepTiming {
    /// The step's own (1-based) index.
    pub index: u32,
    /// The move into this step, time-optimal under the limits, s.
    pub move_s: f64,
    /// Everything else between the previous dwell's end (for the first step: the run's first sample) and
    /// this dwell's start: command latency (the run's start), detection and the step's settle samples, s.
    pub settle_s: f64,
    /// First sample of the dwell.
    pub dwell_start_sample: u64,
    /// One past the dwell's last sample.
    pub dwell_end_sample: u64,
    pub dwell_start_s: f64,
    pub dwell_end_s: f64,
}

/// The predicted timing of a whole run.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Schedule {
    /// In the order the steps were given.
    pub steps: Vec<StepTiming>,
    /// From the run's first sample until the table is at rest after the last dwell, s.
    pub duration_s: f64,
    /// Dwells plus time-optimal moves (the final stop included), without latency or settle, s.
    pub minimum_s: f64,
}

/// A 1-D move to rest at a point `distance_deg` away (signed, the least path), starting at rate `v0_dps`,
/// under a rate limit `vmax_dps` and acceleration `a_dps2`, the way the simulated servo flies it: it aims by
/// the least path at every instant, so an axis that still turns flies into the move when the target lies
/// ahead and braking stops on it, and otherwise brakes at the full acceleration, then comes back from where
/// it stopped; when braking carries it past the point opposite the target, the target lies ahead again.
/// Returns the duration, s.
pub fn position_move_s(distance_deg: f64, v0_dps: f64, vmax_dps: f64, a_dps2: f64) -> f64 {
    let a = a_dps2;
    if v0_dps == 0.0 {
        return forward_move_s(wrap_deg(distance_deg).abs(), 0.0, vmax_dps, a);
    }
    // Mirror so the axis turns forward (+); f is the distance to the target going forward, in [0, 360).
    let s = v0_dps.signum();
    let (mut f, mut v, mut t) = ((s * distance_deg).rem_euclid(360.0), v0_dps.abs(), 0.0);
    // Each round either ends the move or brakes through the opposite point, which lowers v: few rounds.
    loop {
        let brake_deg = v * v / (2.0 * a);
        // How far the axis may brake before the least path flips to the other side.
        let (flip_deg, ahead) = if f <= 180.0 {
            (f + 180.0, true)
        } else {
            (f - 180.0, false)
        };
        if ahead && brake_deg <= f {
            return t + forward_move_s(f, v, vmax_dps, a);
        }
        if brake_deg <= flip_deg || v == 0.0 {
            // Brakes to rest on this side, then the least path from there.
            return t + v / a + forward_move_s(wrap_deg(f - brake_deg).abs(), 0.0, vmax_dps, a);
        }
        let v_flip = (v * v - 2.0 * a * flip_deg).sqrt();
        t += (v - v_flip) / a;
        v = v_flip;
        f = 180.0;
    }
}

/// Time-optimal move over `d ≥ 0` from rate `0 ≤ v0` (stoppable within `d`) to rest.
fn forward_move_s(d: f64, v0: f64, vmax: f64, a: f64) -> f64 {
    if d == 0.0 && v0 == 0.0 {
        return 0.0;
    }
    if v0 > vmax {
        // Slow down to the limit, then cruise and brake.
        let slow_deg = (v0 * v0 - vmax * vmax) / (2.0 * a);
        return (v0 - vmax) / a + (d - slow_deg - vmax * vmax / (2.0 * a)) / vmax + vmax / a;
    }
    // Triangle: accelerate to the peak, brake from it; the peak solves (vp² − v0²)/2a + vp²/2a = d.
    let vp = (a * d + 0.5 * v0 * v0).sqrt();
    if vp <= vmax {
        return (2.0 * vp - v0) / a;
    }
    // Trapezoid: accelerate to the limit, cruise, brake.
    let ramps_deg = (2.0 * vmax * vmax - v0 * v0) / (2.0 * a);
    (vmax - v0) / a + vmax / a + (d - ramps_deg) / vmax
}

/// Slewing a rate from `from_dps` to `to_dps` at `a_dps2`: duration, s, and the angle turned meanwhile, deg.
pub fn rate_slew_s(from_dps: f64, to_dps: f64, a_dps2: f64) -> (f64, f64) {
    let t = (to_dps - from_dps).abs() / a_dps2;
    (t, 0.5 * (from_dps + to_dps) * t)
}

/// One axis as the model tracks it between steps.
#[derive(Debug, Clone, Copy)]
struct AxisModel {
    pos_deg: f64,
    rate_dps: f64,
}

/// The move of one axis into `demand`: duration, s, and the axis afterwards at the move's end.
fn axis_move(ax: usize, a: AxisModel, demand: AxisDemand, l: &MotionLimits) -> (f64, AxisModel) {
    match demand {
        AxisDemand::PositionDeg(p) => {
            let t = position_move_s(
                wrap_deg(p - a.pos_deg),
                a.rate_dps,
                l.position_rate_dps[ax],
                l.position_accel_dps2[ax],
            );
            (
                t,
                AxisModel {
                    pos_deg: wrap_deg(p),
                    rate_dps: 0.0,
                },
            )
        }
        AxisDemand::RateDps(r) => {
            let (t, turned) = rate_slew_s(a.rate_dps, r, l.rate_accel_dps2[ax]);
            (
                t,
                AxisModel {
                    pos_deg: wrap_deg(a.pos_deg + turned),
                    rate_dps: r,
                },
            )
        }
    }
}

/// Predicts when every step of `p` dwells on a run that starts with the table at rest at `start_deg`, in the
/// order of `p.steps`.
pub fn schedule(p: &Procedure, limits: &MotionLimits, start_deg: AxisTriple, settle: &SettleModel) -> Result<Schedule> {
    let err = |message: String| Error::Procedure {
        path: p.name.clone(),
        message,
    };
    limits.validate().map_err(|m| err(format!("limits: {m}")))?;
    let fs = p.sample_rate_hz;
    if !(fs.is_finite() && fs > 0.0) {
        return Err(err(format!("sample_rate_hz must be positive, got {fs}")));
    }
    if start_deg.iter().any(|v| !v.is_finite()) {
        return Err(err(format!("start position must be finite, got {start_deg:?}")));
    }
    let mut axes = start_deg.map(|d| AxisModel {
        pos_deg: wrap_deg(d),
        rate_dps: 0.0,
    });
    let mut steps = Vec::with_capacity(p.steps.len());
    // Where the next move takes effect, in samples from the run's first sample.
    let mut cursor = settle.start_samples;
    let mut minimum_s = 0.0;
    for step in &p.steps {
        let mut move_s: f64 = 0.0;
        let mut after = axes;
        for (ax, d) in step.demand.iter().enumerate() {
            if let AxisDemand::RateDps(r) = *d {
                if !(r.is_finite() && r.abs() <= limits.rate_dps[ax]) {
                    return Err(err(format!(
                        "step {}: rate {r} deg/s on axis {} is beyond the rate limit {} deg/s",
                        step.index,
                        ax + 1,
                        limits.rate_dps[ax]
                    )));
                }
            }
            if let AxisDemand::PositionDeg(v) = *d {
                if !v.is_finite() {
                    return Err(err(format!(
                        "step {}: position on axis {} is not finite",
                        step.index,
                        ax + 1
                    )));
                }
            }
            let (t, a) = axis_move(ax, axes[ax], *d, limits);
            move_s = move_s.max(t);
            after[ax] = a;
        }
        if step.dwell_samples == 0 {
            return Err(err(format!("step {}: dwell_samples must be at least 1", step.index)));
        }
        let move_samples = (move_s * fs).ceil() as u64;
        let detected = cursor + move_samples + settle.detect_samples;
        let dwell_start = detected + step.settle_samples.max(1) + 1;
        let dwell_end = dwell_start + step.dwell_samples;
        let prev_end = cursor - settle.command_latency_samples.min(cursor);
        let from_prev = if steps.is_empty() { 0 } else { prev_end };
        let dwell_start_s = dwell_start as f64 / fs;
        steps.push(StepTiming {
            index: step.index,
            move_s,
            settle_s: (dwell_start - from_prev) as f64 / fs - move_s,
            dwell_start_sample: dwell_start,
            dwell_end_sample: dwell_end,
            dwell_start_s,
            dwell_end_s: dwell_end as f64 / fs,
        });
        minimum_s += move_s + step.dwell_samples as f64 / fs;
        // Rate axes keep turning from the end of their slew until the next move takes effect.
        let next = dwell_end + settle.command_latency_samples;
        for (ax, d) in step.demand.iter().enumerate() {
            if let AxisDemand::RateDps(r) = *d {
                let (slew_s, _) = rate_slew_s(axes[ax].rate_dps, r, limits.rate_accel_dps2[ax]);
                let cruise_s = ((next - cursor) as f64 / fs - slew_s).max(0.0);
                after[ax].pos_deg = wrap_deg(after[ax].pos_deg + r * cruise_s);
            }
        }
        axes = after;
        cursor = next;
    }
    // The table is brought to rest after the last dwell: rate axes brake at the rate-mode limit.
    let stop_s = axes
        .iter()
        .zip(limits.rate_accel_dps2)
        .map(|(a, acc)| a.rate_dps.abs() / acc)
        .fold(0.0, f64::max);
    let end = steps.last().map_or(settle.start_samples, |s| s.dwell_end_sample);
    Ok(Schedule {
        steps,
        duration_s: end as f64 / fs + stop_s,
        minimum_s: minimum_s + stop_s,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::procedure::{thesis, Context, Step, StepKind};
    use nalgebra::Vector3;

    fn close(a: f64, b: f64, tol: f64) -> bool {
        (a - b).abs() <= tol
    }

    fn step(index: u32, demand: [AxisDemand; 3], settle_samples: u64, dwell_samples: u64) -> Step {
        Step {
            index,
            kind: if demand.iter().any(|d| matches!(d, AxisDemand::RateDps(_))) {
                StepKind::Rate
            } else {
                StepKind::Static
            },
            label: format!("step {index}"),
            demand,
            specific_force_g: Vector3::zeros(),
            angular_rate_dps: Vector3::zeros(),
            settle_samples,
            dwell_samples,
            thermal: None,
            mount: None,
        }
    }

    fn procedure(steps: Vec<Step>) -> Procedure {
        Procedure {
            name: "test".into(),
            analysis: Default::default(),
            sample_rate_hz: 1000.0,
            steps,
            limits: Default::default(),
        }
    }

    use AxisDemand::{PositionDeg as P, RateDps as R};

    #[test]
    fn ninety_degrees_at_100_dps_and_100_dps2_is_a_triangle_of_1_9_s() {
        // Peak √(a·d) = √9000 = 94.87 deg/s < 100: a triangle of 2·√(d/a) = 2·√0.9 = 1.897 s.
        let t = position_move_s(90.0, 0.0, 100.0, 100.0);
        assert!(close(t, 2.0 * 0.9f64.sqrt(), 1e-12), "{t}");
        // 25°: peak 50 deg/s, 0.5 s up and 0.5 s down.
        assert!(close(position_move_s(-25.0, 0.0, 100.0, 100.0), 1.0, 1e-12));
        assert_eq!(position_move_s(0.0, 0.0, 100.0, 100.0), 0.0);
    }

    #[test]
    fn a_long_move_is_a_trapezoid() {
        // 150° at 100 deg/s, 100 deg/s²: 1 s up (50°), 1 s down (50°), 50° cruise at 100 deg/s = 0.5 s.
        assert!(close(position_move_s(150.0, 0.0, 100.0, 100.0), 2.5, 1e-12));
        // A slower limit: 40 deg/s, 100 deg/s²: ramps 0.4 s each (8° each), cruise 134°/40 = 3.35 s.
        assert!(close(position_move_s(150.0, 0.0, 40.0, 100.0), 4.15, 1e-12));
    }

    #[test]
    fn a_turning_axis_flies_into_the_move_or_brakes_and_returns() {
        // At 50 deg/s toward a target 100° ahead: 0.5 s up to 100 deg/s (37.5°), 1 s down (50°), 12.5° cruise
        // = 0.125 s.
        assert!(close(position_move_s(100.0, 50.0, 100.0, 100.0), 1.625, 1e-12));
        // At 150 deg/s, 170° ahead (braking from 150 takes 112.5°): 0.5 s down to 100 (62.5°), 1 s of
        // braking (50°), 57.5° cruise = 0.575 s.
        assert!(close(position_move_s(170.0, 150.0, 100.0, 100.0), 2.075, 1e-12));
        // Target 10° behind at 20 deg/s: brake 0.2 s (2° further), then 12° back from rest: 2·√0.12.
        let t = position_move_s(-10.0, 20.0, 100.0, 100.0);
        assert!(close(t, 0.2 + 2.0 * 0.12f64.sqrt(), 1e-12), "{t}");
        // At 200 deg/s with the target 90° ahead: braking takes 2 s and 200°, 110° past the target, then a
        // 110° trapezoid back: 1.1 + 1 = 2.1 s.
        assert!(close(position_move_s(90.0, 200.0, 100.0, 100.0), 4.1, 1e-12));
        // At 200 deg/s with the target 170° ahead: 30° past it after braking: 2 s plus a 30° triangle back.
        assert!(close(
            position_move_s(170.0, 200.0, 100.0, 100.0),
            2.0 + 2.0 * 0.3f64.sqrt(),
            1e-12
        ));
        // Negative rates mirror.
        assert!(close(
            position_move_s(-170.0, -200.0, 100.0, 100.0),
            2.0 + 2.0 * 0.3f64.sqrt(),
            1e-12
        ));
    }

    #[test]
    fn braking_through_the_opposite_point_turns_the_target_ahead_again() {
        // At 200 deg/s with the target 60° behind (300° ahead): braking to rest would take 200°, but after
        // 120° the target lies 180° ahead, at 126 deg/s, from which it can stop within 180°. So it flies on
        // forward: 1 s down to 100 deg/s over 150°, 100° cruise (1 s), 1 s of braking over 50°.
        let t = position_move_s(-60.0, 200.0, 100.0, 100.0);
        assert!(close(t, 3.0, 1e-12), "{t}");
        // Behind by 20° at 100 deg/s: braking takes 50°, within the 160° before the flip: 1 s, then 70° back.
        assert!(close(
            position_move_s(-20.0, 100.0, 100.0, 100.0),
            1.0 + 2.0 * 0.7f64.sqrt(),
            1e-12
        ));
    }

    #[test]
    fn least_path_across_180() {
        // From 170° to −170° is 20° through 180°: a triangle of 2·√0.2 s, not 340°.
        let p = procedure(vec![step(1, [P(-170.0), P(0.0), P(0.0)], 0, 1)]);
        let s = schedule(&p, &MotionLimits::default(), [170.0, 0.0, 0.0], &SettleModel::default()).unwrap();
        assert!(close(s.steps[0].move_s, 2.0 * 0.2f64.sqrt(), 1e-12), "{:?}", s.steps[0]);
        // Axes move together: the slowest sets the move.
        let p = procedure(vec![step(1, [P(10.0), P(-90.0), P(25.0)], 0, 1)]);
        let s = schedule(&p, &MotionLimits::default(), [0.0; 3], &SettleModel::default()).unwrap();
        assert!(close(s.steps[0].move_s, 2.0 * 0.9f64.sqrt(), 1e-12));
    }

    #[test]
    fn rate_steps_spin_up_slew_between_rates_and_stop_at_the_end() {
        let p = procedure(vec![
            step(1, [P(0.0), P(0.0), R(200.0)], 0, 1000),
            step(2, [P(0.0), P(0.0), R(-100.0)], 0, 1000),
        ]);
        let s = schedule(&p, &MotionLimits::default(), [0.0; 3], &SettleModel::default()).unwrap();
        // Spin up to 200 deg/s at 100 deg/s²: 2 s; then 200 → −100 without stopping: 3 s.
        assert!(close(s.steps[0].move_s, 2.0, 1e-12));
        assert!(close(s.steps[1].move_s, 3.0, 1e-12));
        // Minimum: 2 s of dwell, 5 s of slews, 1 s to stop from −100 deg/s.
        assert!(close(s.minimum_s, 8.0, 1e-12), "{}", s.minimum_s);
    }

    #[test]
    fn samples_follow_the_sequencer() {
        let m = SettleModel {
            start_samples: 100,
            command_latency_samples: 10,
            detect_samples: 50,
        };
        // 25° in 1 s = 1000 samples.
        let p = procedure(vec![
            step(1, [P(25.0), P(0.0), P(0.0)], 500, 3000),
            step(2, [P(25.0), P(0.0), P(0.0)], 0, 2000),
        ]);
        let s = schedule(&p, &MotionLimits::default(), [0.0; 3], &m).unwrap();
        let a = s.steps[0];
        // Moves from 100, at target at 1100, detected at 1150, 500 settle samples counted to 1650, dwell next.
        assert_eq!((a.dwell_start_sample, a.dwell_end_sample), (1651, 4651));
        let b = s.steps[1];
        // No move: detected 50 after the command took effect (4661); settle 0 still takes one sample.
        assert_eq!((b.dwell_start_sample, b.dwell_end_sample), (4661 + 50 + 2, 4713 + 2000));
        assert!(close(b.settle_s, (4713 - 4651) as f64 / 1000.0, 1e-12));
        assert!(close(s.duration_s, 6.713, 1e-12));
        assert!(close(s.minimum_s, 1.0 + 5.0, 1e-12));
    }

    #[test]
    fn the_order_given_is_the_order_scheduled() {
        let mut p = thesis(&Context::default());
        let fwd = schedule(&p, &MotionLimits::default(), [0.0; 3], &SettleModel::default()).unwrap();
        p.steps.reverse();
        let rev = schedule(&p, &MotionLimits::default(), [0.0; 3], &SettleModel::default()).unwrap();
        assert_eq!(rev.steps[0].index, 87);
        assert!(rev
            .steps
            .windows(2)
            .all(|w| w[0].dwell_end_sample < w[1].dwell_start_sample));
        assert!(fwd.minimum_s > 87.0 * 3.0 && fwd.minimum_s < fwd.duration_s);
    }

    #[test]
    fn bad_input_is_named() {
        let p = procedure(vec![step(1, [P(0.0), P(0.0), R(400.0)], 0, 1)]);
        let e = schedule(&p, &MotionLimits::default(), [0.0; 3], &SettleModel::default()).unwrap_err();
        assert!(e.to_string().contains("step 1: rate 400 deg/s on axis 3"), "{e}");
        let l = MotionLimits {
            position_accel_dps2: [100.0, 0.0, 100.0],
            ..Default::default()
        };
        let p = procedure(vec![step(1, [P(0.0); 3], 0, 1)]);
        let e = schedule(&p, &l, [0.0; 3], &SettleModel::default()).unwrap_err();
        assert!(e.to_string().contains("position_accel_dps2"), "{e}");
    }
}
