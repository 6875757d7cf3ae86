//! kalibr's `imu.yaml`: the one writer of it, for `ratectl allan --kalibr` (the noise model alone) and
//! `ratectl export --format kalibr` (the noise model and the deterministic calibration in kalibr's
//! scale-misalignment shape). Every number goes through [`yaml_f64`], which YAML 1.1 readers (PyYAML, which
//! kalibr uses) take for a float.

use nalgebra::{Matrix3, Vector3};
use ratectl_procedures::model::{Calibration, ErrorModel};
use ratectl_procedures::G0_MPS2;
use std::fmt::Write as _;

/// kalibr's four noise numbers, SI, and the rate they are discretised at.
#[derive(Debug, Clone, PartialEq)]
pub struct KalibrNoise {
    /// m/s²/√Hz.
    pub accelerometer_noise_density: f64,
    /// m/s³/√Hz.
    pub accelerometer_random_walk: f64,
    /// rad/s/√Hz.
    pub gyroscope_noise_density: f64,
    /// rad/s²/√Hz.
    pub gyroscope_random_walk: f64,
    pub update_rate_hz: f64,
    /// Where the numbers came from, for the file's comment.
    pub source: String,
}

/// The kalibr numbers a simulator profile implies, the largest over the three axes (kalibr has one value
/// per sensor type). White noise: the density itself. Bias random walk: the density of the white noise that
/// drives the first-order Gauss-Markov bias, σ·√(2/τ) (over times short against τ the bias is that random
/// walk; kalibr's bias model has no correlation time).
pub fn noise_from_profile(p: &ratectl_procedures::model::profile::ImuProfile, source: &str) -> KalibrNoise {
    let g = &p.stochastic.gyro;
    let a = &p.stochastic.accel;
    let max3 = |f: &dyn Fn(usize) -> f64| (0..3).map(f).fold(0.0, f64::max);
    let deg = std::f64::consts::PI / 180.0;
    KalibrNoise {
        accelerometer_noise_density: max3(&|i| a.noise_density_g_per_rthz[i]) * G0_MPS2,
        accelerometer_random_walk: max3(&|i| drive(a.bias_instability_mg[i] * 1e-3, a.time_constant_s[i])) * G0_MPS2,
        gyroscope_noise_density: max3(&|i| g.noise_density_dps_per_rthz[i]) * deg,
        gyroscope_random_walk: max3(&|i| drive(g.bias_instability_dps[i], g.time_constant_s[i])) * deg,
        update_rate_hz: p.sample_rate_hz,
        source: format!("{source}: white noise density; random walk σ·√(2/τ) of the Gauss-Markov bias"),
    }
}

/// The kalibr numbers of the noise a fit estimated from its own run (`sigma_source.run_noise` of `fit
/// --json`, of `run --json` under `fit`, or of a recording's `fit.json`), the same way as from a profile.
/// `None` when `v` holds no such estimate; the file's comment says it is one run's estimate.
pub fn noise_from_run(v: &serde_json::Value, source: &str) -> Option<KalibrNoise> {
    let ss = v.get("fit").unwrap_or(v).get("sigma_source")?;
    let rate_hz = ss.get("sample_rate_hz")?.as_f64()?;
    if ss.get("kind")?.as_str()? != "run" {
        return None;
    }
    let chans = ss.get("run_noise")?.as_array()?;
    let get = |name: &str, key: &str| -> Option<f64> {
        let c = chans.iter().find(|c| c["channel"] == name)?;
        c["noise"][key].as_f64()
    };
    let sensor = |names: [&str; 3]| -> Option<(f64, f64)> {
        let mut white: f64 = 0.0;
        let mut walk: f64 = 0.0;
        for n in names {
            white = white.max(get(n, "white_density")?);
            walk = walk.max(drive(get(n, "gm_sigma")?, get(n, "gm_tau_s")?));
        }
        Some((white, walk))
    };
    let (gw, gr) = sensor(["gx", "gy", "gz"])?;
    let (aw, ar) = sensor(["ax", "ay", "az"])?;
    let deg = std::f64::consts::PI / 180.0;
    Some(KalibrNoise {
        accelerometer_noise_density: aw * G0_MPS2,
        accelerometer_random_walk: ar * G0_MPS2,
        gyroscope_noise_density: gw * deg,
        gyroscope_random_walk: gr * deg,
        update_rate_hz: rate_hz,
        source: format!(
            "{source}: the noise the fit estimated from this run itself (white inside the dwells, Gauss-Markov \
             between the steps), not a noise analysis: white noise density; random walk σ·√(2/τ)"
        ),
    })
}

