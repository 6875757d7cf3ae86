//! The results database against hand-written truth, on SQLite (a temporary file) and on a real PostgreSQL
//! server (`RATECTL_TEST_POSTGRES_URL`, which `scripts/postgres-test-db.sh` sets up and prints), and the two
//! backends' answers against each other.

use ratectl_results::scratch::ScratchDatabase;
use ratectl_results::{CalibrationRecord, Filter, Parameter, ResultsError, Store, StoredRecord, TrendPoint};
use std::time::{Duration, Instant};

const BIAS_X: &str = "accelerometer.bias_mg.x";
const BIAS_Y: &str = "accelerometer.bias_mg.y";
const SCALE_Z: &str = "gyro.scale_ppm.z";
/// Only IMU-B units have this one.
const MISALIGN: &str = "gyro.misalignment_mrad.xy";

/// (serial, product, time_utc, result) of the records, inserted in this order. Their time order, worked out by
/// hand, is 6, 0, 1, 2, 4, 3, 5: record 6 is the earliest though inserted last; 3 is written with an offset and
/// is the same instant as 5 (so the insertion order breaks the tie), and sorts after 5 as text.
const ROWS: [(&str, &str, &str, &str); 7] = [
    ("SN-001", "IMU-A", "2026-12-01T09:00:00.000Z", "PASS"),
    ("SN-002", "IMU-A", "2026-12-01T10:00:00.000Z", "FAIL"),
    ("SN-003", "IMU-B", "2026-12-02T08:30:00.000Z", "PASS"),
    ("SN-001", "IMU-A", "2026-12-03T07:00:00.5+01:00", "PASS"),
    ("SN-004", "IMU-B", "2026-12-02T23:59:59.999Z", "NONE"),
    ("SN-002", "IMU-A", "2026-12-03T06:00:00.500Z", "PASS"),
    ("SN-003", "IMU-B", "2026-11-30T12:00:00Z", "FAIL"),
];

/// Values that do not survive a careless float round trip (through text with few digits, or f32).
fn value(i: usize, k: usize) -> f64 {
    [
        0.1 + 0.2,
        -1.0 / 3.0,
        1e-300,
        123_456.789_012_345_67,
        std::f64::consts::PI,
        -2.5e17,
        7.0,
    ][(i + k) % 7]
        * (1.0 + i as f64)
}

fn records() -> Vec<CalibrationRecord> {
    ROWS.iter()
        .enumerate()
        .map(|(i, &(serial, product, time, result))| {
            let mut names = vec![BIAS_X, BIAS_Y, SCALE_Z];
            if product == "IMU-B" {
                names.push(MISALIGN);
            }
            let parameters = names
                .iter()
                .enumerate()
                .map(|(k, name)| Parameter {
                    name: name.to_string(),
                    value: value(i, k),
                    // Record 4 has no sigmas at all, record 2 none for the scale factor.
                    sigma: if i == 4 || (i == 2 && *name == SCALE_Z) { None } else { Some(0.01 * (k + 1) as f64 / 3.0) },
                })
                .collect();
            let violations =
                if result == "FAIL" { vec![format!("{BIAS_X} = {} mg outside ±10 mg", value(i, 0))] } else { vec![] };
            CalibrationRecord {
                serial: serial.into(),
                unit: format!("slot{}", i % 3 + 1),
                product: product.into(),
                station: "bench-2".into(),
                operator: "ana".into(),
                time_utc: time.into(),
                procedure: "six_position".into(),
                parameters,
                verification: serde_json::json!({"rms_residual_mg": 0.1 + i as f64 / 7.0, "passes": [true, false], "note": "ü"}),
                result: result.into(),
                violations,
                recording_path: format!("/data/run{i}.mcap"),
                recording_sha256: format!("{i:064x}"),
                certificate_path: if result == "NONE" { None } else { Some(format!("/data/run{i}.{serial}.html")) },
            }
        })
        .collect()
}

fn f() -> Filter {
    Filter::default()
}

