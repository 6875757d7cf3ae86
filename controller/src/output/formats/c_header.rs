//! `ratectl export --format c-header`: self-contained C99 headers that compensate a sample exactly as
//! ratectl's `ErrorModel` does, or evaluate a thermal calibration's polynomials.

use anyhow::{Context as _, Result};
use nalgebra::{Matrix3, Vector3};
use ratectl_procedures::estimate::thermal::ThermalCalibration;
use ratectl_procedures::model::Calibration;
use std::fmt::Write as _;

/// A C double literal that reads back as exactly `v`.
fn c_f64(v: f64) -> String {
    // C accepts "1e0" and "-2.5e-3" as they are; the shortest round-trip digits keep the value exact.
    format!("{v:e}")
}

fn c_vector(v: &Vector3<f64>) -> String {
    format!("{{{}, {}, {}}}", c_f64(v.x), c_f64(v.y), c_f64(v.z))
}

fn c_matrix(m: &Matrix3<f64>) -> String {
    let rows: Vec<String> = (0..3)
        .map(|r| format!("{{{}, {}, {}}}", c_f64(m[(r, 0)]), c_f64(m[(r, 1)]), c_f64(m[(r, 2)])))
        .collect();
    format!("{{{}}}", rows.join(", "))
}

pub fn calibration_header(cal: &Calibration, source: &str) -> Result<String> {
    let m = cal.model();
    let inv = |k: &Matrix3<f64>, what: &str| {
        k.try_inverse()
            .with_context(|| format!("{source}: the {what} matrix I + diag(S) + M is singular"))
    };
    let (ka_inv, kg_inv) = (inv(&m.accel_k, "accelerometer")?, inv(&m.gyro_k, "gyroscope")?);
    let rate_terms = m.gyro_sf_asymmetry != Vector3::zeros() || m.gyro_nonlinearity_per_dps != Vector3::zeros();
    let json = serde_json::to_string(cal)?;
    // A file name with "*/" in it would end the comment.
    let source = source.replace("*/", "*\\/");
    let mut s = String::new();
    let _ = write!(
        s,
        r#"/* ratectl IMU compensation, written by `ratectl export --format c-header` from {source}.
 *
 * Self-contained C99. Include it in one or more translation units; everything is static.
 *
 * Units and frame. Input: one raw sample as the IMU outputs it, accelerometers in g (1 g = 9.80665 m/s^2)
 * and gyroscopes in deg/s, on the IMU's own sensor axes (ratectl's IMU frame I: the frame the calibration
 * was fitted in). Output: specific force in g and angular rate in deg/s in the same frame.
 *
 * Model (thesis eq. 4.5, 4.7; calibration JSON units converted to plain ratios):
 *   a~ = K_a f + b_a
 *   w~ = K_g w + b_g + G .* f + 0.5 A .* |w| + N .* w .* w      (K = I + diag(S) + M)
 * Compensation (thesis eq. 5.17, 5.18), exactly as ratectl's ErrorModel does it:
 *   f = K_a^-1 (a~ - b_a)
 *   w = K_g^-1 (w~ - b_g - G .* f), then, when A or N is non-zero, 6 fixed-point passes
 *   w = K_g^-1 (w~ - b_g - G .* f - 0.5 A .* |w| - N .* w .* w).
 * The accelerometer lever arm is carried for reference only: ErrorModel does not remove the centripetal
 * term (it needs the rate about the rotation centre, not the IMU's).
 *
 * The calibration: {json}
 */
#ifndef RATECTL_CALIBRATION_H
#define RATECTL_CALIBRATION_H

#include <math.h>

typedef struct {{
    /* (I + diag(S_a) + M_a)^-1, dimensionless, row-major: f = accel_k_inv (a~ - b_a). */
    double accel_k_inv[3][3];
    double accel_bias_g[3];
    /* (I + diag(S_g) + M_g)^-1, dimensionless, row-major. */
    double gyro_k_inv[3][3];
    double gyro_bias_dps[3];
    double gyro_g_sensitivity_dps_per_g[3];
    /* S+ - S-, a ratio (ppm * 1e-6); 0 when not calibrated. */
    double gyro_sf_asymmetry[3];
    /* The quadratic term, per deg/s (ppm per deg/s * 1e-6); 0 when not calibrated. */
    double gyro_nonlinearity_per_dps[3];
    /* The accelerometers' offset from the rotation centre, IMU frame, m (not used by the compensation). */
    double accel_lever_arm_m[3];
    /* Non-zero when the asymmetry or nonlinearity is: the gyro compensation iterates. */
    int gyro_rate_terms;
}} ratectl_calibration_t;

static const ratectl_calibration_t RATECTL_CALIBRATION = {{
    {ka_inv},
    {ba},
    {kg_inv},
    {bg},
    {gs},
    {asym},
    {nl},
    {lever},
    {rate_terms},
}};

static inline void ratectl_mul3(const double k[3][3], const double v[3], double out[3])
{{
    int i;
    for (i = 0; i < 3; i++) {{
        out[i] = k[i][0] * v[0] + k[i][1] * v[1] + k[i][2] * v[2];
    }}
}}

/* Compensates one sample: accel_raw_g, gyro_raw_dps in; accel_g, gyro_dps out (IMU frame). The outputs may
 * not alias the inputs. */
static inline void ratectl_compensate(const ratectl_calibration_t *c, const double accel_raw_g[3],
                                      const double gyro_raw_dps[3], double accel_g[3], double gyro_dps[3])
{{
    double d[3], linear[3], y[3];
    int i, pass;
    for (i = 0; i < 3; i++) {{
        d[i] = accel_raw_g[i] - c->accel_bias_g[i];
    }}
    ratectl_mul3(c->accel_k_inv, d, accel_g);
    for (i = 0; i < 3; i++) {{
        linear[i] = gyro_raw_dps[i] - c->gyro_bias_dps[i] - c->gyro_g_sensitivity_dps_per_g[i] * accel_g[i];
    }}
    ratectl_mul3(c->gyro_k_inv, linear, gyro_dps);
    if (c->gyro_rate_terms) {{
        /* The rate terms are below 1e-3 of the rate: each pass gains three digits. */
        for (pass = 0; pass < 6; pass++) {{
            for (i = 0; i < 3; i++) {{
                y[i] = linear[i] - 0.5 * c->gyro_sf_asymmetry[i] * fabs(gyro_dps[i])
                       - c->gyro_nonlinearity_per_dps[i] * gyro_dps[i] * gyro_dps[i];
            }}
            ratectl_mul3(c->gyro_k_inv, y, gyro_dps);
        }}
    }}
}}

#endif /* RATECTL_CALIBRATION_H */
"#,
        ka_inv = c_matrix(&ka_inv),
        ba = c_vector(&m.accel_bias_g),
        kg_inv = c_matrix(&kg_inv),
        bg = c_vector(&m.gyro_bias_dps),
        gs = c_vector(&m.gyro_g_sens_dps_per_g),
        asym = c_vector(&m.gyro_sf_asymmetry),
        nl = c_vector(&m.gyro_nonlinearity_per_dps),
        lever = c_vector(&m.lever_arm_m),
        rate_terms = i32::from(rate_terms),
    );
    Ok(s)
}

