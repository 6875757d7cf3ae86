//! How a static segment's sensor errors grow into attitude, velocity and position through strapdown integration
//! (section 3.2 of the `static-mems-stochastic-analysis` seed), in small-error form.
//!
//! The IMU stands still on the table. The navigation frame is the IMU frame at the start of the segment, the true
//! inputs are the reference specific force f_ref and angular rate ω_ref in the IMU frame (from the procedure
//! step). The true attitude change, velocity and position stay zero, so whatever the integration produces is
//! sensor error.
//!
//! Sign convention: δθ(t) = ∫(ω − ω_ref) dt is the rotation the integrated attitude has made and the body has
//! not: the computed body-to-navigation matrix is (I + [δθ×]) to first order. The computed specific force in the
//! navigation frame is then (I + [δθ×])·f, and subtracting the true f_ref leaves
//! δf = (f − f_ref)·g0 + δθ × (f_ref·g0).
//! For a gyro x error on a level IMU (f_ref = +z) this is δf_y = −g0·δθ_x: a positive roll error tips the
//! computed +z towards −y. (Writing δf with − δθ × f instead is the same physics with φ = −δθ, the misalignment
//! of the computed navigation frame.) The Earth rate the gyros see is part of ω_ref and cancels; its coupling
//! into the errors (Ω × δθ, Coriolis on δv) and the Schuler feedback are left out, which holds while Ω·t ≪ 1
//! and t is well under the 84-minute Schuler period: minutes, not hours.
//!
//! Every integral is a trapezoid over the samples; time 0 is the first sample.

use crate::{Error, Result, G0_MPS2};
use serde::Serialize;

/// At most this many points in [`ErrorGrowth`]'s time series.
pub const MAX_SERIES_POINTS: usize = 1000;

/// The errors of one static segment.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ErrorGrowth {
    pub rate_hz: f64,
    pub samples: usize,
    /// (samples − 1)/rate: the time of the last sample.
    pub duration_s: f64,
    pub final_attitude_deg: [f64; 3],
    pub final_velocity_mps: [f64; 3],
    pub final_position_m: [f64; 3],
    /// Evenly spaced samples, first and last included, at most [`MAX_SERIES_POINTS`].
    pub time_s: Vec<f64>,
    pub attitude_deg: Vec<[f64; 3]>,
    pub velocity_mps: Vec<[f64; 3]>,
    pub position_m: Vec<[f64; 3]>,
}

