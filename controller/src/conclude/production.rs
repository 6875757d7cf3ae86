//! A production run: every unit of a fixture calibrated by one run of the procedure, each fitted and verified
//! with the reference inputs in its own mounting frame, judged against the product's acceptance spec, stored
//! in the results database and given a certificate. A unit whose link failed is reported failed; the others
//! complete. The same conclusion (spec, database, certificate) serves a single IMU's calibration.

use crate::config::Config;
use crate::engine::links::LinkUnit;
use crate::engine::recorder::RecorderHandle;
use crate::engine::sequencer::UnitOutcome;
use anyhow::{bail, Context as _, Result};
use clap::Args;
use ratectl_drivers::bridge::BridgeStats;
use ratectl_procedures::acceptance::spec::{Judgement, Spec};
use ratectl_procedures::estimate::fit::{fit, FitOptions, FitResult, StepData};
use ratectl_procedures::estimate::uncertainty::NoiseModel;
use ratectl_procedures::estimate::verify::{verify, Verification};
use ratectl_procedures::geometry::frames::Mount;
use ratectl_procedures::geometry::site::Site;
use ratectl_procedures::model::Calibration;
use ratectl_procedures::procedure::{Analysis, Context, Procedure};
use ratectl_results::{CalibrationRecord, Parameter, Store};
use std::path::{Path, PathBuf};
use std::process::ExitCode;

#[derive(Args, Clone, Default)]
pub struct ProductionArgs {
    /// The product's acceptance limits (TOML; see docs/src/guide/acceptance.md): every unit calibrated
    /// is judged PASS or FAIL, naming each limit it violates.
    #[arg(long, value_name = "FILE")]
    pub spec: Option<PathBuf>,
    /// The serial number of a single IMU (a fixture's units carry their own; without one a unit is named
    /// `<procedure>-<unit>`).
    #[arg(long, value_name = "SN")]
    pub serial: Option<String>,
    /// Who runs the station, on records and certificates (default $USER); and, on a table with fewer axes,
    /// how the re-mounts of the IMU in its cube are confirmed: `stdin` prints each instruction on stderr and
    /// reads Enter from stdin (each re-mount is checked against gravity), `fail` (the default) refuses a
    /// procedure that needs one before anything moves. Give it twice for both: `--operator kim --operator
    /// stdin`.
    #[arg(long, value_name = "NAME|stdin|fail", action = clap::ArgAction::Append)]
    pub operator: Vec<String>,
    /// Store every completed calibration in this results database (sqlite://FILE or
    /// postgres://USER:PASSWORD@HOST/DB); default the config's `[results] database`, if any.
    #[arg(long, value_name = "URL")]
    pub database: Option<String>,
    /// Write the certificates into DIR (default: beside the recording, `<recording>.<unit>.certificate.html`).
    #[arg(long, value_name = "DIR")]
    pub certificates: Option<PathBuf>,
}

impl ProductionArgs {
    /// The spec parses, before anything moves. (Whether the database answers is found after the run, which
    /// keeps its recording whatever the database does.)
    pub fn check(&self) -> Result<()> {
        if let Some(p) = &self.spec {
            Spec::load(p)?;
        }
        let names: Vec<&String> = self.operator.iter().filter(|o| Self::mode_of(o).is_none()).collect();
        if names.len() > 1 {
            bail!(
                "--operator names two people ({} and {}): give one name",
                names[0],
                names[1]
            );
        }
        let modes = self.operator.iter().filter(|o| Self::mode_of(o).is_some()).count();
        if modes > 1 {
            bail!("--operator gives `stdin` or `fail` more than once: give one");
        }
        Ok(())
    }

    fn mode_of(value: &str) -> Option<crate::engine::operator::OperatorMode> {
        match value {
            "stdin" => Some(crate::engine::operator::OperatorMode::Stdin),
            "fail" => Some(crate::engine::operator::OperatorMode::Fail),
            _ => None,
        }
    }

