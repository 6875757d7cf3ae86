//! Offline input: samples recorded by other systems, as CSV with the header
//! `t_s,step,gx_dps,gy_dps,gz_dps,ax_g,ay_g,az_g`. `step` is the procedure's step index; 0 marks samples
//! outside any dwell, which are skipped. The noise analyses read the same file as one series ([`read_series`]),
//! ignoring `step`.

use crate::estimate::dwell::DwellStats;
use crate::estimate::fit::StepData;
use crate::procedure::Procedure;
use crate::{Error, Result};
use std::path::Path;

pub const HEADER: [&str; 8] = ["t_s", "step", "gx_dps", "gy_dps", "gz_dps", "ax_g", "ay_g", "az_g"];

/// Reads the CSV into one [`StepData`] per procedure step that has samples, in step order.
pub fn read(path: &Path, procedure: &Procedure) -> Result<Vec<StepData>> {
    let name = path.display().to_string();
    let file = std::fs::File::open(path).map_err(|e| Error::Io(name.clone(), e))?;
    parse(file, &name, procedure)
}

pub fn parse(input: impl std::io::Read, name: &str, procedure: &Procedure) -> Result<Vec<StepData>> {
    // The dwell's samples are collected first: its blocks (see [`DwellStats`]) are cut from its length.
    type Rows = (StepData, Vec<[f64; 3]>, Vec<[f64; 3]>);
    let mut steps: Vec<Option<Rows>> = vec![None; procedure.steps.len()];
    for_each_row(input, name, |row| {
        if row.step == 0 {
            return Ok(());
        }
        let Some(s) = procedure.step(row.step) else {
            return Err(csv_error(
                name,
                row.line,
                format!(
                    "step {} does not exist: procedure '{}' has steps 1 to {}",
                    row.step,
                    procedure.name,
                    procedure.steps.len()
                ),
            ));
        };
        let slot = steps[row.step as usize - 1].get_or_insert_with(|| {
            let data = StepData {
                index: s.index,
                kind: s.kind,
                specific_force_g: s.specific_force_g,
                angular_rate_dps: s.angular_rate_dps,
                first_sample: (row.t_s * procedure.sample_rate_hz).round().max(0.0) as u64,
                stats: DwellStats::new(0),
            };
            (data, Vec::new(), Vec::new())
        });
        slot.1.push(row.gyro_dps);
        slot.2.push(row.accel_g);
        Ok(())
    })?;
    Ok(steps
        .into_iter()
        .flatten()
        .map(|(data, gyro, accel)| StepData {
            stats: DwellStats::from_samples(&gyro, &accel),
            ..data
        })
        .collect())
}

/// Every row of a CSV as one uniformly sampled series, for the noise analyses: the `step` column is
/// ignored, and `t_s` must increase by about `1/rate_hz` from row to row.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Series {
    pub t_s: Vec<f64>,
    pub gyro_dps: Vec<[f64; 3]>,
    pub accel_g: Vec<[f64; 3]>,
}

pub fn read_series(path: &Path, rate_hz: f64) -> Result<Series> {
    let name = path.display().to_string();
    let file = std::fs::File::open(path).map_err(|e| Error::Io(name.clone(), e))?;
    parse_series(std::io::BufReader::new(file), &name, rate_hz)
}

pub fn parse_series(input: impl std::io::Read, name: &str, rate_hz: f64) -> Result<Series> {
    if !(rate_hz.is_finite() && rate_hz > 0.0) {
        return Err(Error::Analysis(format!(
            "--rate-hz must be a positive number, got {rate_hz}"
        )));
    }
    let dt = 1.0 / rate_hz;
    let mut out = Series::default();
    for_each_row(input, name, |row| {
        if let Some(&prev) = out.t_s.last() {
            let step = row.t_s - prev;
            if step <= 0.0 {
                return Err(csv_error(
                    name,
                    row.line,
                    format!("t_s is not increasing: {} after {prev}", row.t_s),
                ));
            }
            // A sample period off by half or more is a gap or a wrong --rate-hz, not jitter.
            if (step - dt).abs() > 0.5 * dt {
                return Err(csv_error(
                    name,
                    row.line,
                    format!(
                        "t_s steps by {step} s after {prev}, but --rate-hz {rate_hz} means {dt} s: the series must be \
                         uniformly sampled without gaps"
                    ),
                ));
            }
        }
        out.t_s.push(row.t_s);
        out.gyro_dps.push(row.gyro_dps);
        out.accel_g.push(row.accel_g);
        Ok(())
    })?;
    if out.t_s.is_empty() {
        return Err(csv_error(name, 2, "no data rows".into()));
    }
    Ok(out)
}

struct Row {
    line: usize,
    t_s: f64,
    step: u32,
    gyro_dps: [f64; 3],
    accel_g: [f64; 3],
}

fn csv_error(name: &str, line: usize, message: String) -> Error {
    Error::Csv {
        path: name.to_string(),
        line,
        message,
    }
}

