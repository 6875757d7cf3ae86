//! The product acceptance spec: limits a calibrated unit must meet, and the judgement of one unit against them.
//!
//! A spec is a TOML file (docs/src/guide/acceptance.md):
//!
//! ```toml
//! product = "IMU-100"
//! [parameters]                                         # limits on the fitted values
//! "accelerometer.bias_mg" = { max_abs = 50.0 }         # a group: every one of its values
//! "gyroscope.bias_dps.z" = { min = -0.1, max = 0.1 }   # or one named value
//! [sigma]                                              # limits on their 1σ uncertainty
//! "gyroscope.scale_factor_ppm" = { max = 50.0 }
//! [residuals]                                          # after compensation, thesis Tables 16 and 17
//! "accelerometer.rms_mg" = { max = 1.0 }
//! "gyroscope.repeatability_dph.x" = { max = 5.0 }      # one axis, or all three
//! ```
//!
//! Parameter and sigma keys are the names of [`Calibration::named_values`] or their groups
//! ([`parameter_group`]); residual keys name the `after` statistics of a [`Verification`]. Every value a limit
//! covers becomes one [`Check`]; a value the calibration lacks (an optional term that was not fitted, or σ
//! when the calibration carries none) fails its check instead of passing unseen.

use crate::estimate::verify::Verification;
use crate::model::{parameter_group, Calibration};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// A product's acceptance limits.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Spec {
    /// The product name the spec is for (`product = "…"`).
    pub product: String,
    /// In a fixed order: parameters, sigma, residuals, each in [`Calibration::named_values`] order.
    pub limits: Vec<Limit>,
}

/// Which table a limit comes from, and so which value it bounds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LimitKind {
    /// `[parameters]`: a fitted value.
    Parameter,
    /// `[sigma]`: the 1σ uncertainty of a fitted value.
    Sigma,
    /// `[residuals]`: a residual statistic after compensation.
    Residual,
}

/// One entry of a spec table. At least one bound is set; all bounds are inclusive.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Limit {
    pub kind: LimitKind,
    /// The key as written in the file: a named value (`gyroscope.bias_dps.z`) or a group (`accelerometer.bias_mg`).
    pub key: String,
    pub min: Option<f64>,
    pub max: Option<f64>,
    pub max_abs: Option<f64>,
}

/// One value checked against one limit.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Check {
    pub kind: LimitKind,
    /// The one value checked, e.g. `accelerometer.bias_mg.x` or `accelerometer.rms_mg.y`; for a sigma check
    /// the name of the parameter whose σ it is.
    pub name: String,
    /// The value in `unit`. NaN (`null` in JSON) when the unit has no such value: an optional term that was
    /// not fitted, or σ of a calibration without σ. Such a check has failed.
    #[serde(with = "nan_as_null")]
    pub value: f64,
    /// From the name's suffix: `mg`, `deg/s`, `ppm`, `mrad`, `deg/s/g`, `deg/h`, `ppm/(deg/s)`, `mm`.
    pub unit: String,
    /// The limit without its unit, e.g. `|value| ≤ 50`, `≤ 0.002`, `-1 ≤ value ≤ 1`.
    pub limit: String,
    pub passed: bool,
}

/// A unit judged against a spec.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Judgement {
    pub product: String,
    /// Every check passed.
    pub pass: bool,
    pub checks: Vec<Check>,
}

/// A spec file that cannot be used. The message names the file, the table and the key.
#[derive(Debug, thiserror::Error)]
pub enum SpecError {
    #[error("{path}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    /// Not TOML at all, or a top-level problem (a missing `product`, an unknown table).
    #[error("{origin}: {message}")]
    File { origin: String, message: String },
    /// One entry of `[parameters]`, `[sigma]` or `[residuals]`.
    #[error("{origin}: [{table}] \"{key}\": {message}")]
    Entry {
        origin: String,
        table: String,
        key: String,
        message: String,
    },
}

impl Judgement {
    /// The checks that failed, in the spec's order.
    pub fn violations(&self) -> impl Iterator<Item = &Check> {
        self.checks.iter().filter(|c| !c.passed)
    }

    /// `"PASS"` or `"FAIL"`.
    pub fn result(&self) -> &'static str {
        if self.pass {
            "PASS"
        } else {
            "FAIL"
        }
    }
}

impl Check {
    /// Whether the unit has the value at all (see [`Check::value`]).
    pub fn measured(&self) -> bool {
        !self.value.is_nan()
    }

    /// One line for a report: `accelerometer.bias_mg.x = 62.10 mg: limit |value| ≤ 50 mg`; a sigma check reads
    /// `σ(gyroscope.scale_factor_ppm.x) = …`, a missing value `… not fitted: limit …`.
    pub fn describe(&self) -> String {
        let what = match self.kind {
            LimitKind::Sigma => format!("σ({})", self.name),
            _ => self.name.clone(),
        };
        let value = if self.measured() {
            format!("= {} {}", significant(self.value), self.unit)
        } else {
            match self.kind {
                LimitKind::Sigma => "not known (the calibration has no sigma for it)".to_string(),
                _ => "not fitted (the calibration has no such term)".to_string(),
            }
        };
        format!("{what} {value}: limit {} {}", self.limit, self.unit)
    }
}

/// Four significant digits, trailing zeros kept (62.10, 0.001200), no exponent.
fn significant(v: f64) -> String {
    if v == 0.0 || !v.is_finite() {
        return format!("{v}");
    }
    let decimals = (3 - v.abs().log10().floor() as i32).clamp(0, 12) as usize;
    format!("{v:.decimals$}")
}