/// The filters tried, with the records (indices into ROWS, in time order) each must return, worked out by hand.
fn filters() -> Vec<(&'static str, Filter, Vec<usize>)> {
    let s = |v: &str| Some(v.to_string());
    vec![
        ("all", f(), vec![6, 0, 1, 2, 4, 3, 5]),
        (
            "serial SN-001",
            Filter {
                serial: s("SN-001"),
                ..f()
            },
            vec![0, 3],
        ),
        (
            "serial SN-003",
            Filter {
                serial: s("SN-003"),
                ..f()
            },
            vec![6, 2],
        ),
        (
            "serial unknown",
            Filter {
                serial: s("SN-999"),
                ..f()
            },
            vec![],
        ),
        (
            "product IMU-A",
            Filter {
                product: s("IMU-A"),
                ..f()
            },
            vec![0, 1, 3, 5],
        ),
        (
            "product IMU-B",
            Filter {
                product: s("IMU-B"),
                ..f()
            },
            vec![6, 2, 4],
        ),
        (
            "since a date",
            Filter {
                since_utc: s("2026-12-02"),
                ..f()
            },
            vec![2, 4, 3, 5],
        ),
        (
            "until a date takes in the whole day",
            Filter {
                until_utc: s("2026-12-02"),
                ..f()
            },
            vec![6, 0, 1, 2, 4],
        ),
        (
            "since and until times, both inclusive",
            Filter {
                since_utc: s("2026-12-01T10:00:00Z"),
                until_utc: s("2026-12-03T06:00:00.5Z"),
                ..f()
            },
            vec![1, 2, 4, 3, 5],
        ),
        (
            "until a time",
            Filter {
                until_utc: s("2026-12-02T23:59:59.998Z"),
                ..f()
            },
            vec![6, 0, 1, 2],
        ),
        (
            "result FAIL",
            Filter {
                result: s("FAIL"),
                ..f()
            },
            vec![6, 1],
        ),
        (
            "result PASS",
            Filter {
                result: s("PASS"),
                ..f()
            },
            vec![0, 2, 3, 5],
        ),
        (
            "result NONE",
            Filter {
                result: s("NONE"),
                ..f()
            },
            vec![4],
        ),
        (
            "product, result and since",
            Filter {
                product: s("IMU-A"),
                result: s("PASS"),
                since_utc: s("2026-12-02"),
                ..f()
            },
            vec![3, 5],
        ),
    ]
}

/// Everything the body asked the store, for comparing backends.
#[derive(Debug, PartialEq, serde::Serialize)]
struct Answers {
    lists: Vec<Vec<StoredRecord>>,
    histories: Vec<Vec<StoredRecord>>,
    trends: Vec<Vec<TrendPoint>>,
    names: Vec<Vec<String>>,
}

fn point(recs: &[CalibrationRecord], i: usize, name: &str) -> TrendPoint {
    let p = recs[i].parameters.iter().find(|p| p.name == name).unwrap();
    TrendPoint {
        serial: recs[i].serial.clone(),
        time_utc: recs[i].time_utc.clone(),
        value: p.value,
        sigma: p.sigma,
    }
}

