//! `ratectl tui`: the terminal UI for operating the table by hand while watching the IMU.
//!
//! - [`app`]: the state ([`app::App`]) and its transitions on key and data events; no I/O.
//! - [`ui`]: rendering, `impl Widget for &App`.
//! - [`worker`]: the table task (commands from a channel, a separate priority E-stop path, state polling).
//! - [`log`]: tracing to a file and to the log panel while the TUI owns the screen.
//!
//! This module wires them together: it connects the drivers (or starts the simulator), runs the IMU reader
//! and the key reader as their own tasks, and redraws at 20 fps. The UI never waits on the table or the
//! IMU: both talk to it over channels. Every way out (quit, SIGTERM, SIGINT) opens the interlocks and waits
//! for rest after the terminal is restored; a panic restores the terminal through ratatui's panic hook.
//!
//! On a table with fewer axes the procedure runs as that table can (`fewer_axes::adapt`): what it cannot reach
//! becomes a re-mount by hand, which the sequencer asks through its operator link and the re-mount panel
//! shows (Enter confirms, `a` aborts, Space is still the E-stop).

pub mod app;
pub mod log;
pub mod pick;
pub mod procedure;
pub mod ui;
pub mod worker;

use crate::config::Config;
use crate::engine::operator::{OperatorLink, Prompt, Reply};
use crate::engine::recorder::{RecorderHandle, RecorderThread};
use crate::engine::sequencer::{run_safely, ImuMsg, SeqEvent, Sequencer, Stop};
use crate::engine::{fewer_axes, safety};
use anyhow::{bail, Context as _, Result};
use app::{App, Effect, TableEvent};
use clap::Args;
use ratatui::crossterm::event::{self, Event, KeyEventKind};
use ratectl_drivers::bridge::{BridgeStats, ImuSample};
use ratectl_procedures::model::Calibration;
use ratectl_procedures::procedure::Procedure;
use ratectl_recordings::RunMeta;
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::{Duration, Instant};
use tokio::sync::{mpsc, watch};
use tokio_util::sync::CancellationToken;
use worker::TableHandle;

/// Redraw period: 20 frames per second.
const FRAME: Duration = Duration::from_millis(50);

#[derive(Args)]
pub struct TuiArgs {
    #[command(flatten)]
    pub links: crate::engine::links::LinkArgs,
    /// Where the logs go while the TUI owns the screen.
    #[arg(long, value_name = "FILE", default_value = "ratectl-tui.log")]
    pub log: PathBuf,
    /// A procedure to run from the TUI: a built-in (thesis, six-position) or a TOML file.
    #[arg(long, value_name = "P")]
    pub procedure: Option<String>,
    /// The MCAP recording of the procedure run; default ratectl-<procedure>-<unix time>.mcap, as `run`.
    #[arg(long, value_name = "FILE.mcap", requires = "procedure")]
    pub record: Option<PathBuf>,
    /// A calibration (its JSON, or a `fit --json`/`run --json` document): the IMU panel shows calibrated
    /// values beside the raw ones.
    #[arg(long, value_name = "FILE")]
    pub calibration: Option<PathBuf>,
    /// Started with no links (none given, none in the station file, no --sim), the TUI scans as `ratectl
    /// discover` does and lets the operator pick the table and the IMU among what it found.
    #[command(flatten)]
    pub scan: crate::cli::discover::ScanArgs,
}

enum ImuUpdate {
    Batch(Vec<ImuSample>, BridgeStats),
    Failed(String),
}

/// A procedure run's subscription to the IMU stream: its samples, and the recorder.
struct ImuFeed {
    tx: mpsc::UnboundedSender<ImuMsg>,
    rec: RecorderHandle,
}

/// What the procedure task reports back to the UI.
enum ProcUpdate {
    Seq(SeqEvent),
    /// The sequencer waits for the operator to re-mount the IMU.
    Prompt(Prompt),
    /// The run ended: `Err((interrupted, why))` when it stopped early; where it was recorded.
    Finished(Result<(), (bool, String)>, Option<String>),
}

