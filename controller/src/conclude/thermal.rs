//! The analysis of a thermal run (`analysis = "thermal"`): one calibration per temperature block (a soak set
//! point, or a cycle of a ramp), fitted like any calibration, then each parameter as a polynomial in the IMU
//! temperature (`ratectl_procedures::estimate::thermal`), and the spread of the parameters across temperature before
//! and after that model. On the simulator the result is compared with the profile's temperature
//! coefficients.

use anyhow::{anyhow, Context as _, Result};
use ratectl_procedures::estimate::fit::{fit, FitOptions, StepData};
use ratectl_procedures::estimate::thermal::{
    fit_thermal, residuals_across_temperature, Baseline, ThermalCalibration, ThermalOptions,
};
use ratectl_procedures::estimate::verify::{verify, verify_each, Verification};
use ratectl_procedures::model::{parameter_group, Calibration};
use ratectl_procedures::procedure::Procedure;
use serde_json::{json, Value};
use std::collections::BTreeMap;
use std::fmt::Write as _;

/// The simulator's truth: the parameters at the thermal reference, and the coefficients.
pub struct ThermalTruth<'a> {
    pub base: &'a Calibration,
    pub coefficients: &'a ratectl_procedures::model::profile::ThermalCoefficients,
}

/// One temperature block's calibration, and its steps' data.
pub struct Block {
    pub block: u32,
    pub temp_c: f64,
    pub calibration: Calibration,
    pub steps: Vec<StepData>,
}

/// Fits every block of the run: the steps grouped by their block, each group's mean IMU temperature.
pub fn block_fits(
    steps: &[StepData],
    temps_c: &BTreeMap<u32, f64>,
    procedure: &Procedure,
    opts: &FitOptions,
) -> Result<Vec<Block>> {
    let mut groups: BTreeMap<u32, Vec<StepData>> = BTreeMap::new();
    for s in steps {
        let block = procedure
            .step(s.index)
            .and_then(|p| p.thermal)
            .map(|t| t.block)
            .ok_or_else(|| anyhow!("step {} is not part of a temperature block", s.index))?;
        groups.entry(block).or_default().push(s.clone());
    }
    let mut out = Vec::new();
    for (block, data) in groups {
        let ts: Vec<f64> = data.iter().filter_map(|s| temps_c.get(&s.index).copied()).collect();
        if ts.len() != data.len() {
            return Err(anyhow!("block {}: some steps have no IMU temperature", block + 1));
        }
        let temp_c = ts.iter().sum::<f64>() / ts.len() as f64;
        let r = fit(&data, opts).with_context(|| format!("temperature block {} ({temp_c:.2} °C)", block + 1))?;
        out.push(Block {
            block,
            temp_c,
            calibration: r.calibration(),
            steps: data,
        });
    }
    Ok(out)
}

/// The truth's coefficients of parameter `name` re-expanded about `reference_c` (c0..c3), if the simulator
/// makes that parameter depend on temperature at all (bias and scale factor); others are constant.
fn truth_coefficients(t: &ThermalTruth, name: &str, reference_c: f64) -> Option<[f64; 4]> {
    let base = t.base.named_values().into_iter().find(|(n, _)| n == name)?.1;
    let axis = ["x", "y", "z"].iter().position(|a| name.ends_with(&format!(".{a}")))?;
    let c = &t.coefficients;
    let a = match parameter_group(name) {
        "accelerometer.bias_mg" => c.accel_bias_mg[axis],
        "accelerometer.scale_factor_ppm" => c.accel_scale_factor_ppm[axis],
        "gyroscope.bias_dps" => c.gyro_bias_dps[axis],
        "gyroscope.scale_factor_ppm" => c.gyro_scale_factor_ppm[axis],
        _ => [0.0; 3],
    };
    // p(T) = base + a1 d + a2 d² + a3 d³, d = T − r0; about r1 = r0 + δ the Taylor coefficients.
    let d = reference_c - c.reference_c;
    Some([
        base + d * (a[0] + d * (a[1] + d * a[2])),
        a[0] + 2.0 * a[1] * d + 3.0 * a[2] * d * d,
        a[1] + 3.0 * a[2] * d,
        a[2],
    ])
}

