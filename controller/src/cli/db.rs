//! `ratectl db`: reading the results database that production runs store every calibration in (see
//! docs/src/guide/results-database.md): list records by unit, product, time and result; one unit's history; a
//! parameter's spread and trend across a product's units, with a plot; a CSV export, one row per record per
//! parameter.

use crate::output::plot::{self, Figure, Series, Style};
use anyhow::{bail, Context as _, Result};
use clap::{Args, Subcommand};
use ratectl_results::{Filter, ResultsError, Store, StoredRecord, TrendPoint, RESULTS};
use std::fmt::Write as _;
use std::io::Write as _;
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Args, Debug)]
pub struct DbArgs {
    /// The results database: `sqlite://FILE` (or a bare path), or `postgres://USER:PASSWORD@HOST[:PORT]/DB`.
    /// Default: the config's `[results] database`, else `sqlite://ratectl-results.db`.
    #[arg(long, global = true, value_name = "URL")]
    pub database: Option<String>,
    #[command(subcommand)]
    pub command: DbCommand,
}

impl DbArgs {
    /// The database to read: `--database`, else the configured one, else [`ratectl_results::DEFAULT_URL`].
    pub fn database_url(&self, configured: Option<&str>) -> String {
        self.database
            .clone()
            .or_else(|| configured.map(str::to_string))
            .unwrap_or_else(|| ratectl_results::DEFAULT_URL.to_string())
    }
}

/// Which records: every option narrows the selection.
#[derive(Args, Debug, Default)]
pub struct FilterArgs {
    /// Only this unit.
    #[arg(long, value_name = "SERIAL")]
    pub serial: Option<String>,
    /// Only this product.
    #[arg(long, value_name = "PRODUCT")]
    pub product: Option<String>,
    /// From this time on: a date `YYYY-MM-DD` (from its start) or an RFC 3339 time.
    #[arg(long, value_name = "DATE")]
    pub since: Option<String>,
    /// Up to this time, inclusive: a date `YYYY-MM-DD` (to its end) or an RFC 3339 time.
    #[arg(long, value_name = "DATE")]
    pub until: Option<String>,
    /// Only this result: PASS, FAIL, or NONE (calibrated without a spec).
    #[arg(long, value_name = "PASS|FAIL|NONE")]
    pub result: Option<String>,
}

#[derive(Subcommand, Debug)]
pub enum DbCommand {
    /// The stored calibrations, oldest first.
    List {
        #[command(flatten)]
        filter: FilterArgs,
        /// The records as JSON (every field, the parameters and the verification included).
        #[arg(long)]
        json: bool,
    },
    /// One unit's history: every calibration, its result and violations, its key parameters.
    Show {
        serial: String,
        /// Every parameter, not only the biases and scale factors.
        #[arg(long)]
        all: bool,
        #[arg(long)]
        json: bool,
    },
    /// One parameter across a product's units: count, mean, standard deviation, extremes, and each value.
    Trend {
        /// A parameter name as stored, e.g. accelerometer.bias_mg.x.
        param: String,
        #[arg(long, value_name = "PRODUCT")]
        product: String,
        /// Draw value ± σ against time (`.svg` or `.png`).
        #[arg(long, value_name = "FILE")]
        plot: Option<PathBuf>,
        #[arg(long)]
        json: bool,
    },
    /// Every record, one CSV row per record per parameter (columns: see docs/src/guide/results-database.md).
    Export {
        /// Write CSV (the one format so far; required so that scripts say what they expect).
        #[arg(long, required = true)]
        csv: bool,
        #[command(flatten)]
        filter: FilterArgs,
        /// Write to this file instead of stdout.
        #[arg(long, value_name = "FILE")]
        out: Option<PathBuf>,
    },
}

/// The export's columns, in order.
pub const CSV_HEADER: [&str; 16] = [
    "id",
    "serial",
    "unit",
    "product",
    "station",
    "operator",
    "time_utc",
    "procedure",
    "result",
    "violations",
    "recording_path",
    "recording_sha256",
    "certificate_path",
    "parameter",
    "value",
    "sigma",
];