/// `accelerometer.bias_mg.x` as a C identifier: `ACCELEROMETER_BIAS_MG_X`.
fn c_identifier(name: &str) -> String {
    name.chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() {
                c.to_ascii_uppercase()
            } else {
                '_'
            }
        })
        .collect()
}

pub fn thermal_header(th: &ThermalCalibration, source: &str) -> String {
    use ratectl_procedures::estimate::thermal::MAX_ORDER;
    let n = th.parameters.len();
    let [lo, hi] = th.valid_range_c;
    // A file name with "*/" in it would end the comment.
    let source = source.replace("*/", "*\\/");
    let mut s = String::new();
    let _ = write!(
        s,
        r#"/* ratectl thermal calibration, written by `ratectl export --format c-header` from {source}.
 *
 * Self-contained C99. Include it in one or more translation units; everything is static.
 *
 * Every calibration parameter p (named as in ratectl's calibration JSON, its unit in its name:
 * accelerometer.bias_mg.x is in mg) is a polynomial in the IMU temperature T, deg C:
 *   p(T) = sum_k c_k (T - RATECTL_THERMAL_REFERENCE_TEMP_C)^k,   c_k in the parameter's unit per degC^k.
 * The polynomials hold from RATECTL_THERMAL_MIN_TEMP_C to RATECTL_THERMAL_MAX_TEMP_C, the temperatures
 * they were fitted over. Outside, ratectl_thermal_eval refuses (returns -1, writes nothing): do not
 * compensate there, a polynomial outside its data can go anywhere.
 * The parameters at T are the calibration at T: compensate as ratectl's ErrorModel does (the
 * calibration header of `ratectl export --format c-header` of a plain calibration).
 */
#ifndef RATECTL_THERMAL_CALIBRATION_H
#define RATECTL_THERMAL_CALIBRATION_H

#define RATECTL_THERMAL_REFERENCE_TEMP_C ({t_ref})
#define RATECTL_THERMAL_MIN_TEMP_C ({lo})
#define RATECTL_THERMAL_MAX_TEMP_C ({hi})
#define RATECTL_THERMAL_MAX_ORDER {MAX_ORDER}
#define RATECTL_THERMAL_PARAMETER_COUNT {n}

/* The parameters' indices into the tables below. */
enum {{
"#,
        t_ref = c_f64(th.reference_temp_c),
        lo = c_f64(lo),
        hi = c_f64(hi),
    );
    for (i, p) in th.parameters.iter().enumerate() {
        let _ = writeln!(s, "    RATECTL_THERMAL_{} = {i},", c_identifier(&p.name));
    }
    s.push_str("};\n\n/* The parameters' names, as ratectl's calibration JSON has them. */\n");
    let _ = writeln!(
        s,
        "static const char *const ratectl_thermal_names[RATECTL_THERMAL_PARAMETER_COUNT] = {{"
    );
    for p in &th.parameters {
        let _ = writeln!(s, "    \"{}\",", p.name);
    }
    s.push_str("};\n\n/* The order of each polynomial. */\n");
    let _ = writeln!(
        s,
        "static const int ratectl_thermal_order[RATECTL_THERMAL_PARAMETER_COUNT] = {{"
    );
    for p in &th.parameters {
        let _ = writeln!(s, "    {}, /* {} */", p.order, p.name);
    }
    s.push_str("};\n\n/* c_0 .. c_3 of each parameter, its unit per degC^k; zero above its order. */\n");
    let _ = writeln!(
        s,
        "static const double ratectl_thermal_coefficients[RATECTL_THERMAL_PARAMETER_COUNT][RATECTL_THERMAL_MAX_ORDER + 1] = {{"
    );
    for p in &th.parameters {
        let c: Vec<String> = (0..=MAX_ORDER)
            .map(|k| c_f64(p.coefficients.get(k).copied().unwrap_or(0.0)))
            .collect();
        let _ = writeln!(s, "    {{{}}}, /* {} */", c.join(", "), p.name);
    }
    s.push_str(
        r#"};

/* One parameter (a RATECTL_THERMAL_... index) at temp_c, deg C, into *value, in the parameter's unit.
 * Returns 0; -1, writing nothing, when temp_c is outside the valid range (or NaN); -2 for a bad index. */
static inline int ratectl_thermal_eval(int parameter, double temp_c, double *value)
{
    double d, v = 0.0;
    int k;
    if (parameter < 0 || parameter >= RATECTL_THERMAL_PARAMETER_COUNT) {
        return -2;
    }
    if (!(temp_c >= RATECTL_THERMAL_MIN_TEMP_C && temp_c <= RATECTL_THERMAL_MAX_TEMP_C)) {
        return -1;
    }
    d = temp_c - RATECTL_THERMAL_REFERENCE_TEMP_C;
    /* Horner's rule, as ratectl evaluates it. */
    for (k = ratectl_thermal_order[parameter]; k >= 0; k--) {
        v = v * d + ratectl_thermal_coefficients[parameter][k];
    }
    *value = v;
    return 0;
}

/* Every parameter at temp_c into values[RATECTL_THERMAL_PARAMETER_COUNT], by index. Returns 0; -1, writing
 * nothing, outside the valid range. */
static inline int ratectl_thermal_eval_all(double temp_c, double values[RATECTL_THERMAL_PARAMETER_COUNT])
{
    int i;
    if (!(temp_c >= RATECTL_THERMAL_MIN_TEMP_C && temp_c <= RATECTL_THERMAL_MAX_TEMP_C)) {
        return -1;
    }
    for (i = 0; i < RATECTL_THERMAL_PARAMETER_COUNT; i++) {
        (void)ratectl_thermal_eval(i, temp_c, &values[i]);
    }
    return 0;
}

#endif /* RATECTL_THERMAL_CALIBRATION_H */
"#,
    );
    s
}
