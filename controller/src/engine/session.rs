//! One `ratectl run`, in its phases: [`prepare`] (the procedure, its limits and the config, checked before
//! anything opens), [`connect`] (the links, the recorder), [`Session::acquire`] (the sequencer's run with its
//! re-measure, the table brought to rest) and [`Session::conclude`] (the fit and verification or the run's
//! analysis, the attachments, the report). `cli/run.rs` parses the command line, offers the dry run between
//! prepare and connect, and installs the signal handler before acquire.

use crate::cli::fit::FitArgs;
use crate::conclude::noise;
use crate::conclude::production::{self, OpenUnit, ProductionArgs};
use crate::config::Config;
use crate::engine::links::LinkArgs;
use crate::engine::recorder::{RecorderHandle, RecorderThread};
use crate::engine::sequencer::{run_safely, ImuMsg, RunOutcome, SeqUnit, Sequencer, Stop};
use crate::engine::{fewer_axes, guardian, safety};
use crate::output::progress::RunOutput;
use crate::output::report;
use anyhow::{Context as _, Result};
use ratectl_drivers::bridge::BridgeStats;
use ratectl_drivers::imu::ImuIdentity;
use ratectl_procedures::estimate::fit::{fit, FitOptions, StepData};
use ratectl_procedures::estimate::uncertainty::NoiseModel;
use ratectl_procedures::model::profile::ImuProfile;
use ratectl_procedures::model::Calibration;
use ratectl_procedures::procedure::{Analysis, Context, Procedure};
use ratectl_recordings::RunMeta;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;

/// The run metadata key of the cube's squareness, arcsec, in a run with re-mounts.
pub const CUBE_SQUARENESS_KEY: &str = "cube_squareness_arcsec";

/// The run metadata of what a unit's link says it is: `{prefix}model`, `serial`, `product_id`, `firmware`.
fn identity_meta(extra: &mut BTreeMap<String, String>, prefix: &str, id: Option<&ImuIdentity>) {
    let Some(id) = id else { return };
    for (key, v) in [
        ("model", &id.model),
        ("serial", &id.serial),
        ("product_id", &id.product_id),
        ("firmware", &id.firmware),
    ] {
        if let Some(v) = v {
            extra.insert(format!("{prefix}{key}"), v.clone());
        }
    }
}

/// How long the chamber has to answer each Modbus request.
const CHAMBER_REPLY_TIMEOUT: Duration = Duration::from_millis(1000);

/// What the command line asks of a session besides the procedure (the options of `ratectl run`; see
/// `cli::run::RunArgs`).
pub struct Request<'a> {
    pub links: &'a LinkArgs,
    pub record: Option<&'a Path>,
    pub json: bool,
    pub no_remeasure: bool,
    pub optimize_order: bool,
    pub max_time_ratio: f64,
    pub fit: &'a FitArgs,
    pub production: &'a ProductionArgs,
    /// Who confirms the re-mounts of a table with fewer axes; `None` refuses them, as `fail` does.
    pub operator: Option<crate::engine::operator::OperatorMode>,
}

/// The procedure, checked against the limits, and the config with the limits it runs under.
pub struct Prepared {
    pub procedure: Procedure,
    pub cfg: Config,
    /// The site and the IMU's mounting of the config.
    ctx: Context,
    resume: Option<crate::engine::resume::Resume>,
    /// As asked, for the procedure to be loaded again for a table with fewer axes.
    name: String,
    dwell_s: Option<f64>,
}

/// Prepare: loads the procedure (`dwell_s` replacing its dwells), derives the limits it runs under and checks
/// it against them and the chamber's, and against what its analysis needs; with `resume`, finds where the
/// run recorded there stopped. Nothing is opened.
pub fn prepare(name: &str, dwell_s: Option<f64>, resume: Option<&Path>, cfg: Config) -> Result<Prepared> {
    let ctx = cfg.context();
    let mut procedure = Procedure::load(name, &ctx)?;
    if let Some(d) = dwell_s {
        procedure.set_dwell_s(d)?;
    }
    let cfg = Config {
        limits: safety::limits_for(&procedure, &cfg.limits)?,
        ..cfg
    };
    safety::check_procedure(&procedure, &cfg.limits)?;
    safety::check_chamber_commands(&procedure, &cfg.chamber.limits)?;
    if procedure.analysis == Analysis::Thermal {
        crate::conclude::thermal::check_ramp(&procedure, &cfg)?;
    }
    if procedure.analysis == Analysis::Magnetometer {
        crate::conclude::magnetic::check_attitudes(&procedure, &ctx.site, &ctx.mount)?;
    }
    let resume = match resume {
        Some(p) => Some(crate::engine::resume::prepare(p, &mut procedure)?),
        None => None,
    };
    Ok(Prepared {
        procedure,
        cfg,
        ctx,
        resume,
        name: name.to_string(),
        dwell_s,
    })
}

