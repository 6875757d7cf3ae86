//! The calibration results database: one record per calibrated unit (who, where, when, which procedure, the
//! fitted parameters, the verification, PASS/FAIL against the product's spec, the recording and certificate),
//! kept in SQLite (the embedded default: a file, created on first use) or PostgreSQL (a shared server).
//!
//! Both backends hold the same tables (`migrations/sqlite`, `migrations/postgres`, applied on open) and give the
//! same answers: records come back in time order (then insertion order), floats exactly as stored, a missing
//! sigma as `None`. Parameters sit one row each, so a parameter's trend across units is a query.

// Library code reports bad input as an error, never by panicking; tests may unwrap.
#![cfg_attr(not(test), deny(clippy::unwrap_used, clippy::expect_used))]

use serde::{Deserialize, Serialize};
use sqlx::migrate::{Migration, MigrationSource, MigrationType, Migrator};
use sqlx::postgres::{PgConnectOptions, PgPool, PgPoolOptions};
use sqlx::sqlite::{SqliteConnectOptions, SqlitePool, SqlitePoolOptions};
use sqlx::{ConnectOptions, Connection, Row};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::time::Duration;

pub mod scratch;
mod time;

/// How long opening a database may take before it is reported unreachable.
pub const CONNECT_TIMEOUT: Duration = Duration::from_secs(5);

/// The database a bare `ratectl db` uses: `ratectl-results.db` in the working directory.
pub const DEFAULT_URL: &str = "sqlite://ratectl-results.db";

/// The values `CalibrationRecord::result` and `Filter::result` may take.
pub const RESULTS: [&str; 3] = ["PASS", "FAIL", "NONE"];

/// Why a results-database operation failed. URLs in messages have their password replaced by `***`. The
/// cause, where there is one, is the [`DbError`] `source()`, not part of the message.
#[derive(Debug, thiserror::Error)]
pub enum ResultsError {
    /// The URL is neither `sqlite://PATH`, a bare path, nor `postgres://...`, or does not parse.
    #[error("results database {url}: {reason}")]
    BadUrl {
        url: String,
        reason: String,
        #[source]
        source: Option<DbError>,
    },
    /// The database could not be opened or reached (refused, timed out, authentication, no such file).
    #[error("results database {url}: cannot open")]
    Open {
        url: String,
        #[source]
        source: DbError,
    },
    /// Applying the schema migrations failed.
    #[error("results database {url}: schema migration failed")]
    Migrate {
        url: String,
        #[source]
        source: DbError,
    },
    /// A query failed (connection lost, constraint, ...).
    #[error("results database {url}: {what} failed")]
    Query {
        url: String,
        what: &'static str,
        #[source]
        source: DbError,
    },
    /// A record to insert is not storable as it stands.
    #[error("calibration record of unit {serial:?}: {problem}")]
    BadRecord { serial: String, problem: String },
    /// A filter field does not parse.
    #[error("filter {field}: {value:?} is not {expected}")]
    BadFilter {
        field: &'static str,
        value: String,
        expected: &'static str,
    },
    /// A stored row does not decode (written by something else, or edited by hand).
    #[error("results database {url}: record {id}: {problem}")]
    Corrupt { url: String, id: i64, problem: String },
}

/// The cause of a [`ResultsError`]: what sqlx reported, or what was found before sqlx was asked.
///
/// sqlx's messages already end with their own cause (`error returned from database: <the server's words>`),
/// so [`DbError::Sqlx`] shows sqlx's message and ends the chain there: printing the chain would otherwise
/// say the server's words twice. The sqlx error itself is in the variant.
#[derive(Debug, thiserror::Error)]
pub enum DbError {
    #[error("{0}")]
    Sqlx(sqlx::Error),
    #[error("{0}")]
    Migrate(sqlx::migrate::MigrateError),
    /// The server accepted no connection, or did not answer, within the connect timeout.
    #[error("no answer within {timeout_s} s")]
    Timeout { timeout_s: u64 },
    /// A SQLite file that a read-only command wants does not exist.
    #[error("{} does not exist (the first calibration stored creates it)", .0.display())]
    NoFile(PathBuf),
    /// The directory a new SQLite file would go in does not exist.
    #[error("directory {} does not exist", .0.display())]
    NoDirectory(PathBuf),
}

