//! Offline input: samples recorded by other systems, as CSV with the header
//! `t_s,step,gx_dps,gy_dps,gz_dps,ax_g,ay_g,az_g`. `step` is the procedure's step index; 0 marks samples
//! outside any dwell, which are skipped.

use crate::fit::StepData;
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
    let err = |line: usize, message: String| Error::Csv {
        path: name.to_string(),
        line,
        message,
    };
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
    let mut steps: Vec<Option<StepData>> = vec![None; procedure.steps.len()];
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
        let vals: Vec<f64> = (2..8).map(num).collect::<Result<_>>()?;
        num(0)?;
        if step == 0 {
            continue;
        }
        let Some(s) = procedure.step(step) else {
            return Err(err(
                line,
                format!(
                    "step {step} does not exist: procedure '{}' has steps 1 to {}",
                    procedure.name,
                    procedure.steps.len()
                ),
            ));
        };
        let slot = steps[step as usize - 1].get_or_insert_with(|| StepData {
            index: s.index,
            kind: s.kind,
            specific_force_g: s.specific_force_g,
            angular_rate_dps: s.angular_rate_dps,
            gyro_dps: Vec::new(),
            accel_g: Vec::new(),
        });
        slot.gyro_dps.push([vals[0], vals[1], vals[2]]);
        slot.accel_g.push([vals[3], vals[4], vals[5]]);
    }
    Ok(steps.into_iter().flatten().collect())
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
            d.iter().map(|s| (s.index, s.gyro_dps.len())).collect::<Vec<_>>(),
            [(1, 1), (2, 2)]
        );
        assert_eq!(d[1].accel_g[0], [0.1, 0.2, 1.0]);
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
}