fn check_inputs(gyro_dps: &[[f64; 3]], accel_g: &[[f64; 3]], rate_hz: f64) -> Result<()> {
    if !(rate_hz.is_finite() && rate_hz > 0.0) {
        return Err(Error::Analysis(format!(
            "strapdown: the rate must be positive, not {rate_hz} Hz"
        )));
    }
    if gyro_dps.len() != accel_g.len() {
        return Err(Error::Analysis(format!(
            "strapdown: {} gyro samples but {} accelerometer samples",
            gyro_dps.len(),
            accel_g.len()
        )));
    }
    for (name, data) in [("gyro", gyro_dps), ("accel", accel_g)] {
        for axis in 0..3 {
            let column: Vec<f64> = data.iter().map(|s| s[axis]).collect();
            super::check_finite(&format!("strapdown: {name} {}", ["x", "y", "z"][axis]), &column)?;
        }
    }
    Ok(())
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

/// Integrates one static segment: gyro in deg/s, accelerometer in g, the references in the same units, all in
/// the IMU frame. Needs 2 samples.
pub fn static_error_growth(
    gyro_dps: &[[f64; 3]],
    accel_g: &[[f64; 3]],
    f_ref_g: [f64; 3],
    w_ref_dps: [f64; 3],
    rate_hz: f64,
) -> Result<ErrorGrowth> {
    check_inputs(gyro_dps, accel_g, rate_hz)?;
    for (name, v) in [("f_ref_g", f_ref_g), ("w_ref_dps", w_ref_dps)] {
        if v.iter().any(|c| !c.is_finite()) {
            return Err(Error::Analysis(format!("strapdown: {name} {v:?} is not finite")));
        }
    }
    let n = gyro_dps.len();
    if n < 2 {
        return Err(Error::Analysis(format!(
            "strapdown: {n} sample(s) are too few: need at least 2"
        )));
    }
    let dt = 1.0 / rate_hz;
    let f_ref = f_ref_g.map(|c| c * G0_MPS2);
    let rate_error = |i: usize| -> [f64; 3] { std::array::from_fn(|a| (gyro_dps[i][a] - w_ref_dps[a]).to_radians()) };
    let force_error = |i: usize, theta: [f64; 3]| -> [f64; 3] {
        let coupling = cross(theta, f_ref);
        std::array::from_fn(|a| (accel_g[i][a] - f_ref_g[a]) * G0_MPS2 + coupling[a])
    };
    let points = n.min(MAX_SERIES_POINTS);
    let mut next_point = 0;
    let point_index = |j: usize| j * (n - 1) / (points - 1).max(1);

    let mut out = ErrorGrowth {
        rate_hz,
        samples: n,
        duration_s: (n - 1) as f64 * dt,
        final_attitude_deg: [0.0; 3],
        final_velocity_mps: [0.0; 3],
        final_position_m: [0.0; 3],
        time_s: Vec::with_capacity(points),
        attitude_deg: Vec::with_capacity(points),
        velocity_mps: Vec::with_capacity(points),
        position_m: Vec::with_capacity(points),
    };
    let (mut theta, mut v, mut p) = ([0.0; 3], [0.0; 3], [0.0; 3]);
    let mut w_prev = rate_error(0);
    let mut f_prev = force_error(0, theta);
    for i in 0..n {
        if i > 0 {
            let w = rate_error(i);
            let theta_new: [f64; 3] = std::array::from_fn(|a| theta[a] + 0.5 * (w_prev[a] + w[a]) * dt);
            let f = force_error(i, theta_new);
            let v_new: [f64; 3] = std::array::from_fn(|a| v[a] + 0.5 * (f_prev[a] + f[a]) * dt);
            p = std::array::from_fn(|a| p[a] + 0.5 * (v[a] + v_new[a]) * dt);
            (theta, v, w_prev, f_prev) = (theta_new, v_new, w, f);
        }
        if next_point < points && i == point_index(next_point) {
            out.time_s.push(i as f64 * dt);
            out.attitude_deg.push(theta.map(f64::to_degrees));
            out.velocity_mps.push(v);
            out.position_m.push(p);
            next_point += 1;
        }
    }
    out.final_attitude_deg = theta.map(f64::to_degrees);
    out.final_velocity_mps = v;
    out.final_position_m = p;
    Ok(out)
}

/// The spread of the final errors across segments, against the random-walk growth white sensor noise predicts.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SegmentsGrowth {
    pub segments: usize,
    pub samples_per_segment: usize,
    /// The duration t of each segment, (samples − 1)/rate.
    pub duration_s: f64,
    /// Across-segment standard deviations (n − 1) of the final errors, per axis.
    pub attitude_std_deg: [f64; 3],
    pub velocity_std_mps: [f64; 3],
    pub position_std_m: [f64; 3],
    /// White-noise densities N = σ/√fs of the data, σ from within-segment variances (means removed per
    /// segment, so biases and slow drifts between segments do not count).
    pub gyro_density_dps_rthz: [f64; 3],
    pub accel_density_mps2_rthz: [f64; 3],
    /// What white noise of those densities gives: attitude N_g·√t; velocity and position from accelerometer
    /// noise, N_a·√t and N_a·t^{3/2}/√3, plus gravity coupling of the attitude random walk, |M N_g|·t^{3/2}/√3 and
    /// |M N_g|·t^{5/2}/√20 with M = [f_ref·g0 ×] (see [`expected_growth`]).
    pub expected_attitude_std_deg: [f64; 3],
    pub expected_velocity_std_mps: [f64; 3],
    pub expected_position_std_m: [f64; 3],
}