    /// Who runs the station: the `--operator` that is not `stdin` or `fail`.
    pub fn operator_name(&self) -> Option<&str> {
        self.operator
            .iter()
            .find(|o| Self::mode_of(o).is_none())
            .map(String::as_str)
    }

    /// How re-mounts are confirmed: `--operator stdin` or `--operator fail`.
    pub fn operator_mode(&self) -> Option<crate::engine::operator::OperatorMode> {
        self.operator.iter().find_map(|o| Self::mode_of(o))
    }

    fn database_url(&self, cfg: &Config) -> Option<String> {
        self.database.clone().or_else(|| cfg.results.database.clone())
    }

    /// Whether a single IMU's calibration is concluded (judged, certified, stored): when a spec, a serial, a
    /// certificate directory or a database says the run is a production one.
    pub fn concludes(&self, cfg: &Config) -> bool {
        self.spec.is_some() || self.serial.is_some() || self.certificates.is_some() || self.database_url(cfg).is_some()
    }
}

/// What a fixture run needs besides a single IMU's: a calibration procedure, no resume, no chamber.
pub fn check_fixture_run(procedure: &Procedure, resume: bool, production: &ProductionArgs) -> Result<()> {
    if procedure.analysis != Analysis::Calibration {
        bail!(
            "procedure '{}': a fixture of several units runs calibration procedures (this one is a {:?} analysis)",
            procedure.name,
            procedure.analysis
        );
    }
    if resume {
        bail!("--resume continues a single IMU's run, not a fixture's");
    }
    if !procedure.set_points_c().is_empty() {
        bail!(
            "procedure '{}': a fixture does not run thermal procedures",
            procedure.name
        );
    }
    if production.serial.is_some() {
        bail!("--serial names a single IMU: give each unit its serial=… (or serial in the fixture file)");
    }
    Ok(())
}

/// The run's procedure as the unit of `mount` sees it: the same steps and demands (the table moves once for
/// all), with the reference inputs computed in the unit's own frame.
pub fn unit_procedure(ctx: &Context, mount: Mount, run: &Procedure) -> Procedure {
    let ctx = Context { mount, ..*ctx };
    let mut p = run.clone();
    for s in &mut p.steps {
        let (f, w) = ratectl_procedures::procedure::reference_inputs(&ctx, &s.demand);
        s.specific_force_g = f;
        s.angular_rate_dps = w;
    }
    p
}

/// A unit opened for the run, or given up at once (its link did not open).
pub struct OpenUnit {
    pub link: LinkUnit,
    /// What its link says it is, where the link carries that.
    pub identity: Option<ratectl_drivers::imu::ImuIdentity>,
}

/// A unit's serial number on its records and certificate: the one given (`--serial`, `serial=`), else
/// the one its device reports, else `fallback`. A given one that differs from the device's is kept, with
/// a warning: it is the operator's word against the device's.
pub fn serial_of(
    given: Option<&str>,
    identity: Option<&ratectl_drivers::imu::ImuIdentity>,
    fallback: impl FnOnce() -> String,
) -> String {
    let reported = identity.and_then(|i| i.serial.as_deref());
    match (given, reported) {
        (Some(g), Some(r)) if g != r => {
            tracing::warn!("serial {g} given; the device reports {r}: the records carry {g}");
            g.to_string()
        }
        (Some(g), _) => g.to_string(),
        (None, Some(r)) => r.to_string(),
        (None, None) => fallback(),
    }
}