/// Checks the header, then parses each row into numbers (finite, or an error naming line and column).
fn for_each_row(input: impl std::io::Read, name: &str, mut f: impl FnMut(Row) -> Result<()>) -> Result<()> {
    let err = |line: usize, message: String| csv_error(name, line, message);
    let mut reader = csv::ReaderBuilder::new()
        .has_headers(true)
        .trim(csv::Trim::All)
        .from_reader(input);
    let header = reader.headers().map_err(|e| err(1, e.to_string()))?.clone();
    if header.iter().collect::<Vec<_>>() != HEADER {
        return Err(err(
            1,
            format!(
                "header is '{}', expected '{}'",
                header.iter().collect::<Vec<_>>().join(","),
                HEADER.join(",")
            ),
        ));
    }
    for record in reader.records() {
        let record = record.map_err(|e| {
            let line = e.position().map(|p| p.line() as usize).unwrap_or(0);
            err(line, e.to_string())
        })?;
        let line = record.position().map(|p| p.line() as usize).unwrap_or(0);
        let num = |i: usize| -> Result<f64> {
            let v = &record[i];
            v.parse::<f64>().ok().filter(|x| x.is_finite()).ok_or_else(|| {
                err(
                    line,
                    format!("column {} ({}) is '{v}', not a finite number", i + 1, HEADER[i]),
                )
            })
        };
        let step: u32 = record[1]
            .parse()
            .map_err(|_| err(line, format!("column 2 (step) is '{}', not a step index", &record[1])))?;
        let v: Vec<f64> = (2..8).map(num).collect::<Result<_>>()?;
        f(Row {
            line,
            t_s: num(0)?,
            step,
            gyro_dps: [v[0], v[1], v[2]],
            accel_g: [v[3], v[4], v[5]],
        })?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::procedure::{six_position, Context};

    fn p() -> Procedure {
        six_position(&Context::default())
    }

    #[test]
    fn rows_are_grouped_by_step_and_step_zero_is_skipped() {
        let text = "t_s,step,gx_dps,gy_dps,gz_dps,ax_g,ay_g,az_g\n0,0,9,9,9,9,9,9\n0.001,2,1,2,3,0.1,0.2,1.0\n0.002,2,1,2,3,0.1,0.2,1.0\n0.003,1,0,0,0,0,0,1\n";
        let d = parse(text.as_bytes(), "x.csv", &p()).unwrap();
        assert_eq!(
            d.iter().map(|s| (s.index, s.samples())).collect::<Vec<_>>(),
            [(1, 1), (2, 2)]
        );
        assert_eq!(d[1].mean_accel_g(), nalgebra::Vector3::new(0.1, 0.2, 1.0));
    }

    #[test]
    fn malformed_rows_name_their_line() {
        let text = "t_s,step,gx_dps,gy_dps,gz_dps,ax_g,ay_g,az_g\n0,1,0,0,0,0,0,1\n0.1,1,0,abc,0,0,0,1\n";
        let e = parse(text.as_bytes(), "x.csv", &p()).unwrap_err().to_string();
        assert!(
            e.starts_with("x.csv:3: ") && e.contains("gy_dps") && e.contains("abc"),
            "{e}"
        );
        let short = "t_s,step,gx_dps,gy_dps,gz_dps,ax_g,ay_g,az_g\n0,1,0,0,0,0,0,1\n0,1,0,0\n";
        let e = parse(short.as_bytes(), "x.csv", &p()).unwrap_err().to_string();
        assert!(e.starts_with("x.csv:3: "), "{e}");
        let bad_step = "t_s,step,gx_dps,gy_dps,gz_dps,ax_g,ay_g,az_g\n0,99,0,0,0,0,0,1\n";
        let e = parse(bad_step.as_bytes(), "x.csv", &p()).unwrap_err().to_string();
        assert!(e.starts_with("x.csv:2: ") && e.contains("step 99"), "{e}");
        let e = parse("t,step\n".as_bytes(), "x.csv", &p()).unwrap_err().to_string();
        assert!(e.starts_with("x.csv:1: ") && e.contains("expected"), "{e}");
    }

    #[test]
    fn series_keep_every_row_and_refuse_bad_time_columns() {
        let ok = "t_s,step,gx_dps,gy_dps,gz_dps,ax_g,ay_g,az_g\n0.000,0,1,2,3,4,5,6\n0.001,7,1,2,3,4,5,7\n";
        let s = parse_series(ok.as_bytes(), "n.csv", 1000.0).unwrap();
        assert_eq!(s.t_s, vec![0.0, 0.001]);
        assert_eq!(s.accel_g[1], [4.0, 5.0, 7.0]);
        let back = "t_s,step,gx_dps,gy_dps,gz_dps,ax_g,ay_g,az_g\n0.002,0,1,2,3,4,5,6\n0.001,0,1,2,3,4,5,6\n";
        let e = parse_series(back.as_bytes(), "n.csv", 1000.0).unwrap_err().to_string();
        assert!(e.starts_with("n.csv:3: ") && e.contains("not increasing"), "{e}");
        let gap = "t_s,step,gx_dps,gy_dps,gz_dps,ax_g,ay_g,az_g\n0,0,1,2,3,4,5,6\n0.005,0,1,2,3,4,5,6\n";
        let e = parse_series(gap.as_bytes(), "n.csv", 1000.0).unwrap_err().to_string();
        assert!(e.starts_with("n.csv:3: ") && e.contains("uniformly"), "{e}");
        let nan = "t_s,step,gx_dps,gy_dps,gz_dps,ax_g,ay_g,az_g\n0,0,1,NaN,3,4,5,6\n";
        let e = parse_series(nan.as_bytes(), "n.csv", 1000.0).unwrap_err().to_string();
        assert!(e.starts_with("n.csv:2: ") && e.contains("gy_dps"), "{e}");
        assert!(parse_series(ok.as_bytes(), "n.csv", 0.0).is_err());
    }
}