/// The procedure as a table of `axes` axes runs it (`fewer_axes::adapt`), with the limits it runs under;
/// `prepared` as it is on three axes. Refuses what a run with re-mounts cannot do, and a run with re-mounts
/// without an operator, before anything moves.
fn for_table(prepared: &mut Prepared, axes: u8, req: &Request<'_>, units: bool) -> Result<()> {
    if axes >= 3 {
        return Ok(());
    }
    let mut cfg = prepared.cfg.clone();
    let a = fewer_axes::adapt(&prepared.name, prepared.dwell_s, axes, &mut cfg)?;
    let Some(what) = a.remounts else {
        return Ok(());
    };
    if units {
        anyhow::bail!("{what}: a fixture of several units cannot be re-mounted in one cube");
    }
    if prepared.resume.is_some() {
        anyhow::bail!("{what}: a run with re-mounts cannot be resumed; run it again from the start");
    }
    if req.optimize_order {
        anyhow::bail!("{what}, grouped by placement: --optimize-order would undo that");
    }
    if let Some(why) = a.refused {
        anyhow::bail!("{why}");
    }
    if req.operator != Some(crate::engine::operator::OperatorMode::Stdin) {
        let first = a.procedure.remounts(&prepared.ctx)[0]
            .mount
            .expect("a re-mount step carries its mount");
        anyhow::bail!(
            "{what} ({}): give --operator stdin to confirm each at the terminal, or run it from the TUI",
            crate::cli::procedure::instruction(&first, &cfg)
        );
    }
    tracing::info!("{what}");
    prepared.procedure = a.procedure;
    prepared.cfg = cfg;
    Ok(())
}

/// A run connected: its links open, its recording started.
pub struct Session {
    procedure: Procedure,
    cfg: Config,
    ctx: Context,
    /// The dwells of a run resumed, which are not measured again.
    done: Option<Vec<StepData>>,
    /// A resumed run's earlier parts, oldest first: where its noise analysis reads those dwells back.
    earlier_parts: Vec<PathBuf>,
    table: safety::Supervised,
    /// Stops the table if ratectl dies or hangs; dismissed once the table is at rest.
    guardian: Option<guardian::Guardian>,
    imus: Vec<Box<dyn ratectl_drivers::ImuSource>>,
    /// Who the single IMU says it is (an IIO ADIS's serial number), where its link carries that.
    imu_identity: Option<ImuIdentity>,
    units: Vec<OpenUnit>,
    chamber: Option<Box<dyn ratectl_drivers::chamber::Chamber>>,
    sim: Option<crate::engine::sim::SimHandle>,
    sim_profile: Option<ImuProfile>,
    truth: Option<Calibration>,
    noise: Option<NoiseModel>,
    fit_opts: Option<FitOptions>,
    record_path: PathBuf,
    recorder: RecorderThread,
    rec: RecorderHandle,
    /// Who re-mounts the IMU, for a procedure that needs it on this table.
    operator: Option<crate::engine::operator::OperatorLink>,
}

