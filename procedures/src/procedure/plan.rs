//! Procedure planning before anything moves: the σ every parameter will have (the fit's own covariance,
//! [`crate::estimate::fit::predict`], over the timing [`crate::procedure::timing::schedule`] predicts), a step order that lowers
//! it, and the dwell that reaches a requested σ.

use crate::estimate::fit::{predict, FitOptions, StepRef};
use crate::geometry::frames::AxisTriple;
use crate::model::Sigma;
use crate::procedure::timing::{schedule, MotionLimits, Schedule, SettleModel};
use crate::procedure::{Procedure, StepKind};
use crate::{Error, Result};

/// The table a plan is made for.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Table {
    pub limits: MotionLimits,
    pub start_deg: AxisTriple,
    pub settle: SettleModel,
}

/// A plan: predicted σ and timing.
#[derive(Debug, Clone, PartialEq)]
pub struct Plan {
    pub sigma: Sigma,
    pub schedule: Schedule,
    /// The step indices in the order they run.
    pub order: Vec<u32>,
}

/// The steps as the fit will see them on a run with this schedule.
pub fn step_refs(p: &Procedure, s: &Schedule) -> Vec<StepRef> {
    p.steps
        .iter()
        .zip(&s.steps)
        .map(|(step, t)| StepRef {
            index: step.index,
            kind: step.kind,
            specific_force_g: step.specific_force_g,
            angular_rate_dps: step.angular_rate_dps,
            first_sample: t.dwell_start_sample,
            samples: t.dwell_end_sample - t.dwell_start_sample,
        })
        .collect()
}

pub fn plan(p: &Procedure, table: &Table, opts: &FitOptions) -> Result<Plan> {
    let schedule = schedule(p, &table.limits, table.start_deg, &table.settle)?;
    let sigma = predict(&step_refs(p, &schedule), opts)?;
    Ok(Plan {
        sigma,
        schedule,
        order: p.steps.iter().map(|s| s.index).collect(),
    })
}

/// The procedure with its steps in `order` (step indices, each once).
pub fn reordered(p: &Procedure, order: &[u32]) -> Result<Procedure> {
    let mut seen = vec![false; p.steps.len()];
    let mut steps = Vec::with_capacity(order.len());
    for &i in order {
        let pos = p
            .steps
            .iter()
            .position(|s| s.index == i)
            .ok_or_else(|| Error::Procedure {
                path: p.name.clone(),
                message: format!("the order names step {i}, which does not exist"),
            })?;
        if std::mem::replace(&mut seen[pos], true) {
            return Err(Error::Procedure {
                path: p.name.clone(),
                message: format!("the order names step {i} twice"),
            });
        }
        steps.push(p.steps[pos].clone());
    }
    if steps.len() != p.steps.len() {
        return Err(Error::Procedure {
            path: p.name.clone(),
            message: format!("the order names {} of the {} steps", steps.len(), p.steps.len()),
        });
    }
    Ok(Procedure { steps, ..p.clone() })
}

/// The variances of `s`, in `reference`'s units: each parameter's σ² over its σ² in the reference, so that
/// every parameter counts the same whatever its unit.
fn score(s: &Sigma, reference: &Sigma) -> f64 {
    let a = s.as_calibration().named_values();
    let b = reference.as_calibration().named_values();
    let terms: Vec<f64> = a
        .iter()
        .zip(&b)
        .filter(|(_, (_, r))| *r > 0.0)
        .map(|((_, v), (_, r))| (v / r).powi(2))
        .collect();
    terms.iter().sum::<f64>() / terms.len().max(1) as f64
}

/// Every rate step directly followed by the same rate with the opposite sign about the same axis, where the
/// procedure has it: the slowly drifting gyro bias then cancels in each pair's difference, which is what
/// fixes scale factor and misalignment.
fn paired(p: &Procedure) -> Vec<u32> {
    let mut order = Vec::with_capacity(p.steps.len());
    let mut used = vec![false; p.steps.len()];
    for (i, s) in p.steps.iter().enumerate() {
        if used[i] {
            continue;
        }
        used[i] = true;
        order.push(s.index);
        if s.kind != StepKind::Rate {
            continue;
        }
        let partner = p.steps.iter().enumerate().position(|(j, t)| {
            !used[j]
                && t.kind == StepKind::Rate
                && (t.angular_rate_dps + s.angular_rate_dps).norm() < 1e-3 * s.angular_rate_dps.norm()
        });
        if let Some(j) = partner {
            used[j] = true;
            order.push(p.steps[j].index);
        }
    }
    order
}