/// Everything a procedure run needs, kept by the UI between runs.
struct ProcSetup {
    procedure: Procedure,
    cfg: Config,
    record: Option<PathBuf>,
    record_opts: crate::engine::recorder::RecordOptions,
    meta_extra: BTreeMap<String, String>,
    truth: Option<Calibration>,
    /// How the run's data are fitted: on the simulator its IMU profile is the noise model.
    fit: ratectl_procedures::estimate::fit::FitOptions,
    /// Why the procedure cannot run on this table (see `fewer_axes::adapt`), when it cannot.
    refused: Option<String>,
}

/// The sequencer's end of the operator link, and the prompts it sends, which the run forwards to the UI
/// (the UI keeps the sender of the replies).
struct Operator {
    link: OperatorLink,
    prompts: mpsc::UnboundedReceiver<Prompt>,
}

/// One procedure run: borrows the table from the table task, records, runs the sequencer (the same one
/// `ratectl run` uses) with a progress hook, a pause control and the operator link (the re-mount panel),
/// and gives the table back.
async fn run_procedure(
    setup: std::sync::Arc<ProcSetup>,
    handle: TableHandle,
    feed: mpsc::UnboundedSender<ImuFeed>,
    pause: watch::Receiver<bool>,
    cancel: CancellationToken,
    operator: Operator,
    out: mpsc::UnboundedSender<ProcUpdate>,
) {
    let finished = |r: Result<(), (bool, String)>, rec: Option<String>| {
        let _ = out.send(ProcUpdate::Finished(r, rec));
    };
    let p = &setup.procedure;
    let path = setup
        .record
        .clone()
        .unwrap_or_else(|| crate::engine::session::default_record_path(&p.name));
    let meta = RunMeta {
        procedure: p.name.clone(),
        sample_rate_hz: p.sample_rate_hz,
        extra: setup.meta_extra.clone(),
    };
    let recorder = match RecorderThread::start(&path, meta, setup.record_opts.clone()) {
        Ok(r) => r,
        Err(e) => return finished(Err((false, format!("{e:#}"))), None),
    };
    let rec = recorder.handle();
    let (imu_tx, imu_rx) = mpsc::unbounded_channel();
    if feed
        .send(ImuFeed {
            tx: imu_tx,
            rec: rec.clone(),
        })
        .is_err()
    {
        return finished(Err((false, "the IMU stream has ended".into())), None);
    }
    let Ok(mut lease) = handle.lend(cancel.clone()).await else {
        return finished(Err((false, "the table task has stopped".into())), None);
    };
    let (progress_tx, mut progress_rx) = mpsc::unbounded_channel();
    let fwd_out = out.clone();
    let forward = tokio::spawn(async move {
        while let Some(ev) = progress_rx.recv().await {
            let _ = fwd_out.send(ProcUpdate::Seq(ev));
        }
    });
    // The prompts end with the sequencer (its link): none can reach the UI after the run has ended.
    let Operator { link, mut prompts } = operator;
    let prompt_out = out.clone();
    let forward_prompts = tokio::spawn(async move {
        while let Some(p) = prompts.recv().await {
            let _ = prompt_out.send(ProcUpdate::Prompt(p));
        }
    });
    let mut seq = Sequencer::new(lease.table(), imu_rx, rec.clone(), p, &setup.cfg, cancel)
        .with_progress(progress_tx)
        .with_pause(pause)
        .with_operator(link);
    let (outcome, rest) = run_safely(&mut seq).await;
    drop(seq);
    drop(lease);
    let _ = forward.await;
    let _ = forward_prompts.await;
    let outcome = match (outcome, rest) {
        (Ok(o), Ok(())) => Ok(o.steps),
        (Ok(_), Err(e)) => Err((false, format!("{:#}", e.context("after the last step")))),
        (Err(Stop::Interrupted), Ok(())) => Err((true, "E-stop: the table is at rest, interlocks open".into())),
        (Err(stop), Ok(())) => Err((false, format!("{stop:#}; the table is at rest"))),
        (Err(stop), Err(e)) => Err((
            stop_is_interrupt(&stop),
            format!("{stop:#}; the table could NOT be brought to rest: {e:#}"),
        )),
    };
    if let Ok(steps) = &outcome {
        // A fit failure is the results panel's to show; the recording keeps the data either way.
        let _ = rec.fit_and_attach(steps, &setup.fit);
    }
    rec.attach_truth(setup.truth.as_ref());
    drop(rec);
    // The IMU task drops its recorder handle at its next batch, when the sequencer's stream is gone.
    let closed = tokio::task::spawn_blocking(move || recorder.finish()).await;
    let recording = match closed {
        Ok(Ok(p)) => format!("{} (closed, readable)", p.display()),
        Ok(Err(e)) => format!("{} could not be closed: {e:#}", path.display()),
        Err(e) => format!("{} could not be closed: {e}", path.display()),
    };
    tracing::info!("recording: {recording}");
    finished(outcome.map(|_| ()), Some(recording));
}