/// Connect: resolves the links (or starts the simulator), settles the fit's options (and with
/// `--optimize-order` the step order), opens the table, the IMUs and the chamber, and starts the recording.
pub async fn connect(req: &Request<'_>, prepared: Prepared, out: &mut RunOutput) -> Result<Session> {
    let Prepared {
        mut procedure,
        mut cfg,
        ctx,
        mut resume,
        name,
        dwell_s,
    } = prepared;
    let crate::engine::links::Links {
        table_uri,
        imu_uri,
        sim,
        sim_profile,
        chamber_uri,
        units,
    } = req
        .links
        .links(&cfg, !procedure.set_points_c().is_empty())
        .with_context(|| format!("procedure '{}'", procedure.name))?;
    if !units.is_empty() {
        production::check_fixture_run(&procedure, resume.is_some(), req.production)?;
    }
    req.production.check()?;
    let truth: Option<Calibration> = sim.as_ref().map(|h| h.truth());
    // The noise model: the one given, else on the simulator its IMU profile. The fit's options are settled
    // before anything moves: the re-measure at the end of the run needs them, and a bad noise model should
    // stop the run before it starts; the profile is kept in the recording so that an offline fit has it too.
    let fitted = matches!(procedure.analysis, Analysis::Calibration | Analysis::Thermal);
    let noise = if req.optimize_order || fitted {
        match (crate::cli::fit::noise_model(req.fit, None)?, &sim_profile) {
            (Some(n), _) => Some(n),
            (None, Some(p)) => crate::cli::fit::noise_from_profile(p, "the simulator's IMU profile"),
            (None, None) => None,
        }
    } else {
        None
    };
    if req.optimize_order {
        let noise = noise.clone().unwrap_or_else(crate::cli::plan::default_noise);
        let opts = crate::cli::fit::options(req.fit, Some(noise), ctx.site, procedure.sample_rate_hz)?;
        let table = crate::cli::plan::table(&cfg);
        let best = ratectl_procedures::procedure::plan::optimize_order(&procedure, &table, &opts, req.max_time_ratio)?;
        procedure = ratectl_procedures::procedure::plan::reordered(&procedure, &best.order)?;
        tracing::info!(
            "optimised step order ({:.0} s predicted): {:?}",
            best.schedule.duration_s,
            best.order
        );
    }

    let reply_timeout = Duration::from_millis(cfg.table.reply_timeout_ms);
    // The in-process simulator dies with ratectl: only a table of its own gets a guardian.
    let guarded = cfg.table.guardian && sim.is_none();
    let (table, pending_guardian) = guardian::open_guarded(&table_uri, reply_timeout, guarded).await?;
    let mut imus = Vec::new();
    if units.is_empty() {
        imus.push(ratectl_drivers::open_imu(&imu_uri).await?);
    }
    let imu_identity = imus.first().and_then(|i| i.identity());
    let units = production::open_units(units, &mut imus).await?;
    // The IMU's own rate, where its link knows it (or the simulator's), is the run's: a procedure written for
    // another keeps every dwell as long in time, in the IMU's samples.
    let link_hz: Vec<f64> = imus.iter().filter_map(|i| i.sample_rate_hz()).collect();
    if let Some(&hz) = link_hz.first() {
        if link_hz.iter().any(|r| (r - hz).abs() > 1e-9 * hz) {
            anyhow::bail!(
                "the units output at different rates ({link_hz:?} Hz): a fixture's units are sampled together"
            );
        }
    }
    if let Some(hz) = link_hz
        .first()
        .copied()
        .or(sim_profile.as_ref().map(|p| p.sample_rate_hz))
    {
        if (hz - procedure.sample_rate_hz).abs() > 1e-9 * hz {
            if resume.is_some() {
                anyhow::bail!(
                    "the IMU outputs at {hz} Hz, the run to resume sampled at {} Hz",
                    procedure.sample_rate_hz
                );
            }
            tracing::info!(
                "the IMU outputs at {hz} Hz: procedure '{}' (written for {} Hz) runs at that rate, every dwell as long",
                procedure.name,
                procedure.sample_rate_hz
            );
            procedure = procedure.at_rate(hz);
        }
    }
    let chamber = match (&chamber_uri, procedure.set_points_c().is_empty()) {
        (Some(uri), _) => {
            let mut c = ratectl_drivers::chamber::open_chamber(uri, &cfg.chamber, CHAMBER_REPLY_TIMEOUT).await?;
            let idn = c
                .identify()
                .await
                .with_context(|| format!("temperature chamber {uri}"))?;
            tracing::info!("chamber: {idn}");
            Some(c)
        }
        (None, false) => anyhow::bail!(
            "procedure '{}' commands a temperature chamber: give --chamber URI (or --sim)",
            procedure.name
        ),
        (None, true) => None,
    };
    // A table with fewer axes: the others locked at 0°, and a procedure that turns one refused here, before
    // anything moves.
    let (table, axes) = fewer_axes::LockedAxes::wrap(table)
        .await
        .with_context(|| format!("the table at {table_uri} does not say how many axes it has"))?;
    // What the table cannot reach becomes a re-mount by hand, or the run is refused here.
    let mut again = Prepared {
        procedure,
        cfg,
        ctx,
        resume,
        name,
        dwell_s,
    };
    for_table(&mut again, axes, req, !units.is_empty())?;
    (procedure, cfg, resume) = (again.procedure, again.cfg, again.resume);
    let operator = (!procedure.remounts(&ctx).is_empty()).then(crate::engine::operator::stdin);
    fewer_axes::check_procedure(&procedure, axes).map_err(anyhow::Error::msg)?;
    let table = safety::Supervised::new(table, cfg.limits);

    let record_path = req.record.map(Path::to_path_buf).unwrap_or_else(|| match &resume {
        Some(r) => r.next_part_path(),
        None => default_record_path(&procedure.name),
    });
    let mut extra = BTreeMap::from([
        ("table".to_string(), table_uri.clone()),
        ("imu".to_string(), imu_uri.clone()),
    ]);
    for u in &units {
        extra.insert(format!("unit.{}", u.link.name), u.link.uri.clone());
        identity_meta(&mut extra, &format!("unit.{}.", u.link.name), u.identity.as_ref());
    }
    identity_meta(&mut extra, "imu_", imu_identity.as_ref());
    if req.optimize_order || resume.is_some() {
        let order: Vec<String> = procedure.steps.iter().map(|s| s.index.to_string()).collect();
        extra.insert("step_order".into(), order.join(","));
    }
    if let Some(r) = &resume {
        extra.extend(r.meta());
        tracing::info!(
            "resuming {} at step {}/{} ({} steps done)",
            r.previous.display(),
            r.start + 1,
            procedure.steps.len(),
            r.start
        );
    }
    if let (false, Some(c)) = (procedure.remounts(&ctx).is_empty(), &cfg.cube) {
        // For an offline fit: the cube's squareness (the placements are in the events).
        extra.insert(CUBE_SQUARENESS_KEY.into(), c.squareness_arcsec.to_string());
    }
    if let Some((seed, time_scale)) = req.links.simulated() {
        extra.insert("sim_seed".into(), seed.to_string());
        extra.insert("sim_time_scale".into(), time_scale.to_string());
    }
    let meta = RunMeta {
        procedure: procedure.name.clone(),
        sample_rate_hz: procedure.sample_rate_hz,
        extra,
    };
    let fit_opts = if fitted {
        let mut o = crate::cli::fit::options(req.fit, noise.clone(), ctx.site, procedure.sample_rate_hz)?;
        o.fixture = crate::cli::plan::fixture_tilt(&procedure, &cfg);
        Some(o)
    } else {
        None
    };
    let recorder = RecorderThread::start(&record_path, meta, req.links.record_options(&cfg.recording)?)?;
    let rec = recorder.handle();
    // Last: nothing has moved the table or locked its panel out before this (the sequencer's prepare does).
    let guardian = pending_guardian.map(|g| g.spawn(&cfg.limits)).transpose()?;
    out.opened(&procedure, &table_uri, &imu_uri, &record_path, &cfg);
    Ok(Session {
        procedure,
        cfg,
        ctx,
        earlier_parts: resume.as_ref().map(|r| r.parts.clone()).unwrap_or_default(),
        done: resume.map(|r| r.done),
        table,
        guardian,
        imus,
        imu_identity,
        units,
        chamber,
        sim,
        sim_profile,
        truth,
        noise,
        fit_opts,
        record_path,
        recorder,
        rec,
        operator,
    })
}