/// Reorders the steps to lower the predicted σ, all parameters weighted alike relative to the given order,
/// taking at most `max_time_ratio` times its duration: the ±r pairing first, then swaps of nearby steps
/// that help, as long as they do. Deterministic.
///
/// Time matters because reversing a rate costs a slew through zero: on the default table (100 deg/s²) the
/// ±r pairing of the thesis rates alone adds about a third to the thesis's duration.
pub fn optimize_order(p: &Procedure, table: &Table, opts: &FitOptions, max_time_ratio: f64) -> Result<Plan> {
    if !(max_time_ratio.is_finite() && max_time_ratio >= 1.0) {
        return Err(Error::Fit(format!(
            "the time ratio for a reordered procedure must be a number ≥ 1 (its duration over the given order's), got {max_time_ratio}"
        )));
    }
    let base = plan(p, table, opts)?;
    let max_duration = base.schedule.duration_s * max_time_ratio;
    let evaluate = |order: &[u32]| -> Option<(f64, Plan)> {
        let q = reordered(p, order).ok()?;
        let pl = plan(&q, table, opts).ok()?;
        (pl.schedule.duration_s <= max_duration).then(|| (score(&pl.sigma, &base.sigma), pl))
    };
    let mut best_order = base.order.clone();
    let mut best = (1.0, base.clone());
    if let Some(c) = evaluate(&paired(p)) {
        if c.0 < best.0 {
            best_order = paired(p);
            best = c;
        }
    }
    // Swaps of pair blocks: a pass over all block pairs, repeated while it improves.
    let n = best_order.len();
    for _pass in 0..3 {
        let mut improved = false;
        for i in 0..n {
            for j in (i + 1)..n.min(i + 12) {
                let mut cand = best_order.clone();
                cand.swap(i, j);
                if let Some(c) = evaluate(&cand) {
                    if c.0 < best.0 * (1.0 - 1e-4) {
                        best_order = cand;
                        best = c;
                        improved = true;
                    }
                }
            }
        }
        if !improved {
            break;
        }
    }
    Ok(best.1)
}

/// The longest dwell a target search tries, s.
pub const MAX_TARGET_DWELL_S: f64 = 3600.0;