/// The standard deviations of attitude (rad), velocity and position errors at time t from white gyro noise of
/// density `gyro_rad_s_rthz` and white accelerometer noise of density `accel_mps2_rthz` per axis.
///
/// A white rate of density N integrates to a Wiener process W with Var W(t) = N²t; its integral has variance
/// N²t³/3 and its double integral N²t⁵/20. Velocity error is ∫(δa + δθ × F) with F = f_ref·g0, i.e. the
/// accelerometer Wiener process plus M·∫δθ, M_ij = Σ_k ε_ijk F_k; position adds one more integration.
/// The gyro and accelerometer noises are independent, so the variances add.
pub fn expected_growth(
    gyro_rad_s_rthz: [f64; 3],
    accel_mps2_rthz: [f64; 3],
    f_ref_mps2: [f64; 3],
    t_s: f64,
) -> ([f64; 3], [f64; 3], [f64; 3]) {
    let attitude = gyro_rad_s_rthz.map(|n| n * t_s.sqrt());
    let mut velocity = [0.0; 3];
    let mut position = [0.0; 3];
    for i in 0..3 {
        // Column j of M is the coupling of δθ_j into axis i: e_j × F.
        let coupling: f64 = (0..3)
            .map(|j| {
                let mut e = [0.0; 3];
                e[j] = 1.0;
                (cross(e, f_ref_mps2)[i] * gyro_rad_s_rthz[j]).powi(2)
            })
            .sum();
        let na2 = accel_mps2_rthz[i].powi(2);
        velocity[i] = (na2 * t_s + coupling * t_s.powi(3) / 3.0).sqrt();
        position[i] = (na2 * t_s.powi(3) / 3.0 + coupling * t_s.powi(5) / 20.0).sqrt();
    }
    (attitude, velocity, position)
}

fn std_dev(values: impl Iterator<Item = f64> + Clone) -> f64 {
    let n = values.clone().count() as f64;
    let m = values.clone().sum::<f64>() / n;
    (values.map(|v| (v - m) * (v - m)).sum::<f64>() / (n - 1.0)).sqrt()
}

/// Runs [`static_error_growth`] over `segments` equal, non-overlapping pieces (the tail that does not fill one is
/// left out) and compares the spread of the final errors with [`expected_growth`].
pub fn over_segments(
    gyro_dps: &[[f64; 3]],
    accel_g: &[[f64; 3]],
    f_ref_g: [f64; 3],
    w_ref_dps: [f64; 3],
    rate_hz: f64,
    segments: usize,
) -> Result<SegmentsGrowth> {
    check_inputs(gyro_dps, accel_g, rate_hz)?;
    if segments < 2 {
        return Err(Error::Analysis(format!(
            "strapdown: {segments} segment(s): need at least 2 for a spread"
        )));
    }
    let len = gyro_dps.len() / segments;
    if len < 3 {
        return Err(Error::Analysis(format!(
            "strapdown: {} samples are too few for {segments} segments: need at least 3 per segment",
            gyro_dps.len()
        )));
    }
    let runs = gyro_dps
        .chunks_exact(len)
        .zip(accel_g.chunks_exact(len))
        .take(segments)
        .map(|(g, a)| static_error_growth(g, a, f_ref_g, w_ref_dps, rate_hz))
        .collect::<Result<Vec<_>>>()?;
    let spread = |pick: &dyn Fn(&ErrorGrowth) -> [f64; 3]| -> [f64; 3] {
        std::array::from_fn(|a| std_dev(runs.iter().map(|r| pick(r)[a])))
    };
    // Pooled within-segment variance, each segment about its own mean.
    let density = |data: &[[f64; 3]], scale: f64| -> [f64; 3] {
        std::array::from_fn(|a| {
            let (mut ss, mut dof) = (0.0, 0.0);
            for chunk in data.chunks_exact(len).take(segments) {
                let m = chunk.iter().map(|s| s[a]).sum::<f64>() / len as f64;
                ss += chunk.iter().map(|s| (s[a] - m).powi(2)).sum::<f64>();
                dof += (len - 1) as f64;
            }
            (ss / dof).sqrt() * scale / rate_hz.sqrt()
        })
    };
    let gyro_density_dps_rthz = density(gyro_dps, 1.0);
    let accel_density_mps2_rthz = density(accel_g, G0_MPS2);
    let duration_s = runs[0].duration_s;
    let (att, vel, pos) = expected_growth(
        gyro_density_dps_rthz.map(f64::to_radians),
        accel_density_mps2_rthz,
        f_ref_g.map(|c| c * G0_MPS2),
        duration_s,
    );
    Ok(SegmentsGrowth {
        segments,
        samples_per_segment: len,
        duration_s,
        attitude_std_deg: spread(&|r| r.final_attitude_deg),
        velocity_std_mps: spread(&|r| r.final_velocity_mps),
        position_std_m: spread(&|r| r.final_position_m),
        gyro_density_dps_rthz,
        accel_density_mps2_rthz,
        expected_attitude_std_deg: att.map(f64::to_degrees),
        expected_velocity_std_mps: vel,
        expected_position_std_m: pos,
    })
}