/// What the acquisition hands to the conclusion.
pub struct Acquired {
    /// The sequencer's outcome; a table that did not come to rest after a complete run makes it a failure.
    outcome: Result<RunOutcome, Stop>,
    /// Where the table was left, in words, for the messages of a run cut short.
    at_rest: String,
    /// Every IMU link's counters, in unit order (`None` where its task failed).
    all_stats: Vec<Option<BridgeStats>>,
    usage: production::Elapsed,
    /// The simulator's sample count and the last counter received, taken together.
    sim_sync: Option<(u64, u64)>,
}

impl Session {
    /// Acquire: streams every IMU into the recorder and the sequencer, runs the procedure (measuring again at
    /// its end the steps the fit flags, unless `--no-remeasure`, a thermal run or a fixture), and brings the
    /// table to rest whatever happened.
    pub async fn acquire(&mut self, req: &Request<'_>, out: &mut RunOutput, cancel: CancellationToken) -> Acquired {
        let (tx, rx) = mpsc::unbounded_channel();
        // The last sample counter received (of the first IMU): lines the simulator's bias truth up with the
        // recording.
        let last_counter = Arc::new(AtomicU64::new(0));
        // Stopped rather than aborted at the end, so that they hand back the links' counters for the report.
        let imu_stop = CancellationToken::new();
        let started = production::Usage::now();
        let units = &self.units;
        let imu_tasks: Vec<_> = std::mem::take(&mut self.imus)
            .into_iter()
            .enumerate()
            .map(|(k, imu)| {
                // A single IMU records on /imu, a fixture's units on /imu/<name>.
                let channel = units.get(k).map(|u| u.link.name.clone());
                let last_seen = (k == 0).then(|| last_counter.clone());
                tokio::spawn(imu_task(
                    k,
                    imu,
                    self.rec.clone(),
                    tx.clone(),
                    channel,
                    last_seen,
                    imu_stop.clone(),
                ))
            })
            .collect();
        drop(tx);
        let ctx = self.ctx;
        let unit_procedures: Vec<Procedure> = units
            .iter()
            .map(|u| production::unit_procedure(&ctx, u.link.mount, &self.procedure))
            .collect();

        let mut seq = Sequencer::new(
            &mut self.table,
            rx,
            self.rec.clone(),
            &self.procedure,
            &self.cfg,
            cancel.clone(),
        )
        .with_progress(out.sender());
        if let Some(op) = self.operator.take() {
            seq = seq.with_operator(op);
        }
        if let Some(done) = self.done.take() {
            seq = seq.with_done(done);
        }
        if let Some(c) = self.chamber.as_deref_mut() {
            seq = seq.with_chamber(c);
        }
        if !units.is_empty() {
            seq = seq.with_units(
                units
                    .iter()
                    .zip(&unit_procedures)
                    .map(|(u, p)| SeqUnit {
                        name: u.link.name.clone(),
                        mount: u.link.mount,
                        procedure: p,
                    })
                    .collect(),
            );
        }
        // A thermal run's steps are not measured again: at the end of the run the temperature is another.
        // Nor are a fixture's: the fit of each unit flags its own steps, and the table's time is the fixture's.
        let thermal = self.procedure.analysis == Analysis::Thermal;
        if let (Some(opts), false, false, true) = (&self.fit_opts, req.no_remeasure, thermal, units.is_empty()) {
            let opts = opts.clone();
            seq = seq.with_remeasure(Box::new(move |steps| flagged_by_fit(&steps, &opts)));
        }
        let (outcome, rest) = run_safely(&mut seq).await;
        drop(seq);
        // At rest: the guardian has nothing left to guard. Not at rest: it stays, and acts when ratectl exits.
        if rest.is_ok() {
            if let Some(g) = self.guardian.take() {
                g.dismiss();
            }
        }
        imu_stop.cancel();
        let mut all_stats = Vec::new();
        for t in imu_tasks {
            all_stats.push(t.await.ok());
        }
        let usage = started.elapsed();
        let stats = all_stats.first().cloned().flatten();
        out.sequenced(stats.as_ref()).await;
        // Taken together, while the pipeline lag is all that separates them.
        let sim_sync = self
            .sim
            .as_ref()
            .map(|h| (h.samples(), last_counter.load(Ordering::Relaxed)));
        if let Some(s) = &stats {
            tracing::info!(
                "IMU link: {} frames, {} CRC errors, {} bytes dropped, {} gaps ({} samples missing)",
                s.frames,
                s.crc_errors,
                s.bytes_dropped,
                s.gaps,
                s.samples_missing
            );
            if s.bad_frames > 0 {
                tracing::info!(
                    "IMU link: {} frames dropped as unusable (a wrong length or field, a stamp that went back, a NaN)",
                    s.bad_frames
                );
            }
        }

        let at_rest = match &rest {
            Ok(()) => "the table is at rest with its interlocks open".to_string(),
            Err(e) => format!(
                "the table could NOT be brought to rest ({e:#}); its host watchdog ({} ms) stops it",
                self.cfg.table.watchdog_ms
            ),
        };
        let outcome = match (outcome, rest) {
            (Ok(_), Err(e)) => Err(Stop::Failed(e.context("after the last step"))),
            (o, _) => o,
        };
        Acquired {
            outcome,
            at_rest,
            all_stats,
            usage,
            sim_sync,
        }
    }