/// The shortest equal dwell of every step that brings every parameter matching `name` (a full name such
/// as `gyroscope.scale_factor_ppm.x`, or a group such as `gyroscope.scale_factor_ppm`) to σ ≤ `target`.
pub fn dwell_for_target(
    p: &Procedure,
    table: &Table,
    opts: &FitOptions,
    name: &str,
    target: f64,
) -> Result<(f64, Plan)> {
    if !(target.is_finite() && target > 0.0) {
        return Err(Error::Fit(format!(
            "target σ for {name} must be positive, got {target}"
        )));
    }
    let worst = |pl: &Plan| -> Option<f64> {
        let v: Vec<f64> = pl
            .sigma
            .as_calibration()
            .named_values()
            .into_iter()
            .filter(|(n, _)| n == name || n.starts_with(&format!("{name}.")))
            .map(|(_, v)| v)
            .collect();
        (!v.is_empty()).then(|| v.into_iter().fold(0.0, f64::max))
    };
    let at = |dwell_s: f64| -> Result<Plan> {
        let mut q = p.clone();
        q.set_dwell_s(dwell_s)?;
        plan(&q, table, opts)
    };
    let first = at(1.0)?;
    if worst(&first).is_none() {
        let names: Vec<String> = first
            .sigma
            .as_calibration()
            .named_values()
            .into_iter()
            .map(|(n, _)| n)
            .collect();
        return Err(Error::Fit(format!(
            "target names '{name}', which is no parameter or group; parameters are e.g. {}",
            names[..4].join(", ")
        )));
    }
    let longest = at(MAX_TARGET_DWELL_S)?;
    let reached = worst(&longest).unwrap_or(f64::INFINITY);
    if reached > target {
        return Err(Error::Fit(format!(
            "σ of {name} ≤ {target} cannot be met: with every step dwelling {MAX_TARGET_DWELL_S} s it is {reached:.4e} \
             (the correlated bias does not average down further within the table's limits)"
        )));
    }
    // σ falls with the dwell; bisect on its logarithm to 1 %.
    let (mut lo, mut hi) = (1e-3f64, MAX_TARGET_DWELL_S);
    let mut best = longest;
    while hi / lo > 1.01 {
        let mid = (lo * hi).sqrt();
        let pl = at(mid)?;
        if worst(&pl).unwrap_or(f64::INFINITY) <= target {
            hi = mid;
            best = pl;
        } else {
            lo = mid;
        }
    }
    Ok((hi, best))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::estimate::uncertainty::{ChannelNoise, NoiseModel};
    use crate::procedure::{six_position, thesis, Context};

    /// Thesis Table 7.
    fn opts() -> FitOptions {
        let gm = |white, sigma, tau| ChannelNoise {
            white_density: white,
            gm_sigma: sigma,
            gm_tau_s: tau,
        };
        FitOptions {
            noise: Some(NoiseModel {
                sample_rate_hz: 1000.0,
                gyro_dps: [gm(0.0015, 0.005, 15.0); 3],
                accel_g: [gm(0.00027, 0.0005, 1.0); 3],
                source: "test".into(),
            }),
            ..FitOptions::default()
        }
    }

    fn sigma_of(pl: &Plan, name: &str) -> f64 {
        pl.sigma
            .as_calibration()
            .named_values()
            .into_iter()
            .find(|(n, _)| n == name)
            .unwrap()
            .1
    }

    #[test]
    fn pairing_the_rates_lowers_the_gyro_scale_factor_sigma() {
        let p = thesis(&Context::default());
        let t = Table::default();
        let given = plan(&p, &t, &opts()).unwrap();
        let best = optimize_order(&p, &t, &opts(), 1.5).unwrap();
        let name = "gyroscope.scale_factor_ppm.x";
        assert!(
            sigma_of(&best, name) < 0.6 * sigma_of(&given, name),
            "{} vs {}",
            sigma_of(&best, name),
            sigma_of(&given, name)
        );
        assert!(best.schedule.duration_s <= 1.5 * given.schedule.duration_s);
        let mut order = best.order.clone();
        order.sort_unstable();
        assert_eq!(order, (1..=87).collect::<Vec<u32>>(), "every step once");
        // A tight time budget keeps the given order or one as quick; a ratio below 1 is refused.
        let tight = optimize_order(&p, &t, &opts(), 1.0).unwrap();
        assert!(tight.schedule.duration_s <= given.schedule.duration_s + 1e-9);
        for bad in [0.5, f64::NAN] {
            assert!(optimize_order(&p, &t, &opts(), bad)
                .unwrap_err()
                .to_string()
                .contains("≥ 1"));
        }
    }

    #[test]
    fn the_target_dwell_reaches_the_target_and_a_shorter_one_does_not() {
        let p = six_position(&Context::default());
        let t = Table::default();
        let (dwell, pl) = dwell_for_target(&p, &t, &opts(), "gyroscope.bias_dps", 0.002).unwrap();
        for k in ["x", "y", "z"] {
            assert!(sigma_of(&pl, &format!("gyroscope.bias_dps.{k}")) <= 0.002);
        }
        let mut q = p.clone();
        q.set_dwell_s(dwell * 0.9).unwrap();
        let shorter = plan(&q, &t, &opts()).unwrap();
        assert!(["x", "y", "z"]
            .iter()
            .any(|k| sigma_of(&shorter, &format!("gyroscope.bias_dps.{k}")) > 0.002));
    }

    #[test]
    fn an_unreachable_target_and_an_unknown_name_are_refused() {
        let p = six_position(&Context::default());
        let t = Table::default();
        let e = dwell_for_target(&p, &t, &opts(), "gyroscope.scale_factor_ppm", 1e-6)
            .unwrap_err()
            .to_string();
        assert!(e.contains("cannot be met") && e.contains("3600"), "{e}");
        let e = dwell_for_target(&p, &t, &opts(), "gyroscope.nonsense", 1.0)
            .unwrap_err()
            .to_string();
        assert!(e.contains("no parameter or group"), "{e}");
    }

    #[test]
    fn reorder_checks_the_order() {
        let p = six_position(&Context::default());
        assert!(reordered(&p, &[1, 2]).unwrap_err().to_string().contains("2 of the 12"));
        assert!(reordered(&p, &[1; 12]).unwrap_err().to_string().contains("twice"));
        assert!(reordered(&p, &[99]).unwrap_err().to_string().contains("step 99"));
    }
}
