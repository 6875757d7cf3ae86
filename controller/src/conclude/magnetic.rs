//! The analysis of a magnetometer run (`analysis = "magnetometer"`): the table-referenced fit (hard iron,
//! soft iron and alignment, with σ) and the classic ellipsoid fit on the same step means
//! (`ratectl_procedures::estimate::mag`), and the heading error each leaves over the procedure's level sweep. On the
//! simulator both are compared with the profile's magnetometer.

use anyhow::{anyhow, Result};
use ratectl_procedures::estimate::fit::StepData;
use ratectl_procedures::estimate::mag::{
    field_in_imu_ut, fit_ellipsoid, fit_table, heading_sweep_error, MagCalibration, MagStep, SweepPoint,
};
use ratectl_procedures::geometry::frames::{AxisTriple, Mount};
use ratectl_procedures::geometry::site::Site;
use ratectl_procedures::procedure::{AxisDemand, Procedure, MAG_SWEEP_LABEL};
use serde_json::{json, Value};
use std::collections::BTreeMap;
use std::fmt::Write as _;

fn static_angles(demand: &[AxisDemand; 3]) -> Option<AxisTriple> {
    let mut a = [0.0; 3];
    for (i, d) in demand.iter().enumerate() {
        match d {
            AxisDemand::PositionDeg(p) => a[i] = *p,
            AxisDemand::RateDps(_) => return None,
        }
    }
    Some(a)
}

/// Refuses, before anything moves, a magnetometer procedure whose static attitudes cannot determine the
/// table-referenced fit (too few, or all about one axis): the fit is tried on the readings an ideal
/// magnetometer would give there.
pub fn check_attitudes(procedure: &Procedure, site: &Site, mount: &Mount) -> Result<()> {
    let steps: Vec<MagStep> = procedure
        .steps
        .iter()
        .filter_map(|s| static_angles(&s.demand))
        .map(|a| {
            let h: [f64; 3] = field_in_imu_ut(site, mount, &a).into();
            MagStep {
                field_imu_ut: h,
                mag_ut: h,
                sigma_ut: None,
                samples: 1,
            }
        })
        .collect();
    fit_table(&steps)
        .map(|_| ())
        .map_err(|e| anyhow!("procedure '{}' cannot calibrate the magnetometer: {e}", procedure.name))
}

/// The report: `(JSON, text)`. `truth`: the simulator's magnetometer.
pub fn report(
    steps: &[StepData],
    mag_ut: &BTreeMap<u32, [f64; 3]>,
    procedure: &Procedure,
    site: &Site,
    mount: &Mount,
    truth: Option<&ratectl_procedures::model::profile::Magnetometer>,
) -> Result<(Value, String)> {
    let mut table_steps = Vec::new();
    let mut sweep = Vec::new();
    let mut means = Vec::new();
    for s in steps {
        let step = procedure
            .step(s.index)
            .ok_or_else(|| anyhow!("step {} is not in the procedure", s.index))?;
        let Some(angles) = static_angles(&step.demand) else {
            continue;
        };
        let m = *mag_ut.get(&s.index).ok_or_else(|| {
            anyhow!(
                "step {} ({}) has no magnetometer readings: is the IMU 9-axis, and its link carrying them?",
                s.index,
                step.label
            )
        })?;
        means.push(m);
        table_steps.push(MagStep {
            field_imu_ut: field_in_imu_ut(site, mount, &angles).into(),
            mag_ut: m,
            sigma_ut: None,
            samples: s.samples(),
        });
        if step.label.starts_with(MAG_SWEEP_LABEL) {
            // The table's attitude gives the level: the heading error is the magnetometer's alone.
            sweep.push(SweepPoint {
                angles_deg: angles,
                mag_ut: m,
                accel_g: step.specific_force_g.into(),
            });
        }
    }
    let table = fit_table(&table_steps)?;
    let ellipsoid = fit_ellipsoid(&means, Some(site.magnetic.intensity_ut))?;
    let heading = |c: &MagCalibration| heading_sweep_error(c, site, mount, &sweep);
    let (h_table, h_ellipsoid) = if sweep.is_empty() {
        (None, None)
    } else {
        (
            Some(heading(&table.calibration)?),
            Some(heading(&ellipsoid.calibration)?),
        )
    };
    let mut text = String::new();
    let c = &table.calibration;
    let sigma = c.sigma.unwrap_or_default();
    let _ = writeln!(
        text,
        "magnetometer, table-referenced fit ({} static steps):",
        table.steps
    );
    let _ = writeln!(
        text,
        "  hard iron µT      {}",
        fmt3(&c.hard_iron_ut, &sigma.hard_iron_ut, 4)
    );
    for r in 0..3 {
        let _ = writeln!(
            text,
            "  soft iron row {}   {}",
            r + 1,
            fmt3(&c.soft_iron[r], &sigma.soft_iron[r], 6)
        );
    }
    let _ = writeln!(
        text,
        "  alignment mrad    {}",
        fmt3(&c.alignment_mrad, &sigma.alignment_mrad, 4)
    );
    let e = &ellipsoid.calibration;
    let _ = writeln!(
        text,
        "magnetometer, ellipsoid fit (no attitude; cannot see the alignment):"
    );
    let _ = writeln!(
        text,
        "  hard iron µT      {:?}",
        e.hard_iron_ut.map(|v| (v * 1e3).round() / 1e3)
    );
    if let (Some(a), Some(b)) = (&h_table, &h_ellipsoid) {
        let _ = writeln!(
            text,
            "heading error over the {}-point level sweep: table-referenced RMS {:.3}° (max {:.3}°), ellipsoid RMS \
             {:.3}° (max {:.3}°)",
            a.points, a.rms_deg, a.max_abs_deg, b.rms_deg, b.max_abs_deg
        );
    }
    let mut doc = json!({
        "table_fit": table,
        "ellipsoid_fit": ellipsoid,
        "heading_error": {"table_fit": h_table, "ellipsoid_fit": h_ellipsoid},
    });
    if let Some(t) = truth {
        let truth_cal = MagCalibration {
            hard_iron_ut: t.hard_iron_ut,
            soft_iron: t.soft_iron,
            alignment_mrad: t.alignment_mrad,
            sigma: None,
        };
        doc["truth"] = json!(truth_cal);
        if !sweep.is_empty() {
            doc["heading_error"]["truth"] = json!(heading(&truth_cal)?);
            // The ellipsoid fit's hard and soft iron with the true alignment: what its heading error would be
            // if the alignment were all it missed.
            let with_alignment = MagCalibration {
                alignment_mrad: t.alignment_mrad,
                ..ellipsoid.calibration
            };
            doc["heading_error"]["ellipsoid_fit_with_true_alignment"] = json!(heading(&with_alignment)?);
        }
    }
    Ok((doc, text))
}

fn fmt3(v: &[f64; 3], s: &[f64; 3], decimals: usize) -> String {
    (0..3)
        .map(|k| format!("{:>10.p$} ± {:<8.p$}", v[k], s[k], p = decimals))
        .collect::<Vec<_>>()
        .join(" ")
}