pub async fn run(args: DbArgs, database_url: &str) -> Result<ExitCode> {
    // Reading only: a SQLite file that is not there is a mistyped path, not a new database.
    let store = Store::open_existing(database_url).await?;
    let out = match args.command {
        DbCommand::List { filter, json } => list(&store, &filter, json).await,
        DbCommand::Show { serial, all, json } => show(&store, &serial, all, json).await,
        DbCommand::Trend {
            param,
            product,
            plot,
            json,
        } => trend(&store, &param, &product, plot, json).await,
        DbCommand::Export { csv: _, filter, out } => export(&store, &filter, out).await,
    };
    store.close().await;
    out.map(|()| ExitCode::SUCCESS)
}

impl FilterArgs {
    fn filter(&self) -> Result<Filter> {
        let result = match &self.result {
            Some(r) if RESULTS.contains(&r.to_ascii_uppercase().as_str()) => Some(r.to_ascii_uppercase()),
            Some(r) => bail!("--result {r:?}: expected PASS, FAIL or NONE"),
            None => None,
        };
        Ok(Filter {
            serial: self.serial.clone(),
            product: self.product.clone(),
            since_utc: self.since.clone(),
            until_utc: self.until.clone(),
            result,
        })
    }

    fn describe(&self) -> String {
        let parts: Vec<String> = [
            ("serial", &self.serial),
            ("product", &self.product),
            ("since", &self.since),
            ("until", &self.until),
            ("result", &self.result),
        ]
        .iter()
        .filter_map(|(k, v)| v.as_ref().map(|v| format!("--{k} {v}")))
        .collect();
        if parts.is_empty() {
            String::new()
        } else {
            format!(" matching {}", parts.join(" "))
        }
    }
}

/// The store's records for a filter, a bad `--since`/`--until` named as the option.
async fn select(store: &Store, f: &FilterArgs) -> Result<Vec<StoredRecord>> {
    match store.list(&f.filter()?).await {
        Err(ResultsError::BadFilter { field, value, expected }) => bail!("--{field} {value:?}: expected {expected}"),
        r => Ok(r?),
    }
}

fn print_json(v: &impl serde::Serialize) -> Result<()> {
    println!("{}", serde_json::to_string_pretty(v)?);
    Ok(())
}

/// A number for a table: six significant-ish decimals, exponent form where that would hide the value.
fn num(v: f64) -> String {
    let a = v.abs();
    if a != 0.0 && !(1e-3..1e7).contains(&a) {
        format!("{v:.6e}")
    } else {
        format!("{v:.6}")
    }
}

fn value_sigma(v: f64, s: Option<f64>) -> String {
    match s {
        Some(s) => format!("{} ± {}", num(v), num(s)),
        None => num(v),
    }
}

/// Rows as left-aligned columns under a header.
fn table(header: &[&str], rows: &[Vec<String>]) -> String {
    let mut widths: Vec<usize> = header.iter().map(|h| h.chars().count()).collect();
    for r in rows {
        for (w, c) in widths.iter_mut().zip(r) {
            *w = (*w).max(c.chars().count());
        }
    }
    let mut s = String::new();
    let line = |s: &mut String, cells: &mut dyn Iterator<Item = &str>| {
        let cells: Vec<String> = cells.zip(&widths).map(|(c, w)| format!("{c:<w$}")).collect();
        let _ = writeln!(s, "{}", cells.join("  ").trim_end());
    };
    line(&mut s, &mut header.iter().copied());
    for r in rows {
        line(&mut s, &mut r.iter().map(String::as_str));
    }
    s
}

/// "1 unit", "2 units".
fn count(n: usize, what: &str) -> String {
    format!("{n} {what}{}", if n == 1 { "" } else { "s" })
}

fn tally(records: &[StoredRecord]) -> String {
    let n = |r: &str| records.iter().filter(|s| s.record.result == r).count();
    format!(
        "{}: {} PASS, {} FAIL, {} NONE",
        count(records.len(), "record"),
        n("PASS"),
        n("FAIL"),
        n("NONE")
    )
}

