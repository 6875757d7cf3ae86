//! `ratectl export` and `ratectl apply` against independent truths: the C header, compiled with the system C
//! compiler, compensates as `ErrorModel` does and inverts the forward model; the TOML reads back as the same
//! calibration (also through Python's own TOML reader); the kalibr numbers are the ones a profile implies
//! by kalibr's conventions, computed here from the profile's numbers, and those of a real Allan analysis
//! agree with `allan --kalibr`; the kalibr intrinsics multiply back to the calibration's matrices; a
//! noise-free run, compensated with its truth, fits to the identity and reads in the official Python MCAP
//! reader.

use ratectl_procedures::model::{Calibration, ErrorModel};
use ratectl_procedures::Vector3;
use ratectl_tests::{fails_with, flatten, group, json_stdout, ratectl, read_mcap_py};
use serde_json::Value;
use std::collections::BTreeMap;
use std::f64::consts::PI;
use std::path::Path;
use std::process::{Command, Stdio};

const G0: f64 = 9.80665;

/// Thesis Table 6 with every optional term set, so that the exports carry them and the C code iterates.
fn full_calibration() -> Calibration {
    let mut c = Calibration::thesis_table6();
    c.gyroscope.scale_factor_asymmetry_ppm = Some([200.0, -150.0, 80.0]);
    c.gyroscope.nonlinearity_ppm_per_dps = Some([1.5, -0.7, 2.0]);
    c.accelerometer.lever_arm_mm = Some([30.0, -20.0, 10.0]);
    c
}

fn write_json(path: &Path, v: &Value) {
    std::fs::write(path, serde_json::to_string_pretty(v).unwrap()).unwrap();
}

