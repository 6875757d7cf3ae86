//! `ratectl bench accuracy`: the Monte Carlo that checks the fit's uncertainties against what it achieves.
//!
//! Each run simulates the whole procedure sample by sample with the simulator's own IMU (the thesis error
//! model, Gauss-Markov bias and white noise, the exact kinematics with Earth rate), on the timing that
//! `procedure plan` predicts, a new seed and a random phase of every turning axis per run; then fits it with
//! OLS and with GLS. Per parameter group it reports the RMS error of each estimator, the σ the planner
//! predicts for it, and the RMS of the errors normalised by each fit's own σ. A benchmark: it measures and
//! reports, it asserts nothing.

use crate::cli::fit::noise_from_profile;
use crate::cli::plan as planning;
use crate::config::Config;
use anyhow::{Context as _, Result};
use clap::Args;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use ratectl_procedures::estimate::dwell::DwellStats;
use ratectl_procedures::estimate::fit::{fit, Estimator, FitOptions, StepData, Term};
use ratectl_procedures::model::profile::ImuProfile;
use ratectl_procedures::procedure::plan::{self, step_refs};
use ratectl_procedures::procedure::timing::Schedule;
use ratectl_procedures::procedure::{AxisDemand, Procedure};
use sim_table::imu::Imu;
use std::collections::BTreeMap;
use std::path::PathBuf;

#[derive(Args, Debug)]
pub struct AccuracyBench {
    /// Monte Carlo runs.
    #[arg(long, default_value_t = 200)]
    pub runs: usize,
    /// The procedure (built-in name or TOML file).
    #[arg(long, default_value = "thesis")]
    pub procedure: String,
    /// Run the order `procedure plan --optimize-order` finds.
    #[arg(long)]
    pub optimize_order: bool,
    #[arg(long, default_value_t = 1.5)]
    pub max_time_ratio: f64,
    /// The simulated IMU (default: thesis Tables 6 and 7).
    #[arg(long, value_name = "FILE")]
    pub imu_profile: Option<PathBuf>,
    /// Optional terms to fit (and, from the profile, to simulate): asymmetry, nonlinearity, lever-arm.
    #[arg(long, value_name = "LIST", default_value = "")]
    pub terms: String,
    /// Where the fit under test takes its noise model: `profile` (the simulated IMU's own, beside OLS under
    /// it) or `run` (estimated from each run, beside GLS under the true model).
    #[arg(long, value_name = "SOURCE", default_value = "profile", value_parser = ["profile", "run"])]
    pub noise_model: String,
    /// Override every channel's Gauss-Markov time constant of the simulated IMU, s (`0`: white noise only).
    #[arg(long, value_name = "S")]
    pub gm_tau_s: Option<f64>,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Worker threads (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
    #[arg(long)]
    pub json: bool,
}

/// One run's errors (estimate − truth) and the fit's own σ, per parameter, for OLS then GLS.
struct RunErrors {
    err: [Vec<f64>; 2],
    sigma: [Vec<f64>; 2],
}

/// Simulates one run of `p` on `schedule` and returns its step data.
fn simulate(p: &Procedure, schedule: &Schedule, profile: &ImuProfile, cfg: &Config, seed: u64) -> Vec<StepData> {
    let ctx = cfg.context();
    let mut imu = Imu::new(ctx.site, ctx.mount, profile, seed);
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed_f00d);
    let fs = p.sample_rate_hz;
    let mut pose = [0.0; 3];
    p.steps
        .iter()
        .zip(&schedule.steps)
        .map(|(step, t)| {
            // Between dwells only the bias processes matter; the pose is not the move's, and need not be.
            while imu.index() < t.dwell_start_sample {
                imu.sample(&pose, &[0.0; 3]);
            }
            let mut angles = [0.0; 3];
            let mut rates = [0.0; 3];
            let mut phase = [0.0; 3];
            for (ax, d) in step.demand.iter().enumerate() {
                match *d {
                    AxisDemand::PositionDeg(v) => angles[ax] = v,
                    AxisDemand::RateDps(r) => {
                        rates[ax] = r;
                        phase[ax] = rng.random_range(0.0..360.0);
                    }
                }
            }
            let n = t.dwell_end_sample - t.dwell_start_sample;
            let mut stats = DwellStats::new(n);
            for k in 0..n {
                for ax in 0..3 {
                    if rates[ax] != 0.0 {
                        angles[ax] = phase[ax] + rates[ax] * k as f64 / fs;
                    }
                }
                let s = imu.sample(&angles, &rates);
                stats.push(s.gyro_dps.into(), s.accel_g.into());
            }
            pose = angles;
            StepData {
                index: step.index,
                kind: step.kind,
                specific_force_g: step.specific_force_g,
                angular_rate_dps: step.angular_rate_dps,
                first_sample: t.dwell_start_sample,
                stats,
            }
        })
        .collect()
}