async fn list(store: &Store, f: &FilterArgs, json: bool) -> Result<()> {
    let records = select(store, f).await?;
    if json {
        return print_json(&records);
    }
    if records.is_empty() {
        println!("no records{} in {}", f.describe(), store.url());
        return Ok(());
    }
    let rows: Vec<Vec<String>> = records
        .iter()
        .map(|s| {
            let r = &s.record;
            vec![
                s.id.to_string(),
                r.time_utc.clone(),
                r.serial.clone(),
                r.product.clone(),
                r.unit.clone(),
                r.station.clone(),
                r.operator.clone(),
                r.procedure.clone(),
                r.result.clone(),
                r.violations.len().to_string(),
            ]
        })
        .collect();
    let header = [
        "ID",
        "TIME (UTC)",
        "SERIAL",
        "PRODUCT",
        "UNIT",
        "STATION",
        "OPERATOR",
        "PROCEDURE",
        "RESULT",
        "VIOLATIONS",
    ];
    print!("{}", table(&header, &rows));
    println!("{}", tally(&records));
    Ok(())
}

/// The parameters `show` prints unless `--all`: biases and scale factors, the ones a spec mostly limits.
fn is_key(name: &str) -> bool {
    name.contains(".bias_") || name.contains(".scale_factor_ppm.")
}

async fn show(store: &Store, serial: &str, all: bool, json: bool) -> Result<()> {
    let records = store.history(serial).await?;
    if json {
        return print_json(&records);
    }
    if records.is_empty() {
        println!("no records of unit {serial} in {}", store.url());
        return Ok(());
    }
    let mut s = String::new();
    let _ = writeln!(s, "unit {serial}: {}", tally(&records));
    for st in &records {
        let r = &st.record;
        let _ = writeln!(
            s,
            "\n#{} {}  {}  {}  product {}  unit {}  station {}  operator {}  procedure {}",
            st.id, r.time_utc, r.result, r.serial, r.product, r.unit, r.station, r.operator, r.procedure
        );
        for v in &r.violations {
            let _ = writeln!(s, "  violation: {v}");
        }
        let _ = writeln!(s, "  recording: {} (sha256 {})", r.recording_path, r.recording_sha256);
        if let Some(c) = &r.certificate_path {
            let _ = writeln!(s, "  certificate: {c}");
        }
        let shown: Vec<_> = r.parameters.iter().filter(|p| all || is_key(&p.name)).collect();
        // A record whose names are not the usual ones still shows its parameters.
        let shown = if shown.is_empty() {
            r.parameters.iter().collect()
        } else {
            shown
        };
        let width = shown.iter().map(|p| p.name.len()).max().unwrap_or(0);
        for p in shown {
            let _ = writeln!(s, "  {:<width$}  {}", p.name, value_sigma(p.value, p.sigma));
        }
        if !all && r.parameters.iter().any(|p| !is_key(&p.name)) {
            let _ = writeln!(s, "  ({} parameters in all: --all shows them)", r.parameters.len());
        }
    }
    print!("{s}");
    Ok(())
}

/// The statistics `trend` reports, over every calibration of the product (a unit calibrated twice counts twice).
#[derive(Debug, serde::Serialize)]
struct TrendSummary<'a> {
    parameter: &'a str,
    product: &'a str,
    count: usize,
    units: usize,
    mean: f64,
    /// The sample standard deviation (n − 1); null for one value.
    std: Option<f64>,
    min: f64,
    min_serial: &'a str,
    max: f64,
    max_serial: &'a str,
    points: &'a [TrendPoint],
}

fn summarize<'a>(parameter: &'a str, product: &'a str, points: &'a [TrendPoint]) -> TrendSummary<'a> {
    let n = points.len();
    let mean = points.iter().map(|p| p.value).sum::<f64>() / n as f64;
    let std = (n > 1).then(|| (points.iter().map(|p| (p.value - mean).powi(2)).sum::<f64>() / (n - 1) as f64).sqrt());
    let by_value = |a: &&TrendPoint, b: &&TrendPoint| a.value.total_cmp(&b.value);
    let lo = points.iter().min_by(by_value).expect("not empty");
    let hi = points.iter().max_by(by_value).expect("not empty");
    let mut serials: Vec<&str> = points.iter().map(|p| p.serial.as_str()).collect();
    serials.sort_unstable();
    serials.dedup();
    TrendSummary {
        parameter,
        product,
        count: n,
        units: serials.len(),
        mean,
        std,
        min: lo.value,
        min_serial: &lo.serial,
        max: hi.value,
        max_serial: &hi.serial,
        points,
    }
}