/// Inserts the records into an empty store, asks every question and checks each answer against the truth.
async fn exercise(store: &Store) -> Answers {
    let recs = records();
    let mut ids = Vec::new();
    for r in &recs {
        ids.push(store.insert(r).await.unwrap());
    }
    let mut sorted = ids.clone();
    sorted.sort();
    sorted.dedup();
    assert_eq!(sorted.len(), ids.len(), "ids are distinct: {ids:?}");
    let truth = |idx: &[usize]| -> Vec<StoredRecord> {
        idx.iter()
            .map(|&i| StoredRecord {
                id: ids[i],
                record: recs[i].clone(),
            })
            .collect()
    };

    let mut answers = Answers {
        lists: vec![],
        histories: vec![],
        trends: vec![],
        names: vec![],
    };
    for (what, filter, idx) in filters() {
        let got = store.list(&filter).await.unwrap();
        let expected = truth(&idx);
        let got_idx: Vec<usize> = got
            .iter()
            .map(|r| ids.iter().position(|&id| id == r.id).unwrap())
            .collect();
        assert_eq!(
            got_idx,
            idx,
            "{}: {what}: which records, in which order",
            store.backend()
        );
        assert_eq!(got, expected, "{}: {what}: the records as inserted", store.backend());
        answers.lists.push(got);
    }
    for (serial, idx) in [
        ("SN-002", vec![1, 5]),
        ("SN-003", vec![6, 2]),
        ("SN-004", vec![4]),
        ("nobody", vec![]),
    ] {
        let got = store.history(serial).await.unwrap();
        assert_eq!(got, truth(&idx), "{}: history of {serial}", store.backend());
        answers.histories.push(got);
    }
    for (name, product, idx) in [
        (BIAS_X, "IMU-A", vec![0, 1, 3, 5]),
        (SCALE_Z, "IMU-B", vec![6, 2, 4]),
        (MISALIGN, "IMU-B", vec![6, 2, 4]),
        (MISALIGN, "IMU-A", vec![]),
        (BIAS_X, "IMU-C", vec![]),
    ] {
        let got = store.trend(name, product).await.unwrap();
        let expected: Vec<TrendPoint> = idx.iter().map(|&i| point(&recs, i, name)).collect();
        assert_eq!(got, expected, "{}: trend of {name} for {product}", store.backend());
        answers.trends.push(got);
    }
    // The NULL sigma came back as None, the others bit for bit.
    let scale_b = &answers.trends[1];
    assert_eq!(scale_b[1].sigma, None);
    assert_eq!(scale_b[2].sigma, None);
    assert_eq!(scale_b[0].sigma.map(f64::to_bits), Some((0.03_f64 / 3.0).to_bits()));

    for (product, expected) in [
        (Some("IMU-A"), vec![BIAS_X, BIAS_Y, SCALE_Z]),
        (Some("IMU-B"), vec![BIAS_X, BIAS_Y, MISALIGN, SCALE_Z]),
        (None, vec![BIAS_X, BIAS_Y, MISALIGN, SCALE_Z]),
        (Some("IMU-C"), vec![]),
    ] {
        let got = store.parameter_names(product).await.unwrap();
        assert_eq!(got, expected, "{}: parameter names of {product:?}", store.backend());
        answers.names.push(got);
    }
    assert_eq!(store.products().await.unwrap(), ["IMU-A", "IMU-B"]);

    // Bad input is refused, naming what, and stores nothing.
    let mut nan = recs[0].clone();
    nan.parameters[1].value = f64::NAN;
    let e = store.insert(&nan).await.unwrap_err();
    assert!(
        matches!(e, ResultsError::BadRecord { .. }) && e.to_string().contains(BIAS_Y),
        "{e}"
    );
    let mut bad = recs[0].clone();
    bad.result = "OK".into();
    let e = store.insert(&bad).await.unwrap_err();
    assert!(
        e.to_string().contains("\"OK\"") && e.to_string().contains("SN-001"),
        "{e}"
    );
    bad.result = "PASS".into();
    bad.time_utc = "15/12/2026".into();
    let e = store.insert(&bad).await.unwrap_err();
    assert!(e.to_string().contains("15/12/2026"), "{e}");
    let mut twice = recs[0].clone();
    twice.parameters.push(twice.parameters[0].clone());
    let e = store.insert(&twice).await.unwrap_err();
    assert!(e.to_string().contains("appears twice"), "{e}");
    for (filter, field) in [
        (
            Filter {
                result: Some("pass".into()),
                ..f()
            },
            "result",
        ),
        (
            Filter {
                since_utc: Some("yesterday".into()),
                ..f()
            },
            "since",
        ),
        (
            Filter {
                until_utc: Some("2026-02-30".into()),
                ..f()
            },
            "until",
        ),
    ] {
        let e = store.list(&filter).await.unwrap_err();
        assert!(
            matches!(e, ResultsError::BadFilter { field: fl, .. } if fl == field),
            "{e}"
        );
    }
    assert_eq!(
        store.list(&f()).await.unwrap().len(),
        recs.len(),
        "{}: nothing bad was stored",
        store.backend()
    );
    answers
}

/// A PostgreSQL server the tests may create databases on, or a failure saying how to get one.
fn postgres_url() -> String {
    std::env::var("RATECTL_TEST_POSTGRES_URL").unwrap_or_else(|_| {
        panic!(
            "RATECTL_TEST_POSTGRES_URL is not set: run `eval \"$(scripts/postgres-test-db.sh)\"` (installs and starts \
             a local PostgreSQL and prints the variable to export), or point it at a server whose role may create \
             databases"
        )
    })
}

async fn sqlite_answers() -> Answers {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("results.db");
    let url = format!("sqlite://{}", path.display());
    let store = Store::open(&url).await.unwrap();
    assert_eq!(store.backend(), "sqlite");
    let answers = exercise(&store).await;
    store.close().await;
    // Reopened, the file keeps its records and its schema is not applied twice; a bare path is the same file.
    let again = Store::open(path.to_str().unwrap()).await.unwrap();
    assert_eq!(again.list(&f()).await.unwrap(), answers.lists[0]);
    again.close().await;
    answers
}

/// Runs `exercise` on a fresh database on the test server, dropped afterwards even when an assertion fails.
async fn postgres_answers() -> Answers {
    let scratch = ScratchDatabase::create(&postgres_url(), "ratectl_results_test")
        .await
        .unwrap();
    let url = scratch.url.clone();
    let outcome = tokio::spawn(async move {
        let store = Store::open(&url).await.unwrap();
        assert_eq!(store.backend(), "postgres");
        let answers = exercise(&store).await;
        store.close().await;
        let again = Store::open(&url).await.unwrap();
        assert_eq!(again.list(&f()).await.unwrap(), answers.lists[0]);
        again.close().await;
        answers
    })
    .await;
    scratch.drop().await.unwrap();
    outcome.unwrap_or_else(|e| std::panic::resume_unwind(e.into_panic()))
}

#[tokio::test]
async fn sqlite_answers_match_the_records() {
    sqlite_answers().await;
}

#[tokio::test]
async fn postgres_answers_match_the_records() {
    postgres_answers().await;
}

