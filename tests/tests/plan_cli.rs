//! `ratectl procedure plan`: the predicted σ in the calibration's shape, the timing, the optimised order,
//! the dwell for a target σ, and the refusals (a design that cannot see a parameter, a target out of reach).

use ratectl_tests::{fails_with, flatten, json_stdout, ratectl};

fn plan(args: &[&str]) -> serde_json::Value {
    let mut all = vec!["procedure", "plan"];
    all.extend_from_slice(args);
    json_stdout(&ratectl(&all))
}

fn sigma(doc: &serde_json::Value, name: &str) -> Vec<f64> {
    flatten(&doc["sigma"])
        .into_iter()
        .filter(|(n, _)| n.starts_with(name))
        .map(|(_, v)| v)
        .collect()
}

#[test]
fn plan_json_has_the_documented_shape_and_consistent_timing() {
    let doc = plan(&["thesis", "--json"]);
    for key in ["sigma", "duration_s", "steps"] {
        assert!(doc.get(key).is_some(), "plan --json lacks {key}: {doc}");
    }
    // The calibration JSON's shape: every parameter has its σ.
    let names: Vec<String> = flatten(&doc["sigma"]).into_iter().map(|(n, _)| n).collect();
    let cal = serde_json::to_value(ratectl_procedures::model::Calibration::thesis_table6()).unwrap();
    let want: Vec<String> = flatten(&cal).into_iter().map(|(n, _)| n).collect();
    assert_eq!(names, want);
    assert!(flatten(&doc["sigma"]).iter().all(|(_, v)| *v > 0.0 && v.is_finite()));
    let steps: Vec<u64> = doc["steps"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap())
        .collect();
    assert_eq!(steps, (1..=87).collect::<Vec<u64>>());
    // 87 dwells of 3 s at least, and the settle-free minimum below the prediction.
    let (d, m) = (doc["duration_s"].as_f64().unwrap(), doc["minimum_s"].as_f64().unwrap());
    assert!(m > 261.0 && d >= m, "duration {d}, minimum {m}");
}

#[test]
fn the_optimised_order_lowers_the_gyro_sigma_and_keeps_every_step() {
    let given = plan(&["thesis", "--json"]);
    let best = plan(&["thesis", "--optimize-order", "--json"]);
    let mut steps: Vec<u64> = best["steps"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap())
        .collect();
    assert_ne!(steps, (1..=87).collect::<Vec<u64>>(), "the order did not change");
    steps.sort_unstable();
    assert_eq!(steps, (1..=87).collect::<Vec<u64>>());
    for g in ["gyroscope.scale_factor_ppm", "gyroscope.misalignment_mrad"] {
        let (a, b) = (sigma(&given, g), sigma(&best, g));
        let worst = |v: &[f64]| v.iter().copied().fold(0.0, f64::max);
        assert!(worst(&b) < 0.7 * worst(&a), "{g}: {b:?} vs {a:?}");
    }
    assert!(best["duration_s"].as_f64().unwrap() <= 1.5 * given["duration_s"].as_f64().unwrap());
}

#[test]
fn target_finds_a_dwell_that_meets_it() {
    let doc = plan(&["six-position", "--target", "gyroscope.bias_dps=0.002", "--json"]);
    let dwell = doc["dwell_s"].as_f64().unwrap();
    assert!(dwell > 3.0, "dwell {dwell}");
    assert!(sigma(&doc, "gyroscope.bias_dps").iter().all(|s| *s <= 0.002));
    // 10 % shorter misses it: the search found the shortest.
    let shorter = plan(&["six-position", "--dwell-s", &format!("{}", dwell * 0.9), "--json"]);
    assert!(sigma(&shorter, "gyroscope.bias_dps").iter().any(|s| *s > 0.002));
}