async fn trend(store: &Store, param: &str, product: &str, plot_path: Option<PathBuf>, json: bool) -> Result<()> {
    let products = store.products().await?;
    if !products.iter().any(|p| p == product) {
        if json {
            return print_json(&serde_json::json!({"parameter": param, "product": product, "count": 0, "points": []}));
        }
        let known = if products.is_empty() {
            "none".to_string()
        } else {
            products.join(", ")
        };
        println!(
            "no records of product {product} in {} (products stored: {known})",
            store.url()
        );
        return Ok(());
    }
    let names = store.parameter_names(Some(product)).await?;
    if !names.iter().any(|n| n == param) {
        let closest = names.iter().min_by_key(|n| strsim::levenshtein(param, n));
        let hint = match closest {
            Some(c) if strsim::levenshtein(param, c) <= param.len() / 3 + 2 => format!("did you mean '{c}'? "),
            _ => String::new(),
        };
        bail!(
            "unknown parameter '{param}' for product {product}: {hint}its records have {}",
            names.join(", ")
        );
    }
    let points = store.trend(param, product).await?;
    let summary = summarize(param, product, &points);
    if let Some(path) = &plot_path {
        plot::draw(&trend_figure(&summary)?, path).with_context(|| format!("--plot {}", path.display()))?;
    }
    if json {
        return print_json(&summary);
    }
    let mut s = String::new();
    let _ = writeln!(
        s,
        "{param} of {product}: {} calibrations of {} units",
        summary.count, summary.units
    );
    let _ = writeln!(s, "  mean  {}", num(summary.mean));
    let _ = writeln!(s, "  std   {}", summary.std.map_or("- (one value)".to_string(), num));
    let _ = writeln!(s, "  min   {}  ({})", num(summary.min), summary.min_serial);
    let _ = writeln!(s, "  max   {}  ({})", num(summary.max), summary.max_serial);
    let rows: Vec<Vec<String>> = points
        .iter()
        .map(|p| {
            vec![
                p.time_utc.clone(),
                p.serial.clone(),
                num(p.value),
                p.sigma.map_or("-".to_string(), num),
            ]
        })
        .collect();
    s.push('\n');
    s.push_str(&table(&["TIME (UTC)", "SERIAL", "VALUE", "SIGMA"], &rows));
    if let Some(path) = &plot_path {
        let _ = writeln!(s, "plot: {}", path.display());
    }
    print!("{s}");
    Ok(())
}

/// Value against days since the first calibration, a ±σ bar on each that has σ, the mean dashed.
fn trend_figure(t: &TrendSummary) -> Result<Figure> {
    let us = |p: &TrendPoint| {
        ratectl_results::time_us(&p.time_utc)
            .with_context(|| format!("record of {}: time {:?} is not RFC 3339", p.serial, p.time_utc))
    };
    let t0 = us(&t.points[0])?;
    let x = t
        .points
        .iter()
        .map(|p| Ok((us(p)? - t0) as f64 / 86_400e6))
        .collect::<Result<Vec<f64>>>()?;
    let y: Vec<f64> = t.points.iter().map(|p| p.value).collect();
    // The bars are one line series broken by NaN (plot.rs starts a new run at a non-finite point): a vertical
    // segment per point. A band would join the units' points as if they were one signal.
    let (mut bar_x, mut bar_y) = (Vec::new(), Vec::new());
    for (p, &xi) in t.points.iter().zip(&x) {
        if let Some(s) = p.sigma {
            bar_x.extend([xi, xi, f64::NAN]);
            bar_y.extend([p.value - s, p.value + s, f64::NAN]);
        }
    }
    let x_end = x.last().copied().unwrap_or(0.0);
    let mut series = Vec::new();
    if !bar_x.is_empty() {
        series.push(Series {
            label: "± σ".into(),
            x: bar_x,
            y: bar_y,
            band: None,
            style: Style::Line,
        });
    }
    series.push(Series {
        label: "value".into(),
        x,
        y,
        band: None,
        style: Style::Points,
    });
    series.push(Series {
        label: format!("mean {}", num(t.mean)),
        x: vec![0.0, x_end],
        y: vec![t.mean, t.mean],
        band: None,
        style: Style::Dashed,
    });
    Ok(Figure {
        title: format!(
            "{} of {} ({} units, {} calibrations)",
            t.parameter, t.product, t.units, t.count
        ),
        x_label: format!("days since {}", t.points[0].time_utc),
        y_label: t.parameter.to_string(),
        log_x: false,
        log_y: false,
        series,
    })
}