/// One fitted calibration parameter.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Parameter {
    /// The `Calibration::named_values` name, e.g. `accelerometer.bias_mg.x`.
    pub name: String,
    pub value: f64,
    /// The fit's 1-σ uncertainty, where it has one.
    pub sigma: Option<f64>,
}

/// What one unit's calibration produced, as stored.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CalibrationRecord {
    pub serial: String,
    /// The unit's name in the run's fixture.
    pub unit: String,
    pub product: String,
    pub station: String,
    pub operator: String,
    /// RFC 3339, e.g. `2026-12-15T05:00:00.000Z`.
    pub time_utc: String,
    pub procedure: String,
    pub parameters: Vec<Parameter>,
    /// `procedures::verify::Verification` as JSON.
    pub verification: serde_json::Value,
    /// "PASS", "FAIL" or "NONE" (no spec).
    pub result: String,
    pub violations: Vec<String>,
    pub recording_path: String,
    pub recording_sha256: String,
    pub certificate_path: Option<String>,
}

/// A record with its database id.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StoredRecord {
    pub id: i64,
    pub record: CalibrationRecord,
}

/// Which records `Store::list` returns; a `None` field does not filter.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Filter {
    pub serial: Option<String>,
    pub product: Option<String>,
    /// From this time on: RFC 3339, or a date `YYYY-MM-DD` (from its start).
    pub since_utc: Option<String>,
    /// Up to this time, inclusive: RFC 3339, or a date `YYYY-MM-DD` (to its end).
    pub until_utc: Option<String>,
    /// "PASS", "FAIL" or "NONE".
    pub result: Option<String>,
}

/// One unit's value of one parameter at one calibration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrendPoint {
    pub serial: String,
    pub time_utc: String,
    pub value: f64,
    pub sigma: Option<f64>,
}

enum Backend {
    Sqlite(SqlitePool),
    Postgres(PgPool),
}

/// An open results database.
pub struct Store {
    backend: Backend,
    /// The URL with its password redacted, for messages.
    url: String,
}

/// Runs one body against whichever pool the store holds: each arm type-checks on its own, so one query text
/// serves both backends (sqlx's `$N` placeholders work in SQLite too).
macro_rules! on_pool {
    ($store:expr, $pool:ident => $body:expr) => {
        match &$store.backend {
            Backend::Sqlite($pool) => $body,
            Backend::Postgres($pool) => $body,
        }
    };
}

/// The migrations of one backend, compiled in.
#[derive(Debug)]
struct Embedded(&'static [(i64, &'static str, &'static str)]);

impl MigrationSource<'static> for Embedded {
    fn resolve(
        self,
    ) -> std::pin::Pin<
        Box<dyn std::future::Future<Output = Result<Vec<Migration>, sqlx::error::BoxDynError>> + Send + 'static>,
    > {
        Box::pin(async move {
            Ok(self
                .0
                .iter()
                .map(|&(version, description, sql)| {
                    Migration::new(version, description.into(), MigrationType::Simple, sql.into(), false)
                })
                .collect())
        })
    }
}

const SQLITE_MIGRATIONS: Embedded = Embedded(&[(1, "init", include_str!("../migrations/sqlite/0001_init.sql"))]);
const POSTGRES_MIGRATIONS: Embedded = Embedded(&[(1, "init", include_str!("../migrations/postgres/0001_init.sql"))]);

/// `scheme://user:password@host/...` with the password (and a `password=` query parameter) as `***`.
pub fn redact_url(url: &str) -> String {
    let mut out = url.to_string();
    if let Some(start) = url.find("://").map(|i| i + 3) {
        let authority_end = url[start..].find(['/', '?']).map_or(url.len(), |i| start + i);
        if let Some(at) = url[start..authority_end].rfind('@').map(|i| start + i) {
            if let Some(colon) = url[start..at].find(':').map(|i| start + i) {
                out = format!("{}***{}", &url[..=colon], &url[at..]);
            }
        }
    }
    if let Some(q) = out.find('?') {
        let (head, query) = out.split_at(q + 1);
        let query: Vec<String> = query
            .split('&')
            .map(|kv| match kv.split_once('=') {
                Some((k, _)) if k.eq_ignore_ascii_case("password") => format!("{k}=***"),
                _ => kv.to_string(),
            })
            .collect();
        out = format!("{head}{}", query.join("&"));
    }
    out
}