/// Opens every unit's link. A link that does not open fails that unit only; a fixture whose every link fails
/// does not start.
pub async fn open_units(
    units: Vec<LinkUnit>,
    imus: &mut Vec<Box<dyn ratectl_drivers::ImuSource>>,
) -> Result<Vec<OpenUnit>> {
    let mut out = Vec::new();
    let mut failed = Vec::new();
    for u in units {
        match ratectl_drivers::open_imu(&u.uri).await {
            Ok(imu) => {
                let identity = imu.identity();
                imus.push(imu);
                out.push(OpenUnit { link: u, identity });
            }
            Err(e) => {
                let e = ratectl_drivers::chain(&e);
                tracing::error!("unit {}: cannot open {}: {e}; it is left out of the run", u.name, u.uri);
                failed.push(format!("{} ({}): {e}", u.name, u.uri));
            }
        }
    }
    if out.is_empty() && !failed.is_empty() {
        bail!("no unit's IMU link opens: {}", failed.join("; "));
    }
    if !failed.is_empty() {
        eprintln!(
            "warning: units left out, their links do not open: {}",
            failed.join("; ")
        );
    }
    Ok(out)
}

/// CPU time and wall time of this process from a start.
#[derive(Debug, Clone, Copy)]
pub struct Usage {
    wall: std::time::Instant,
    cpu_s: f64,
}

/// Wall and CPU seconds over a stretch of the run.
#[derive(Debug, Clone, Copy, Default, serde::Serialize)]
pub struct Elapsed {
    pub wall_s: f64,
    /// User + system CPU of the whole process (the in-process simulator included, with --sim).
    pub cpu_s: f64,
}

impl Usage {
    pub fn now() -> Usage {
        Usage {
            wall: std::time::Instant::now(),
            cpu_s: process_cpu_s(),
        }
    }
    pub fn elapsed(&self) -> Elapsed {
        Elapsed {
            wall_s: self.wall.elapsed().as_secs_f64(),
            cpu_s: process_cpu_s() - self.cpu_s,
        }
    }
}

fn process_cpu_s() -> f64 {
    use nix::sys::resource::{getrusage, UsageWho};
    getrusage(UsageWho::RUSAGE_SELF).map_or(0.0, |u| {
        let t = |tv: nix::sys::time::TimeVal| tv.tv_sec() as f64 + tv.tv_usec() as f64 * 1e-6;
        t(u.user_time()) + t(u.system_time())
    })
}

/// A fixture run after the sequencer: the units and what became of each.
pub struct FixtureRun<'a> {
    pub procedure: &'a Procedure,
    pub units: &'a [OpenUnit],
    pub outcomes: Vec<UnitOutcome>,
    /// Each unit's link counters, as its task handed them back.
    pub stats: Vec<Option<BridgeStats>>,
    pub site: Site,
    /// The noise model given (`--imu-profile`, `--noise`); on the simulator each unit's own profile otherwise.
    pub noise: Option<NoiseModel>,
    pub fit_args: &'a crate::cli::fit::FitArgs,
}

/// One unit's result.
pub struct UnitResult {
    pub name: String,
    pub serial: String,
    pub mount: Mount,
    pub failed: Option<String>,
    pub steps: Vec<StepData>,
    pub fitted: Option<(FitResult, Verification)>,
    pub truth: Option<Calibration>,
    pub stats: Option<BridgeStats>,
    /// What the unit's device said it is.
    pub identity: Option<ratectl_drivers::imu::ImuIdentity>,
}