impl Limit {
    /// The bounds as text, without a unit: `|value| ≤ 50`, `-1 ≤ value ≤ 1`, `≤ 0.002`, `≥ 3`.
    pub fn describe(&self) -> String {
        let mut parts = Vec::new();
        if let Some(a) = self.max_abs {
            parts.push(format!("|value| ≤ {a}"));
        }
        let lead = if parts.is_empty() { "" } else { "value " };
        match (self.min, self.max) {
            (Some(lo), Some(hi)) => parts.push(format!("{lo} ≤ value ≤ {hi}")),
            (None, Some(hi)) => parts.push(format!("{lead}≤ {hi}")),
            (Some(lo), None) => parts.push(format!("{lead}≥ {lo}")),
            (None, None) => {}
        }
        parts.join(" and ")
    }

    /// Whether a value meets every bound. NaN never does.
    pub fn admits(&self, v: f64) -> bool {
        v.is_finite()
            && self.min.is_none_or(|lo| v >= lo)
            && self.max.is_none_or(|hi| v <= hi)
            && self.max_abs.is_none_or(|a| v.abs() <= a)
    }
}

const XYZ: [&str; 3] = ["x", "y", "z"];
const RESIDUAL_GROUPS: [&str; 4] = [
    "accelerometer.rms_mg",
    "accelerometer.repeatability_mg",
    "gyroscope.rms_dph",
    "gyroscope.repeatability_dph",
];

/// A calibration with every optional term present: its names are every name a calibration can have.
fn full_calibration() -> Calibration {
    let mut c = Calibration::default();
    c.gyroscope.scale_factor_asymmetry_ppm = Some([0.0; 3]);
    c.gyroscope.nonlinearity_ppm_per_dps = Some([0.0; 3]);
    c.accelerometer.lever_arm_mm = Some([0.0; 3]);
    c
}

/// Every named value, in [`Calibration::named_values`] order.
fn parameter_names() -> Vec<String> {
    full_calibration().named_values().into_iter().map(|(n, _)| n).collect()
}

/// Every group, in order of first appearance.
fn parameter_groups(names: &[String]) -> Vec<String> {
    let mut groups: Vec<String> = Vec::new();
    for n in names {
        let g = parameter_group(n);
        if !groups.iter().any(|x| x == g) {
            groups.push(g.to_string());
        }
    }
    groups
}

fn residual_names() -> Vec<String> {
    RESIDUAL_GROUPS
        .iter()
        .flat_map(|g| XYZ.iter().map(move |a| format!("{g}.{a}")))
        .collect()
}

/// The unit of a value from its name's suffix, longest suffix first (`_dps_per_g` before `_dps`).
pub fn unit_of(name: &str) -> &'static str {
    let group = if name.ends_with(".x") || name.ends_with(".y") || name.ends_with(".z") || has_pair_component(name) {
        parameter_group(name)
    } else {
        name
    };
    const UNITS: [(&str, &str); 8] = [
        ("_ppm_per_dps", "ppm/(deg/s)"),
        ("_dps_per_g", "deg/s/g"),
        ("_dps", "deg/s"),
        ("_dph", "deg/h"),
        ("_mg", "mg"),
        ("_ppm", "ppm"),
        ("_mrad", "mrad"),
        ("_mm", "mm"),
    ];
    UNITS
        .iter()
        .find(|(suffix, _)| group.ends_with(suffix))
        .map_or("", |(_, u)| u)
}

/// A misalignment component (`.xy` … `.zy`) ends the name.
fn has_pair_component(name: &str) -> bool {
    name.rsplit_once('.')
        .is_some_and(|(_, c)| ["xy", "xz", "yx", "yz", "zx", "zy"].contains(&c))
}

/// The known name nearest to `key`, when it is near enough to be a typo.
fn closest<'a>(key: &str, known: impl Iterator<Item = &'a String>) -> Option<&'a String> {
    let (best, d) = known
        .map(|k| (k, strsim::levenshtein(key, k)))
        .min_by_key(|(_, d)| *d)?;
    (d <= (key.len() / 4).max(3)).then_some(best)
}

impl Spec {
    /// Reads and parses a spec file.
    pub fn load(path: &Path) -> Result<Spec, SpecError> {
        let text = std::fs::read_to_string(path).map_err(|source| SpecError::Io {
            path: path.display().to_string(),
            source,
        })?;
        Spec::parse(&text, &path.display().to_string())
    }