enum Target {
    Sqlite(PathBuf),
    Postgres(Box<PgConnectOptions>),
}

fn parse_url(url: &str, redacted: &str) -> Result<Target, ResultsError> {
    let bad = |reason: String| ResultsError::BadUrl {
        url: redacted.to_string(),
        reason,
        source: None,
    };
    if url.starts_with("postgres://") || url.starts_with("postgresql://") {
        return PgConnectOptions::from_str(url)
            .map(|o| Target::Postgres(Box::new(o)))
            .map_err(|e| malformed_postgres_url(redacted, e));
    }
    let path = if let Some(p) = url.strip_prefix("sqlite://").or_else(|| url.strip_prefix("sqlite:")) {
        p
    } else if let Some((scheme, _)) = url.split_once("://") {
        return Err(bad(format!(
            "unsupported scheme {scheme:?} (use sqlite://PATH, a bare path, or postgres://USER:PASSWORD@HOST/DB)"
        )));
    } else {
        url
    };
    if path.is_empty() {
        return Err(bad("no file path (use sqlite://PATH or a bare path)".into()));
    }
    if path.contains('?') {
        return Err(bad("SQLite URLs take no options here: give sqlite://PATH".into()));
    }
    Ok(Target::Sqlite(PathBuf::from(path)))
}

/// The error of a PostgreSQL URL that sqlx cannot parse (`redacted` is the URL without its password).
fn malformed_postgres_url(redacted: &str, e: sqlx::Error) -> ResultsError {
    ResultsError::BadUrl {
        url: redacted.to_string(),
        reason: "malformed PostgreSQL URL".into(),
        source: Some(DbError::Sqlx(e)),
    }
}

/// One connection within `CONNECT_TIMEOUT`, with the real cause on failure (a pool would retry a refused
/// connection until its timeout and then report only the timeout).
async fn connect<O: ConnectOptions>(opts: &O, url: &str) -> Result<O::Connection, ResultsError>
where
    O::Connection: Sized,
{
    match tokio::time::timeout(CONNECT_TIMEOUT, opts.connect()).await {
        Ok(Ok(conn)) => Ok(conn),
        Ok(Err(e)) => Err(ResultsError::Open {
            url: url.to_string(),
            source: DbError::Sqlx(e),
        }),
        Err(_) => Err(ResultsError::Open {
            url: url.to_string(),
            source: DbError::Timeout {
                timeout_s: CONNECT_TIMEOUT.as_secs(),
            },
        }),
    }
}

async fn migrate<C: Connection + sqlx::migrate::Migrate>(
    conn: &mut C,
    migrations: Embedded,
    url: &str,
) -> Result<(), ResultsError> {
    let err = |e: sqlx::migrate::MigrateError| ResultsError::Migrate {
        url: url.to_string(),
        source: DbError::Migrate(e),
    };
    let migrator = Migrator::new(migrations).await.map_err(err)?;
    migrator.run_direct(conn).await.map_err(err)
}

/// A calibration row before its parameters are attached.
struct Row0 {
    id: i64,
    serial: String,
    unit: String,
    product: String,
    station: String,
    operator: String,
    time_utc: String,
    procedure: String,
    verification: String,
    result: String,
    violations: String,
    recording_path: String,
    recording_sha256: String,
    certificate_path: Option<String>,
}

/// A value bound into a built query.
enum Arg {
    Text(String),
    Int(i64),
}

const RECORD_COLUMNS: &str = "c.id, c.serial, c.unit, c.product, c.station, c.operator, c.time_utc, c.procedure, \
     c.verification, c.result, c.violations, c.recording_path, c.recording_sha256, c.certificate_path";

fn has_nul(s: &str) -> bool {
    s.contains('\0')
}

impl Store {
    /// Opens (SQLite: creating the file if missing) the database at `url` and brings its schema up to date.
    /// `url` is `sqlite://PATH`, `sqlite:PATH`, a bare path, or `postgres://USER:PASSWORD@HOST[:PORT]/DB`.
    pub async fn open(url: &str) -> Result<Store, ResultsError> {
        Store::open_with(url, true).await
    }

