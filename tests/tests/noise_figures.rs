//! With the thesis noise (Table 7), the estimates land within the thesis's error magnitudes (Tables 8, 9).
//! Eight seeded runs of `ratectl run thesis --sim`, errors pooled per parameter group.

use ratectl_tests::{flatten, group_rms_vs_thesis, json_stdout, ratectl, Flat, MAGNITUDE};

#[test]
fn eight_noisy_runs_land_within_the_thesis_error_magnitudes() {
    let dir = tempfile::tempdir().unwrap();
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
            (flatten(&doc["calibration"]), flatten(&doc["truth"]))
        })
        .collect();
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