fn stop_is_interrupt(s: &Stop) -> bool {
    matches!(s, Stop::Interrupted)
}

/// Reads keys on a plain thread (crossterm's `read` blocks) and forwards them.
fn spawn_key_reader(tx: mpsc::UnboundedSender<Event>) {
    std::thread::spawn(move || loop {
        match event::poll(Duration::from_millis(100)) {
            Ok(true) => match event::read() {
                Ok(ev) => {
                    if tx.send(ev).is_err() {
                        return;
                    }
                }
                Err(e) => {
                    tracing::error!("cannot read the terminal: {e}");
                    return;
                }
            },
            Ok(false) => {
                if tx.is_closed() {
                    return;
                }
            }
            Err(e) => {
                tracing::error!("cannot poll the terminal: {e}");
                return;
            }
        }
    });
}

pub async fn run(mut args: TuiArgs, cfg: Config) -> Result<ExitCode> {
    // Read before anything connects or takes the screen: a bad file is refused with its name.
    let calibration = match &args.calibration {
        Some(path) => Some((crate::cli::load_calibration(path)?, path.display().to_string())),
        None => None,
    };
    let procedure = match &args.procedure {
        Some(p) => Some(Procedure::load(p, &cfg.context())?),
        None => None,
    };
    // A script's own lower limits hold for the whole session, manual commands included.
    let mut cfg = cfg;
    if let Some(p) = &procedure {
        cfg.limits = safety::limits_for(p, &cfg.limits)?;
        safety::check_procedure(p, &cfg.limits)?;
    }
    let rate = procedure
        .as_ref()
        .map_or(ratectl_procedures::procedure::DEFAULT_SAMPLE_RATE_HZ, |p| {
            p.sample_rate_hz
        });
    let l = &args.links;
    let no_links = l.table.is_none() && l.imu.is_empty() && l.fixture.is_none() && l.simulated().is_none();
    if no_links && cfg.links.table.is_none() && cfg.links.imu.is_none() {
        eprintln!("No links given: scanning for tables and IMUs (as `ratectl discover`)…");
        let scan = crate::cli::discover::scan(&args.scan, &cfg).await?;
        match pick::pick(&scan.report)? {
            Some((table, imu)) => {
                tracing::info!(table, imu, "links picked");
                args.links.table = Some(table);
                args.links.imu = vec![imu];
            }
            None => {
                eprintln!("No links picked: nothing opened.");
                return Ok(ExitCode::SUCCESS);
            }
        }
    }
    let crate::engine::links::Links {
        table_uri,
        imu_uri,
        sim,
        sim_profile,
        // The TUI drives no chamber: a thermal procedure stops at its first chamber command, saying so.
        chamber_uri: _,
        units,
    } = args.links.links(&cfg, false)?;
    if !units.is_empty() {
        bail!("the TUI operates one IMU: give a single --imu URI (a fixture runs with `ratectl run`)");
    }
    let fit = ratectl_procedures::estimate::fit::FitOptions {
        noise: sim_profile
            .as_ref()
            .and_then(|p| crate::cli::fit::noise_from_profile(p, "the simulator's IMU profile")),
        site: cfg.site,
        ..Default::default()
    };
    let reply_timeout = Duration::from_millis(cfg.table.reply_timeout_ms);
    // The in-process simulator dies with ratectl: only a table of its own gets a guardian.
    let (table, pending_guardian) =
        crate::engine::guardian::open_guarded(&table_uri, reply_timeout, cfg.table.guardian && sim.is_none())
            .await
            .with_context(|| format!("cannot open the table {table_uri}"))?;
    let mut imu = ratectl_drivers::open_imu(&imu_uri)
        .await
        .with_context(|| format!("cannot open the IMU {imu_uri}"))?;
    let (table, axes) = fewer_axes::LockedAxes::wrap(table)
        .await
        .with_context(|| format!("the table at {table_uri} does not say how many axes it has"))?;
    // On a table with fewer axes, the procedure it can run: what it cannot reach becomes a re-mount by hand.
    let (procedure, refused) = match (procedure, &args.procedure) {
        (Some(_), Some(name)) if axes < ratectl_drivers::table::AXES => {
            let a = fewer_axes::adapt(name, None, axes, &mut cfg)?;
            if let Some(what) = a.remounts.as_ref().filter(|_| a.refused.is_none()) {
                tracing::info!("{what}: the re-mount panel asks for each");
            }
            if let Some(why) = &a.refused {
                tracing::warn!("{why}");
            }
            (Some(a.procedure), a.refused)
        }
        (p, _) => (p, None),
    };
    let mut table = safety::Supervised::new(table, cfg.limits);
    let id = ratectl_drivers::Table::identify(&mut table)
        .await
        .with_context(|| format!("the table at {table_uri} does not answer"))?;
    tracing::info!("table: {id}");
    safety::apply_limits(&mut table, &cfg.limits)
        .await
        .context("cannot set the limits on the table")?;
    ratectl_drivers::Table::set_watchdog_ms(&mut table, cfg.table.watchdog_ms)
        .await
        .context("cannot arm the table's watchdog")?;
    // Before the lockout, the first command the guardian must undo after a crash.
    let guardian = pending_guardian.map(|g| g.spawn(&cfg.limits)).transpose()?;
    // Last before the worker takes the table, so every way out from here releases it.
    ratectl_drivers::Table::set_lockout(&mut table, true)
        .await
        .context("cannot lock the table's operator panel out")?;

    let (ev_tx, mut ev_rx) = mpsc::unbounded_channel::<TableEvent>();
    let (handle, task) = worker::spawn(Box::new(table), ev_tx);

    // The IMU task fans out: every batch goes to the charts and, while a procedure runs, to its sequencer
    // and its recording.
    let (imu_tx, mut imu_rx) = mpsc::unbounded_channel();
    let (feed_tx, mut feed_rx) = mpsc::unbounded_channel::<ImuFeed>();
    let imu_task = tokio::spawn(async move {
        let mut buf = Vec::with_capacity(4096);
        let mut feed: Option<ImuFeed> = None;
        loop {
            match imu.read_samples(&mut buf).await {
                Ok(()) => {
                    while let Ok(f) = feed_rx.try_recv() {
                        feed = Some(f);
                    }
                    let batch = std::mem::take(&mut buf);
                    if let Some(f) = &feed {
                        // A recorder that cannot keep up fails the link, which stops the run.
                        let fed = match f.rec.imu(batch.clone()) {
                            Ok(()) => f.tx.send(ImuMsg::Samples(0, batch.clone())).is_ok(),
                            Err(e) => {
                                let _ = f.tx.send(ImuMsg::Unrecorded(e));
                                false
                            }
                        };
                        if !fed {
                            feed = None;
                        }
                    }
                    if imu_tx.send(ImuUpdate::Batch(batch, imu.stats())).is_err() {
                        break;
                    }
                }
                Err(e) => {
                    let e = ratectl_drivers::chain(&e);
                    if let Some(f) = &feed {
                        let _ = f.tx.send(ImuMsg::Failed(0, e.clone()));
                    }
                    let _ = imu_tx.send(ImuUpdate::Failed(e));
                    break;
                }
            }
        }
    });
    let truth = sim.as_ref().map(|h| h.truth());
    let record_opts = args.links.record_options(&cfg.recording)?;
    let setup = procedure.map(|procedure| {
        let mut extra = BTreeMap::from([
            ("table".to_string(), table_uri.clone()),
            ("imu".to_string(), imu_uri.clone()),
            ("ui".to_string(), "tui".to_string()),
        ]);
        if let Some((seed, time_scale)) = args.links.simulated() {
            extra.insert("sim_seed".into(), seed.to_string());
            extra.insert("sim_time_scale".into(), time_scale.to_string());
        }
        // On a table with fewer axes, the cube's squareness in σ (see `fit::FixtureTilt`).
        let fixture = crate::cli::plan::fixture_tilt(&procedure, &cfg);
        std::sync::Arc::new(ProcSetup {
            procedure,
            cfg: cfg.clone(),
            record: args.record.clone(),
            record_opts,
            meta_extra: extra,
            truth,
            fit: ratectl_procedures::estimate::fit::FitOptions { fixture, ..fit.clone() },
            refused: refused.clone(),
        })
    });
    let (proc_tx, mut proc_rx) = mpsc::unbounded_channel::<ProcUpdate>();
    let (pause_tx, pause_rx) = watch::channel(false);
    let mut proc_task: Option<tokio::task::JoinHandle<()>> = None;
    // The current run's token: the E-stop cancels it here too, so a press that comes before the table
    // task has lent the table still stops the run.
    let mut run_cancel: Option<CancellationToken> = None;
    // The current run's answers to its re-mount prompts.
    let mut operator_replies: Option<mpsc::UnboundedSender<Reply>> = None;

    let mut log_rx = log::take_lines();
    let (key_tx, mut key_rx) = mpsc::unbounded_channel();
    let mut term_signal = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
        .context("cannot install the SIGTERM handler")?;
    let mut int_signal = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::interrupt())
        .context("cannot install the SIGINT handler")?;

    let name = if args.links.simulated().is_some() {
        "sim (in-process)".to_string()
    } else {
        table_uri.clone()
    };
    let mut app = App::new(cfg.limits, name).with_sample_rate(rate);
    // Allan deviations are computed on a blocking thread, at most one at a time (the app hands out jobs).
    let (adev_tx, mut adev_rx) = mpsc::unbounded_channel();
    if let Some(s) = &setup {
        let view = procedure::ProcView::new(&s.procedure, truth)
            .with_fit_options(s.fit.clone())
            .with_remounts(s.procedure.remounts(&cfg.context()).len())
            .with_refusal(s.refused.clone());
        app = app.with_procedure(view);
        if let Some(why) = &s.refused {
            app.status = Some(format!("refused: {why}"));
        }
    }
    if let Some((cal, source)) = &calibration {
        app = app.with_calibration(cal, source.clone());
    }
    let panic_after = panic_trigger();
    let mut terminal = ratatui::try_init().context("cannot set up the terminal")?;
    spawn_key_reader(key_tx);
    let started = Instant::now();
    let mut frame = tokio::time::interval(FRAME);
    let mut signalled = false;
    let mut draw_error = None;
    while !app.quit {
        tokio::select! {
            Some(ev) = key_rx.recv() => {
                if let Event::Key(k) = ev {
                    if k.kind != KeyEventKind::Release {
                        for fx in app.on_key(k) {
                            match fx {
                                Effect::EStop => {
                                    handle.estop();
                                    if let Some(c) = &run_cancel {
                                        c.cancel();
                                    }
                                }
                                Effect::Send(cmds) => {
                                    for c in cmds {
                                        if !handle.send(c) {
                                            app.status = Some("the table task has stopped".into());
                                        }
                                    }
                                }
                                Effect::Pause(on) => {
                                    pause_tx.send_replace(on);
                                }
                                Effect::Operator(reply) => {
                                    let sent = operator_replies.as_ref().is_some_and(|tx| tx.send(reply).is_ok());
                                    if !sent {
                                        app.status = Some("no run waits for the operator any more".into());
                                    }
                                }
                                Effect::StartProcedure => match &setup {
                                    Some(s) if s.refused.is_some() => {
                                        app.status = s.refused.as_ref().map(|why| format!("refused: {why}"));
                                    }
                                    Some(s) if proc_task.as_ref().is_none_or(|t| t.is_finished()) => {
                                        pause_tx.send_replace(false);
                                        let cancel = CancellationToken::new();
                                        run_cancel = Some(cancel.clone());
                                        let (link, desk) = crate::engine::operator::pair();
                                        operator_replies = Some(desk.replies);
                                        proc_task = Some(tokio::spawn(run_procedure(
                                            s.clone(),
                                            handle.clone(),
                                            feed_tx.clone(),
                                            pause_rx.clone(),
                                            cancel,
                                            Operator { link, prompts: desk.prompts },
                                            proc_tx.clone(),
                                        )));
                                    }
                                    Some(_) => app.status = Some("the previous run is still ending".into()),
                                    None => app.status = Some("no procedure loaded".into()),
                                },
                            }
                        }
                    }
                }
            }
            Some(ev) = ev_rx.recv() => app.on_table(ev),
            Some(u) = proc_rx.recv() => match u {
                ProcUpdate::Seq(ev) => app.on_seq(ev),
                ProcUpdate::Prompt(p) => app.on_prompt(p),
                ProcUpdate::Finished(outcome, recording) => app.on_proc_finished(outcome, recording),
            },
            Some(u) = imu_rx.recv() => match u {
                ImuUpdate::Batch(b, stats) => app.on_imu(&b, stats, started.elapsed().as_secs_f64()),
                ImuUpdate::Failed(why) => app.on_imu_failed(why),
            },
            Some(r) = adev_rx.recv() => app.on_adev(r),
            Some(line) = async { match log_rx.as_mut() { Some(r) => r.recv().await, None => std::future::pending().await } } => app.on_log(line),
            _ = term_signal.recv() => { signalled = true; app.quit = true; }
            _ = int_signal.recv() => { signalled = true; app.quit = true; }
            _ = frame.tick() => {
                app.tick(started.elapsed().as_secs_f64());
                if let Some(job) = app.adev_job(started.elapsed().as_secs_f64()) {
                    let tx = adev_tx.clone();
                    tokio::task::spawn_blocking(move || {
                        let _ = tx.send(job.run());
                    });
                }
                if panic_after.is_some_and(|d| started.elapsed() >= d) {
                    panic!("RATECTL_TUI_PANIC_AFTER_MS: the deliberate test panic");
                }
                if let Err(e) = terminal.draw(|f| f.render_widget(&app, f.area())) {
                    draw_error = Some(e);
                    app.quit = true;
                }
            }
        }
    }
    ratatui::restore();
    imu_task.abort();
    // The way out always stops the table: E-stop first (cancels anything pending), then wait for rest.
    handle.estop();
    if let Some(c) = &run_cancel {
        c.cancel();
    }
    drop(handle);
    // A running procedure sees the E-stop through the table task, brings the table to rest, closes its
    // recording and gives the table back.
    if let Some(t) = proc_task.take() {
        if tokio::time::timeout(Duration::from_secs(60), t).await.is_err() {
            eprintln!("ratectl tui: the procedure run did not end within 60 s");
        }
    }
    let mut table = task.await.context("the table task failed")?;
    eprintln!("ratectl tui: bringing the table to rest…");
    let rest = worker::stop_on_exit(table.as_mut()).await;
    if let Err(e) = table.set_lockout(false).await {
        tracing::warn!("cannot release the panel lockout: {}", ratectl_drivers::chain(&e));
    }
    match &rest {
        Ok(()) => {
            if let Err(e) = table.set_watchdog_ms(0).await {
                tracing::warn!("cannot disarm the watchdog: {}", ratectl_drivers::chain(&e));
            }
            eprintln!("ratectl tui: the table is at rest with its interlocks open");
            if let Some(g) = guardian {
                g.dismiss();
            }
        }
        Err(e) => eprintln!(
            "ratectl tui: the table could NOT be brought to rest ({e:#}); its host watchdog ({} ms) stops it",
            cfg.table.watchdog_ms
        ),
    }
    if let Some(h) = sim {
        h.shutdown();
    }
    if let Some(e) = draw_error {
        bail!("cannot draw on the terminal: {e}");
    }
    rest?;
    Ok(if signalled {
        ExitCode::from(130)
    } else {
        ExitCode::SUCCESS
    })
}

/// The deliberate panic for the test that the terminal is restored on a panic: `RATECTL_TUI_PANIC_AFTER_MS=N`
/// makes the UI panic N ms after it starts. Only in debug builds, or with the env var and the
/// `RATECTL_TUI_TEST_HOOKS=1` guard in release builds, so it cannot fire by accident.
fn panic_trigger() -> Option<Duration> {
    let hooks = cfg!(debug_assertions) || std::env::var("RATECTL_TUI_TEST_HOOKS").is_ok_and(|v| v == "1");
    if !hooks {
        return None;
    }
    let ms: u64 = std::env::var("RATECTL_TUI_PANIC_AFTER_MS").ok()?.trim().parse().ok()?;
    Some(Duration::from_millis(ms))
}