    /// As [`open`](Self::open), but a SQLite file must exist already: for the commands that only read, where a
    /// mistyped path should not become a new empty database.
    pub async fn open_existing(url: &str) -> Result<Store, ResultsError> {
        Store::open_with(url, false).await
    }

    async fn open_with(url: &str, create: bool) -> Result<Store, ResultsError> {
        let redacted = redact_url(url);
        let backend = match parse_url(url, &redacted)? {
            Target::Sqlite(path) => {
                if !create && !path.is_file() {
                    return Err(ResultsError::Open {
                        url: redacted,
                        source: DbError::NoFile(path),
                    });
                }
                let dir = path.parent().filter(|d| !d.as_os_str().is_empty());
                if let Some(dir) = dir.filter(|d| !d.is_dir()) {
                    return Err(ResultsError::Open {
                        url: redacted,
                        source: DbError::NoDirectory(dir.to_path_buf()),
                    });
                }
                let opts = SqliteConnectOptions::new()
                    .filename(&path)
                    .create_if_missing(true)
                    .busy_timeout(CONNECT_TIMEOUT);
                let mut conn = connect(&opts, &redacted).await?;
                // SQLite gives the migrator no lock: processes creating the same file at once may each try the
                // first migration, and all but one fail. A second attempt finds it applied.
                if migrate(&mut conn, SQLITE_MIGRATIONS, &redacted).await.is_err() {
                    migrate(&mut conn, SQLITE_MIGRATIONS, &redacted).await?;
                }
                let _ = conn.close().await;
                Backend::Sqlite(
                    SqlitePoolOptions::new()
                        .max_connections(4)
                        .acquire_timeout(CONNECT_TIMEOUT)
                        .connect_lazy_with(opts),
                )
            }
            Target::Postgres(opts) => {
                let mut conn = connect(&*opts, &redacted).await?;
                migrate(&mut conn, POSTGRES_MIGRATIONS, &redacted).await?;
                let _ = conn.close().await;
                Backend::Postgres(
                    PgPoolOptions::new()
                        .max_connections(4)
                        .acquire_timeout(CONNECT_TIMEOUT)
                        .connect_lazy_with(*opts),
                )
            }
        };
        Ok(Store { backend, url: redacted })
    }

    /// The database's URL, password redacted.
    pub fn url(&self) -> &str {
        &self.url
    }

