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

pub mod app;
pub mod log;
pub mod ui;
pub mod worker;

use crate::config::Config;
use crate::safety;
use anyhow::{bail, Context as _, Result};
use app::{App, Effect, TableEvent};
use clap::Args;
use ratatui::crossterm::event::{self, Event, KeyEventKind};
use ratectl_drivers::bridge::{BridgeStats, ImuSample};
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::{Duration, Instant};
use tokio::sync::mpsc;

/// Redraw period: 20 frames per second.
const FRAME: Duration = Duration::from_millis(50);

#[derive(Args)]
pub struct TuiArgs {
    #[command(flatten)]
    pub links: crate::links::LinkArgs,
    /// Where the logs go while the TUI owns the screen.
    #[arg(long, value_name = "FILE", default_value = "ratectl-tui.log")]
    pub log: PathBuf,
}

enum ImuUpdate {
    Batch(Vec<ImuSample>, BridgeStats),
    Failed(String),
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

pub async fn run(args: TuiArgs, cfg: Config) -> Result<ExitCode> {
    let crate::links::Links {
        table_uri,
        imu_uri,
        sim,
    } = args
        .links
        .links(&cfg, ratectl_procedures::procedure::DEFAULT_SAMPLE_RATE_HZ)?;
    let reply_timeout = Duration::from_millis(cfg.table.reply_timeout_ms);
    let table = ratectl_drivers::open_table(&table_uri, reply_timeout)
        .await
        .with_context(|| format!("cannot open the table {table_uri}"))?;
    let mut imu = ratectl_drivers::open_imu(&imu_uri)
        .await
        .with_context(|| format!("cannot open the IMU {imu_uri}"))?;
    let mut table = safety::Supervised::new(table, cfg.limits.clone());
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

    let (ev_tx, mut ev_rx) = mpsc::unbounded_channel::<TableEvent>();
    let (handle, task) = worker::spawn(Box::new(table), ev_tx);

    let (imu_tx, mut imu_rx) = mpsc::unbounded_channel();
    let imu_task = tokio::spawn(async move {
        let mut buf = Vec::with_capacity(4096);
        loop {
            match imu.read_samples(&mut buf).await {
                Ok(()) => {
                    if imu_tx
                        .send(ImuUpdate::Batch(std::mem::take(&mut buf), imu.stats()))
                        .is_err()
                    {
                        break;
                    }
                }
                Err(e) => {
                    let _ = imu_tx.send(ImuUpdate::Failed(e.to_string()));
                    break;
                }
            }
        }
    });

    let mut log_rx = log::take_lines();
    let (key_tx, mut key_rx) = mpsc::unbounded_channel();
    let mut term_signal = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
        .context("cannot install the SIGTERM handler")?;
    let mut int_signal = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::interrupt())
        .context("cannot install the SIGINT handler")?;

    let name = if args.links.sim {
        "sim (in-process)".to_string()
    } else {
        table_uri.clone()
    };
    let mut app = App::new(cfg.limits.clone(), name);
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
                                Effect::EStop => handle.estop(),
                                Effect::Send(cmds) => {
                                    for c in cmds {
                                        if !handle.send(c) {
                                            app.status = Some("the table task has stopped".into());
                                        }
                                    }
                                }
                            }
                        }
                    }
                }
            }
            Some(ev) = ev_rx.recv() => app.on_table(ev),
            Some(u) = imu_rx.recv() => match u {
                ImuUpdate::Batch(b, stats) => app.on_imu(&b, stats, started.elapsed().as_secs_f64()),
                ImuUpdate::Failed(why) => app.on_imu_failed(why),
            },
            Some(line) = async { match log_rx.as_mut() { Some(r) => r.recv().await, None => std::future::pending().await } } => app.on_log(line),
            _ = term_signal.recv() => { signalled = true; app.quit = true; }
            _ = int_signal.recv() => { signalled = true; app.quit = true; }
            _ = frame.tick() => {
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
    drop(handle);
    let mut table = task.await.context("the table task failed")?;
    eprintln!("ratectl tui: bringing the table to rest…");
    let rest = worker::stop_on_exit(table.as_mut()).await;
    match &rest {
        Ok(()) => {
            if let Err(e) = table.set_watchdog_ms(0).await {
                tracing::warn!("cannot disarm the watchdog: {e}");
            }
            eprintln!("ratectl tui: the table is at rest with its interlocks open");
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
