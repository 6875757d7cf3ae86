//! `ratectl run --dry-run`: the whole procedure validated and planned before anything is opened or moves.

use ratectl_tests::{fails_with, json_stdout, ratectl};

#[test]
fn a_dry_run_plans_without_links_and_without_motion() {
    // No --table, --imu or --sim: nothing can be opened, so a dry run that tried would fail.
    let doc = json_stdout(&ratectl(&["run", "thesis", "--dry-run", "--json"]));
    assert_eq!(doc["valid"], true);
    assert_eq!(doc["steps"].as_array().unwrap().len(), 87);
    let (d, m) = (doc["duration_s"].as_f64().unwrap(), doc["minimum_s"].as_f64().unwrap());
    // The thesis dwells alone take 261 s; the plan agrees with `procedure plan`.
    assert!(m > 261.0 && d >= m, "duration {d}, minimum {m}");
    let plan = json_stdout(&ratectl(&["procedure", "plan", "thesis", "--json"]));
    assert_eq!(plan["duration_s"], doc["duration_s"]);
    let text = ratectl(&["run", "thesis", "--dry-run"]);
    assert!(text.status.success());
    let out = String::from_utf8_lossy(&text.stdout);
    assert!(
        out.contains("valid: every step within the limits") && out.contains("nothing moved"),
        "{out}"
    );
}

#[test]
fn a_script_beyond_a_limit_is_refused_naming_step_axis_and_limit() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("fast.toml");
    std::fs::write(
        &p,
        "name = \"fast\"\n[[step]]\nimu_up = [0, 0, 1]\n[[step]]\nimu_up = [0, 0, 1]\nrate_dps = 450\n",
    )
    .unwrap();
    fails_with(
        &["run", p.to_str().unwrap(), "--dry-run"],
        &["step 2", "axis 3", "450 deg/s", "limit 300 deg/s"],
    );
    fails_with(&["run", "thesis"], &["--table URI and --imu URI, or --sim"]);
}