    /// "sqlite" or "postgres".
    pub fn backend(&self) -> &'static str {
        match self.backend {
            Backend::Sqlite(_) => "sqlite",
            Backend::Postgres(_) => "postgres",
        }
    }

    /// Closes the store's connections (a PostgreSQL database cannot be dropped while they are open).
    pub async fn close(&self) {
        on_pool!(self, pool => pool.close().await)
    }

    fn query_error(&self, what: &'static str) -> impl Fn(sqlx::Error) -> ResultsError + '_ {
        move |e| ResultsError::Query {
            url: self.url.clone(),
            what,
            source: DbError::Sqlx(e),
        }
    }

    /// Stores a record and its parameters (in one transaction); returns its id.
    pub async fn insert(&self, r: &CalibrationRecord) -> Result<i64, ResultsError> {
        let time_us = validate(r)?;
        let verification = r.verification.to_string();
        let violations = serde_json::Value::from(r.violations.clone()).to_string();
        let sql = "INSERT INTO calibrations (serial, unit, product, station, operator, time_utc, time_us, procedure, \
                   verification, result, violations, recording_path, recording_sha256, certificate_path) \
                   VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11, $12, $13, $14) RETURNING id";
        let param_sql =
            "INSERT INTO parameters (calibration_id, position, name, value, sigma) VALUES ($1, $2, $3, $4, $5)";
        on_pool!(self, pool => async {
            let mut tx = pool.begin().await?;
            let id: i64 = sqlx::query_scalar(sql)
                .bind(r.serial.as_str())
                .bind(r.unit.as_str())
                .bind(r.product.as_str())
                .bind(r.station.as_str())
                .bind(r.operator.as_str())
                .bind(r.time_utc.as_str())
                .bind(time_us)
                .bind(r.procedure.as_str())
                .bind(verification.as_str())
                .bind(r.result.as_str())
                .bind(violations.as_str())
                .bind(r.recording_path.as_str())
                .bind(r.recording_sha256.as_str())
                .bind(r.certificate_path.as_deref())
                .fetch_one(&mut *tx)
                .await?;
            for (i, p) in r.parameters.iter().enumerate() {
                sqlx::query(param_sql)
                    .bind(id)
                    .bind(i as i64)
                    .bind(p.name.as_str())
                    .bind(p.value)
                    .bind(p.sigma)
                    .execute(&mut *tx)
                    .await?;
            }
            tx.commit().await?;
            Ok(id)
        }
        .await)
        .map_err(self.query_error("insert"))
    }

    /// The records `f` selects, in time order, then insertion order.
    pub async fn list(&self, f: &Filter) -> Result<Vec<StoredRecord>, ResultsError> {
        let (cond, args) = where_clause(f)?;
        let records_sql = format!("SELECT {RECORD_COLUMNS} FROM calibrations c{cond} ORDER BY c.time_us, c.id");
        let params_sql = format!(
            "SELECT p.calibration_id, p.name, p.value, p.sigma FROM parameters p \
             JOIN calibrations c ON c.id = p.calibration_id{cond} ORDER BY p.calibration_id, p.position"
        );
        let (rows, params) = on_pool!(self, pool => async {
            let mut q = sqlx::query(&records_sql);
            for a in &args {
                q = match a {
                    Arg::Text(s) => q.bind(s.as_str()),
                    Arg::Int(i) => q.bind(*i),
                };
            }
            let rows = q
                .fetch_all(pool)
                .await?
                .iter()
                .map(|row| {
                    Ok(Row0 {
                        id: row.try_get("id")?,
                        serial: row.try_get("serial")?,
                        unit: row.try_get("unit")?,
                        product: row.try_get("product")?,
                        station: row.try_get("station")?,
                        operator: row.try_get("operator")?,
                        time_utc: row.try_get("time_utc")?,
                        procedure: row.try_get("procedure")?,
                        verification: row.try_get("verification")?,
                        result: row.try_get("result")?,
                        violations: row.try_get("violations")?,
                        recording_path: row.try_get("recording_path")?,
                        recording_sha256: row.try_get("recording_sha256")?,
                        certificate_path: row.try_get("certificate_path")?,
                    })
                })
                .collect::<Result<Vec<_>, sqlx::Error>>()?;
            let mut q = sqlx::query(&params_sql);
            for a in &args {
                q = match a {
                    Arg::Text(s) => q.bind(s.as_str()),
                    Arg::Int(i) => q.bind(*i),
                };
            }
            let params = q
                .fetch_all(pool)
                .await?
                .iter()
                .map(|row| {
                    Ok((
                        row.try_get::<i64, _>("calibration_id")?,
                        Parameter { name: row.try_get("name")?, value: row.try_get("value")?, sigma: row.try_get("sigma")? },
                    ))
                })
                .collect::<Result<Vec<_>, sqlx::Error>>()?;
            Ok((rows, params))
        }
        .await)
        .map_err(self.query_error("list"))?;
        let mut by_id: HashMap<i64, Vec<Parameter>> = HashMap::new();
        for (id, p) in params {
            by_id.entry(id).or_default().push(p);
        }
        rows.into_iter()
            .map(|r| {
                let parameters = by_id.remove(&r.id).unwrap_or_default();
                self.record(r, parameters)
            })
            .collect()
    }

    fn record(&self, r: Row0, parameters: Vec<Parameter>) -> Result<StoredRecord, ResultsError> {
        let corrupt = |problem: String| ResultsError::Corrupt {
            url: self.url.clone(),
            id: r.id,
            problem,
        };
        let verification =
            serde_json::from_str(&r.verification).map_err(|e| corrupt(format!("verification is not JSON: {e}")))?;
        let violations = serde_json::from_str(&r.violations)
            .map_err(|e| corrupt(format!("violations are not a JSON list of strings: {e}")))?;
        Ok(StoredRecord {
            id: r.id,
            record: CalibrationRecord {
                serial: r.serial,
                unit: r.unit,
                product: r.product,
                station: r.station,
                operator: r.operator,
                time_utc: r.time_utc,
                procedure: r.procedure,
                parameters,
                verification,
                result: r.result,
                violations,
                recording_path: r.recording_path,
                recording_sha256: r.recording_sha256,
                certificate_path: r.certificate_path,
            },
        })
    }

    /// Every calibration of one unit, oldest first.
    pub async fn history(&self, serial: &str) -> Result<Vec<StoredRecord>, ResultsError> {
        self.list(&Filter {
            serial: Some(serial.to_string()),
            ..Filter::default()
        })
        .await
    }

    /// One parameter across every unit of a product, in time order (then insertion order).
    pub async fn trend(&self, param: &str, product: &str) -> Result<Vec<TrendPoint>, ResultsError> {
        let sql = "SELECT c.serial, c.time_utc, p.value, p.sigma FROM parameters p \
                   JOIN calibrations c ON c.id = p.calibration_id \
                   WHERE p.name = $1 AND c.product = $2 ORDER BY c.time_us, c.id";
        on_pool!(self, pool => async {
            sqlx::query(sql)
                .bind(param)
                .bind(product)
                .fetch_all(pool)
                .await?
                .iter()
                .map(|row| {
                    Ok(TrendPoint {
                        serial: row.try_get("serial")?,
                        time_utc: row.try_get("time_utc")?,
                        value: row.try_get("value")?,
                        sigma: row.try_get("sigma")?,
                    })
                })
                .collect::<Result<Vec<_>, sqlx::Error>>()
        }
        .await)
        .map_err(self.query_error("trend"))
    }

    /// The distinct parameter names stored (of one product, or of all), sorted.
    pub async fn parameter_names(&self, product: Option<&str>) -> Result<Vec<String>, ResultsError> {
        let sql = match product {
            Some(_) => {
                "SELECT DISTINCT p.name FROM parameters p JOIN calibrations c ON c.id = p.calibration_id \
                 WHERE c.product = $1"
            }
            None => "SELECT DISTINCT name FROM parameters",
        };
        let mut names = on_pool!(self, pool => async {
            let mut q = sqlx::query_scalar::<_, String>(sql);
            if let Some(p) = product {
                q = q.bind(p);
            }
            q.fetch_all(pool).await
        }
        .await)
        .map_err(self.query_error("listing parameter names"))?;
        // Sorted here: a PostgreSQL server's collation need not be byte order, SQLite's is.
        names.sort();
        Ok(names)
    }

    /// The distinct products stored, sorted.
    pub async fn products(&self) -> Result<Vec<String>, ResultsError> {
        let mut names =
            on_pool!(self, pool => sqlx::query_scalar::<_, String>("SELECT DISTINCT product FROM calibrations")
            .fetch_all(pool)
            .await)
            .map_err(self.query_error("listing products"))?;
        names.sort();
        Ok(names)
    }
}