/// The thermal report: `(JSON, text, the thermal calibration)`.
pub fn report(
    blocks: &[Block],
    truth: Option<ThermalTruth>,
) -> Result<(Value, String, ThermalCalibration, VerificationAcrossTemperature)> {
    let points: Vec<(f64, Calibration)> = blocks.iter().map(|b| (b.temp_c, b.calibration)).collect();
    let thermal = fit_thermal(&points, &ThermalOptions::default())?;
    let spread = residuals_across_temperature(&points, &thermal, Baseline::NearestToReference)?;
    let mut text = String::new();
    let _ = writeln!(
        text,
        "thermal calibration: {} temperatures, {:.2} to {:.2} °C, reference {:.2} °C",
        points.len(),
        thermal.valid_range_c[0],
        thermal.valid_range_c[1],
        thermal.reference_temp_c
    );
    let _ = writeln!(
        text,
        "{:<40} {:>9} {:>7} {:>7}  coefficients c0 c1 … (± 1σ)",
        "parameter", "order", "weight", "σ² from"
    );
    let _ = writeln!(text, "{:<40} {:>9} {:>7} {:>7}", "", "(likeliest)", "", "order");
    let mut compared = Vec::new();
    for p in thermal.parameters.iter().filter(|p| !p.fixed) {
        let coeffs: Vec<String> = p
            .coefficients
            .iter()
            .zip(&p.sigma)
            .map(|(c, s)| format!("{c:.4e}±{s:.1e}"))
            .collect();
        // The polynomial is the average over the orders (each weighted by its BIC): the likeliest order, its
        // weight (`?` where the data could not tell the orders apart) and the share of the variance that
        // not knowing the order adds.
        let (likeliest, weight, share) = match &p.order_choice {
            Some(c) => (
                c.most_probable.to_string(),
                format!(
                    "{:.2}{}",
                    c.weights[c.most_probable],
                    if c.distinguished { "" } else { "?" }
                ),
                format!("{:.0} %", 100.0 * c.variance_share),
            ),
            None => (p.order.to_string(), "-".into(), "-".into()),
        };
        let _ = writeln!(
            text,
            "{:<40} {:>9} {:>7} {:>7}  {}",
            p.name,
            likeliest,
            weight,
            share,
            coeffs.join("  ")
        );
        if let Some(tc) = truth
            .as_ref()
            .and_then(|t| truth_coefficients(t, &p.name, thermal.reference_temp_c))
        {
            let true_order = (0..4).rev().find(|&k| tc[k] != 0.0).unwrap_or(0);
            let z: Vec<f64> = p
                .coefficients
                .iter()
                .zip(&p.sigma)
                .enumerate()
                .map(|(k, (c, s))| (c - tc[k]) / s)
                .collect();
            // The polynomial against the truth at each temperature, in σ of the polynomial there.
            let z_at: Vec<f64> = points
                .iter()
                .map(|(t, _)| {
                    let d = t - thermal.reference_temp_c;
                    let truth_v = tc[0] + d * (tc[1] + d * (tc[2] + d * tc[3]));
                    (p.value_at(thermal.reference_temp_c, *t) - truth_v) / p.sigma_at(thermal.reference_temp_c, *t)
                })
                .collect();
            compared.push(json!({
                "name": p.name, "order": p.order, "true_order": true_order,
                "most_probable_order": p.order_choice.as_ref().map(|c| c.most_probable),
                "orders_distinguished": p.order_choice.as_ref().map(|c| c.distinguished),
                "truth": &tc[..], "z": z, "z_at_temperatures": z_at,
            }));
        }
    }
    let _ = writeln!(text, "\nspread across temperature (RMS over the set points):");
    let _ = writeln!(
        text,
        "{:<34} {:>14} {:>14} {:>10}",
        "group", "one calibration", "thermal model", "reduction"
    );
    for g in &spread.groups {
        let _ = writeln!(
            text,
            "{:<34} {:>14.4} {:>14.4} {:>10}",
            g.group,
            g.rms_before,
            g.rms_after,
            g.reduction.map_or("-".into(), |r| format!("{r:.1}×"))
        );
    }
    let verification = verify_across_temperature(blocks, &thermal)?;
    let _ = writeln!(
        text,
        "\nresiduals after compensation, per temperature (RMS over the block's steps; one calibration = the one \
         at {:.2} °C applied everywhere):",
        verification.baseline_temp_c
    );
    let _ = writeln!(
        text,
        "{:>9} {:>22} {:>22}",
        "temp °C", "accel mg: one / model", "gyro °/h: one / model"
    );
    for r in &verification.rows {
        let _ = writeln!(
            text,
            "{:>9.2} {:>10.3} / {:<10.3} {:>10.2} / {:<10.2}",
            r.temp_c,
            norm3(&r.single.accelerometer.after.rms_mg),
            norm3(&r.thermal.accelerometer.after.rms_mg),
            norm3(&r.single.gyroscope.after.rms_dph),
            norm3(&r.thermal.gyroscope.after.rms_dph)
        );
    }
    let mut doc = json!({
        "verification_across_temperature": verification,
        "noise_floor": noise_floor(blocks),
        "thermal_calibration": thermal,
        "blocks": blocks.iter().map(|b| json!({"block": b.block + 1, "temp_c": b.temp_c, "calibration": b.calibration})).collect::<Vec<_>>(),
        "residuals": spread,
    });
    if truth.is_some() {
        doc["truth_comparison"] = Value::Array(compared);
        let predicted = truth.as_ref().map(|t| predicted_spread(t, &points, &spread));
        doc["predicted_before"] = json!(predicted);
    }
    Ok((doc, text, thermal, verification))
}

