//! A recording conforms to the JSON Schemas it embeds: every message of a short simulated run on
//! `/procedure/events`, `/table/state` and `/imu/status` validates against its channel's schema, with a
//! JSON-Schema validator (`ratectl_tests::schema_check`, which `read_mcap_py` also applies to the recordings
//! of the other end-to-end tests).

use ratectl_tests::schema_check;
use ratectl_tests::{json_stdout, ratectl};

#[test]
fn every_json_message_of_a_simulated_run_conforms_to_its_embedded_schema() {
    let dir = tempfile::tempdir().unwrap();
    let rec = dir.path().join("run.mcap");
    json_stdout(&ratectl(&[
        "run",
        "six-position",
        "--sim",
        "--time-scale",
        "50",
        "--seed",
        "7",
        "--dwell-s",
        "1",
        "--record",
        rec.to_str().unwrap(),
        "--json",
    ]));
    let checked = schema_check::assert_conforms(&rec);
    let r = ratectl_tests::read_recording(&rec).unwrap();
    // Every event and table state was checked, not only some.
    assert_eq!(checked.get("/procedure/events"), Some(&r.events.len()), "{checked:?}");
    assert_eq!(checked.get("/table/state"), Some(&r.table_states.len()), "{checked:?}");
    assert!(checked.get("/imu/status").is_some_and(|n| *n > 0), "{checked:?}");
    assert!(r.events.iter().any(|(_, e)| e.event == "dwell_end"));

    // The check can fail: a message that is not what its channel's schema allows is named with its topic.
    let bad = dir.path().join("bad.mcap");
    let first = r.imu.first().map_or(0, |s| s.counter);
    ratectl_recordings::copy_with_json_channel(
        &rec,
        &bad,
        "/not/an/object",
        "ratectl.Test",
        r.sample_rate_hz,
        [(first, serde_json::json!([1, 2, 3]))],
    )
    .unwrap();
    let e = schema_check::check(&bad).unwrap_err();
    assert!(e.contains("/not/an/object") && e.contains("ratectl.Test"), "{e}");
}