impl FixtureRun<'_> {
    /// Fits and verifies every unit that completed, with its own noise model, and attaches the results to
    /// the recording (`units.json`: per unit its mount, calibration, verification, fit, link counters).
    pub fn fit_all(self, rec: &RecorderHandle) -> Result<Vec<UnitResult>> {
        let mut out = Vec::new();
        for ((u, o), stats) in self.units.iter().zip(self.outcomes).zip(self.stats) {
            let noise = self.noise.clone().or_else(|| {
                u.link
                    .profile
                    .as_ref()
                    .and_then(|p| crate::cli::fit::noise_from_profile(p, "the simulator's IMU profile"))
            });
            let opts: FitOptions =
                crate::cli::fit::options(self.fit_args, noise, self.site, self.procedure.sample_rate_hz)?;
            let mut failed = o.failed.clone();
            let fitted = if failed.is_none() {
                match fit(&o.steps, &opts) {
                    Ok(r) => {
                        let ver = verify(&o.steps, &r.model);
                        rec.fitted(&o.steps, Some(&u.link.name), &r);
                        Some((r, ver))
                    }
                    Err(e) => {
                        failed = Some(format!("the fit failed: {e}"));
                        None
                    }
                }
            } else {
                None
            };
            out.push(UnitResult {
                serial: serial_of(u.link.serial.as_deref(), u.identity.as_ref(), || {
                    format!("{}-{}", self.procedure.name, u.link.name)
                }),
                identity: u.identity.clone(),
                name: u.link.name.clone(),
                mount: u.link.mount,
                failed,
                steps: o.steps,
                fitted,
                truth: u.link.truth,
                stats,
            });
        }
        let doc: Vec<serde_json::Value> = out.iter().map(|r| r.json(None)).collect::<Result<_>>()?;
        rec.attach_json("units.json", serde_json::json!(doc));
        Ok(out)
    }
}

impl UnitResult {
    /// `{"name", "serial", "mount_rpy_deg", "status", "failure"?, "samples", "link"?, "calibration"?, "truth"?,
    /// "verification"?, "fit"?, "acceptance"?}`.
    fn json(&self, judgement: Option<&Judgement>) -> Result<serde_json::Value> {
        let mut doc = match &self.fitted {
            Some((f, v)) => crate::output::report::result_json(f, v, self.truth.as_ref(), None)?,
            None => serde_json::json!({}),
        };
        doc["name"] = serde_json::json!(self.name);
        doc["serial"] = serde_json::json!(self.serial);
        doc["mount_rpy_deg"] = serde_json::json!(self.mount.rpy_deg);
        doc["status"] = serde_json::json!(if self.failed.is_some() { "failed" } else { "calibrated" });
        if let Some(f) = &self.failed {
            doc["failure"] = serde_json::json!(f);
        }
        doc["steps"] = serde_json::json!(self.steps.len());
        doc["samples"] = serde_json::json!(self.steps.iter().map(|s| s.samples()).sum::<u64>());
        if let Some(s) = &self.stats {
            doc["link"] = serde_json::json!({
                "frames": s.frames, "crc_errors": s.crc_errors, "bytes_dropped": s.bytes_dropped,
                "gaps": s.gaps, "samples_missing": s.samples_missing,
            });
        }
        if let Some(j) = judgement {
            doc["acceptance"] = serde_json::to_value(j)?;
            doc["result"] = serde_json::json!(j.result());
        }
        Ok(doc)
    }
}

/// Where the conclusion goes: the spec, the database, the certificates, the identities on them.
pub struct Conclusion<'a> {
    pub production: &'a ProductionArgs,
    pub cfg: &'a Config,
    pub procedure: &'a str,
    pub site: Site,
}

/// A unit concluded: its judgement, its record (as stored, or as it would have been), its certificate.
pub struct Concluded {
    pub judgement: Option<Judgement>,
    pub record: Option<CalibrationRecord>,
    pub certificate: Option<PathBuf>,
}

impl Concluded {
    /// Adds `"result"`, `"acceptance"`, `"serial"` and `"certificate"` to a result document.
    pub fn add_to_json(&self, doc: &mut serde_json::Value) -> Result<()> {
        if let Some(j) = &self.judgement {
            doc["acceptance"] = serde_json::to_value(j)?;
            doc["result"] = serde_json::json!(j.result());
        }
        if let Some(r) = &self.record {
            doc["serial"] = serde_json::json!(r.serial);
        }
        if let Some(p) = &self.certificate {
            doc["certificate"] = serde_json::json!(p);
        }
        Ok(())
    }

