//! The schedule model's moves against the simulated table's own physics: the table is stepped at the sample
//! rate exactly as the sequencer commands it (mode changes only where they differ, then the demands), and
//! each move's duration is counted until the table reports every axis at its target.
//!
//! Two checks, for the thesis procedure in its own order, reversed, and interleaved (static and rate steps
//! alternating, so axes turning at up to 200 deg/s must brake or fly into position moves):
//! - the servo model (`position_move_s`, `rate_slew_s`) from the table's real state before each move gives
//!   the simulated duration within a few samples;
//! - the whole schedule, which also tracks where turning axes are, gives every move within a few samples in
//!   the orders without a fast rate-to-position transition, and the total of the moves within 0.1 % in the
//!   interleaved one (there a sample of difference in when a turning axis is stopped moves its stop point by
//!   0.2°, which the braking and return can turn into ten samples).

use ratectl_procedures::geometry::frames::wrap_deg;
use ratectl_procedures::procedure::timing::{position_move_s, rate_slew_s, schedule, MotionLimits, SettleModel};
use ratectl_procedures::procedure::{thesis, AxisDemand, Context, Procedure};
use sim_table::table::{AxisSnapshot, Limits, Table};
use sim_table::{Mode, TableConfig};

/// Per step: the table before the move, and the samples it needs to reach the step's target, holding
/// `hold` samples after each arrival.
fn simulated_moves(p: &Procedure, limits: &MotionLimits, hold: u64) -> Vec<([AxisSnapshot; 3], u64)> {
    let dt = 1.0 / p.sample_rate_hz;
    let config = TableConfig {
        position_mode: std::array::from_fn(|i| Limits {
            rate_dps: limits.position_rate_dps[i],
            accel_dps2: limits.position_accel_dps2[i],
        }),
        rate_mode: std::array::from_fn(|i| Limits {
            rate_dps: limits.rate_dps[i],
            accel_dps2: limits.rate_accel_dps2[i],
        }),
        ..TableConfig::default()
    };
    let mut t = Table::new(&config);
    for ax in 1..=3 {
        t.interlock_close(ax).unwrap();
    }
    let mut out = Vec::new();
    for step in &p.steps {
        let before = t.snapshot();
        for (i, d) in step.demand.iter().enumerate() {
            let axis = i as u8 + 1;
            let want = match d {
                AxisDemand::PositionDeg(_) => Mode::Position,
                AxisDemand::RateDps(_) => Mode::Rate,
            };
            if t.axis(axis).unwrap().mode != want {
                t.set_mode(axis, want).unwrap();
            }
            match *d {
                AxisDemand::PositionDeg(v) => t.demand_position(axis, v).unwrap(),
                AxisDemand::RateDps(r) => t.demand_rate(axis, r).unwrap(),
            }
        }
        let mut n = 0;
        while !t.all_at_target() {
            t.step(dt);
            n += 1;
            assert!(n < 100_000, "step {}: the table never reached the target", step.index);
        }
        out.push((before, n));
        for _ in 0..hold {
            t.step(dt);
        }
    }
    out
}

fn check(p: &Procedure, what: &str, every_move_tracked: bool) {
    let limits = MotionLimits::default();
    // No latency or detection: the dwell starts 2 samples after the move (the sequencer's settle count of
    // at least one sample, then the next), so the table holds 2 + dwell samples between moves.
    let model = SettleModel {
        start_samples: 0,
        command_latency_samples: 0,
        detect_samples: 0,
    };
    let sch = schedule(p, &limits, [0.0; 3], &model).unwrap();
    let dwell = p.steps[0].dwell_samples;
    assert!(p
        .steps
        .iter()
        .all(|s| s.dwell_samples == dwell && s.settle_samples <= 1));
    let sim = simulated_moves(p, &limits, 2 + dwell);
    let fs = p.sample_rate_hz;
    let (mut total_sim, mut total_model) = (0.0, 0.0);
    for ((t, (before, n)), s) in sch.steps.iter().zip(&sim).zip(&p.steps) {
        let n = *n as f64;
        let servo_s = s
            .demand
            .iter()
            .enumerate()
            .map(|(i, d)| match *d {
                AxisDemand::PositionDeg(v) => position_move_s(
                    wrap_deg(v - before[i].position_deg),
                    before[i].rate_dps,
                    limits.position_rate_dps[i],
                    limits.position_accel_dps2[i],
                ),
                AxisDemand::RateDps(r) => rate_slew_s(before[i].rate_dps, r, limits.rate_accel_dps2[i]).0,
            })
            .fold(0.0, f64::max);
        // The discrete servo lands within a few samples of the continuous profile.
        assert!(
            (n - servo_s * fs).abs() <= 3.0 + 0.002 * servo_s * fs,
            "{what}, step {} ({}): from {before:?} the simulated table took {n} samples, the servo model {:.1}",
            s.index,
            s.label,
            servo_s * fs
        );
        if every_move_tracked {
            assert!(
                (n - t.move_s * fs).abs() <= 3.0 + 0.002 * t.move_s * fs,
                "{what}, step {} ({}): the simulated table took {n} samples, the schedule {:.1}",
                s.index,
                s.label,
                t.move_s * fs
            );
        }
        total_sim += n / fs;
        // The schedule counts a move as the samples it spans, rounded up.
        total_model += (t.move_s * fs).ceil() / fs;
    }
    eprintln!("{what}: moves {total_sim:.3} s on the simulated table, {total_model:.3} s in the schedule");
    assert!(
        (total_sim - total_model).abs() <= 1e-3 * total_sim,
        "{what}: the moves take {total_sim} s on the simulated table, {total_model} s in the schedule"
    );
}

#[test]
fn the_schedule_moves_match_the_simulated_table_in_any_order() {
    let p = thesis(&Context::default());
    check(&p, "thesis order", true);
    let mut rev = p.clone();
    rev.steps.reverse();
    check(&rev, "reversed", true);
    let (statics, rates): (Vec<_>, Vec<_>) = p.steps.iter().cloned().partition(|s| s.rate_axis().is_none());
    let mut inter = p.clone();
    inter.steps.clear();
    let mut r = rates.into_iter();
    for s in statics {
        inter.steps.push(s);
        inter.steps.extend(r.next());
        inter.steps.extend(r.next());
    }
    inter.steps.extend(r);
    check(&inter, "interleaved", false);
}