    /// Conclude: a run cut short closes its recording and says where the table is; a fixture's units are
    /// fitted, judged and stored; a noise, thermal, magnetometer or modulation run gets its analysis; a
    /// calibration its fit and verification (and with a production option its verdict, record and
    /// certificate). The report and the attachments go into the recording, the result to stdout.
    pub async fn conclude(self, req: &Request<'_>, acquired: Acquired, out: &mut RunOutput) -> Result<ExitCode> {
        let Acquired {
            outcome,
            at_rest,
            all_stats,
            usage,
            sim_sync,
        } = acquired;
        let outcome = match outcome {
            Ok(o) => o,
            Err(stop) => return self.cut_short(stop, &at_rest, out),
        };
        if !self.units.is_empty() {
            self.fixture(req, outcome, all_stats, usage, out).await
        } else if self.procedure.analysis != Analysis::Calibration {
            self.analysis(req, outcome, sim_sync, out)
        } else {
            let stats = all_stats.into_iter().next().flatten();
            self.calibration(req, outcome, stats, out).await
        }
    }

    /// A run cut short: the recording closed with why, and where the table was left said.
    fn cut_short(self, stop: Stop, at_rest: &str, out: &mut RunOutput) -> Result<ExitCode> {
        let closed = Closing::of(self.rec, self.recorder, self.sim).close(out, Some(&stop));
        let saved = match &closed {
            Ok(p) => format!("the recording {} is closed and readable", p.display()),
            Err(e) => format!("the recording could not be closed: {e:#}"),
        };
        match stop {
            Stop::Interrupted => {
                eprintln!("interrupted: {at_rest}; {saved}");
                out.set_message(format!("{at_rest}; {saved}"));
                Ok(ExitCode::from(130))
            }
            Stop::Failed(e) => Err(e.context(format!("run aborted: {at_rest}; {saved}"))),
        }
    }

    /// A fixture's run: every unit fitted, then judged, stored and certified.
    async fn fixture(
        self,
        req: &Request<'_>,
        outcome: RunOutcome,
        all_stats: Vec<Option<BridgeStats>>,
        usage: production::Elapsed,
        out: &mut RunOutput,
    ) -> Result<ExitCode> {
        let Session {
            procedure,
            cfg,
            ctx,
            units,
            sim,
            noise,
            recorder,
            rec,
            ..
        } = self;
        let run = production::FixtureRun {
            procedure: &procedure,
            units: &units,
            outcomes: outcome.units,
            stats: all_stats,
            site: ctx.site,
            noise: noise.clone(),
            fit_args: req.fit,
        };
        // On the simulator its time, from the first sample of the run to its end (the simulator ran before
        // the run began); on a real table the wall clock's.
        let table_time_s = if sim.is_some() {
            outcome.span_samples as f64 / procedure.sample_rate_hz
        } else {
            usage.wall_s
        };
        let fitted = run.fit_all(&rec);
        let path = Closing::of(rec, recorder, sim).close(out, None)?;
        let units = fitted?;
        let conclusion = production::Conclusion {
            production: req.production,
            cfg: &cfg,
            procedure: &procedure.name,
            site: ctx.site,
        };
        let (concluded, db) = conclusion.conclude(&units, &path).await?;
        let done = production::FixtureDone {
            units,
            concluded,
            db,
            usage,
            table_time_s,
            json: req.json,
            quiet: out.events(),
        };
        done.print(&path)
    }