#[test]
fn bad_plans_are_refused_with_the_reason() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("flat.toml");
    let mut toml = String::from("name = \"flat\"\n");
    for _ in 0..4 {
        toml.push_str("[[step]]\nimu_up = [0, 0, 1]\n");
    }
    for up in ["[1, 0, 0]", "[0, 1, 0]", "[0, 0, 1]"] {
        for r in [50, -50] {
            toml.push_str(&format!("[[step]]\nimu_up = {up}\nrate_dps = {r}\n"));
        }
    }
    std::fs::write(&p, toml).unwrap();
    fails_with(
        &["procedure", "plan", p.to_str().unwrap()],
        &[
            "rank deficient",
            "accelerometer.scale_factor_ppm.x",
            "accelerometer.bias_mg.x",
        ],
    );
    fails_with(
        &[
            "procedure",
            "plan",
            "six-position",
            "--target",
            "gyroscope.scale_factor_ppm=0.001",
        ],
        &["cannot be met", "3600 s"],
    );
    fails_with(
        &["procedure", "plan", "thesis", "--target", "gyroscope.nope=1"],
        &["no parameter or group"],
    );
    fails_with(&["procedure", "plan", "thesis", "--target", "5"], &["NAME=SIGMA"]);
    fails_with(
        &["procedure", "plan", "thesis", "--terms", "wobble"],
        &["unknown term 'wobble'"],
    );
    fails_with(
        &["fit", "--procedure", "thesis", "--csv", "x.csv", "--estimator", "wls"],
        &["unknown estimator 'wls'"],
    );
}

/// On a single-axis table: `procedure show --table-axes 1` lists the re-mounts with their instructions, and
/// the plan counts them and carries the cube's squareness into σ: a coarser cube, a larger misalignment σ,
/// while the scale factors, which a tilt reaches only at second order, keep theirs.
#[test]
fn a_single_axis_plan_counts_its_re_mounts_and_takes_the_cube_into_sigma() {
    let show = json_stdout(&ratectl(&[
        "procedure",
        "show",
        "six-position",
        "--table-axes",
        "1",
        "--json",
    ]));
    let before: Vec<u64> = show["remounts"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["before_step"].as_u64().unwrap())
        .collect();
    assert_eq!(before, [4, 7, 8, 11, 12]);
    assert_eq!(
        show["remounts"][0]["instruction"],
        "turn the cube so that the IMU's +x axis points up and its -z axis towards the platter's 0° mark"
    );
    assert_eq!(show["table_axes"], 1);
    let dir = tempfile::tempdir().unwrap();
    let plan_with = |arcsec: f64| {
        let cfg = dir.path().join(format!("cube-{arcsec}.toml"));
        std::fs::write(&cfg, format!("[cube]\nsquareness_arcsec = {arcsec}\n")).unwrap();
        plan(&[
            "thesis",
            "--table-axes",
            "1",
            "--json",
            "--config",
            cfg.to_str().unwrap(),
        ])
    };
    let (square, coarse) = (plan_with(0.0), plan_with(120.0));
    assert_eq!(square["remounts"], 5);
    assert_eq!(square["steps"].as_array().unwrap().len(), 84);
    for m in sigma(&coarse, "accelerometer.misalignment_mrad")
        .iter()
        .zip(sigma(&square, "accelerometer.misalignment_mrad"))
    {
        // 120" is 0.58 mrad: each misalignment comes from two placements, so about 0.41 mrad more in quadrature.
        assert!(*m.0 > 0.3 && *m.0 > 3.0 * m.1, "{m:?}");
    }
    // A tilt changes the reading along the axis up only at second order: the scale factors keep their σ.
    for b in sigma(&coarse, "accelerometer.scale_factor_ppm")
        .iter()
        .zip(sigma(&square, "accelerometer.scale_factor_ppm"))
    {
        assert!((b.0 / b.1 - 1.0).abs() < 0.02, "{b:?}");
    }
    // A station without a cube plans with a square one, and says so.
    let out = ratectl(&["procedure", "plan", "thesis", "--table-axes", "1"]);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        text.contains("5 operator step(s)") && text.contains("no [cube] in the station configuration"),
        "{text}"
    );
}