/// The record's time in microseconds, once it is known to be storable alike on both backends.
fn validate(r: &CalibrationRecord) -> Result<i64, ResultsError> {
    let bad = |problem: String| ResultsError::BadRecord {
        serial: r.serial.clone(),
        problem,
    };
    if r.serial.is_empty() {
        return Err(bad("the serial number is empty".into()));
    }
    if !RESULTS.contains(&r.result.as_str()) {
        return Err(bad(format!("result {:?} is none of PASS, FAIL, NONE", r.result)));
    }
    let texts = [
        ("serial", r.serial.as_str()),
        ("unit", &r.unit),
        ("product", &r.product),
        ("station", &r.station),
        ("operator", &r.operator),
        ("procedure", &r.procedure),
        ("recording_path", &r.recording_path),
        ("recording_sha256", &r.recording_sha256),
        ("certificate_path", r.certificate_path.as_deref().unwrap_or("")),
    ];
    // PostgreSQL's text cannot hold NUL; refusing it on both keeps the backends alike.
    if let Some((field, _)) = texts.iter().find(|(_, s)| has_nul(s)) {
        return Err(bad(format!("{field} contains a NUL character")));
    }
    let mut seen = std::collections::HashSet::new();
    for p in &r.parameters {
        if has_nul(&p.name) || p.name.is_empty() {
            return Err(bad(format!("parameter name {:?} is empty or contains NUL", p.name)));
        }
        if !seen.insert(p.name.as_str()) {
            return Err(bad(format!("parameter {} appears twice", p.name)));
        }
        // SQLite stores NaN as NULL; a non-finite value would not come back as it went in.
        if !p.value.is_finite() || p.sigma.is_some_and(|s| !s.is_finite()) {
            return Err(bad(format!(
                "parameter {} is not finite (value {}, sigma {:?})",
                p.name, p.value, p.sigma
            )));
        }
    }
    time::rfc3339_us(&r.time_utc).ok_or_else(|| bad(format!("time_utc {:?} is not an RFC 3339 time", r.time_utc)))
}