    /// A noise, thermal, magnetometer or modulation run: its analysis, into the recording and to stdout.
    fn analysis(
        self,
        req: &Request<'_>,
        outcome: RunOutcome,
        sim_sync: Option<(u64, u64)>,
        out: &mut RunOutput,
    ) -> Result<ExitCode> {
        let Session {
            procedure,
            ctx,
            sim,
            sim_profile,
            truth,
            fit_opts,
            record_path,
            earlier_parts,
            recorder,
            rec,
            ..
        } = self;
        let RunOutcome {
            steps,
            step_temp_c,
            step_mag_ut,
            ..
        } = outcome;
        // The run kept each dwell's statistics; the noise analyses need its samples, from the recording.
        let series = || {
            rec.flush()?;
            noise::read_dwells(&earlier_parts, &record_path, &steps, &procedure.name)
        };
        let mut thermal_cal = None;
        let (name, report) = match procedure.analysis {
            Analysis::Noise => ("noise", series().and_then(|d| noise::noise_report(d, &procedure.name))),
            Analysis::Thermal => {
                let opts = fit_opts
                    .as_ref()
                    .context("internal: a thermal run without fit options")?;
                let truth = sim_profile.as_ref().and_then(|p| {
                    p.thermal.as_ref().map(|c| crate::conclude::thermal::ThermalTruth {
                        base: &p.deterministic,
                        coefficients: c,
                    })
                });
                let r = crate::conclude::thermal::block_fits(&steps, &step_temp_c, &procedure, opts)
                    .and_then(|blocks| crate::conclude::thermal::report(&blocks, truth));
                let r = r.map(|(doc, text, cal, ver)| {
                    thermal_cal = Some((cal, ver));
                    (doc, text)
                });
                ("thermal", r)
            }
            Analysis::Magnetometer => {
                let truth = sim_profile.as_ref().and_then(|p| p.magnetometer.as_ref());
                let r =
                    crate::conclude::magnetic::report(&steps, &step_mag_ut, &procedure, &ctx.site, &ctx.mount, truth);
                ("magnetometer", r)
            }
            _ => (
                "modulation",
                series().and_then(|d| noise::modulation_report(d, &procedure.name)),
            ),
        };
        let mut report = report;
        if let (Some((cal, ver)), Ok((doc, text))) = (&thermal_cal, &mut report) {
            let file = record_path.with_extension("thermal.json");
            std::fs::write(&file, serde_json::to_string_pretty(cal)?)
                .with_context(|| format!("cannot write {}", file.display()))?;
            doc["thermal_calibration_file"] = serde_json::json!(file);
            text.push_str(&format!("thermal calibration: {}\n", file.display()));
            let svg = record_path.with_extension("thermal.svg");
            crate::conclude::thermal::plot(ver, &svg)?;
            doc["residual_plot"] = serde_json::json!(svg);
            text.push_str(&format!("residuals across temperature (plot): {}\n", svg.display()));
        }
        if let Ok((r, _)) = &report {
            rec.attach_json(&format!("{name}.json"), r.clone());
        }
        if let (Some(h), Some(p)) = (&sim, &sim_profile) {
            rec.attach_truth(truth.as_ref());
            rec.attach_json("sim_profile.json", serde_json::to_value(p)?);
            let bias = crate::engine::sim::bias_truth(h, sim_sync.unwrap_or_default());
            rec.attach_json("truth_bias.json", serde_json::to_value(bias)?);
        }
        out.analysis(name, &report);
        let path = Closing::of(rec, recorder, sim).close(out, None)?;
        let (report, text) = report.context("the analysis failed (the recording is kept)")?;
        if req.json {
            let mut doc = serde_json::json!({ name: report, "recording": path });
            if let Some(t) = &truth {
                doc["truth"] = serde_json::to_value(t)?;
            }
            if let Some(p) = &sim_profile {
                doc["sim_profile"] = serde_json::to_value(p)?;
            }
            println!("{}", serde_json::to_string_pretty(&doc)?);
        } else if !out.events() {
            print!("{text}");
            println!("recording: {}", path.display());
        }
        Ok(ExitCode::SUCCESS)
    }