    /// The verdict, each violated limit, the certificate and the database, as text lines.
    pub fn text(&self, db: &DbOutcome) -> String {
        let mut s = String::new();
        if let Some(j) = &self.judgement {
            s += &format!("acceptance ({}): {}\n", j.product, j.result());
            for c in j.violations() {
                s += &format!("  violated: {}\n", c.describe());
            }
        }
        if let Some(p) = &self.certificate {
            s += &format!("certificate: {}\n", p.display());
        }
        match (&db.url, &db.error) {
            (Some(url), None) => s += &format!("stored in {url} (record {:?})\n", db.stored),
            (Some(_), Some(e)) => s += &format!("NOT stored: {e}\n"),
            _ => {}
        }
        s
    }

    /// 0 when passed (or no spec) and stored, 1 when the database failed, 2 when the spec failed.
    pub fn exit_code(&self, db: &DbOutcome) -> ExitCode {
        ExitCode::from(if db.error.is_some() {
            1
        } else if self.judgement.as_ref().is_some_and(|j| !j.pass) {
            2
        } else {
            0
        })
    }
}

/// What became of the database for the run: stored (with ids), not configured, or not reachable.
#[derive(Debug, Clone, serde::Serialize)]
pub struct DbOutcome {
    pub url: Option<String>,
    pub stored: Vec<i64>,
    pub error: Option<String>,
}

impl Conclusion<'_> {
    /// Judges, certifies and stores every unit that was calibrated. The recording is closed: its hash is on
    /// every record and certificate. A database that cannot be reached is reported (the recording is kept and
    /// its path said), and is not an error of the run.
    pub async fn conclude(&self, units: &[UnitResult], recording: &Path) -> Result<(Vec<Concluded>, DbOutcome)> {
        let spec = match &self.production.spec {
            Some(p) => Some(Spec::load(p)?),
            None => None,
        };
        // Records outlive the working directory they were made in.
        let recording_abs = std::fs::canonicalize(recording).unwrap_or_else(|_| recording.to_path_buf());
        let hash = ratectl_results::sha256_file(recording)
            .with_context(|| format!("cannot hash the recording {}", recording.display()))?;
        let station = self
            .cfg
            .results
            .station
            .clone()
            .or_else(|| nix::unistd::gethostname().ok().and_then(|h| h.into_string().ok()))
            .unwrap_or_else(|| "unknown".into());
        let operator = self
            .production
            .operator_name()
            .map(str::to_string)
            .or_else(|| std::env::var("USER").ok())
            .unwrap_or_else(|| "unknown".into());
        let time_utc = crate::output::report::utc_rfc3339(std::time::SystemTime::now());
        let mut out = Vec::new();
        for u in units {
            let Some((f, v)) = &u.fitted else {
                out.push(Concluded {
                    judgement: None,
                    record: None,
                    certificate: None,
                });
                continue;
            };
            let cal = f.calibration();
            let judgement = spec.as_ref().map(|s| s.evaluate(&cal, v));
            let sigma = cal.sigma.map(|s| s.as_calibration().named_values());
            let parameters = cal
                .named_values()
                .into_iter()
                .map(|(name, value)| Parameter {
                    sigma: sigma
                        .as_ref()
                        .and_then(|s| s.iter().find(|(n, _)| *n == name).map(|(_, v)| *v)),
                    name,
                    value,
                })
                .collect();
            let cert_path = match &self.production.certificates {
                Some(dir) => {
                    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
                    dir.join(format!("{}.certificate.html", u.serial_file_name()))
                }
                None => recording.with_extension(format!("{}.certificate.html", u.name)),
            };
            let record = CalibrationRecord {
                serial: u.serial.clone(),
                unit: u.name.clone(),
                product: spec.as_ref().map_or_else(String::new, |s| s.product.clone()),
                station: station.clone(),
                operator: operator.clone(),
                time_utc: time_utc.clone(),
                procedure: self.procedure.to_string(),
                parameters,
                verification: serde_json::to_value(v)?,
                result: judgement.as_ref().map_or("NONE", |j| j.result()).to_string(),
                violations: judgement
                    .as_ref()
                    .map(|j| j.violations().map(|c| c.describe()).collect())
                    .unwrap_or_default(),
                recording_path: recording_abs.display().to_string(),
                recording_sha256: hash.clone(),
                certificate_path: Some(cert_path.display().to_string()),
            };
            let truth_note = u.truth.as_ref().map(|_| {
                "simulated unit (sim-table): its error parameters are known, and the fit is compared with them \
                 in the run's JSON"
                    .to_string()
            });
            let input = crate::output::certificate::CertificateInput {
                record: &record,
                verification: v,
                judgement: judgement.as_ref(),
                site: &self.site,
                mount: &u.mount,
                imu_temperature_c: None,
                residual_svgs: crate::output::certificate::residual_svgs(&u.steps, &f.model)?,
                truth_note,
                identity: u.identity.as_ref(),
            };
            crate::output::certificate::write(&input, &cert_path)?;
            out.push(Concluded {
                judgement,
                record: Some(record),
                certificate: Some(cert_path),
            });
        }
        let url = self.production.database_url(self.cfg);
        let mut db = DbOutcome {
            url: url.as_deref().map(ratectl_results::redact_url),
            stored: Vec::new(),
            error: None,
        };
        if let Some(url) = &url {
            match store(url, &out).await {
                Ok(ids) => db.stored = ids,
                Err(e) => {
                    let msg = format!(
                        "{e:#}; nothing was stored: the recording {} is kept, and holds every result (ratectl fit can redo them)",
                        recording.display()
                    );
                    tracing::error!("{msg}");
                    eprintln!("error: {msg}");
                    db.error = Some(msg);
                }
            }
        }
        Ok((out, db))
    }
}