/// ` WHERE ...` over `calibrations c` for a filter, and the values to bind, in `$N` order.
fn where_clause(f: &Filter) -> Result<(String, Vec<Arg>), ResultsError> {
    let mut conds = Vec::new();
    let mut args = Vec::new();
    let mut push = |cond: &str, arg: Arg| {
        args.push(arg);
        conds.push(format!("{cond} ${}", args.len()));
    };
    if let Some(s) = &f.serial {
        push("c.serial =", Arg::Text(s.clone()));
    }
    if let Some(p) = &f.product {
        push("c.product =", Arg::Text(p.clone()));
    }
    let expected = "an RFC 3339 time or a date YYYY-MM-DD";
    if let Some(s) = &f.since_utc {
        let us = time::bound_us(s, false).ok_or(ResultsError::BadFilter {
            field: "since",
            value: s.clone(),
            expected,
        })?;
        push("c.time_us >=", Arg::Int(us));
    }
    if let Some(s) = &f.until_utc {
        let us = time::bound_us(s, true).ok_or(ResultsError::BadFilter {
            field: "until",
            value: s.clone(),
            expected,
        })?;
        push("c.time_us <=", Arg::Int(us));
    }
    if let Some(r) = &f.result {
        if !RESULTS.contains(&r.as_str()) {
            return Err(ResultsError::BadFilter {
                field: "result",
                value: r.clone(),
                expected: "PASS, FAIL or NONE",
            });
        }
        push("c.result =", Arg::Text(r.clone()));
    }
    let cond = if conds.is_empty() {
        String::new()
    } else {
        format!(" WHERE {}", conds.join(" AND "))
    };
    Ok((cond, args))
}

/// An RFC 3339 time (`2026-12-15T05:00:00.000Z`, any fraction, `Z` or `±HH:MM`) as microseconds since
/// 1970-01-01 UTC, as the database orders records by; `None` when it is not one.
pub fn time_us(rfc3339: &str) -> Option<i64> {
    time::rfc3339_us(rfc3339)
}

/// The SHA-256 of a file's contents, as lowercase hex.
pub fn sha256_file(path: &Path) -> std::io::Result<String> {
    use sha2::{Digest, Sha256};
    use std::io::Read;
    let mut f = std::fs::File::open(path)?;
    let mut h = Sha256::new();
    let mut buf = vec![0u8; 1 << 16];
    loop {
        let n = f.read(&mut buf)?;
        if n == 0 {
            break;
        }
        h.update(&buf[..n]);
    }
    Ok(h.finalize().iter().map(|b| format!("{b:02x}")).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn passwords_are_redacted() {
        assert_eq!(
            redact_url("postgres://u:secret@host:5432/db"),
            "postgres://u:***@host:5432/db"
        );
        assert_eq!(redact_url("postgres://u:p@ss@host/db"), "postgres://u:***@host/db");
        assert_eq!(
            redact_url("postgres://u@host/db?password=secret&x=1"),
            "postgres://u@host/db?password=***&x=1"
        );
        assert_eq!(redact_url("postgres://host/db"), "postgres://host/db");
        assert_eq!(redact_url("sqlite:///tmp/a.db"), "sqlite:///tmp/a.db");
    }

    #[test]
    fn sha256_matches_the_standard_vector() {
        // FIPS 180-2's "abc".
        let dir = std::env::temp_dir().join(format!("ratectl-results-sha-{}", std::process::id()));
        std::fs::write(&dir, "abc").unwrap();
        let h = sha256_file(&dir).unwrap();
        std::fs::remove_file(&dir).unwrap();
        assert_eq!(h, "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad");
    }
}