/// The parameter group of a flattened name: `gyroscope.scale_factor_ppm.x` → `gyroscope.scale_factor_ppm`.
fn group(name: &str) -> &str {
    name.rsplit_once('.').map_or(name, |(g, _)| g)
}

/// What the issue quotes as the GLS bound for the thesis's 87 steps (3 s, ~2 s transitions), per group:
/// (thesis order, ±r paired). For comparison only.
fn quoted_bound(g: &str) -> Option<(f64, f64)> {
    Some(match g {
        "gyroscope.scale_factor_ppm" => (12.5, 4.7),
        "gyroscope.misalignment_mrad" => (0.012, 0.0047),
        "gyroscope.g_sensitivity_dps_per_g" => (0.0015, 0.0015),
        "gyroscope.bias_dps" => (0.0013, 0.0013),
        _ => return None,
    })
}

pub fn accuracy_bench(a: AccuracyBench, cfg: &Config) -> Result<()> {
    let (doc, threads) = measure(&a, cfg)?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&doc)?);
        return Ok(());
    }
    println!(
        "{} runs of '{}'{} ({:.0} s simulated each; {:.1} s wall on {threads} threads)",
        doc["runs"],
        a.procedure,
        if a.optimize_order { ", optimised order" } else { "" },
        doc["duration_s"].as_f64().unwrap_or(f64::NAN),
        doc["elapsed_s"].as_f64().unwrap_or(f64::NAN),
    );
    if a.noise_model == "run" {
        println!("columns OLS: {}; columns GLS: {}", doc["ols_is"], doc["gls_is"]);
    }
    println!(
        "{:<36} {:>11} {:>11} {:>11} {:>11} {:>9} {:>9} {:>9} {:>9}",
        "group", "OLS rms", "GLS rms", "OLS pred", "GLS pred", "GLS r/p", "OLS z", "GLS z", "quoted"
    );
    for (g, v) in doc["groups"].as_object().into_iter().flatten() {
        let f = |k: &str| v[k].as_f64().unwrap_or(f64::NAN);
        println!(
            "{g:<36} {:>11.5} {:>11.5} {:>11.5} {:>11.5} {:>9.3} {:>9.3} {:>9.3} {:>9}",
            f("ols_rms_error"),
            f("gls_rms_error"),
            f("ols_predicted_sigma"),
            f("gls_predicted_sigma"),
            f("gls_rms_over_predicted"),
            f("ols_normalised_rms"),
            f("gls_normalised_rms"),
            v["quoted_gls_bound"].as_f64().map_or("".into(), |b| format!("{b}"))
        );
    }
    Ok(())
}