fn to_json(c: &Calibration) -> Value {
    serde_json::to_value(c).unwrap()
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn ok(args: &[&str]) -> String {
    let out = ratectl(args);
    assert!(
        out.status.success(),
        "{args:?} failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

/// Raw samples (accel g, gyro deg/s) of known true inputs through the forward model, plus a few that are
/// no output of any input in particular.
/// A raw sample (accel g, gyro deg/s) and, when known, the true inputs behind it (specific force g, rate deg/s).
type Sample = ([f64; 3], [f64; 3], Option<([f64; 3], [f64; 3])>);

fn samples(m: &ErrorModel) -> Vec<Sample> {
    let truths = [
        ([0.0, 0.0, 1.0], [0.0, 0.0, 0.0]),
        ([0.3, -0.5, 0.81], [150.0, -3.0, 20.0]),
        ([-1.0, 0.0, 0.0], [-200.0, 0.5, 199.0]),
        ([0.0, 0.6, -0.8], [1.0, -1.0, -200.0]),
        ([0.01, 0.02, 0.99], [-75.0, 100.0, -0.001]),
    ];
    let mut out: Vec<_> = truths
        .iter()
        .map(|(f, w)| {
            let fv: Vector3<f64> = (*f).into();
            let a = m.accel_output_g(&fv);
            let g = m.gyro_output_dps(&(*w).into(), &fv);
            ([a.x, a.y, a.z], [g.x, g.y, g.z], Some((*f, *w)))
        })
        .collect();
    out.push(([2.0, -3.0, 0.5], [1234.5, -0.25, 7.0], None));
    out.push(([0.0; 3], [0.0; 3], None));
    out
}

/// Equal to `rel` of the vector's size, or of one unit (1 g, 1 deg/s) for a vector smaller than that: a
/// zero rate compensated from a raw 1.6 deg/s is zero only to its rounding.
fn close(a: &[f64], b: &[f64], rel: f64) -> bool {
    let scale = b.iter().fold(1.0f64, |m, v| m.max(v.abs()));
    a.iter().zip(b).all(|(x, y)| (x - y).abs() <= rel * scale)
}

#[test]
fn the_c_header_compensates_as_the_error_model_and_inverts_the_forward_model() {
    let cc_ok = Command::new("cc").arg("--version").output().map(|o| o.status.success());
    assert!(
        matches!(cc_ok, Ok(true)),
        "this test compiles C: no working `cc` on PATH (install gcc or clang)"
    );
    let dir = tempfile::tempdir().unwrap();
    let program = concat!(env!("CARGO_MANIFEST_DIR"), "/c/compensate_test.c");
    for (label, cal) in [
        ("optional terms", full_calibration()),
        ("table 6", Calibration::thesis_table6()),
    ] {
        let cal_path = dir.path().join("cal.json");
        write_json(&cal_path, &to_json(&cal));
        let header = dir.path().join("ratectl_calibration.h");
        ok(&["export", s(&cal_path), "--format", "c-header", "-o", s(&header)]);
        let exe = dir.path().join("compensate_test");
        let build = Command::new("cc")
            .args(["-std=c99", "-O2", "-Wall", "-Wextra", "-Werror", "-pedantic", "-I"])
            .arg(dir.path())
            .arg(program)
            .arg("-o")
            .arg(&exe)
            .arg("-lm")
            .output()
            .unwrap();
        assert!(
            build.status.success(),
            "{label}: the header does not compile:\n{}",
            String::from_utf8_lossy(&build.stderr)
        );
        let m = cal.model();
        let input = samples(&m);
        let stdin: String = input
            .iter()
            .map(|(a, g, _)| format!("{:e} {:e} {:e} {:e} {:e} {:e}\n", a[0], a[1], a[2], g[0], g[1], g[2]))
            .collect();
        let mut child = Command::new(&exe)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .spawn()
            .unwrap();
        std::io::Write::write_all(&mut child.stdin.take().unwrap(), stdin.as_bytes()).unwrap();
        let out = child.wait_with_output().unwrap();
        assert!(out.status.success(), "{label}: the C program failed");
        let lines: Vec<Vec<f64>> = String::from_utf8(out.stdout)
            .unwrap()
            .lines()
            .map(|l| l.split_whitespace().map(|v| v.parse().unwrap()).collect())
            .collect();
        assert_eq!(lines.len(), input.len());
        for ((a, g, truth), c) in input.iter().zip(&lines) {
            let f = m.compensate_accel_g(&(*a).into());
            let w = m.compensate_gyro_dps(&(*g).into(), &f);
            let rust = [f.x, f.y, f.z, w.x, w.y, w.z];
            // In the measure `close` uses: of the triad's size, or of one unit.
            let worst = [(0..3), (3..6)]
                .into_iter()
                .map(|r| {
                    let scale = rust[r.clone()].iter().fold(1.0f64, |m, v| m.max(v.abs()));
                    r.map(|i| (c[i] - rust[i]).abs() / scale).fold(0.0, f64::max)
                })
                .fold(0.0, f64::max);
            eprintln!("{label}: C {c:?} vs Rust {rust:?}: largest relative difference {worst:.1e}");
            assert!(
                close(&c[..3], &[f.x, f.y, f.z], 1e-9),
                "{label}: accel C {c:?} vs {f:?}"
            );
            assert!(close(&c[3..], &[w.x, w.y, w.z], 1e-9), "{label}: gyro C {c:?} vs {w:?}");
            if let Some((ft, wt)) = truth {
                assert!(
                    close(&c[..3], ft, 1e-9),
                    "{label}: C accel {c:?} vs the true input {ft:?}"
                );
                assert!(
                    close(&c[3..], wt, 1e-9),
                    "{label}: C gyro {c:?} vs the true input {wt:?}"
                );
            }
        }
    }
}

#[test]
fn toml_export_reads_back_as_the_same_calibration() {
    let dir = tempfile::tempdir().unwrap();
    let mut cal = full_calibration();
    let mut sigma = Calibration::default();
    sigma.gyroscope.bias_dps = [1e-3, 2e-3, 3e-3];
    cal.sigma = Some(ratectl_procedures::model::Sigma {
        accelerometer: sigma.accelerometer,
        gyroscope: sigma.gyroscope,
    });
    let json = dir.path().join("cal.json");
    write_json(&json, &to_json(&cal));
    let original = serde_json::to_value(cal).unwrap();
    // Through ratectl: JSON → TOML → JSON.
    let toml_path = dir.path().join("cal.toml");
    ok(&["export", s(&json), "--format", "toml", "-o", s(&toml_path)]);
    let back: Value = serde_json::from_str(&ok(&["export", s(&toml_path), "--format", "json"])).unwrap();
    assert_eq!(back, original);
    // And through Python's own TOML reader, which knows nothing of ratectl.
    let py = Command::new("python3")
        .args([
            "-c",
            "import json, sys, tomllib; json.dump(tomllib.load(open(sys.argv[1], 'rb')), sys.stdout)",
        ])
        .arg(&toml_path)
        .output()
        .expect("python3");
    assert!(
        py.status.success(),
        "python3 (3.11 or later, for tomllib) could not read the TOML:\n{}",
        String::from_utf8_lossy(&py.stderr)
    );
    let parsed: Value = serde_json::from_slice(&py.stdout).unwrap();
    assert_eq!(flatten(&parsed), flatten(&original));
    // A fit --json document is read for its "calibration", and json export is the calibration JSON again.
    let doc = dir.path().join("fit.json");
    write_json(&doc, &serde_json::json!({"calibration": original, "verification": {}}));
    let again: Value = serde_json::from_str(&ok(&["export", s(&doc), "--format", "json"])).unwrap();
    assert_eq!(again, original);
}

/// The `key: value` pairs of the YAML export, nested keys joined by dots; flow lists as JSON.
fn read_yaml(text: &str) -> BTreeMap<String, Value> {
    let mut out = BTreeMap::new();
    let mut section = String::new();
    for line in text.lines() {
        let body = line.split(" #").next().unwrap();
        if body.trim().is_empty() || body.trim_start().starts_with('#') {
            continue;
        }
        let nested = body.starts_with("  ");
        let (k, v) = body
            .trim()
            .split_once(':')
            .unwrap_or_else(|| panic!("not key: value: {line}"));
        let v = v.trim();
        if v.is_empty() {
            section = k.to_string();
            continue;
        }
        let key = if nested {
            format!("{section}.{k}")
        } else {
            k.to_string()
        };
        let value = serde_json::from_str(v).unwrap_or_else(|_| Value::String(v.to_string()));
        out.insert(key, value);
    }
    out
}

type M3 = [[f64; 3]; 3];

fn m3(v: &Value) -> M3 {
    let r: Vec<Vec<f64>> = serde_json::from_value(v.clone()).unwrap();
    [0, 1, 2].map(|i| [r[i][0], r[i][1], r[i][2]])
}

fn mul(a: &M3, b: &M3) -> M3 {
    let mut c = [[0.0; 3]; 3];
    for (i, row) in c.iter_mut().enumerate() {
        for (j, x) in row.iter_mut().enumerate() {
            *x = (0..3).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    c
}

fn transpose(a: &M3) -> M3 {
    [0, 1, 2].map(|i| [a[0][i], a[1][i], a[2][i]])
}

fn max_diff(a: &M3, b: &M3) -> f64 {
    (0..9)
        .map(|k| (a[k / 3][k % 3] - b[k / 3][k % 3]).abs())
        .fold(0.0, f64::max)
}

/// K = I + diag(S)·1e-6 + M·1e-3 from the calibration JSON's own numbers.
fn k_of(block: &Value) -> M3 {
    let s: Vec<f64> = serde_json::from_value(block["scale_factor_ppm"].clone()).unwrap();
    let m = &block["misalignment_mrad"];
    let mis = |k: &str| m[k].as_f64().unwrap() * 1e-3;
    [
        [1.0 + s[0] * 1e-6, mis("xy"), mis("xz")],
        [mis("yx"), 1.0 + s[1] * 1e-6, mis("yz")],
        [mis("zx"), mis("zy"), 1.0 + s[2] * 1e-6],
    ]
}

#[test]
fn kalibr_yaml_has_what_the_noise_source_implies_and_intrinsics_that_multiply_back() {
    let dir = tempfile::tempdir().unwrap();
    let cal = full_calibration();
    let cal_path = dir.path().join("cal.json");
    write_json(&cal_path, &to_json(&cal));
    let profile = dir.path().join("imu.toml");
    std::fs::write(
        &profile,
        "sample_rate_hz = 400\n[stochastic.gyro]\ntime_constant_s = [10, 20, 40]\n\
         bias_instability_dps = [0.004, 0.006, 0.005]\nnoise_density_dps_per_rthz = [0.001, 0.0025, 0.0015]\n\
         [stochastic.accel]\ntime_constant_s = [1, 2, 0.5]\nbias_instability_mg = [0.5, 0.8, 0.3]\n\
         noise_density_g_per_rthz = [0.0002, 0.0001, 0.0003]\n",
    )
    .unwrap();
    let text = ok(&[
        "export",
        s(&cal_path),
        "--format",
        "kalibr",
        "--imu-profile",
        s(&profile),
        "--rostopic",
        "/imu0",
    ]);
    let y = read_yaml(&text);
    let num = |k: &str| {
        y.get(k)
            .and_then(Value::as_f64)
            .unwrap_or_else(|| panic!("no number {k}:\n{text}"))
    };
    // kalibr: continuous-time densities in SI; the bias random walk of a Gauss-Markov bias is the density of
    // its driving noise, σ·√(2/τ). One value per sensor type: the largest axis.
    let rel = |a: f64, b: f64| (a - b).abs() <= 1e-12 * b.abs();
    let gyro_rw = [
        0.004 * (2.0f64 / 10.0).sqrt(),
        0.006 * (2.0f64 / 20.0).sqrt(),
        0.005 * (2.0f64 / 40.0).sqrt(),
    ];
    let accel_rw = [0.5e-3 * (2.0f64).sqrt(), 0.8e-3 * 1.0, 0.3e-3 * (4.0f64).sqrt()];
    let max = |v: [f64; 3]| v.into_iter().fold(0.0, f64::max);
    for (key, want) in [
        ("gyroscope_noise_density", 0.0025 * PI / 180.0),
        ("gyroscope_random_walk", max(gyro_rw) * PI / 180.0),
        ("accelerometer_noise_density", 0.0003 * G0),
        ("accelerometer_random_walk", max(accel_rw) * G0),
        ("update_rate", 400.0),
    ] {
        assert!(rel(num(key), want), "{key}: {} vs {want}", num(key));
    }
    assert_eq!(y["rostopic"], Value::String("/imu0".into()));
    assert_eq!(y["model"], Value::String("scale-misalignment".into()));

    // The intrinsics: kalibr's M lower triangular, and multiplied back through the frame rotations they give
    // the calibration's own K_a, K_g and g-sensitivity.
    let v = serde_json::to_value(cal).unwrap();
    let (ka, kg) = (k_of(&v["accelerometer"]), k_of(&v["gyroscope"]));
    let (ma, mg) = (m3(&y["accelerometers.M"]), m3(&y["gyroscopes.M"]));
    let (c_i, c_g, a) = (
        m3(&y["ratectl.C_i_imu"]),
        m3(&y["gyroscopes.C_gyro_i"]),
        m3(&y["gyroscopes.A"]),
    );
    for m in [&ma, &mg] {
        assert!(
            m[0][1] == 0.0 && m[0][2] == 0.0 && m[1][2] == 0.0,
            "not lower triangular: {m:?}"
        );
    }
    for c in [&c_i, &c_g] {
        let eye = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
        assert!(max_diff(&mul(c, &transpose(c)), &eye) < 1e-14, "not a rotation: {c:?}");
    }
    assert!(max_diff(&mul(&ma, &c_i), &ka) < 1e-14, "M_a C_i_imu ≠ K_a");
    assert!(
        max_diff(&mul(&mul(&mg, &c_g), &c_i), &kg) < 1e-14,
        "M_g C_gyro_i C_i_imu ≠ K_g"
    );
    let g_si = 0.05 * PI / 180.0 / G0;
    let diag_g = [[g_si, 0.0, 0.0], [0.0, g_si, 0.0], [0.0, 0.0, g_si]];
    assert!(
        max_diff(&mul(&mul(&a, &c_g), &c_i), &diag_g) < 1e-18,
        "A C_gyro_i C_i_imu ≠ diag(G)"
    );
    // What kalibr has no place for is kept in ratectl's units.
    assert_eq!(
        y["ratectl.gyroscope_scale_factor_asymmetry_ppm"],
        serde_json::json!([200.0, -150.0, 80.0])
    );
    assert_eq!(
        y["ratectl.accelerometer_lever_arm_mm"],
        serde_json::json!([30.0, -20.0, 10.0])
    );
    let bias: Vec<f64> = serde_json::from_value(y["ratectl.gyroscope_bias_radps"].clone()).unwrap();
    assert!(rel(bias[2], 1.6820 * PI / 180.0));

    // From an Allan analysis: each channel's kalibr block is SI already; the largest axis again.
    let channel = |n: f64, w: f64| {
        serde_json::json!({"parameters": {"kalibr": {
        "noise_density": {"value": n, "sigma": 0.0, "unit": ""},
        "random_walk": {"value": w, "sigma": 0.0, "unit": ""}, "random_walk_from": "gauss_markov"}}})
    };
    let allan = serde_json::json!({"rate_hz": 250.0, "channels": {
        "gx": channel(1e-4, 1e-6), "gy": channel(3e-4, 2e-6), "gz": channel(2e-4, 5e-6),
        "ax": channel(2e-3, 4e-5), "ay": channel(1e-3, 6e-5), "az": channel(3e-3, 1e-5)}});
    let noise = dir.path().join("allan.json");
    write_json(&noise, &allan);
    let y = read_yaml(&ok(&[
        "export",
        s(&cal_path),
        "--format",
        "kalibr",
        "--noise",
        s(&noise),
    ]));
    for (key, want) in [
        ("gyroscope_noise_density", 3e-4),
        ("gyroscope_random_walk", 5e-6),
        ("accelerometer_noise_density", 3e-3),
        ("accelerometer_random_walk", 6e-5),
        ("update_rate", 250.0),
    ] {
        assert_eq!(y[key].as_f64(), Some(want), "{key}");
    }
    // A noise run's noise.json: one analysis per static step, the largest over steps too.
    let mut second = allan.clone();
    second["channels"]["gx"] = channel(9e-4, 1e-6);
    write_json(&noise, &serde_json::json!({"steps": [allan, second]}));
    let y = read_yaml(&ok(&[
        "export",
        s(&cal_path),
        "--format",
        "kalibr",
        "--noise",
        s(&noise),
    ]));
    assert_eq!(y["gyroscope_noise_density"].as_f64(), Some(9e-4));
}

#[test]
fn bad_input_exits_non_zero_naming_the_problem() {
    let dir = tempfile::tempdir().unwrap();
    let mut v = serde_json::to_value(Calibration::thesis_table6()).unwrap();
    v["accelerometer"].as_object_mut().unwrap().remove("bias_mg");
    let missing = dir.path().join("missing.json");
    write_json(&missing, &v);
    fails_with(
        &["export", s(&missing), "--format", "json"],
        &["missing.json", "`accelerometer`", "missing field `bias_mg`"],
    );
    let mut v = serde_json::to_value(Calibration::thesis_table6()).unwrap();
    v["gyroscope"]["bias_dps"] = serde_json::json!([1.0, 2.0]);
    let short = dir.path().join("short.json");
    write_json(&short, &v);
    fails_with(
        &["export", s(&short), "--format", "c-header"],
        &["short.json", "gyroscope.bias_dps", "length 2"],
    );
    let mut v = serde_json::to_value(Calibration::thesis_table6()).unwrap();
    v["gyroscope"]["misalignment_mrad"] = serde_json::json!([1, 2, 3]);
    write_json(&short, &v);
    fails_with(
        &["export", s(&short), "--format", "toml"],
        &["gyroscope.misalignment_mrad", "expected struct Misalignment"],
    );
    let good = dir.path().join("good.json");
    write_json(&good, &to_json(&Calibration::thesis_table6()));
    fails_with(
        &["export", s(&good), "--format", "xml"],
        &["invalid value 'xml'", "--format"],
    );
    fails_with(
        &["export", s(&good), "--format", "kalibr"],
        &["--format kalibr needs the IMU noise", "--imu-profile"],
    );
    fails_with(
        &["export", s(&good), "--format", "json", "--noise", s(&good)],
        &["for --format kalibr only"],
    );
    // An Allan document without a channel's kalibr numbers names the channel.
    let allan = dir.path().join("allan.json");
    write_json(
        &allan,
        &serde_json::json!({"rate_hz": 100.0, "channels": {"gx": {"parameters": null, "parameters_error": "too short"}}}),
    );
    fails_with(
        &["export", s(&good), "--format", "kalibr", "--noise", s(&allan)],
        &["allan.json", "channels.gx", "too short"],
    );
    fails_with(
        &["export", s(&good), "--format", "kalibr", "--noise", s(&good)],
        &["good.json: not an Allan analysis"],
    );
    let bad_profile = dir.path().join("p.toml");
    std::fs::write(&bad_profile, "[stochastic.gyro]\nnoise = 1\n").unwrap();
    fails_with(
        &[
            "export",
            s(&good),
            "--format",
            "kalibr",
            "--imu-profile",
            s(&bad_profile),
        ],
        &["p.toml", "noise"],
    );
    // apply: a malformed CSV row names its line and column; the input is never overwritten.
    let csv = dir.path().join("in.csv");
    std::fs::write(
        &csv,
        "t_s,step,gx_dps,gy_dps,gz_dps,ax_g,ay_g,az_g\n0,1,0,0,0,0,0,1\n0.001,1,0,x,0,0,0,1\n",
    )
    .unwrap();
    let out = dir.path().join("out.csv");
    fails_with(
        &["apply", s(&csv), "--calibration", s(&good), "-o", s(&out)],
        &["in.csv:3", "gy_dps", "'x'"],
    );
    fails_with(
        &["apply", s(&csv), "--calibration", s(&good), "-o", s(&csv)],
        &["is the input itself"],
    );
    fails_with(
        &["apply", s(&good), "--calibration", s(&good), "-o", s(&out)],
        &["good.json is neither a recording"],
    );
    fails_with(
        &["apply", s(&csv), "--calibration", s(&missing), "-o", s(&out)],
        &["missing field `bias_mg`"],
    );
}

#[test]
fn apply_to_a_csv_recovers_the_true_inputs_and_keeps_time_and_steps() {
    let dir = tempfile::tempdir().unwrap();
    let cal = full_calibration();
    let cal_path = dir.path().join("cal.json");
    write_json(&cal_path, &to_json(&cal));
    let m = cal.model();
    let input = samples(&m);
    let mut text = String::from("t_s,step,gx_dps,gy_dps,gz_dps,ax_g,ay_g,az_g\n");
    for (i, (a, g, _)) in input.iter().enumerate() {
        text += &format!(
            "{:.3},{},{},{},{},{},{},{}\n",
            i as f64 * 0.001,
            i % 3,
            g[0],
            g[1],
            g[2],
            a[0],
            a[1],
            a[2]
        );
    }
    let csv = dir.path().join("raw.csv");
    std::fs::write(&csv, &text).unwrap();
    let out = dir.path().join("compensated.csv");
    ok(&["apply", s(&csv), "--calibration", s(&cal_path), "-o", s(&out)]);
    let got = std::fs::read_to_string(&out).unwrap();
    let mut lines = got.lines();
    assert_eq!(lines.next(), Some("t_s,step,gx_dps,gy_dps,gz_dps,ax_g,ay_g,az_g"));
    let rows: Vec<&str> = lines.collect();
    assert_eq!(rows.len(), input.len());
    for (i, (row, (_, _, truth))) in rows.iter().zip(&input).enumerate() {
        let cols: Vec<&str> = row.split(',').collect();
        assert_eq!(cols[0], format!("{:.3}", i as f64 * 0.001));
        assert_eq!(cols[1], (i % 3).to_string());
        let v: Vec<f64> = cols[2..].iter().map(|c| c.parse().unwrap()).collect();
        if let Some((f, w)) = truth {
            assert!(
                close(&v[..3], w, 1e-9) && close(&v[3..], f, 1e-9),
                "row {i}: {v:?} vs {w:?} {f:?}"
            );
        }
    }
    // Without -o the copy goes beside the input, and is the same.
    ok(&["apply", s(&csv), "--calibration", s(&cal_path)]);
    assert_eq!(
        std::fs::read_to_string(dir.path().join("raw-compensated.csv")).unwrap(),
        got
    );
}

const NOISE_FREE: &str =
    "[stochastic.gyro]\nbias_instability_dps = [0, 0, 0]\nnoise_density_dps_per_rthz = [0, 0, 0]\n\
[stochastic.accel]\nbias_instability_mg = [0, 0, 0]\nnoise_density_g_per_rthz = [0, 0, 0]\n";

#[test]
fn a_noise_free_run_compensated_with_its_truth_fits_to_the_identity_and_reads_in_python() {
    let dir = tempfile::tempdir().unwrap();
    let profile = dir.path().join("noise-free.toml");
    std::fs::write(&profile, NOISE_FREE).unwrap();
    // At the pole every reference input is exact, so the fit itself adds nothing (see noise_free.rs).
    let config = dir.path().join("site.toml");
    std::fs::write(&config, "[site]\nlatitude_deg = 90\n").unwrap();
    // The fit weighs the step means under a noise model: noise-free data have none, so it is given thesis
    // Table 7's (an empty profile). Any weights fit data that the model explains exactly to the same values.
    let weights = dir.path().join("table7.toml");
    std::fs::write(&weights, "").unwrap();
    let rec = dir.path().join("raw.mcap");
    let doc = json_stdout(&ratectl(&[
        "--config",
        s(&config),
        "run",
        "thesis",
        "--sim",
        "--time-scale",
        "50",
        "--sim-profile",
        s(&profile),
        "--imu-profile",
        s(&weights),
        "--record",
        s(&rec),
        "--json",
    ]));
    let truth_path = dir.path().join("truth.json");
    write_json(&truth_path, &doc["truth"]);
    let comp = dir.path().join("compensated.mcap");
    ok(&["apply", s(&rec), "--calibration", s(&truth_path), "-o", s(&comp)]);

    // The compensated recording fits to the identity, to what the output words resolve.
    let fit = json_stdout(&ratectl(&[
        "--config",
        s(&config),
        "fit",
        s(&comp),
        "--imu-profile",
        s(&weights),
        "--json",
    ]));
    assert!(
        fit.get("truth").is_none(),
        "the raw truth must not be compared with compensated data"
    );
    let truth_flat = flatten(&doc["truth"]);
    let mut scale: BTreeMap<&str, f64> = BTreeMap::new();
    for (n, v) in &truth_flat {
        let e = scale.entry(group(n)).or_default();
        *e = e.max(v.abs());
    }
    let est = flatten(&fit["calibration"]);
    for (n, _) in &truth_flat {
        let v = est
            .iter()
            .find(|(m, _)| m == n)
            .map(|(_, v)| *v)
            .unwrap_or_else(|| panic!("the fit has no {n}"));
        // As for the raw fit at the pole (noise_free.rs): 1e-6 of the parameter group's size, or one output
        // word in the biases and g-sensitivity, since a step mean of identical words is exact to half an LSB.
        let tol = match group(n) {
            "gyroscope.bias_dps" | "gyroscope.g_sensitivity_dps_per_g" => ratectl_drivers::bridge::GYRO_LSB_DPS,
            "accelerometer.bias_mg" => ratectl_drivers::bridge::ACCEL_LSB_G * 1e3,
            g => 1e-6 * scale[g],
        };
        eprintln!("{n}: compensated fit {v:.3e}, tolerance {tol:.1e}");
        assert!(v.abs() <= tol, "{n}: {v} after compensation, tolerance {tol}");
    }
    let residual =
        |file: &Path, cal: &Path| json_stdout(&ratectl(&["verify", s(file), "--calibration", s(cal), "--json"]));
    // Verified with the identity, the compensated data have the residuals the truth leaves on the raw data.
    let identity = dir.path().join("identity.json");
    write_json(&identity, &to_json(&Calibration::default()));
    let after = residual(&comp, &identity);
    let raw = residual(&rec, &truth_path);
    for (sensor, key) in [("gyroscope", "rms_dph"), ("accelerometer", "rms_mg")] {
        let a: Vec<f64> = serde_json::from_value(after[sensor]["before"][key].clone()).unwrap();
        let r: Vec<f64> = serde_json::from_value(raw[sensor]["after"][key].clone()).unwrap();
        let before: Vec<f64> = serde_json::from_value(raw[sensor]["before"][key].clone()).unwrap();
        for i in 0..3 {
            assert!(
                (a[i] - r[i]).abs() <= 1e-6 * before[i],
                "{sensor} {key}[{i}]: {} vs {}",
                a[i],
                r[i]
            );
            assert!(
                a[i] < 1e-2 * before[i],
                "{sensor} {key}[{i}]: {} left of {}",
                a[i],
                before[i]
            );
        }
    }

    // The official Python reader opens the copy: every sample, in order, and the compensated values.
    let pyv = read_mcap_py(&comp);
    let raw_rec = ratectl_tests::read_recording(&rec).unwrap();
    assert_eq!(pyv["imu_count"].as_u64(), Some(raw_rec.imu.len() as u64));
    assert_eq!(pyv["gaps"], 0);
    let attachments: Vec<String> = serde_json::from_value(pyv["attachments"].clone()).unwrap();
    for a in [
        "applied_calibration.json",
        "raw_calibration.json",
        "raw_truth.json",
        "raw_verification.json",
    ] {
        assert!(attachments.iter().any(|x| x == a), "no {a} in {attachments:?}");
    }
    let truth: Calibration = serde_json::from_value(doc["truth"].clone()).unwrap();
    let m = truth.model();
    let first = &raw_rec.imu[0];
    let f = m.compensate_accel_g(&first.accel_g.into());
    let w = m.compensate_gyro_dps(&first.gyro_dps.into(), &f);
    let py_w: Vec<f64> = serde_json::from_value(pyv["first"]["angular_velocity"].clone()).unwrap();
    let py_a: Vec<f64> = serde_json::from_value(pyv["first"]["linear_acceleration"].clone()).unwrap();
    let py_w: Vec<f64> = py_w.iter().map(|v| v.to_degrees()).collect();
    let py_a: Vec<f64> = py_a.iter().map(|v| v / G0).collect();
    assert!(close(&py_w, &[w.x, w.y, w.z], 1e-12), "{py_w:?} vs {w:?}");
    assert!(close(&py_a, &[f.x, f.y, f.z], 1e-12), "{py_a:?} vs {f:?}");
    // kalibr's noise from the recording is its simulator profile's, when the run attached it.
    let from_rec = ratectl(&["export", s(&truth_path), "--format", "kalibr", "--recording", s(&rec)]);
    if raw_rec.attachments.contains_key("sim_profile.json") {
        assert!(
            from_rec.status.success(),
            "{}",
            String::from_utf8_lossy(&from_rec.stderr)
        );
        let a = read_yaml(&String::from_utf8(from_rec.stdout).unwrap());
        let b = read_yaml(&ok(&[
            "export",
            s(&truth_path),
            "--format",
            "kalibr",
            "--imu-profile",
            s(&profile),
        ]));
        for key in [
            "accelerometer_noise_density",
            "accelerometer_random_walk",
            "gyroscope_noise_density",
        ] {
            assert_eq!(a[key], b[key], "{key}");
        }
        assert_eq!(a["gyroscope_random_walk"], b["gyroscope_random_walk"]);
        assert_eq!(a["update_rate"].as_f64(), Some(raw_rec.sample_rate_hz));
    } else {
        let stderr = String::from_utf8_lossy(&from_rec.stderr);
        assert!(!from_rec.status.success() && stderr.contains("has neither a sim_profile.json nor a noise.json"));
    }
}

#[test]
fn kalibr_from_a_real_allan_analysis_agrees_with_allan_kalibr() {
    // White noise plus a random walk on every channel, from a fixed-seed generator; the shape of the
    // `allan --json` document is what is under test here, the numbers are allan's own.
    let dir = tempfile::tempdir().unwrap();
    let mut state: u64 = 0x2545_f491_4f6c_dd1d;
    let mut uniform = move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        (state >> 11) as f64 / (1u64 << 53) as f64
    };
    let mut gauss = move || {
        let (u, v) = (uniform().max(1e-300), uniform());
        (-2.0 * u.ln()).sqrt() * (2.0 * PI * v).cos()
    };
    let mut walk = [0.0f64; 6];
    let mut text = String::from("t_s,step,gx_dps,gy_dps,gz_dps,ax_g,ay_g,az_g\n");
    for k in 0..100_000 {
        let mut row = format!("{:.2},0", k as f64 / 100.0);
        for (c, w) in walk.iter_mut().enumerate() {
            *w += 1e-4 * (1.0 + c as f64 / 6.0) * gauss();
            row += &format!(",{:.9}", *w + 0.01 * gauss());
        }
        text += &row;
        text.push('\n');
    }
    let csv = dir.path().join("still.csv");
    std::fs::write(&csv, text).unwrap();
    let theirs = dir.path().join("allan-imu.yaml");
    let json = dir.path().join("allan.json");
    let out = ok(&[
        "allan",
        "--csv",
        s(&csv),
        "--rate-hz",
        "100",
        "--json",
        "--kalibr",
        s(&theirs),
    ]);
    std::fs::write(&json, out).unwrap();
    let cal = dir.path().join("cal.json");
    write_json(&cal, &to_json(&Calibration::thesis_table6()));
    let ours = read_yaml(&ok(&["export", s(&cal), "--format", "kalibr", "--noise", s(&json)]));
    let theirs = read_yaml(&std::fs::read_to_string(&theirs).unwrap());
    for key in [
        "accelerometer_noise_density",
        "accelerometer_random_walk",
        "gyroscope_noise_density",
        "gyroscope_random_walk",
        "update_rate",
    ] {
        let (a, b) = (ours[key].as_f64().unwrap(), theirs[key].as_f64().unwrap());
        // One writer, which prints the digits that round-trip: the same numbers, but for the last bit that
        // serde_json's float parsing of the `allan --json` document may change.
        assert!(a > 0.0 && (a - b).abs() <= 1e-15 * b, "{key}: export {a}, allan {b}");
    }
}