#[tokio::test]
async fn both_backends_give_identical_answers() {
    let (lite, pg) = (sqlite_answers().await, postgres_answers().await);
    assert_eq!(lite, pg);
    // Down to the bits of every float and the JSON text.
    assert_eq!(
        serde_json::to_string(&lite).unwrap(),
        serde_json::to_string(&pg).unwrap()
    );
}

#[tokio::test]
async fn an_unreachable_server_is_a_prompt_clear_error() {
    let t0 = Instant::now();
    let e = Store::open("postgres://u:secret@127.0.0.1:1/x").await.err().unwrap();
    let msg = chain(&e);
    assert!(matches!(e, ResultsError::Open { .. }), "{msg}");
    assert!(msg.contains("postgres://u:***@127.0.0.1:1/x"), "names the URL: {msg}");
    assert!(!msg.contains("secret"), "hides the password: {msg}");
    assert!(msg.to_lowercase().contains("refused"), "gives the cause: {msg}");
    assert!(
        t0.elapsed() < Duration::from_secs(3),
        "refused promptly, took {:?}",
        t0.elapsed()
    );

    // A server that accepts the connection and never answers (a listener nobody reads: the kernel completes
    // the handshake) is cut off by the connect timeout, not waited for.
    let silent = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let url = format!("postgres://u:secret@{}/x", silent.local_addr().unwrap());
    let t0 = Instant::now();
    let e = Store::open(&url).await.err().unwrap();
    let took = t0.elapsed();
    let msg = chain(&e);
    assert!(
        matches!(e, ResultsError::Open { .. }) && msg.contains("no answer within 5 s"),
        "{msg}"
    );
    assert!(
        msg.contains("postgres://u:***@127.0.0.1:") && !msg.contains("secret"),
        "{msg}"
    );
    assert!(
        took >= Duration::from_millis(4900) && took < Duration::from_secs(10),
        "took {took:?}"
    );
}

#[tokio::test]
async fn malformed_urls_are_named_errors() {
    for (url, says) in [
        ("postgres://u:secret@host:port/x", "malformed PostgreSQL URL"),
        ("mysql://u:secret@host/x", "unsupported scheme \"mysql\""),
        ("sqlite://", "no file path"),
        ("sqlite:///tmp/x.db?mode=ro", "take no options"),
    ] {
        let e = Store::open(url).await.err().unwrap();
        let msg = chain(&e);
        assert!(matches!(e, ResultsError::BadUrl { .. }), "{url}: {msg}");
        assert!(msg.contains(says) && !msg.contains("secret"), "{url}: {msg}");
    }
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("no/such/dir/results.db");
    let e = Store::open(missing.to_str().unwrap()).await.err().unwrap();
    let msg = chain(&e);
    assert!(msg.contains("no/such/dir") && msg.contains("does not exist"), "{msg}");
}

/// The error and its causes, `: `-separated, as `ratectl` prints them: the cause is the error's source, not
/// part of its message.
fn chain(e: &ResultsError) -> String {
    let mut out = e.to_string();
    let mut cause = std::error::Error::source(e);
    while let Some(c) = cause {
        out = format!("{out}: {c}");
        cause = c.source();
    }
    out
}

/// Opens `url` from `n` tasks at once (racing to create the schema), inserts from each, and counts.
async fn concurrent_opens_and_inserts(url: &str, n: usize) {
    let tasks: Vec<_> = (0..n)
        .map(|i| {
            let url = url.to_string();
            tokio::spawn(async move {
                let store = Store::open(&url).await.unwrap();
                let mut r = records()[i % ROWS.len()].clone();
                r.serial = format!("CONC-{i}");
                let id = store.insert(&r).await.unwrap();
                store.close().await;
                id
            })
        })
        .collect();
    let mut ids = Vec::new();
    for t in tasks {
        ids.push(t.await.unwrap());
    }
    ids.sort();
    ids.dedup();
    assert_eq!(ids.len(), n);
    let store = Store::open(url).await.unwrap();
    let all = store.list(&f()).await.unwrap();
    assert_eq!(all.len(), n, "{}: every task's record is there", store.backend());
    store.close().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn sqlite_survives_concurrent_first_opens() {
    let dir = tempfile::tempdir().unwrap();
    concurrent_opens_and_inserts(dir.path().join("fresh.db").to_str().unwrap(), 16).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn postgres_survives_concurrent_first_opens() {
    let scratch = ScratchDatabase::create(&postgres_url(), "ratectl_results_conc")
        .await
        .unwrap();
    let url = scratch.url.clone();
    let outcome = tokio::spawn(async move { concurrent_opens_and_inserts(&url, 8).await }).await;
    scratch.drop().await.unwrap();
    outcome.unwrap_or_else(|e| std::panic::resume_unwind(e.into_panic()));
}