    /// Parses spec TOML; `origin` (usually the file name) starts every error message.
    pub fn parse(text: &str, origin: &str) -> Result<Spec, SpecError> {
        let file_err = |message: String| SpecError::File {
            origin: origin.to_string(),
            message,
        };
        let table: toml::Table = text
            .parse()
            .map_err(|e: toml::de::Error| file_err(e.to_string().trim_end().to_string()))?;
        let names = parameter_names();
        let groups = parameter_groups(&names);
        let residuals = residual_names();
        let mut product = None;
        let mut limits = Vec::new();
        for (top, value) in &table {
            let kind = match top.as_str() {
                "product" => {
                    match value.as_str() {
                        Some(p) if !p.trim().is_empty() => product = Some(p.to_string()),
                        _ => return Err(file_err(format!("product must be a non-empty string, not {value}"))),
                    }
                    continue;
                }
                "parameters" => LimitKind::Parameter,
                "sigma" => LimitKind::Sigma,
                "residuals" => LimitKind::Residual,
                other => {
                    return Err(file_err(format!(
                        "unknown top-level key '{other}': a spec has product = \"…\" and the tables [parameters], \
                         [sigma], [residuals]"
                    )))
                }
            };
            let Some(entries) = value.as_table() else {
                return Err(file_err(format!(
                    "'{top}' must be a table ([{top}]), not {}",
                    value.type_str()
                )));
            };
            for (key, entry) in entries {
                let entry_err = |message: String| SpecError::Entry {
                    origin: origin.to_string(),
                    table: top.clone(),
                    key: key.clone(),
                    message,
                };
                let known = match kind {
                    LimitKind::Residual => residuals.contains(key) || RESIDUAL_GROUPS.contains(&key.as_str()),
                    _ => names.contains(key) || groups.contains(key),
                };
                if !known {
                    return Err(entry_err(unknown_name_message(kind, key, &names, &groups, &residuals)));
                }
                limits.push(parse_limit(kind, key, entry).map_err(entry_err)?);
            }
        }
        let product = product.ok_or_else(|| file_err("missing product = \"…\": the spec names its product".into()))?;
        // A fixed order, so that checks, certificates and database rows line up across specs and runs.
        let order = |l: &Limit| {
            let list = if l.kind == LimitKind::Residual {
                &residuals
            } else {
                &names
            };
            let pos = list
                .iter()
                .position(|n| n == &l.key || parameter_group(n) == l.key)
                .unwrap_or(usize::MAX);
            // A group before a single value of it.
            (l.kind, pos, usize::from(list.contains(&l.key)))
        };
        limits.sort_by_key(order);
        Ok(Spec { product, limits })
    }

    /// Judges one unit: every value each limit covers becomes one check.
    pub fn evaluate(&self, cal: &Calibration, ver: &Verification) -> Judgement {
        let values = cal.named_values();
        let sigma = cal.sigma.map(|s| s.as_calibration().named_values());
        let all_names = parameter_names();
        let residual_values = residual_values(ver);
        let mut checks = Vec::new();
        for limit in &self.limits {
            let covered: Vec<String> = match limit.kind {
                LimitKind::Residual => residual_names()
                    .into_iter()
                    .filter(|n| n == &limit.key || parameter_group(n) == limit.key)
                    .collect(),
                _ => all_names
                    .iter()
                    .filter(|n| *n == &limit.key || parameter_group(n) == limit.key)
                    .cloned()
                    .collect(),
            };
            for name in covered {
                let find = |list: &[(String, f64)]| list.iter().find(|(n, _)| n == &name).map(|(_, v)| *v);
                let value = match limit.kind {
                    LimitKind::Parameter => find(&values),
                    // σ of a term the calibration lacks is not known either, whatever the sigma carries.
                    LimitKind::Sigma => find(&values).and(sigma.as_deref().and_then(find)),
                    LimitKind::Residual => find(&residual_values),
                }
                .unwrap_or(f64::NAN);
                checks.push(Check {
                    kind: limit.kind,
                    unit: unit_of(&name).to_string(),
                    name,
                    value,
                    limit: limit.describe(),
                    passed: limit.admits(value),
                });
            }
        }
        Judgement {
            product: self.product.clone(),
            pass: checks.iter().all(|c| c.passed),
            checks,
        }
    }
}

/// The `after` statistics of a verification, named like the residual keys.
fn residual_values(ver: &Verification) -> Vec<(String, f64)> {
    let g = &ver.gyroscope.after;
    let a = &ver.accelerometer.after;
    let groups: [(&str, [f64; 3]); 4] = [
        ("accelerometer.rms_mg", a.rms_mg),
        ("accelerometer.repeatability_mg", a.repeatability_mg),
        ("gyroscope.rms_dph", g.rms_dph),
        ("gyroscope.repeatability_dph", g.repeatability_dph),
    ];
    groups
        .iter()
        .flat_map(|(g, v)| XYZ.iter().zip(v).map(move |(a, v)| (format!("{g}.{a}"), *v)))
        .collect()
}

fn unknown_name_message(
    kind: LimitKind,
    key: &str,
    names: &[String],
    groups: &[String],
    residuals: &[String],
) -> String {
    let residual_groups: Vec<String> = RESIDUAL_GROUPS.iter().map(|s| s.to_string()).collect();
    if kind == LimitKind::Residual {
        if names.iter().chain(groups).any(|n| n == key) {
            return "unknown residual: it is a parameter, put it under [parameters] or [sigma]".to_string();
        }
        let hint = match closest(key, residuals.iter().chain(&residual_groups)) {
            Some(c) => format!("did you mean '{c}'?"),
            None => format!(
                "expected one of {}, with an optional .x, .y or .z",
                RESIDUAL_GROUPS.join(", ")
            ),
        };
        return format!("unknown residual: {hint}");
    }
    if residuals.iter().chain(&residual_groups).any(|n| n == key) {
        return "unknown parameter: it is a residual, put it under [residuals]".to_string();
    }
    let hint = match closest(key, names.iter().chain(groups)) {
        Some(c) => format!("did you mean '{c}'?"),
        None => format!(
            "expected a name of the calibration (e.g. accelerometer.bias_mg.x) or one of its groups: {}",
            groups.join(", ")
        ),
    };
    format!("unknown parameter: {hint}")
}