/// What the simulator's coefficients predict for the "one calibration" spread: per group, the RMS over the
/// run's temperatures of the truth's change from the baseline temperature.
fn predicted_spread(
    t: &ThermalTruth,
    points: &[(f64, Calibration)],
    spread: &ratectl_procedures::estimate::thermal::TemperatureResiduals,
) -> BTreeMap<String, f64> {
    let base_t = spread.baseline_temp_c.unwrap_or(t.coefficients.reference_c);
    let at = |temp: f64| t.coefficients.at(t.base, temp).named_values();
    let b = at(base_t);
    rms_by_group(points.iter().flat_map(|(temp, _)| {
        at(*temp)
            .into_iter()
            .zip(b.clone())
            .map(|((name, v), (_, v0))| (name, v - v0))
    }))
}

/// The RMS of named values per parameter group (`accelerometer.bias_mg`: its x, y, z together).
fn rms_by_group(values: impl Iterator<Item = (String, f64)>) -> BTreeMap<String, f64> {
    let mut sums: BTreeMap<String, (f64, usize)> = BTreeMap::new();
    for (name, v) in values {
        let e = sums.entry(parameter_group(&name).to_string()).or_default();
        e.0 += v * v;
        e.1 += 1;
    }
    sums.into_iter().map(|(g, (s, n))| (g, (s / n as f64).sqrt())).collect()
}

/// |v| of a per-axis RMS: the three axes' residuals together.
fn norm3(v: &[f64; 3]) -> f64 {
    (v.iter().map(|x| x * x).sum::<f64>() / 3.0).sqrt()
}

/// One temperature's verification, with one calibration and with the thermal model.
#[derive(serde::Serialize)]
pub struct VerificationRow {
    pub temp_c: f64,
    pub single: Verification,
    pub thermal: Verification,
}

#[derive(serde::Serialize)]
pub struct VerificationAcrossTemperature {
    /// The block whose calibration is "one calibration": the nearest to the thermal reference.
    pub baseline_temp_c: f64,
    pub rows: Vec<VerificationRow>,
}

/// Each block's steps compensated by the calibration nearest the reference temperature (what a lab without a
/// chamber has) and by the thermal model at the block's temperature.
fn verify_across_temperature(blocks: &[Block], thermal: &ThermalCalibration) -> Result<VerificationAcrossTemperature> {
    let base = blocks
        .iter()
        .min_by(|a, b| {
            (a.temp_c - thermal.reference_temp_c)
                .abs()
                .total_cmp(&(b.temp_c - thermal.reference_temp_c).abs())
        })
        .ok_or_else(|| anyhow!("no temperature blocks"))?;
    let single = base.calibration.model();
    let mut rows = Vec::new();
    for b in blocks {
        let model = thermal.at(b.temp_c)?.model();
        rows.push(VerificationRow {
            temp_c: b.temp_c,
            single: verify(&b.steps, &single),
            thermal: verify_each(&b.steps, |_| &model),
        });
    }
    Ok(VerificationAcrossTemperature {
        baseline_temp_c: base.temp_c,
        rows,
    })
}

/// The residuals across temperature, one calibration against the thermal model: accelerometers and gyros.
pub fn plot(v: &VerificationAcrossTemperature, path: &std::path::Path) -> Result<()> {
    use crate::output::plot::{Figure, Series, Style};
    let x: Vec<f64> = v.rows.iter().map(|r| r.temp_c).collect();
    let series = |label: &str, f: &dyn Fn(&VerificationRow) -> f64, style| Series {
        label: label.into(),
        x: x.clone(),
        y: v.rows.iter().map(f).collect(),
        band: None,
        style,
    };
    let figs = [
        Figure {
            title: "accelerometer residual after compensation".into(),
            x_label: "IMU temperature, °C".into(),
            y_label: "RMS residual, mg".into(),
            log_x: false,
            log_y: true,
            series: vec![
                series(
                    &format!("one calibration ({:.1} °C)", v.baseline_temp_c),
                    &|r| norm3(&r.single.accelerometer.after.rms_mg),
                    Style::Dashed,
                ),
                series(
                    "thermal model",
                    &|r| norm3(&r.thermal.accelerometer.after.rms_mg),
                    Style::Line,
                ),
            ],
        },
        Figure {
            title: "gyroscope residual after compensation".into(),
            x_label: "IMU temperature, °C".into(),
            y_label: "RMS residual, °/h".into(),
            log_x: false,
            log_y: true,
            series: vec![
                series(
                    &format!("one calibration ({:.1} °C)", v.baseline_temp_c),
                    &|r| norm3(&r.single.gyroscope.after.rms_dph),
                    Style::Dashed,
                ),
                series(
                    "thermal model",
                    &|r| norm3(&r.thermal.gyroscope.after.rms_dph),
                    Style::Line,
                ),
            ],
        },
    ];
    crate::output::plot::draw_panels(&figs, 2, path)
}