async fn store(url: &str, units: &[Concluded]) -> Result<Vec<i64>> {
    let store = Store::open(url).await?;
    let mut ids = Vec::new();
    for r in units.iter().filter_map(|c| c.record.as_ref()) {
        ids.push(store.insert(r).await?);
    }
    store.close().await;
    Ok(ids)
}

impl UnitResult {
    /// The serial as a file name: anything but letters, digits, `-` and `_` becomes `_`.
    fn serial_file_name(&self) -> String {
        self.serial
            .chars()
            .map(|c| {
                if c.is_ascii_alphanumeric() || c == '-' || c == '_' {
                    c
                } else {
                    '_'
                }
            })
            .collect()
    }
}

/// The fixture run's output: per unit its result, and the run's throughput and units per table-hour.
pub struct FixtureDone {
    pub units: Vec<UnitResult>,
    pub concluded: Vec<Concluded>,
    pub db: DbOutcome,
    /// Over the sequencing.
    pub usage: Elapsed,
    /// The table's time of the run, s: simulated time on the simulator, else wall time.
    pub table_time_s: f64,
    pub json: bool,
    pub quiet: bool,
}

impl FixtureDone {
    /// Prints it (text or JSON); the exit code is 0 when every unit was calibrated and passed (or had no spec),
    /// 1 when one failed its link or its fit, 2 when one failed the spec only.
    pub fn print(self, recording: &Path) -> Result<ExitCode> {
        let samples: u64 = self.units.iter().filter_map(|u| u.stats.map(|s| s.frames)).sum();
        let calibrated = self.units.iter().filter(|u| u.fitted.is_some()).count();
        let per_hour = if self.table_time_s > 0.0 {
            calibrated as f64 * 3600.0 / self.table_time_s
        } else {
            0.0
        };
        let throughput = serde_json::json!({
            "samples": samples,
            "wall_s": self.usage.wall_s,
            "cpu_s": self.usage.cpu_s,
            "samples_per_s": samples as f64 / self.usage.wall_s.max(1e-9),
            "cpu_per_wall": self.usage.cpu_s / self.usage.wall_s.max(1e-9),
        });
        let link_failed = self.units.iter().any(|u| u.failed.is_some());
        let spec_failed = self
            .concluded
            .iter()
            .any(|c| c.judgement.as_ref().is_some_and(|j| !j.pass));
        if self.json {
            let mut units = Vec::new();
            for (u, c) in self.units.iter().zip(&self.concluded) {
                let mut d = u.json(c.judgement.as_ref())?;
                if let Some(p) = &c.certificate {
                    d["certificate"] = serde_json::json!(p);
                }
                units.push(d);
            }
            let doc = serde_json::json!({
                "units": units,
                "recording": recording,
                "table_time_s": self.table_time_s,
                "units_per_table_hour": per_hour,
                "throughput": throughput,
                "database": self.db,
            });
            println!("{}", serde_json::to_string_pretty(&doc)?);
        } else if !self.quiet {
            println!(
                "{:<10} {:<14} {:<22} {:<10} {:>9}  details",
                "unit", "serial", "mount r,p,y deg", "status", "samples"
            );
            for (u, c) in self.units.iter().zip(&self.concluded) {
                let mount = format!(
                    "{:.0},{:.0},{:.0}",
                    u.mount.rpy_deg[0], u.mount.rpy_deg[1], u.mount.rpy_deg[2]
                );
                let status = match (&u.failed, &c.judgement) {
                    (Some(_), _) => "FAILED",
                    (None, Some(j)) => j.result(),
                    (None, None) => "calibrated",
                };
                let details = match (&u.failed, &c.judgement) {
                    (Some(why), _) => why.clone(),
                    (None, Some(j)) if !j.pass => j.violations().map(|c| c.describe()).collect::<Vec<_>>().join("; "),
                    _ => c
                        .certificate
                        .as_ref()
                        .map_or(String::new(), |p| format!("certificate {}", p.display())),
                };
                let n: u64 = u.steps.iter().map(|s| s.samples()).sum();
                println!(
                    "{:<10} {:<14} {:<22} {:<10} {:>9}  {details}",
                    u.name, u.serial, mount, status, n
                );
            }
            println!(
                "{calibrated} of {} units calibrated in {:.0} s of table time: {per_hour:.1} units per table-hour",
                self.units.len(),
                self.table_time_s
            );
            println!(
                "{samples} samples in {:.1} s ({:.0} samples/s), CPU {:.1} s ({:.0} % of one core)",
                self.usage.wall_s,
                samples as f64 / self.usage.wall_s.max(1e-9),
                self.usage.cpu_s,
                100.0 * self.usage.cpu_s / self.usage.wall_s.max(1e-9)
            );
            match (&self.db.url, &self.db.error) {
                (Some(url), None) => println!("stored {} records in {url}", self.db.stored.len()),
                (Some(_), Some(e)) => println!("NOT stored: {e}"),
                _ => {}
            }
            println!("recording: {}", recording.display());
        }
        Ok(ExitCode::from(if link_failed || self.db.error.is_some() {
            1
        } else if spec_failed {
            2
        } else {
            0
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::operator::OperatorMode;

    fn args(ops: &[&str]) -> ProductionArgs {
        ProductionArgs {
            operator: ops.iter().map(|s| s.to_string()).collect(),
            ..Default::default()
        }
    }

    /// `--operator` names the station's operator and, as `stdin` or `fail`, how re-mounts are confirmed: one
    /// of each at most.
    #[test]
    fn operator_is_a_name_a_confirmation_mode_or_both() {
        let a = args(&["kim", "stdin"]);
        a.check().unwrap();
        assert_eq!(
            (a.operator_name(), a.operator_mode()),
            (Some("kim"), Some(OperatorMode::Stdin))
        );
        let b = args(&["fail"]);
        assert_eq!((b.operator_name(), b.operator_mode()), (None, Some(OperatorMode::Fail)));
        let e = args(&["kim", "lee"]).check().unwrap_err().to_string();
        assert!(e.contains("two people (kim and lee)"), "{e}");
        let e = args(&["stdin", "fail"]).check().unwrap_err().to_string();
        assert!(e.contains("more than once"), "{e}");
    }
}