/// One `{ min = …, max = …, max_abs = … }`; the error message is about this entry only.
fn parse_limit(kind: LimitKind, key: &str, entry: &toml::Value) -> Result<Limit, String> {
    let Some(fields) = entry.as_table() else {
        return Err(format!(
            "a limit is an inline table such as {{ max = 1.0 }}, not {}",
            entry.type_str()
        ));
    };
    let mut limit = Limit {
        kind,
        key: key.to_string(),
        min: None,
        max: None,
        max_abs: None,
    };
    for (field, v) in fields {
        let slot = match field.as_str() {
            "min" => &mut limit.min,
            "max" => &mut limit.max,
            "max_abs" => &mut limit.max_abs,
            other => return Err(format!("unknown field '{other}': a limit has min, max and max_abs")),
        };
        let x = match v {
            toml::Value::Float(x) => *x,
            toml::Value::Integer(i) => *i as f64,
            other => return Err(format!("{field} must be a number, not {}", other.type_str())),
        };
        if !x.is_finite() {
            return Err(format!("{field} = {x} is not a finite number"));
        }
        *slot = Some(x);
    }
    if limit.min.is_none() && limit.max.is_none() && limit.max_abs.is_none() {
        return Err("the limit sets none of min, max, max_abs".into());
    }
    if let (Some(lo), Some(hi)) = (limit.min, limit.max) {
        if lo > hi {
            return Err(format!("min = {lo} is above max = {hi}"));
        }
    }
    if let Some(a) = limit.max_abs {
        if a < 0.0 {
            return Err(format!("max_abs = {a} is negative"));
        }
    }
    if kind == LimitKind::Sigma && limit.min.is_some() {
        return Err("a sigma limit has no min: a smaller uncertainty is never a fault (use max or max_abs)".into());
    }
    Ok(limit)
}

