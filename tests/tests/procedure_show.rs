//! `ratectl procedure show --json` prints the documented shape, with the thesis reference inputs.

use ratectl_tests::{json_stdout, ratectl};

#[test]
fn thesis_plan_json() {
    let dir = tempfile::tempdir().unwrap();
    let c = dir.path().join("c.toml");
    std::fs::write(&c, "[site]\nlatitude_deg = 90\ngravity_mps2 = 9.80665\n").unwrap();
    let v = json_stdout(&ratectl(&[
        "--config",
        c.to_str().unwrap(),
        "procedure",
        "show",
        "thesis",
        "--json",
    ]));
    assert_eq!(v["name"], "thesis");
    assert_eq!(v["sample_rate_hz"], 1000.0);
    let steps = v["steps"].as_array().unwrap();
    assert_eq!(steps.len(), 87);
    let earth_dps = 7.292_115e-5f64.to_degrees();
    for (i, s) in steps.iter().enumerate() {
        assert_eq!(s["index"], i as u64 + 1);
        assert_eq!(s["dwell_samples"], 3000);
        let f: Vec<f64> = s["specific_force_g"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect();
        let w: Vec<f64> = s["angular_rate_dps"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect();
        if i < 27 {
            assert_eq!(s["kind"], "static");
            let th = (22.5 * (i % 9) as f64).to_radians();
            let want = match i / 9 {
                0 => [th.sin(), -th.cos(), 0.0],
                1 => [0.0, -th.sin(), th.cos()],
                _ => [th.sin(), 0.0, th.cos()],
            };
            for k in 0..3 {
                assert!((f[k] - want[k]).abs() < 1e-9, "step {}: {f:?} vs {want:?}", i + 1);
            }
            // At the pole Earth rate is straight up, along the specific force.
            for k in 0..3 {
                assert!((w[k] - want[k] * earth_dps).abs() < 1e-12, "step {}: {w:?}", i + 1);
            }
        } else {
            assert_eq!(s["kind"], "rate");
            let axis = (i - 27) / 20;
            let r = [1.0, 5.0, 10.0, 15.0, 20.0, 50.0, 75.0, 100.0, 150.0, 200.0][(i - 27) % 10]
                * if (i - 27) % 20 < 10 { 1.0 } else { -1.0 };
            assert!((w[axis] - (r + earth_dps)).abs() < 1e-9, "step {}: {w:?}", i + 1);
            assert!((f[axis] - 1.0).abs() < 1e-9);
        }
    }
}

#[test]
fn custom_toml_procedure() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("quick.toml");
    std::fs::write(&p, "name = \"quick\"\ndwell_samples = 500\n[[step]]\nimu_up = [1, 0, 0]\n[[step]]\nimu_up = [0, 0, 1]\nrate_dps = -30\n").unwrap();
    let v = json_stdout(&ratectl(&["procedure", "show", p.to_str().unwrap(), "--json"]));
    assert_eq!(v["name"], "quick");
    assert_eq!(v["steps"][0]["dwell_samples"], 500);
    assert_eq!(v["steps"][1]["kind"], "rate");
    assert_eq!(v["steps"][1]["table"][2]["rate_dps"], -30.0);
}