/// The density of the white noise that drives a Gauss-Markov bias of σ and τ: σ·√(2/τ); 0 without one.
fn drive(sigma: f64, tau_s: f64) -> f64 {
    if sigma > 0.0 && tau_s > 0.0 {
        sigma * (2.0 / tau_s).sqrt()
    } else {
        0.0
    }
}

/// A float as YAML 1.1 (PyYAML, which kalibr uses) reads it: a dot and a signed exponent, shortest digits
/// that round-trip.
pub fn yaml_f64(v: f64) -> String {
    // YAML 1.1 spells the non-finite floats its own way.
    if v.is_nan() {
        return ".nan".into();
    }
    if v.is_infinite() {
        return if v > 0.0 { ".inf".into() } else { "-.inf".into() };
    }
    let s = format!("{v:e}");
    let (mantissa, exp) = s.split_once('e').unwrap_or((&s, "0"));
    let mantissa = if mantissa.contains('.') {
        mantissa.to_string()
    } else {
        format!("{mantissa}.0")
    };
    let exp = if exp.starts_with('-') {
        exp.to_string()
    } else {
        format!("+{exp}")
    };
    format!("{mantissa}e{exp}")
}

fn yaml_matrix(m: &Matrix3<f64>) -> String {
    let rows: Vec<String> = (0..3)
        .map(|r| {
            format!(
                "[{}]",
                (0..3).map(|c| yaml_f64(m[(r, c)])).collect::<Vec<_>>().join(", ")
            )
        })
        .collect();
    format!("[{}]", rows.join(", "))
}

fn yaml_vector(v: &Vector3<f64>) -> String {
    format!("[{}, {}, {}]", yaml_f64(v.x), yaml_f64(v.y), yaml_f64(v.z))
}

/// K = L·Q with L lower triangular (positive diagonal) and Q a rotation: kalibr's intrinsics are lower
/// triangular, the rest of K is a rotation of the frame. From the QR decomposition of Kᵀ = Qᵀ·Lᵀ.
pub fn lq(k: &Matrix3<f64>) -> (Matrix3<f64>, Matrix3<f64>) {
    let qr = k.transpose().qr();
    let (q, r) = (qr.q(), qr.r());
    let d = Matrix3::from_diagonal(&r.diagonal().map(|x| if x < 0.0 { -1.0 } else { 1.0 }));
    // (Q·D)(D·R) = Q·R, with D·R's diagonal positive.
    ((d * r).transpose(), (q * d).transpose())
}

/// kalibr's scale-misalignment model of the same calibration (kalibr's frame i, rad/s and m/s²):
///
/// ```text
/// a~ = M_a · f_i + b_a                              f_i = C_i_r · f_r (r: ratectl's IMU frame)
/// w~ = M_g · C_gyro_i · w_i + A · C_gyro_i · f_i + b_g
/// ```
///
/// With K_a = M_a·C_i_r and K_g·C_i_rᵀ = M_g·C_gyro_i (both LQ), ratectl's model is reproduced exactly:
/// A·C_gyro_i·C_i_r = diag(G), in (rad/s)/(m/s²).
pub struct KalibrIntrinsics {
    pub accel_m: Matrix3<f64>,
    pub c_i_r: Matrix3<f64>,
    pub gyro_m: Matrix3<f64>,
    pub c_gyro_i: Matrix3<f64>,
    pub gyro_a: Matrix3<f64>,
}

pub fn kalibr_intrinsics(m: &ErrorModel) -> KalibrIntrinsics {
    let (accel_m, c_i_r) = lq(&m.accel_k);
    let (gyro_m, c_gyro_i) = lq(&(m.gyro_k * c_i_r.transpose()));
    let g_si = Matrix3::from_diagonal(&m.gyro_g_sens_dps_per_g) * (std::f64::consts::PI / 180.0 / G0_MPS2);
    let gyro_a = g_si * c_i_r.transpose() * c_gyro_i.transpose();
    KalibrIntrinsics {
        accel_m,
        c_i_r,
        gyro_m,
        c_gyro_i,
        gyro_a,
    }
}

/// The noise model alone, as `ratectl allan --kalibr` writes it: `command` is the ratectl command that
/// writes it and `source` its input, for the file's comment.
pub fn noise_yaml(n: &KalibrNoise, rostopic: &str, command: &str, source: &str) -> String {
    let mut s = String::new();
    noise_block(&mut s, n, rostopic, command, source);
    s
}