    /// A calibration run: the fit and its verification (and with a production option its verdict, record and
    /// certificate), into the recording and to stdout.
    async fn calibration(
        self,
        req: &Request<'_>,
        outcome: RunOutcome,
        stats: Option<BridgeStats>,
        out: &mut RunOutput,
    ) -> Result<ExitCode> {
        let Session {
            procedure,
            cfg,
            ctx,
            sim,
            sim_profile,
            truth,
            fit_opts,
            recorder,
            rec,
            imu_identity,
            ..
        } = self;
        let RunOutcome {
            steps,
            remeasured,
            placements,
            ..
        } = outcome;
        if let Some(p) = &sim_profile {
            rec.attach_json("sim_profile.json", serde_json::to_value(p)?);
        }
        let mut opts = fit_opts.context("internal: a calibration run without fit options")?;
        // The placements as they were: a step measured again after another re-mount has its own tilt.
        if let Some(f) = opts.fixture.as_mut() {
            f.placement = placements;
        }
        let result = rec.fit_and_attach(&steps, &opts);
        rec.attach_truth(truth.as_ref());
        out.calibration(&result, truth.as_ref(), &remeasured);
        let path = Closing::of(rec, recorder, sim).close(out, None)?;
        let (fit, ver) = result.context("the fit failed")?;
        let remeasured: Vec<Remeasured> = remeasured
            .into_iter()
            .map(|(step, reason)| Remeasured {
                flagged_again: fit.diagnostics.flagged.contains(&step),
                step,
                reason,
            })
            .collect();
        // A single IMU of a production station is judged, stored and certified like a fixture's unit.
        let concluded = if req.production.concludes(&cfg) {
            let unit = crate::conclude::production::UnitResult {
                name: "imu".into(),
                serial: crate::conclude::production::serial_of(
                    req.production.serial.as_deref(),
                    imu_identity.as_ref(),
                    || format!("{}-imu", procedure.name),
                ),
                identity: imu_identity.clone(),
                mount: ctx.mount,
                failed: None,
                steps,
                fitted: Some((fit.clone(), ver)),
                truth,
                stats,
            };
            let conclusion = crate::conclude::production::Conclusion {
                production: req.production,
                cfg: &cfg,
                procedure: &procedure.name,
                site: ctx.site,
            };
            let (mut c, db) = conclusion.conclude(std::slice::from_ref(&unit), &path).await?;
            c.pop().map(|c| (c, db))
        } else {
            None
        };
        if req.json {
            let mut doc = report::result_json(&fit, &ver, truth.as_ref(), Some(&path))?;
            doc["remeasured"] = serde_json::to_value(&remeasured)?;
            if let Some((c, db)) = &concluded {
                c.add_to_json(&mut doc)?;
                doc["database"] = serde_json::to_value(db)?;
            }
            println!("{}", serde_json::to_string_pretty(&doc)?);
        } else if !out.events() {
            report::print_result(&fit, &ver, truth.as_ref(), Some(&path), false)?;
            print!(
                "{}",
                remeasure_text(&remeasured, &fit.diagnostics.flagged, req.no_remeasure)
            );
            if let Some((c, db)) = &concluded {
                print!("{}", c.text(db));
            }
        }
        Ok(concluded.map_or(ExitCode::SUCCESS, |(c, db)| c.exit_code(&db)))
    }
}

/// What a run closes at its end: the recording (its writer thread and the handle the run wrote through) and
/// the simulator.
struct Closing {
    rec: RecorderHandle,
    recorder: RecorderThread,
    sim: Option<crate::engine::sim::SimHandle>,
}

impl Closing {
    fn of(rec: RecorderHandle, recorder: RecorderThread, sim: Option<crate::engine::sim::SimHandle>) -> Closing {
        Closing { rec, recorder, sim }
    }

    /// The run's own attachments (with why it stopped, if it did) into the recording, the recording closed,
    /// the simulator stopped. The handle goes first: the writer finishes once every handle is gone.
    fn close(self, out: &mut RunOutput, stop: Option<&Stop>) -> Result<PathBuf> {
        out.attach(&self.rec, stop);
        drop(self.rec);
        let path = self.recorder.finish();
        if let Some(h) = self.sim {
            h.shutdown();
        }
        path
    }
}

/// Reads one IMU link into the recorder (on `/imu`, or a unit's `/imu/<channel>`) and the sequencer (as unit
/// `k`) until stopped or the link fails; hands back the link's counters.
pub(crate) async fn imu_task(
    k: usize,
    mut imu: Box<dyn ratectl_drivers::ImuSource>,
    rec: crate::engine::recorder::RecorderHandle,
    tx: mpsc::UnboundedSender<ImuMsg>,
    channel: Option<String>,
    last_seen: Option<Arc<AtomicU64>>,
    stop: CancellationToken,
) -> ratectl_drivers::bridge::BridgeStats {
    let mut buf = Vec::with_capacity(4096);
    loop {
        let read = tokio::select! {
            r = imu.read_samples(&mut buf) => r,
            _ = stop.cancelled() => break,
        };
        match read {
            Ok(()) => {
                let batch = std::mem::take(&mut buf);
                if let (Some(s), Some(l)) = (batch.last(), &last_seen) {
                    l.store(s.counter, Ordering::Relaxed);
                }
                let mut recorded = match &channel {
                    Some(unit) => rec.unit_imu(unit, batch.clone()),
                    None => rec.imu(batch.clone()),
                };
                let mut raw = Vec::new();
                imu.take_raw_frames(&mut raw);
                if let (Ok(()), false, Some(s), None) = (&recorded, raw.is_empty(), batch.last(), &channel) {
                    recorded = rec.can_frames(s.counter, raw);
                }
                // A recorder that cannot keep up (or has failed) fails the link: the run stops with the
                // table at rest rather than go on with samples that cannot be kept.
                if let Err(e) = recorded {
                    tracing::error!("{e}: the run stops");
                    let _ = tx.send(ImuMsg::Unrecorded(e));
                    break;
                }
                if tx.send(ImuMsg::Samples(k, batch)).is_err() {
                    break;
                }
            }
            Err(e) => {
                let _ = tx.send(ImuMsg::Failed(k, ratectl_drivers::chain(&e)));
                break;
            }
        }
    }
    imu.stats()
}

