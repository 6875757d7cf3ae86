//! The CSV importer: `csv::parse` (samples grouped by the six-position procedure's steps) and
//! `csv::parse_series` (one uniformly sampled series at 1 kHz), fed arbitrary bytes.
//!
//! Invariants beyond "no panic": an error is a CSV error naming the file and a line (≥ 1); grouped data
//! come in increasing step order, only for steps that exist, carry that step's reference inputs, and hold
//! as many finite gyro as accel samples; a series is non-empty, finite, and its time steps lie within half
//! a sample period of 1 ms.
#![no_main]

use libfuzzer_sys::fuzz_target;
use ratectl_procedures::procedure::csv::{parse, parse_series};
use ratectl_procedures::procedure::{six_position, Context};
use ratectl_procedures::Error;

const NAME: &str = "fuzz.csv";
const RATE_HZ: f64 = 1000.0;

fn check_error(e: &Error) {
    match e {
        Error::Csv { path, line, .. } => {
            assert_eq!(path, NAME);
            assert!(*line >= 1, "error names line 0: {e}");
        }
        other => panic!("not a CSV error: {other}"),
    }
}

fuzz_target!(|data: &[u8]| {
    let procedure = six_position(&Context::default());
    match parse(data, NAME, &procedure) {
        Ok(steps) => {
            let mut prev = 0;
            for s in &steps {
                assert!(s.index > prev, "steps out of order");
                prev = s.index;
                let want = procedure.step(s.index).expect("an existing step");
                assert_eq!(
                    (s.kind, s.specific_force_g, s.angular_rate_dps),
                    (want.kind, want.specific_force_g, want.angular_rate_dps)
                );
                assert!(!s.stats.is_empty());
                assert!(s.stats.mean().iter().all(|v| v.is_finite()));
            }
        }
        Err(e) => check_error(&e),
    }
    match parse_series(data, NAME, RATE_HZ) {
        Ok(s) => {
            assert!(!s.t_s.is_empty());
            assert_eq!((s.t_s.len(), s.t_s.len()), (s.gyro_dps.len(), s.accel_g.len()));
            assert!(s.t_s.iter().all(|t| t.is_finite()));
            assert!(s.gyro_dps.iter().chain(&s.accel_g).flatten().all(|v| v.is_finite()));
            for w in s.t_s.windows(2) {
                let dt = w[1] - w[0];
                assert!(
                    dt > 0.0 && (dt - 1.0 / RATE_HZ).abs() <= 0.5 / RATE_HZ,
                    "t_s {} then {}",
                    w[0],
                    w[1]
                );
            }
        }
        Err(e) => check_error(&e),
    }
});