async fn export(store: &Store, f: &FilterArgs, out: Option<PathBuf>) -> Result<()> {
    let records = select(store, f).await?;
    let sink: Box<dyn std::io::Write> = match &out {
        Some(path) => Box::new(std::fs::File::create(path).with_context(|| format!("--out {}", path.display()))?),
        None => Box::new(std::io::stdout().lock()),
    };
    let mut w = csv::Writer::from_writer(sink);
    w.write_record(CSV_HEADER)?;
    // Floats as Rust's shortest text that reads back to the same double (`{:?}`: 0.1, 1e-300, 35.0).
    for s in &records {
        let r = &s.record;
        let head = [
            s.id.to_string(),
            r.serial.clone(),
            r.unit.clone(),
            r.product.clone(),
            r.station.clone(),
            r.operator.clone(),
            r.time_utc.clone(),
            r.procedure.clone(),
            r.result.clone(),
            r.violations.join("; "),
            r.recording_path.clone(),
            r.recording_sha256.clone(),
            r.certificate_path.clone().unwrap_or_default(),
        ];
        if r.parameters.is_empty() {
            // Still one row, so that no record is missing from the export.
            w.write_record(head.iter().map(String::as_str).chain(["", "", ""]))?;
        }
        for p in &r.parameters {
            let value = format!("{:?}", p.value);
            let sigma = p.sigma.map(|s| format!("{s:?}")).unwrap_or_default();
            w.write_record(head.iter().map(String::as_str).chain([p.name.as_str(), &value, &sigma]))?;
        }
    }
    let what = out.as_ref().map_or("stdout".to_string(), |p| p.display().to_string());
    w.flush().with_context(|| format!("writing {what}"))?;
    if records.is_empty() {
        eprintln!("no records{} in {}: wrote the header only", f.describe(), store.url());
    } else if let Some(path) = &out {
        let rows: usize = records.iter().map(|s| s.record.parameters.len().max(1)).sum();
        eprintln!("wrote {} ({} records, {rows} rows)", path.display(), records.len());
    }
    std::io::stderr().flush().ok();
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn trend_statistics_match_hand_computation() {
        let p = |serial: &str, value: f64| TrendPoint {
            serial: serial.into(),
            time_utc: "2026-12-01T00:00:00Z".into(),
            value,
            sigma: None,
        };
        // 2, 4, 4, 4, 5, 5, 7, 9: mean 5, sum of squares 32, sample std sqrt(32 / 7).
        let points: Vec<TrendPoint> = [2.0, 4.0, 4.0, 4.0, 5.0, 5.0, 7.0, 9.0]
            .iter()
            .enumerate()
            .map(|(i, &v)| p(&format!("SN{}", i % 5), v))
            .collect();
        let s = summarize("x", "P", &points);
        assert_eq!((s.count, s.units, s.mean, s.min, s.max), (8, 5, 5.0, 2.0, 9.0));
        assert!((s.std.unwrap() - (32.0_f64 / 7.0).sqrt()).abs() < 1e-15);
        assert_eq!((s.min_serial, s.max_serial), ("SN0", "SN2"));
        assert_eq!(summarize("x", "P", &points[..1]).std, None);
    }

    #[test]
    fn a_bad_result_is_named() {
        let f = FilterArgs {
            result: Some("maybe".into()),
            ..FilterArgs::default()
        };
        assert!(f
            .filter()
            .unwrap_err()
            .to_string()
            .contains("--result \"maybe\": expected PASS, FAIL or NONE"));
        let f = FilterArgs {
            result: Some("fail".into()),
            ..FilterArgs::default()
        };
        assert_eq!(f.filter().unwrap().result.as_deref(), Some("FAIL"));
    }
}