/// A step measured again at the end of the run because the fit flagged it.
#[derive(Debug, serde::Serialize)]
struct Remeasured {
    step: u32,
    /// Why the fit flagged it.
    reason: String,
    /// The final fit, with the new dwell, flags it again; it is not measured a third time.
    flagged_again: bool,
}

/// The steps to measure again, each with the fit's reasons: the steps the fit flags, found one at a time. A
/// bad step pulls the fit towards itself, so good steps beside it can show residuals beyond 4σ too; so the
/// worst flagged step (largest standardised residual) is set aside and the rest fitted again, until none is
/// flagged, or a tenth of the steps are set aside (more than that is a model that does not fit, which
/// re-measuring does not mend; the final fit reports them). A fit that fails here fails again, with its
/// message, after the run; nothing more is re-measured.
///
/// It runs between steps while the IMU streams, so its fits must be cheap: without a noise model it flags
/// with the residuals' σ, not with a model estimated from the run (a grid of REML fits per channel, which on
/// a slow machine starved the IMU reader); the final fit after the run estimates it.
fn flagged_by_fit(steps: &[StepData], opts: &FitOptions) -> Vec<(u32, String)> {
    let opts = &FitOptions {
        estimate_noise_at_hz: None,
        ..opts.clone()
    };
    let cap = (steps.len() / 10).max(1);
    let mut kept = steps.to_vec();
    let mut out = Vec::new();
    while out.len() < cap {
        let r = match fit(&kept, opts) {
            Ok(r) => r,
            Err(e) => {
                tracing::warn!("the fit before re-measuring failed ({e}): no more steps are re-measured");
                break;
            }
        };
        let worst = r
            .diagnostics
            .steps
            .into_iter()
            .filter(|d| r.diagnostics.flagged.contains(&d.index))
            .max_by(|a, b| a.max_abs_z.total_cmp(&b.max_abs_z));
        let Some(w) = worst else { break };
        kept.retain(|s| s.index != w.index);
        out.push((w.index, w.flags.join("; ")));
    }
    out
}

/// What the re-measure did, for the human output (the fit's own text has already listed the flagged steps).
fn remeasure_text(remeasured: &[Remeasured], flagged: &[u32], disabled: bool) -> String {
    let mut s = String::new();
    for r in remeasured {
        let now = if r.flagged_again {
            "flagged again, not re-measured a second time"
        } else {
            "in family now; its new dwell is in the fit"
        };
        s += &format!("step {} re-measured ({}): {now}\n", r.step, r.reason);
    }
    if disabled && !flagged.is_empty() {
        let list: Vec<String> = flagged.iter().map(u32::to_string).collect();
        s += &format!("flagged steps not re-measured (--no-remeasure): {}\n", list.join(", "));
    }
    s
}

pub(crate) fn default_record_path(name: &str) -> PathBuf {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0);
    let safe: String = name
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() || c == '-' { c } else { '_' })
        .collect();
    PathBuf::from(format!("ratectl-{safe}-{secs}.mcap"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_text_says_what_each_re_measure_did_and_what_was_left() {
        let r = |step, flagged_again| Remeasured {
            step,
            reason: "residual +9.0σ on ax".into(),
            flagged_again,
        };
        let text = remeasure_text(&[r(2, false), r(7, true)], &[7], false);
        assert_eq!(
            text,
            "step 2 re-measured (residual +9.0σ on ax): in family now; its new dwell is in the fit\n\
             step 7 re-measured (residual +9.0σ on ax): flagged again, not re-measured a second time\n"
        );
        assert_eq!(
            remeasure_text(&[], &[3, 5], true),
            "flagged steps not re-measured (--no-remeasure): 3, 5\n"
        );
        assert_eq!(remeasure_text(&[], &[], true), "");
        let json = serde_json::to_value([r(2, false)]).unwrap();
        assert_eq!(
            json,
            serde_json::json!([{"step": 2, "reason": "residual +9.0σ on ax", "flagged_again": false}])
        );
    }
}