#[cfg(test)]
// The axis loops index several per-axis arrays at once.
#[allow(clippy::needless_range_loop)]
mod tests {
    use super::*;
    use nalgebra::{Rotation3, Unit, Vector3};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use rand_distr::StandardNormal;

    fn white(seed: u64, n: usize, sigma: [f64; 3], mean: [f64; 3]) -> Vec<[f64; 3]> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        (0..n)
            .map(|_| std::array::from_fn(|a| mean[a] + sigma[a] * rng.sample::<f64, _>(StandardNormal)))
            .collect()
    }

    #[test]
    fn an_accelerometer_bias_grows_as_t_and_t_squared() {
        // Trapezoid integration is exact for these polynomials.
        let (fs, n) = (100.0, 5001);
        let f_ref = [0.0, 0.0, 1.0];
        let bias_g = [1e-3, -2e-3, 5e-4];
        let accel = vec![std::array::from_fn(|a| f_ref[a] + bias_g[a]); n];
        let gyro = vec![[0.0, 0.0, 0.01]; n];
        let r = static_error_growth(&gyro, &accel, f_ref, [0.0, 0.0, 0.01], fs).unwrap();
        let t = 50.0;
        assert_eq!(r.duration_s, t);
        for a in 0..3 {
            let b = bias_g[a] * G0_MPS2;
            assert!((r.final_velocity_mps[a] - b * t).abs() < 1e-12 * (b * t).abs().max(1.0));
            assert!((r.final_position_m[a] - b * t * t / 2.0).abs() < 1e-9 * (b * t * t).abs());
            assert_eq!(r.final_attitude_deg[a], 0.0);
        }
        assert_eq!(r.time_s.len(), MAX_SERIES_POINTS);
        assert_eq!((r.time_s[0], *r.time_s.last().unwrap()), (0.0, t));
        assert_eq!(*r.velocity_mps.last().unwrap(), r.final_velocity_mps);
        assert_eq!(r.position_m.len(), MAX_SERIES_POINTS);
    }

    #[test]
    fn a_tilt_error_couples_gravity_as_the_rotated_reference_force() {
        // A constant gyro error ε about an axis makes the integrated attitude turn by εt. The independent
        // reference: rotate F = f_ref·g0 by the finite rotation R(εt) (nalgebra) and integrate R F − F twice by
        // fine rectangles. First order in εt ≤ 1e-3 rad, so the two agree to ~1e-3 relative.
        let (fs, n) = (200.0, 4001);
        let t = (n - 1) as f64 / fs;
        for (axis, f_ref) in [
            ([1.0, 0.0, 0.0], [0.0, 0.0, 1.0]),
            ([0.0, 1.0, 0.0], [0.0, 0.0, 1.0]),
            ([0.0, 0.0, 1.0], [1.0, 0.0, 0.0]),
            ([0.6, -0.8, 0.0], [0.0, 0.6, 0.8]),
        ] {
            let eps_dps = 1e-3f64.to_degrees() / t;
            let w_ref = [0.002, -0.001, 0.003];
            let gyro = vec![std::array::from_fn(|a| w_ref[a] + eps_dps * axis[a]); n];
            let accel = vec![f_ref; n];
            let r = static_error_growth(&gyro, &accel, f_ref, w_ref, fs).unwrap();

            let u = Unit::new_normalize(Vector3::from(axis));
            let force = Vector3::from(f_ref) * G0_MPS2;
            let steps = 200_000;
            let h = t / steps as f64;
            let (mut v, mut p) = (Vector3::zeros(), Vector3::zeros());
            for s in 0..steps {
                let tm = (s as f64 + 0.5) * h;
                let df = Rotation3::from_axis_angle(&u, eps_dps.to_radians() * tm) * force - force;
                p += v * h + df * h * h / 2.0;
                v += df * h;
            }
            for a in 0..3 {
                let scale = v.norm();
                assert!(
                    (r.final_velocity_mps[a] - v[a]).abs() < 2e-3 * scale,
                    "{axis:?} {f_ref:?}: {:?} vs {v}",
                    r.final_velocity_mps
                );
                assert!(
                    (r.final_position_m[a] - p[a]).abs() < 2e-3 * p.norm(),
                    "{:?} vs {p}",
                    r.final_position_m
                );
                assert!((r.final_attitude_deg[a] - 1e-3f64.to_degrees() * axis[a]).abs() < 1e-12);
            }
        }
        // The sign, spelled out: +roll error on a level IMU gives δv_y = −g0·ε·t²/2.
        let eps = 1e-5f64;
        let gyro = vec![[eps.to_degrees(), 0.0, 0.0]; n];
        let r = static_error_growth(&gyro, &vec![[0.0, 0.0, 1.0]; n], [0.0, 0.0, 1.0], [0.0; 3], fs).unwrap();
        assert!((r.final_velocity_mps[1] / (-G0_MPS2 * eps * t * t / 2.0) - 1.0).abs() < 1e-9);
        assert!((r.final_position_m[1] / (-G0_MPS2 * eps * t.powi(3) / 6.0) - 1.0).abs() < 1e-4);
    }

    #[test]
    fn white_accelerometer_noise_spreads_velocity_as_n_sqrt_t_and_position_as_n_t_three_halves() {
        // 400 segments of 10 s: the across-segment std of a Gaussian final error has relative standard error
        // 1/√(2·399) = 3.5 %, so 12 % is 3.4 standard errors. Gyro noise is zero, so there is no gravity coupling.
        let (fs, len, k) = (100.0, 1001, 400);
        let sigma_g = [2e-3, 1e-3, 3e-3];
        let f_ref = [0.0, 0.0, 1.0];
        let accel = white(1, len * k, sigma_g, f_ref);
        let gyro = vec![[0.0; 3]; len * k];
        let r = over_segments(&gyro, &accel, f_ref, [0.0; 3], fs, k).unwrap();
        let t = 10.0f64;
        assert_eq!((r.segments, r.samples_per_segment, r.duration_s), (k, len, t));
        for a in 0..3 {
            let density = sigma_g[a] * G0_MPS2 / fs.sqrt();
            // The density from the data: 400 400 samples, relative error ≈ 1/√(2·4e5) ≈ 0.1 %.
            assert!((r.accel_density_mps2_rthz[a] / density - 1.0).abs() < 0.005);
            let (v, p) = (density * t.sqrt(), density * t.powf(1.5) / 3f64.sqrt());
            assert!((r.expected_velocity_std_mps[a] / v - 1.0).abs() < 0.005);
            assert!((r.expected_position_std_m[a] / p - 1.0).abs() < 0.005);
            assert!(
                (r.velocity_std_mps[a] / v - 1.0).abs() < 0.12,
                "axis {a}: {} vs {v}",
                r.velocity_std_mps[a]
            );
            assert!(
                (r.position_std_m[a] / p - 1.0).abs() < 0.12,
                "axis {a}: {} vs {p}",
                r.position_std_m[a]
            );
            assert_eq!(r.attitude_std_deg[a], 0.0);
        }
    }

    #[test]
    fn white_gyro_noise_tilts_gravity_into_horizontal_velocity() {
        // A level IMU with attitude random walk N_g: δv_x = −g0∫δθ_y, δv_y = g0∫δθ_x, so the horizontal velocity
        // spreads as g0·N_g·t^{3/2}/√3 and position as g0·N_g·t^{5/2}/√20; vertical is untouched to first order.
        // Same 3.5 % standard error as above.
        let (fs, len, k) = (100.0, 501, 400);
        let sigma_dps = [0.02, 0.01, 0.05];
        let f_ref = [0.0, 0.0, 1.0];
        let gyro = white(2, len * k, sigma_dps, [0.0; 3]);
        let accel = vec![f_ref; len * k];
        let r = over_segments(&gyro, &accel, f_ref, [0.0; 3], fs, k).unwrap();
        let t = 5.0f64;
        let n_rad = sigma_dps.map(|s| s.to_radians() / fs.sqrt());
        for a in 0..3 {
            let att = n_rad[a].to_degrees() * t.sqrt();
            assert!(
                (r.attitude_std_deg[a] / att - 1.0).abs() < 0.12,
                "axis {a}: {} vs {att}",
                r.attitude_std_deg[a]
            );
        }
        for (a, tilt) in [(0, 1), (1, 0)] {
            let v = G0_MPS2 * n_rad[tilt] * t.powf(1.5) / 3f64.sqrt();
            let p = G0_MPS2 * n_rad[tilt] * t.powf(2.5) / 20f64.sqrt();
            assert!((r.expected_velocity_std_mps[a] / v - 1.0).abs() < 0.01);
            assert!((r.expected_position_std_m[a] / p - 1.0).abs() < 0.01);
            assert!(
                (r.velocity_std_mps[a] / v - 1.0).abs() < 0.12,
                "axis {a}: {} vs {v}",
                r.velocity_std_mps[a]
            );
            assert!(
                (r.position_std_m[a] / p - 1.0).abs() < 0.12,
                "axis {a}: {} vs {p}",
                r.position_std_m[a]
            );
        }
        assert_eq!(r.velocity_std_mps[2], 0.0);
        assert_eq!(r.expected_velocity_std_mps[2], 0.0);
    }

    #[test]
    fn bad_input_is_named() {
        let g = vec![[0.0; 3]; 10];
        let mut a = vec![[0.0, 0.0, 1.0]; 10];
        let f = [0.0, 0.0, 1.0];
        assert!(static_error_growth(&g, &a[..9], f, [0.0; 3], 100.0)
            .unwrap_err()
            .to_string()
            .contains("10 gyro samples but 9"));
        assert!(static_error_growth(&g, &a, f, [0.0; 3], 0.0)
            .unwrap_err()
            .to_string()
            .contains("rate"));
        assert!(static_error_growth(&g[..1], &a[..1], f, [0.0; 3], 100.0)
            .unwrap_err()
            .to_string()
            .contains("too few"));
        assert!(static_error_growth(&g, &a, [f64::NAN, 0.0, 1.0], [0.0; 3], 100.0)
            .unwrap_err()
            .to_string()
            .contains("f_ref_g"));
        a[5][1] = f64::INFINITY;
        let e = static_error_growth(&g, &a, f, [0.0; 3], 100.0).unwrap_err().to_string();
        assert!(e.contains("accel y") && e.contains("sample 5"), "{e}");
        a[5][1] = 0.0;
        assert!(over_segments(&g, &a, f, [0.0; 3], 100.0, 1)
            .unwrap_err()
            .to_string()
            .contains("at least 2"));
        assert!(over_segments(&g, &a, f, [0.0; 3], 100.0, 4)
            .unwrap_err()
            .to_string()
            .contains("4 segments"));
    }
}