/// Runs the Monte Carlo; returns the report document and the threads used.
fn measure(a: &AccuracyBench, cfg: &Config) -> Result<(serde_json::Value, usize)> {
    if a.runs < 2 {
        anyhow::bail!(
            "--runs {}: a Monte Carlo needs at least 2 runs (200 for the figures)",
            a.runs
        );
    }
    let ctx = cfg.context();
    let mut p = Procedure::load(&a.procedure, &ctx)?;
    let mut profile = match &a.imu_profile {
        Some(path) => ImuProfile::from_file(path)?,
        None => ImuProfile::default(),
    };
    if let Some(tau) = a.gm_tau_s {
        if !(tau.is_finite() && tau >= 0.0) {
            anyhow::bail!("--gm-tau-s {tau}: a time constant is a non-negative number of seconds");
        }
        let st = &mut profile.stochastic;
        for k in 0..3 {
            st.gyro.time_constant_s[k] = tau;
            st.accel.time_constant_s[k] = tau;
            if tau == 0.0 {
                st.gyro.bias_instability_dps[k] = 0.0;
                st.accel.bias_instability_mg[k] = 0.0;
            }
        }
    }
    let terms = Term::parse_list(&a.terms).map_err(anyhow::Error::msg)?;
    let noise = noise_from_profile(&profile, "the simulated IMU's profile")
        .context("the IMU profile has a channel without noise: there is nothing to Monte Carlo")?;
    let gls = FitOptions {
        estimator: Estimator::Gls,
        noise: Some(noise),
        terms,
        site: ctx.site,
        fixture: None,
        estimate_noise_at_hz: None,
    };
    let run_noise = a.noise_model == "run";
    // The first fit is the reference, the second the one under test: OLS and GLS under the true model, or
    // GLS under the true model and GLS under the run's own estimate.
    let ols = if run_noise {
        gls.clone()
    } else {
        FitOptions {
            estimator: Estimator::Ols,
            ..gls.clone()
        }
    };
    let tested = if run_noise {
        FitOptions {
            noise: None,
            estimate_noise_at_hz: Some(p.sample_rate_hz),
            ..gls.clone()
        }
    } else {
        gls.clone()
    };
    let table = planning::table(cfg);
    let given = plan::plan(&p, &table, &gls).context("planning the procedure")?;
    if a.optimize_order {
        let best = plan::optimize_order(&p, &table, &gls, a.max_time_ratio)?;
        p = plan::reordered(&p, &best.order)?;
    }
    let planned = plan::plan(&p, &table, &gls)?;
    let refs = step_refs(&p, &planned.schedule);
    let predicted = [
        ratectl_procedures::estimate::fit::predict(&refs, &ols)?,
        ratectl_procedures::estimate::fit::predict(&refs, &gls)?,
    ]
    .map(|s| s.as_calibration().named_values());
    let truth = profile.deterministic.named_values();

    let threads = a
        .threads
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
        .max(1);
    let started = std::time::Instant::now();
    let results: Vec<Result<RunErrors>> = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..threads)
            .map(|w| {
                let (p, sched, profile, gls, ols, truth) = (&p, &planned.schedule, &profile, &tested, &ols, &truth);
                scope.spawn(move || {
                    (w..a.runs)
                        .step_by(threads)
                        .map(|r| {
                            let seed = a.seed.wrapping_mul(1_000_003).wrapping_add(r as u64);
                            let data = simulate(p, sched, profile, cfg, seed);
                            let mut out = RunErrors {
                                err: [Vec::new(), Vec::new()],
                                sigma: [Vec::new(), Vec::new()],
                            };
                            for (e, opts) in [ols, gls].into_iter().enumerate() {
                                let f = fit(&data, opts).with_context(|| format!("run {r}"))?;
                                let est = f.model.calibration().named_values();
                                let sd = f.sigma.as_calibration().named_values();
                                for (name, t) in truth.iter() {
                                    let v = est.iter().find(|(n, _)| n == name).map_or(0.0, |x| x.1);
                                    let s = sd.iter().find(|(n, _)| n == name).map_or(f64::NAN, |x| x.1);
                                    out.err[e].push(v - t);
                                    out.sigma[e].push(s);
                                }
                            }
                            Ok(out)
                        })
                        .collect::<Vec<_>>()
                })
            })
            .collect();
        handles.into_iter().flat_map(|h| h.join().expect("worker")).collect()
    });
    let runs: Vec<RunErrors> = results.into_iter().collect::<Result<_>>()?;
    let elapsed = started.elapsed().as_secs_f64();

    // Per group: Σ err², Σ (err/σ)², Σ predicted σ², counts.
    let mut groups: BTreeMap<&str, [f64; 7]> = BTreeMap::new();
    for (j, (name, _)) in truth.iter().enumerate() {
        let g = groups.entry(group(name)).or_default();
        let pred = |e: usize| predicted[e].iter().find(|(n, _)| n == name).map_or(f64::NAN, |x| x.1);
        for r in &runs {
            for e in 0..2 {
                g[e] += r.err[e][j].powi(2);
                g[2 + e] += (r.err[e][j] / r.sigma[e][j]).powi(2);
            }
            g[6] += 1.0;
        }
        g[4] += pred(0).powi(2) * runs.len() as f64;
        g[5] += pred(1).powi(2) * runs.len() as f64;
    }
    let paired = a.optimize_order;
    let mut doc_groups = serde_json::Map::new();
    for (g, v) in &groups {
        let n = v[6];
        let row = serde_json::json!({
            "ols_rms_error": (v[0] / n).sqrt(),
            "gls_rms_error": (v[1] / n).sqrt(),
            "ols_predicted_sigma": (v[4] / n).sqrt(),
            "gls_predicted_sigma": (v[5] / n).sqrt(),
            "gls_rms_over_predicted": (v[1] / v[5]).sqrt(),
            "ols_rms_over_predicted": (v[0] / v[4]).sqrt(),
            "ols_normalised_rms": (v[2] / n).sqrt(),
            "gls_normalised_rms": (v[3] / n).sqrt(),
            "quoted_gls_bound": quoted_bound(g).map(|b| if paired { b.1 } else { b.0 }),
        });
        doc_groups.insert(g.to_string(), row);
    }
    let doc = serde_json::json!({
        "runs": runs.len(),
        "noise_model": a.noise_model,
        // What the `ols_*` and `gls_*` figures are of.
        "ols_is": if run_noise { "GLS under the true noise model" } else { "OLS under the true noise model" },
        "gls_is": if run_noise { "GLS under the noise estimated from the run" } else { "GLS under the true noise model" },
        "procedure": p.name,
        "optimized_order": a.optimize_order,
        "order": p.steps.iter().map(|s| s.index).collect::<Vec<_>>(),
        "duration_s": planned.schedule.duration_s,
        "given_order_duration_s": given.schedule.duration_s,
        "minimum_s": planned.schedule.minimum_s,
        "elapsed_s": elapsed,
        "groups": doc_groups,
    });
    Ok((doc, threads))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run_once(profile: &ImuProfile, terms: &[Term], seed: u64) -> ratectl_procedures::estimate::fit::FitResult {
        let cfg = Config::default();
        let p = Procedure::load("thesis", &cfg.context()).unwrap();
        let opts = FitOptions {
            estimator: Estimator::Gls,
            noise: noise_from_profile(profile, "test"),
            terms: terms.to_vec(),
            site: cfg.site,
            fixture: None,
            estimate_noise_at_hz: None,
        };
        let sched = plan::plan(&p, &planning::table(&cfg), &opts).unwrap().schedule;
        fit(&simulate(&p, &sched, profile, &cfg, seed), &opts).unwrap()
    }

    #[test]
    fn optional_terms_are_offered_when_the_imu_has_them_and_then_recovered() {
        let mut profile = ImuProfile::default();
        let g = &mut profile.deterministic.gyroscope;
        g.scale_factor_asymmetry_ppm = Some([400.0, -300.0, 350.0]);
        g.nonlinearity_ppm_per_dps = Some([1.0, -0.8, 0.7]);
        profile.deterministic.accelerometer.lever_arm_mm = Some([40.0, -30.0, 25.0]);
        let plain = run_once(&profile, &[], 11);
        for t in &plain.terms {
            assert!(t.offered, "{:?} not offered: {t:?}", t.term);
        }
        let all = [Term::Asymmetry, Term::Nonlinearity, Term::LeverArm];
        let r = run_once(&profile, &all, 11);
        let sigma = r.sigma.as_calibration().named_values();
        let est = r.model.calibration().named_values();
        let truth = profile.deterministic.named_values();
        assert_eq!(est.len(), truth.len());
        for ((name, t), ((_, e), (_, s))) in truth.iter().zip(est.iter().zip(&sigma)) {
            assert!((e - t).abs() < 4.5 * s, "{name}: {e} vs truth {t} (σ {s})");
        }
        assert!(r.terms.iter().all(|t| t.adopted && !t.offered));
    }

    #[test]
    fn a_term_left_out_that_the_data_show_or_hint_at_is_a_warning() {
        use crate::output::report::fit_warnings;
        let mut profile = ImuProfile::default();
        profile.deterministic.gyroscope.scale_factor_asymmetry_ppm = Some([400.0, -300.0, 350.0]);
        let plain = run_once(&profile, &[], 11);
        let w = fit_warnings(&plain);
        // Left out, the asymmetry also leaks into the nonlinearity's test and the χ²; its own warning says
        // how to carry it.
        assert!(
            w.iter()
                .any(|w| w.contains("the data show the optional asymmetry term") && w.contains("--terms asymmetry")),
            "{w:?}"
        );
        // Adopted, its σ carries it: nothing to say.
        let w = fit_warnings(&run_once(&profile, &[Term::Asymmetry], 11));
        assert!(w.is_empty(), "{w:?}");
        // No terms in the IMU: no warning; a test short of offering but below p 0.01 is a hint.
        let mut clean = run_once(&ImuProfile::default(), &[], 1);
        assert!(fit_warnings(&clean).is_empty(), "{:?}", fit_warnings(&clean));
        let t = clean.terms.iter_mut().find(|t| t.term == Term::Nonlinearity).unwrap();
        t.p_value = 0.004;
        let w = fit_warnings(&clean);
        assert!(
            w.len() == 1
                && w[0].contains("hint at the optional nonlinearity term")
                && w[0].contains("--terms nonlinearity"),
            "{w:?}"
        );
    }

    #[test]
    fn no_term_is_offered_for_an_imu_without_them() {
        for seed in [1, 2] {
            let r = run_once(&ImuProfile::default(), &[], seed);
            for t in &r.terms {
                assert!(!t.offered, "seed {seed}: {:?} offered without cause: {t:?}", t.term);
            }
        }
    }

    /// 30 runs of the thesis with the noise model taken from `noise_model`, the bench's report.
    fn short_monte_carlo(noise_model: &str, seed: u64) -> serde_json::Value {
        let a = AccuracyBench {
            runs: 30,
            procedure: "thesis".into(),
            optimize_order: false,
            max_time_ratio: 1.5,
            imu_profile: None,
            terms: String::new(),
            noise_model: noise_model.into(),
            gm_tau_s: None,
            seed,
            threads: None,
            json: true,
        };
        measure(&a, &Config::default()).unwrap().0
    }

    /// A short Monte Carlo: GLS errors match the predicted σ and each fit's own σ (the bench does 200 runs).
    #[test]
    fn sigma_is_honest_over_a_short_monte_carlo() {
        let doc = short_monte_carlo("profile", 7);
        let groups = doc["groups"].as_object().unwrap();
        assert_eq!(groups.len(), 7);
        for (g, v) in groups {
            for key in ["gls_rms_over_predicted", "gls_normalised_rms", "ols_normalised_rms"] {
                let x = v[key].as_f64().unwrap();
                assert!((0.7..1.35).contains(&x), "{g} {key} = {x}");
            }
        }
        // GLS beats the thesis method where the correlated gyro bias matters.
        let sf = &groups["gyroscope.scale_factor_ppm"];
        assert!(sf["gls_predicted_sigma"].as_f64().unwrap() < 0.8 * sf["ols_predicted_sigma"].as_f64().unwrap());
    }

    /// With no noise model given, the fit estimates one from each run: its σ stay honest (the old fallback,
    /// step means taken as white, had an RMS of normalised errors of 1.56), and its errors stay near those of
    /// GLS under the true model. The bench does 200 runs per IMU.
    #[test]
    fn with_the_noise_estimated_from_the_run_sigma_is_honest_over_a_short_monte_carlo() {
        let doc = short_monte_carlo("run", 9);
        for (g, v) in doc["groups"].as_object().unwrap() {
            let z = v["gls_normalised_rms"].as_f64().unwrap();
            assert!((0.7..1.35).contains(&z), "{g}: RMS of the normalised errors {z}");
            let ratio = v["gls_rms_error"].as_f64().unwrap() / v["ols_rms_error"].as_f64().unwrap();
            assert!(ratio < 1.2, "{g}: RMS error {ratio} × that under the true model");
        }
    }
}