/// `value` as a number in JSON, NaN as `null` (JSON has no NaN).
mod nan_as_null {
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(v: &f64, s: S) -> Result<S::Ok, S::Error> {
        if v.is_nan() {
            s.serialize_none()
        } else {
            s.serialize_f64(*v)
        }
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
        Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::estimate::verify::{AccelStats, BeforeAfter, GyroStats};
    use crate::model::Sigma;

    /// A verification whose `after` statistics are the given ones and whose `before` ones are far outside any
    /// limit, so that a check on `before` by mistake would show.
    fn verification(
        accel_rms_mg: [f64; 3],
        accel_rep_mg: [f64; 3],
        gyro_rms_dph: [f64; 3],
        gyro_rep_dph: [f64; 3],
    ) -> Verification {
        Verification {
            steps: 87,
            samples: 87 * 2000,
            gyroscope: BeforeAfter {
                before: GyroStats {
                    rms_dph: [40000.0; 3],
                    repeatability_dph: [30000.0; 3],
                },
                after: GyroStats {
                    rms_dph: gyro_rms_dph,
                    repeatability_dph: gyro_rep_dph,
                },
            },
            accelerometer: BeforeAfter {
                before: AccelStats {
                    rms_mg: [350.0; 3],
                    repeatability_mg: [300.0; 3],
                },
                after: AccelStats {
                    rms_mg: accel_rms_mg,
                    repeatability_mg: accel_rep_mg,
                },
            },
        }
    }

    /// Residuals well inside every limit of the tests (Table 16/17-like magnitudes).
    fn good_verification() -> Verification {
        verification([0.30, 0.28, 0.35], [0.20, 0.22, 0.25], [8.0, 9.0, 7.0], [3.1, 3.4, 2.9])
    }

    fn parse(text: &str) -> Spec {
        Spec::parse(text, "test.toml").unwrap_or_else(|e| panic!("{e}"))
    }

    fn failed(j: &Judgement) -> Vec<&str> {
        j.violations().map(|c| c.name.as_str()).collect()
    }

    fn check<'a>(j: &'a Judgement, kind: LimitKind, name: &str) -> &'a Check {
        j.checks
            .iter()
            .find(|c| c.kind == kind && c.name == name)
            .unwrap_or_else(|| panic!("no check of {name}"))
    }

    #[test]
    fn parameter_limits_pass_just_inside_and_fail_just_outside() {
        let spec = parse(
            r#"product = "IMU-100"
            [parameters]
            "accelerometer.bias_mg" = { max_abs = 50.0 }
            "gyroscope.bias_dps.z" = { min = -0.1, max = 0.1 }
            "gyroscope.bias_dps.y" = { min = -0.1, max = 0.1 }
            "gyroscope.scale_factor_ppm.x" = { min = 100 }
            "gyroscope.scale_factor_ppm.y" = { max = 0.002 }
            "#,
        );
        let mut cal = Calibration::default();
        cal.accelerometer.bias_mg = [49.99, -50.01, -49.99];
        cal.gyroscope.bias_dps = [7.0, -0.1001, 0.0999];
        cal.gyroscope.scale_factor_ppm = [99.9, 0.0021, 0.0];
        let j = spec.evaluate(&cal, &good_verification());
        // The group gives one check per axis; gyroscope.bias_dps.x has no limit, so no check.
        let names: Vec<&str> = j.checks.iter().map(|c| c.name.as_str()).collect();
        assert_eq!(
            names,
            [
                "accelerometer.bias_mg.x",
                "accelerometer.bias_mg.y",
                "accelerometer.bias_mg.z",
                "gyroscope.bias_dps.y",
                "gyroscope.bias_dps.z",
                "gyroscope.scale_factor_ppm.x",
                "gyroscope.scale_factor_ppm.y",
            ]
        );
        assert_eq!(
            failed(&j),
            [
                "accelerometer.bias_mg.y",
                "gyroscope.bias_dps.y",
                "gyroscope.scale_factor_ppm.x",
                "gyroscope.scale_factor_ppm.y"
            ]
        );
        assert!(!j.pass);
        assert_eq!(j.result(), "FAIL");
        assert_eq!(j.product, "IMU-100");
        let y = check(&j, LimitKind::Parameter, "accelerometer.bias_mg.y");
        assert_eq!(
            (y.value, y.unit.as_str(), y.limit.as_str()),
            (-50.01, "mg", "|value| ≤ 50")
        );
        assert_eq!(
            check(&j, LimitKind::Parameter, "gyroscope.bias_dps.z").limit,
            "-0.1 ≤ value ≤ 0.1"
        );
        assert_eq!(check(&j, LimitKind::Parameter, "gyroscope.bias_dps.z").unit, "deg/s");
        assert_eq!(
            check(&j, LimitKind::Parameter, "gyroscope.scale_factor_ppm.x").limit,
            "≥ 100"
        );
        assert_eq!(
            check(&j, LimitKind::Parameter, "gyroscope.scale_factor_ppm.y").limit,
            "≤ 0.002"
        );

        // Move the failing values just inside: everything passes.
        cal.accelerometer.bias_mg[1] = -49.99;
        cal.gyroscope.bias_dps[1] = -0.0999;
        cal.gyroscope.scale_factor_ppm = [100.1, 0.0019, 0.0];
        let j = spec.evaluate(&cal, &good_verification());
        assert!(
            j.pass && j.result() == "PASS" && failed(&j).is_empty(),
            "{:?}",
            failed(&j)
        );
        // The bounds are inclusive.
        cal.accelerometer.bias_mg = [50.0, -50.0, 0.0];
        assert!(spec.evaluate(&cal, &good_verification()).pass);
    }

    #[test]
    fn misalignment_and_g_sensitivity_groups_check_each_component_with_its_unit() {
        let spec = parse(
            r#"product = "P"
            [parameters]
            "gyroscope.misalignment_mrad" = { max_abs = 1.0 }
            "gyroscope.g_sensitivity_dps_per_g" = { max = 0.1 }
            "#,
        );
        let mut cal = Calibration::default();
        cal.gyroscope.misalignment_mrad.zy = -1.01;
        cal.gyroscope.g_sensitivity_dps_per_g = [0.05, 0.11, 0.0];
        let j = spec.evaluate(&cal, &good_verification());
        assert_eq!(j.checks.len(), 6 + 3);
        assert_eq!(
            failed(&j),
            ["gyroscope.misalignment_mrad.zy", "gyroscope.g_sensitivity_dps_per_g.y"]
        );
        assert_eq!(
            check(&j, LimitKind::Parameter, "gyroscope.misalignment_mrad.xy").unit,
            "mrad"
        );
        assert_eq!(
            check(&j, LimitKind::Parameter, "gyroscope.g_sensitivity_dps_per_g.x").unit,
            "deg/s/g"
        );
    }

    #[test]
    fn sigma_limits_bound_the_calibrations_sigma_and_fail_without_one() {
        let spec = parse(
            r#"product = "P"
            [parameters]
            "gyroscope.scale_factor_ppm" = { max_abs = 20000.0 }
            [sigma]
            "gyroscope.scale_factor_ppm" = { max = 50.0 }
            "accelerometer.bias_mg.z" = { max_abs = 0.2 }
            "#,
        );
        let mut cal = Calibration::default();
        cal.gyroscope.scale_factor_ppm = [10000.0, 10000.0, 10000.0];
        let mut s = Calibration::default();
        s.gyroscope.scale_factor_ppm = [49.9, 50.1, 12.0];
        s.accelerometer.bias_mg = [9.0, 9.0, 0.19];
        cal.sigma = Some(Sigma {
            accelerometer: s.accelerometer,
            gyroscope: s.gyroscope,
        });
        let j = spec.evaluate(&cal, &good_verification());
        assert_eq!(j.checks.len(), 3 + 3 + 1);
        // The σ, not the value (10000 ppm), is what the sigma limit bounds.
        assert_eq!(failed(&j), ["gyroscope.scale_factor_ppm.y"]);
        let c = j.violations().next().unwrap();
        assert_eq!((c.kind, c.value, c.unit.as_str()), (LimitKind::Sigma, 50.1, "ppm"));
        assert_eq!(
            c.describe(),
            "σ(gyroscope.scale_factor_ppm.y) = 50.10 ppm: limit ≤ 50 ppm"
        );

        // No sigma at all: every sigma check fails, the parameter checks still pass.
        cal.sigma = None;
        let j = spec.evaluate(&cal, &good_verification());
        let failed_sigma: Vec<&Check> = j.violations().collect();
        assert_eq!(failed_sigma.len(), 4);
        for c in failed_sigma {
            assert!(c.kind == LimitKind::Sigma && !c.measured(), "{c:?}");
            assert!(c.describe().contains("not known"), "{}", c.describe());
        }
        assert!(!j.pass);
    }

    #[test]
    fn residual_limits_bound_the_after_statistics_per_axis() {
        let spec = parse(
            r#"product = "P"
            [residuals]
            "accelerometer.rms_mg" = { max = 1.0 }
            "accelerometer.repeatability_mg.z" = { max = 0.5 }
            "gyroscope.rms_dph" = { max = 20.0 }
            "gyroscope.repeatability_dph.x" = { max = 5.0 }
            "#,
        );
        let ver = verification(
            [0.99, 1.01, 0.5],
            [9.0, 9.0, 0.49],
            [19.9, 20.1, 1.0],
            [5.01, 99.0, 99.0],
        );
        let j = spec.evaluate(&Calibration::default(), &ver);
        assert_eq!(j.checks.len(), 3 + 1 + 3 + 1);
        assert_eq!(
            failed(&j),
            [
                "accelerometer.rms_mg.y",
                "gyroscope.rms_dph.y",
                "gyroscope.repeatability_dph.x"
            ]
        );
        assert_eq!(check(&j, LimitKind::Residual, "gyroscope.rms_dph.x").unit, "deg/h");
        assert_eq!(
            check(&j, LimitKind::Residual, "accelerometer.repeatability_mg.z").unit,
            "mg"
        );
        assert_eq!(
            check(&j, LimitKind::Residual, "gyroscope.repeatability_dph.x").describe(),
            "gyroscope.repeatability_dph.x = 5.010 deg/h: limit ≤ 5 deg/h"
        );
        let good = verification(
            [0.99, 0.99, 0.5],
            [9.0, 9.0, 0.49],
            [19.9, 19.9, 1.0],
            [4.99, 99.0, 99.0],
        );
        assert!(spec.evaluate(&Calibration::default(), &good).pass);
    }

    #[test]
    fn a_limit_on_a_term_that_was_not_fitted_fails_with_not_fitted() {
        let spec = parse(
            r#"product = "P"
            [parameters]
            "gyroscope.nonlinearity_ppm_per_dps" = { max_abs = 5.0 }
            [sigma]
            "gyroscope.nonlinearity_ppm_per_dps.x" = { max = 1.0 }
            "#,
        );
        let mut cal = Calibration::thesis_table6();
        cal.sigma = Some(Sigma::default());
        let j = spec.evaluate(&cal, &good_verification());
        assert_eq!(j.checks.len(), 4);
        assert_eq!(j.violations().count(), 4);
        let c = check(&j, LimitKind::Parameter, "gyroscope.nonlinearity_ppm_per_dps.y");
        assert!(!c.passed && !c.measured());
        assert_eq!(c.unit, "ppm/(deg/s)");
        assert_eq!(
            c.describe(),
            "gyroscope.nonlinearity_ppm_per_dps.y not fitted (the calibration has no such term): limit |value| ≤ 5 \
             ppm/(deg/s)"
        );
        // Fitted: the values are checked like any other, and σ of 0.5 passes its limit of 1.
        cal.gyroscope.nonlinearity_ppm_per_dps = Some([1.0, -4.9, 5.1]);
        let mut s = Sigma::default();
        s.gyroscope.nonlinearity_ppm_per_dps = Some([0.5; 3]);
        cal.sigma = Some(s);
        let j = spec.evaluate(&cal, &good_verification());
        assert_eq!(failed(&j), ["gyroscope.nonlinearity_ppm_per_dps.z"]);
    }

    #[test]
    fn describe_gives_value_unit_and_limit() {
        let c = Check {
            kind: LimitKind::Parameter,
            name: "accelerometer.bias_mg.x".into(),
            value: 62.1,
            unit: "mg".into(),
            limit: "|value| ≤ 50".into(),
            passed: false,
        };
        assert_eq!(
            c.describe(),
            "accelerometer.bias_mg.x = 62.10 mg: limit |value| ≤ 50 mg"
        );
        assert_eq!(significant(0.0012), "0.001200");
        assert_eq!(significant(-15529.0), "-15529");
        assert_eq!(significant(349.66), "349.7");
    }

    #[test]
    fn limits_come_in_a_fixed_order_whatever_the_file_order() {
        let spec = parse(
            r#"[residuals]
            "gyroscope.rms_dph" = { max = 20 }
            [sigma]
            "gyroscope.bias_dps" = { max = 0.01 }
            [parameters]
            "gyroscope.bias_dps.x" = { max = 1 }
            "accelerometer.scale_factor_ppm" = { max_abs = 1 }
            "gyroscope.bias_dps" = { max_abs = 2 }
            "#
            .replace("[residuals]", "product = \"P\"\n[residuals]")
            .as_str(),
        );
        let keys: Vec<(LimitKind, &str)> = spec.limits.iter().map(|l| (l.kind, l.key.as_str())).collect();
        assert_eq!(
            keys,
            [
                (LimitKind::Parameter, "accelerometer.scale_factor_ppm"),
                (LimitKind::Parameter, "gyroscope.bias_dps"),
                (LimitKind::Parameter, "gyroscope.bias_dps.x"),
                (LimitKind::Sigma, "gyroscope.bias_dps"),
                (LimitKind::Residual, "gyroscope.rms_dph"),
            ]
        );
        // Integers are numbers too.
        assert_eq!(spec.limits[1].max_abs, Some(2.0));
    }

    #[test]
    fn judgement_json_has_lowercase_kinds_and_null_for_a_missing_value() {
        let spec = parse("product = \"P\"\n[sigma]\n\"gyroscope.bias_dps.x\" = { max = 0.01 }\n");
        let j = spec.evaluate(&Calibration::default(), &good_verification());
        let v = serde_json::to_value(&j).unwrap();
        assert_eq!(v["checks"][0]["kind"], "sigma");
        assert!(v["checks"][0]["value"].is_null());
        assert_eq!(v["pass"], false);
        let back: Judgement = serde_json::from_value(v.clone()).unwrap();
        assert!(back.checks[0].value.is_nan());
        assert_eq!(serde_json::to_value(&back).unwrap(), v);
        let kinds =
            [LimitKind::Parameter, LimitKind::Sigma, LimitKind::Residual].map(|k| serde_json::to_value(k).unwrap());
        assert_eq!(kinds, ["parameter", "sigma", "residual"]);
    }

    /// Parses `text` and returns its error message, which must name the file.
    fn error(text: &str) -> String {
        let e = Spec::parse(text, "imu.toml").expect_err(text).to_string();
        assert!(e.starts_with("imu.toml: "), "{e}");
        e
    }

    /// An entry error names the file, the table and the key, and says `what`.
    fn entry_error(table: &str, entry: &str, key: &str, what: &str) {
        let text = format!("product = \"P\"\n[{table}]\n{entry}\n");
        let e = error(&text);
        assert!(
            e.contains(&format!("[{table}]")) && e.contains(&format!("\"{key}\"")),
            "{e}"
        );
        assert!(e.contains(what), "expected '{what}' in: {e}");
    }

    #[test]
    fn bad_entries_are_errors_naming_file_table_and_key() {
        entry_error(
            "parameters",
            r#""accelerometer.bias_mg" = {}"#,
            "accelerometer.bias_mg",
            "none of min, max, max_abs",
        );
        entry_error(
            "parameters",
            r#""gyroscope.bias_dps.z" = { min = 0.2, max = 0.1 }"#,
            "gyroscope.bias_dps.z",
            "min = 0.2 is above max = 0.1",
        );
        entry_error(
            "parameters",
            r#""gyroscope.bias_dps.z" = { max = nan }"#,
            "gyroscope.bias_dps.z",
            "not a finite number",
        );
        entry_error(
            "residuals",
            r#""gyroscope.rms_dph" = { max = inf }"#,
            "gyroscope.rms_dph",
            "not a finite number",
        );
        entry_error(
            "sigma",
            r#""gyroscope.bias_dps" = { max_abs = -inf }"#,
            "gyroscope.bias_dps",
            "not a finite number",
        );
        entry_error(
            "parameters",
            r#""accelerometer.bias_mg" = { max_abs = -1.0 }"#,
            "accelerometer.bias_mg",
            "max_abs = -1 is negative",
        );
        entry_error(
            "sigma",
            r#""gyroscope.scale_factor_ppm" = { min = 1.0, max = 50.0 }"#,
            "gyroscope.scale_factor_ppm",
            "a sigma limit has no min",
        );
        entry_error(
            "parameters",
            r#""accelerometer.bias_mg" = { maximum = 1.0 }"#,
            "accelerometer.bias_mg",
            "unknown field 'maximum'",
        );
        entry_error(
            "parameters",
            r#""accelerometer.bias_mg" = { max = "1" }"#,
            "accelerometer.bias_mg",
            "max must be a number",
        );
        entry_error(
            "parameters",
            r#""accelerometer.bias_mg" = 50.0"#,
            "accelerometer.bias_mg",
            "inline table",
        );
    }

    #[test]
    fn unknown_names_are_errors_with_a_suggestion_or_the_groups() {
        // A typo: the nearest name.
        entry_error(
            "parameters",
            r#""accelerometer.bias_mg.w" = { max = 1 }"#,
            "accelerometer.bias_mg.w",
            "did you mean 'accelerometer.bias_mg.x'?",
        );
        entry_error(
            "sigma",
            r#""gyroscope.scale_factor" = { max = 1 }"#,
            "gyroscope.scale_factor",
            "did you mean 'gyroscope.scale_factor_ppm'?",
        );
        entry_error(
            "residuals",
            r#""gyroscope.rms_dps" = { max = 1 }"#,
            "gyroscope.rms_dps",
            "did you mean 'gyroscope.rms_dph'?",
        );
        entry_error(
            "residuals",
            r#""accelerometer.rms_mg.w" = { max = 1 }"#,
            "accelerometer.rms_mg.w",
            "did you mean 'accelerometer.rms_mg",
        );
        // Nothing near: the groups.
        entry_error(
            "parameters",
            r#""magnetometer.hard_iron_ut" = { max = 1 }"#,
            "magnetometer.hard_iron_ut",
            "gyroscope.g_sensitivity_dps_per_g, ",
        );
        entry_error(
            "residuals",
            r#""temperature_c" = { max = 1 }"#,
            "temperature_c",
            "gyroscope.repeatability_dph, with an optional .x, .y or .z",
        );
        // The wrong table.
        entry_error(
            "parameters",
            r#""gyroscope.rms_dph" = { max = 1 }"#,
            "gyroscope.rms_dph",
            "put it under [residuals]",
        );
        entry_error(
            "residuals",
            r#""gyroscope.bias_dps" = { max = 1 }"#,
            "gyroscope.bias_dps",
            "put it under [parameters]",
        );
        // A component that is not a group (the top of a name is not a group either).
        entry_error(
            "parameters",
            r#""gyroscope" = { max = 1 }"#,
            "gyroscope",
            "unknown parameter: expected a name of the calibration",
        );
    }

    #[test]
    fn bad_files_are_errors_naming_the_file_and_the_key() {
        let e = error("[parameters]\n\"gyroscope.bias_dps\" = { max_abs = 1 }\n");
        assert!(e.contains("missing product"), "{e}");
        let e = error("product = \"\"\n");
        assert!(e.contains("product must be a non-empty string"), "{e}");
        let e = error("product = 100\n");
        assert!(e.contains("product must be a non-empty string"), "{e}");
        let e = error("product = \"P\"\nrevision = 2\n");
        assert!(e.contains("unknown top-level key 'revision'"), "{e}");
        let e = error("product = \"P\"\n[limits]\n\"gyroscope.bias_dps\" = { max = 1 }\n");
        assert!(e.contains("unknown top-level key 'limits'"), "{e}");
        let e = error("product = \"P\"\nparameters = 3\n");
        assert!(e.contains("'parameters' must be a table"), "{e}");
        let e = error("product = \"P\"\n[parameters\n");
        assert!(e.contains("line 2"), "{e}");
        let missing = Path::new("/nonexistent/spec.toml");
        let e = Spec::load(missing).unwrap_err();
        assert!(
            matches!(&e, SpecError::Io { source, .. } if source.kind() == std::io::ErrorKind::NotFound)
                && e.to_string() == "/nonexistent/spec.toml",
            "{e:?}"
        );
        // A spec with a product and no limits is valid, and judges nothing.
        let j = parse("product = \"P\"\n").evaluate(&Calibration::default(), &good_verification());
        assert!(j.pass && j.checks.is_empty());
    }

    /// The 1σ of a fit of the thesis procedure (docs/src/method/uncertainty.md, "Accuracy: measured", GLS predicted).
    fn thesis_sigma() -> Sigma {
        let mut s = Calibration::default();
        s.accelerometer.bias_mg = [0.114; 3];
        s.accelerometer.scale_factor_ppm = [158.0; 3];
        s.accelerometer.misalignment_mrad = crate::model::Misalignment {
            xy: 0.158,
            xz: 0.158,
            yx: 0.158,
            yz: 0.158,
            zx: 0.158,
            zy: 0.158,
        };
        s.gyroscope.bias_dps = [0.00153; 3];
        s.gyroscope.scale_factor_ppm = [12.6; 3];
        s.gyroscope.misalignment_mrad = crate::model::Misalignment {
            xy: 0.013,
            xz: 0.013,
            yx: 0.013,
            yz: 0.013,
            zx: 0.013,
            zy: 0.013,
        };
        s.gyroscope.g_sensitivity_dps_per_g = [0.0016; 3];
        Sigma {
            accelerometer: s.accelerometer,
            gyroscope: s.gyroscope,
        }
    }

    #[test]
    fn example_spec_passes_the_thesis_imu_and_fails_a_doubled_accel_x_bias() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/spec-imu100.toml");
        let spec = Spec::load(&path).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(spec.product, "IMU-100");
        let mut cal = Calibration::thesis_table6();
        cal.sigma = Some(thesis_sigma());
        let ver = good_verification();
        let j = spec.evaluate(&cal, &ver);
        assert!(j.pass, "{:?}", j.violations().map(Check::describe).collect::<Vec<_>>());
        // Every kind is exercised, every named value of Table 6 is checked at least once.
        for kind in [LimitKind::Parameter, LimitKind::Sigma, LimitKind::Residual] {
            assert!(j.checks.iter().any(|c| c.kind == kind), "{kind:?}");
        }
        for (name, _) in cal.named_values() {
            assert!(
                j.checks
                    .iter()
                    .any(|c| c.kind == LimitKind::Parameter && c.name == name),
                "{name}"
            );
        }
        // Comfortably: each value uses at most 80 % of its limit's room.
        for (limit, c) in spec.limits.iter().flat_map(|l| {
            j.checks
                .iter()
                .filter(move |c| c.kind == l.kind && (c.name == l.key || parameter_group(&c.name) == l.key))
                .map(move |c| (l, c))
        }) {
            if let Some(a) = limit.max_abs {
                assert!(c.value.abs() <= 0.8 * a, "{}", c.describe());
            }
            if let Some(hi) = limit.max {
                let lo = limit.min.unwrap_or(0.0);
                assert!(c.value <= lo + 0.8 * (hi - lo), "{}", c.describe());
            }
            if let Some(lo) = limit.min {
                let hi = limit.max.unwrap_or(f64::INFINITY);
                assert!(
                    c.value >= lo + 0.2 * (hi - lo).min(lo.abs().max(1.0)),
                    "{}",
                    c.describe()
                );
            }
        }

        // Table 6 as it stands, without σ: only the sigma checks fail, each of them.
        let j = spec.evaluate(&Calibration::thesis_table6(), &ver);
        assert!(j.violations().all(|c| c.kind == LimitKind::Sigma && !c.measured()));
        assert_eq!(
            j.violations().count(),
            j.checks.iter().filter(|c| c.kind == LimitKind::Sigma).count()
        );

        let mut doubled = cal;
        doubled.accelerometer.bias_mg[0] *= 2.0;
        let j = spec.evaluate(&doubled, &ver);
        assert_eq!(failed(&j), ["accelerometer.bias_mg.x"]);
        assert_eq!(j.result(), "FAIL");
        assert_eq!(
            j.violations().next().unwrap().describe(),
            "accelerometer.bias_mg.x = 699.3 mg: limit |value| ≤ 500 mg"
        );
    }
}
