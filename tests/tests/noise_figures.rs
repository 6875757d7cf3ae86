//! With the thesis noise (Table 7), the estimates land within the thesis's error magnitudes (Tables 8, 9).
//! Eight seeded runs of `ratectl run thesis --sim`, errors pooled per parameter group. The same runs check
//! that the σ the fit reports (GLS under the simulator's noise model) is honest: errors over σ have an RMS
//! near 1.

use ratectl_tests::{flatten, flatten_params, group_rms_vs_thesis, json_stdout, ratectl, rms, Flat, MAGNITUDE};

#[test]
fn eight_noisy_runs_land_within_the_thesis_error_magnitudes() {
    let dir = tempfile::tempdir().unwrap();
    let mut normalised: Vec<f64> = Vec::new();
    let runs: Vec<(Flat, Flat)> = (1..=8)
        .map(|seed| {
            let rec = dir.path().join(format!("s{seed}.mcap"));
            let out = ratectl(&[
                "run",
                "thesis",
                "--sim",
                "--seed",
                &seed.to_string(),
                "--time-scale",
                "100",
                "--record",
                rec.to_str().unwrap(),
                "--json",
            ]);
            let doc = json_stdout(&out);
            assert_eq!(doc["fit"]["sigma_source"]["kind"], "noise-model");
            let (est, truth) = (flatten_params(&doc["calibration"]), flatten(&doc["truth"]));
            let sigma = flatten(&doc["calibration"]["sigma"]);
            for ((e, t), s) in est.iter().zip(&truth).zip(&sigma) {
                assert_eq!((&e.0, &t.0), (&s.0, &s.0));
                normalised.push((e.1 - t.1) / s.1);
            }
            (est, truth)
        })
        .collect();
    // 216 normalised errors: their RMS is 1 within ±0.1 at 2σ when σ is right.
    let z = rms(normalised.iter().copied());
    eprintln!("RMS of error/σ over {} parameters × runs: {z:.3}", normalised.len());
    assert!(
        (0.75..1.3).contains(&z),
        "error/σ RMS {z}: the reported σ is not honest"
    );
    eprintln!(
        "{:<36} {:>12} {:>12} {:>7}",
        "group (RMS error over 8 runs)", "ours", "thesis", "ratio"
    );
    let figures = group_rms_vs_thesis(&runs);
    for (g, ours, theirs) in &figures {
        eprintln!("{g:<36} {ours:>12.5} {theirs:>12.5} {:>7.2}", ours / theirs);
    }
    for (g, ours, theirs) in figures {
        assert!(
            ours <= MAGNITUDE * theirs,
            "{g}: RMS error {ours} is more than {MAGNITUDE}× the thesis's {theirs}"
        );
    }
}