/// Per parameter group, the RMS of the blocks' own 1σ: the spread across temperature that measurement noise
/// alone leaves, which the thermal model cannot remove.
fn noise_floor(blocks: &[Block]) -> BTreeMap<String, f64> {
    rms_by_group(
        blocks
            .iter()
            .filter_map(|b| b.calibration.sigma)
            .flat_map(|sigma| sigma.as_calibration().named_values()),
    )
}

/// `ratectl verify REC --calibration thermal.json`: each step compensated by the thermal calibration at its
/// dwell's mean IMU temperature (from the recording's `/imu/status`). One recording: the step counters of a
/// resumed run's parts are offset from their samples'.
pub fn verify_recording(
    recs: &[ratectl_recordings::Recording],
    steps: &[StepData],
    th: &ThermalCalibration,
) -> Result<Verification> {
    let [rec] = recs else {
        anyhow::bail!("a thermal calibration is verified on one recording at a time");
    };
    let mut models = BTreeMap::new();
    for s in steps {
        let first = rec.imu.partition_point(|x| x.counter < s.first_sample);
        let n = s.samples() as usize;
        let dwell = &rec.imu[first..(first + n).min(rec.imu.len())];
        if dwell.len() != n {
            anyhow::bail!("step {}: its dwell's samples are not all in the recording", s.index);
        }
        let temp_c = dwell.iter().map(|x| x.temp_c).sum::<f64>() / dwell.len() as f64;
        let (cal, clamped) = th
            .at_clamped(temp_c, 2.0)
            .with_context(|| format!("step {} at {temp_c:.2} °C", s.index))?;
        if let Some(t) = clamped.filter(|t| (t - temp_c).abs() > 0.1) {
            tracing::warn!(
                "step {} at {temp_c:.2} °C: outside the calibration's range, evaluated at {t} °C",
                s.index
            );
        }
        models.insert(s.index, cal.model());
    }
    Ok(verify_each(steps, |s| &models[&s.index]))
}

/// A ramp's cycles must span the ramp: refuses a ramp procedure whose cycles after the start (by the timing
/// model) last less than 80 % or more than 150 % of the ramp's own duration, saying how many cycles would.
pub fn check_ramp(procedure: &Procedure, cfg: &crate::config::Config) -> Result<()> {
    let commands: Vec<(usize, ratectl_procedures::procedure::ChamberCommand)> = procedure
        .steps
        .iter()
        .enumerate()
        .filter_map(|(i, s)| s.chamber_command().map(|c| (i, c)))
        .collect();
    let (Some((_, start)), Some((ramp_at, ramp))) = (commands.first(), commands.iter().find(|(_, c)| c.soak.is_none()))
    else {
        return Ok(());
    };
    let table = crate::cli::plan::table(cfg);
    let schedule =
        ratectl_procedures::procedure::timing::schedule(procedure, &table.limits, table.start_deg, &table.settle)?;
    let cycles_s = schedule.duration_s - schedule.steps[*ramp_at].dwell_start_s + schedule.steps[*ramp_at].move_s;
    let ramp_s = (ramp.set_point_c - start.set_point_c).abs() / ramp.ramp_c_per_min * 60.0;
    let blocks = procedure.steps.last().and_then(|s| s.thermal).map_or(0, |t| t.block);
    let per_cycle_s = cycles_s / blocks.max(1) as f64;
    if cycles_s < 0.8 * ramp_s || cycles_s > 1.5 * ramp_s {
        anyhow::bail!(
            "procedure '{}': the ramp from {} to {} °C at {} °C/min takes {:.0} min, but its {blocks} cycles after \
             the start take {:.1} min (about {:.0} s each): use cycles = {} or ramp_c_per_min = {:.2}",
            procedure.name,
            start.set_point_c,
            ramp.set_point_c,
            ramp.ramp_c_per_min,
            ramp_s / 60.0,
            cycles_s / 60.0,
            per_cycle_s,
            (ramp_s / per_cycle_s).round() as u64 + 1,
            (ramp.set_point_c - start.set_point_c).abs() / (cycles_s / 60.0)
        );
    }
    Ok(())
}