/// The header comment and the noise keys that every imu.yaml of ratectl starts with.
fn noise_block(s: &mut String, n: &KalibrNoise, rostopic: &str, command: &str, source: &str) {
    let _ = write!(
        s,
        "# kalibr IMU configuration (imu.yaml), written by ratectl {command} from {source}.\n\
         # Noise from {}.\n\
         # The largest value over the three axes (kalibr has one per sensor type); continuous-time densities,\n\
         # which kalibr discretises with update_rate.\n\
         rostopic: {rostopic}\n\
         update_rate: {}  # Hz\n\
         accelerometer_noise_density: {}  # m/s^2/sqrt(Hz)\n\
         accelerometer_random_walk: {}  # m/s^3/sqrt(Hz)\n\
         gyroscope_noise_density: {}  # rad/s/sqrt(Hz)\n\
         gyroscope_random_walk: {}  # rad/s^2/sqrt(Hz)\n",
        n.source,
        yaml_f64(n.update_rate_hz),
        yaml_f64(n.accelerometer_noise_density),
        yaml_f64(n.accelerometer_random_walk),
        yaml_f64(n.gyroscope_noise_density),
        yaml_f64(n.gyroscope_random_walk),
    );
}

/// The noise model and the deterministic calibration, as `ratectl export --format kalibr` writes them;
/// `source` names the calibration's file.
pub fn calibration_yaml(cal: &Calibration, n: &KalibrNoise, rostopic: &str, source: &str) -> String {
    let m = cal.model();
    let k = kalibr_intrinsics(&m);
    let deg = std::f64::consts::PI / 180.0;
    let mut s = String::new();
    noise_block(&mut s, n, rostopic, "export", source);
    let _ = write!(
        s,
        "\n# The deterministic calibration in kalibr's scale-misalignment IMU model, in the shape of kalibr's result\n\
         # file (kalibr_calibrate_imu_camera takes no intrinsics as input; these are for tools that read its results):\n\
         #   a~ = M_a f_i + b_a,   w~ = M_g C_gyro_i w_i + A C_gyro_i f_i + b_g   (rad/s, m/s^2; frame i)\n\
         # M lower triangular. Frame i is ratectl's IMU frame turned by ratectl.C_i_imu (f_i = C_i_imu f_imu):\n\
         # kalibr's accelerometer M has no upper triangle, so that part of ratectl's K_a is a rotation here.\n\
         model: scale-misalignment\n\
         accelerometers:\n  M: {}\n\
         gyroscopes:\n  M: {}\n  A: {}  # (rad/s)/(m/s^2)\n  C_gyro_i: {}\n",
        yaml_matrix(&k.accel_m),
        yaml_matrix(&k.gyro_m),
        yaml_matrix(&k.gyro_a),
        yaml_matrix(&k.c_gyro_i),
    );
    let _ = write!(
        s,
        "\n# What kalibr's model has no place for: its biases are estimated states, not intrinsics, and it has no\n\
         # scale-factor asymmetry or nonlinearity. ratectl's own parameters (calibration JSON units) are kept here.\n\
         ratectl:\n  C_i_imu: {}\n  accelerometer_bias_mps2: {}\n  gyroscope_bias_radps: {}\n  \
         accelerometer_k: {}  # I + diag(S_a) + M_a\n  gyroscope_k: {}  # I + diag(S_g) + M_g\n  \
         gyroscope_g_sensitivity_dps_per_g: {}\n",
        yaml_matrix(&k.c_i_r),
        yaml_vector(&(m.accel_bias_g * G0_MPS2)),
        yaml_vector(&(m.gyro_bias_dps * deg)),
        yaml_matrix(&m.accel_k),
        yaml_matrix(&m.gyro_k),
        yaml_vector(&m.gyro_g_sens_dps_per_g),
    );
    let optional = [
        (
            "gyroscope_scale_factor_asymmetry_ppm",
            cal.gyroscope.scale_factor_asymmetry_ppm,
        ),
        (
            "gyroscope_nonlinearity_ppm_per_dps",
            cal.gyroscope.nonlinearity_ppm_per_dps,
        ),
        // kalibr's r_b is the offset of a second IMU from the reference one, not of the accelerometers.
        ("accelerometer_lever_arm_mm", cal.accelerometer.lever_arm_mm),
    ];
    for (name, v) in optional {
        if let Some(v) = v {
            let _ = writeln!(s, "  {name}: {}", yaml_vector(&Vector3::from(v)));
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    fn noise() -> KalibrNoise {
        KalibrNoise {
            accelerometer_noise_density: 2.0,
            accelerometer_random_walk: 2.6477955e-4,
            gyroscope_noise_density: 1.0,
            gyroscope_random_walk: 0.0,
            update_rate_hz: 1000.0,
            source: "a test".into(),
        }
    }

    /// Every scalar of `yaml` as PyYAML (a YAML 1.1 reader, as kalibr's own) loads it: (key path, Python
    /// type name, value as text).
    fn pyyaml_scalars(yaml: &str) -> Vec<(String, String, String)> {
        let script = r#"
import sys, yaml
def walk(path, v):
    if isinstance(v, dict):
        for k, x in v.items():
            walk(path + [str(k)], x)
    elif isinstance(v, list):
        for i, x in enumerate(v):
            walk(path + [str(i)], x)
    else:
        print(".".join(path), type(v).__name__, repr(v), sep="\t")
walk([], yaml.safe_load(sys.stdin))
"#;
        let mut child = std::process::Command::new("python3")
            .args(["-c", script])
            .stdin(std::process::Stdio::piped())
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .expect("python3 on PATH");
        std::io::Write::write_all(&mut child.stdin.take().unwrap(), yaml.as_bytes()).unwrap();
        let out = child.wait_with_output().unwrap();
        assert!(
            out.status.success(),
            "PyYAML cannot load the file (needs `pip install PyYAML`, as tests/run.sh does):\n{}",
            String::from_utf8_lossy(&out.stderr)
        );
        String::from_utf8(out.stdout)
            .unwrap()
            .lines()
            .map(|l| {
                let mut f = l.splitn(3, '\t').map(str::to_string);
                (f.next().unwrap(), f.next().unwrap(), f.next().unwrap())
            })
            .collect()
    }

    /// kalibr reads imu.yaml with PyYAML, which takes `2.000000e0` (no dot or no signed exponent) for a
    /// string: every number of both files must load as a float, and as the value written.
    #[test]
    fn pyyaml_loads_every_number_of_both_imu_yamls_as_a_float() {
        let mut cal = Calibration::thesis_table6();
        cal.gyroscope.scale_factor_asymmetry_ppm = Some([100.0, -50.0, 0.0]);
        cal.accelerometer.lever_arm_mm = Some([30.0, -20.0, 10.0]);
        let n = noise();
        let strings = ["rostopic", "model"];
        for yaml in [
            noise_yaml(&n, "/imu", "allan", "a test"),
            calibration_yaml(&cal, &n, "/imu", "cal.json"),
        ] {
            let scalars = pyyaml_scalars(&yaml);
            assert!(scalars.len() >= 6, "{yaml}");
            for (path, ty, value) in &scalars {
                if strings.contains(&path.as_str()) {
                    assert_eq!(ty, "str", "{path}");
                } else {
                    assert_eq!(ty, "float", "{path} = {value} loads as {ty}:\n{yaml}");
                }
            }
            let get = |k: &str| scalars.iter().find(|s| s.0 == k).map(|s| s.2.parse::<f64>().unwrap());
            assert_eq!(get("update_rate"), Some(1000.0));
            assert_eq!(get("accelerometer_noise_density"), Some(2.0));
            assert_eq!(get("accelerometer_random_walk"), Some(2.6477955e-4));
            assert_eq!(get("gyroscope_random_walk"), Some(0.0));
        }
    }

    #[test]
    fn yaml_floats_have_a_dot_and_a_signed_exponent_and_round_trip() {
        assert_eq!(
            [f64::NAN, f64::INFINITY, f64::NEG_INFINITY].map(yaml_f64),
            [".nan", ".inf", "-.inf"]
        );
        for v in [1.0, -2.5e-3, 1.0039, 0.0, 123456.789, 7.5879e-3] {
            let s = yaml_f64(v);
            let (m, e) = s.split_once('e').unwrap();
            assert!(m.contains('.') && (e.starts_with('+') || e.starts_with('-')), "{s}");
            assert_eq!(s.parse::<f64>().unwrap(), v);
        }
    }

    #[test]
    fn lq_gives_a_lower_triangle_times_a_rotation() {
        let k = Calibration::thesis_table6().model().gyro_k;
        let (l, q) = lq(&k);
        assert!(l[(0, 1)] == 0.0 && l[(0, 2)] == 0.0 && l[(1, 2)].abs() < 1e-15);
        assert!((0..3).all(|i| l[(i, i)] > 0.0));
        assert!((q * q.transpose() - Matrix3::identity()).norm() < 1e-14 && (q.determinant() - 1.0).abs() < 1e-14);
        assert!((l * q - k).norm() < 1e-14);
    }
}
