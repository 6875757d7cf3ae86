//! `ratectl run`: connect (or start the simulator), record, sequence, fit, verify, report.

use crate::config::Config;
use crate::recorder::RecorderThread;
use crate::sequencer::{run_safely, ImuMsg, Sequencer, Stop};
use crate::{report, safety};
use anyhow::{Context as _, Result};
use clap::Args;
use ratectl_procedures::model::Calibration;
use ratectl_procedures::procedure::Procedure;
use ratectl_recordings::RunMeta;
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;
use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;

#[derive(Args)]
pub struct RunArgs {
    /// A built-in procedure (thesis, six-position) or a TOML file.
    pub procedure: String,
    #[command(flatten)]
    pub links: crate::links::LinkArgs,
    /// The MCAP recording; default ratectl-<procedure>-<unix time>.mcap in the current directory.
    #[arg(long, value_name = "FILE.mcap")]
    pub record: Option<PathBuf>,
    /// Print the result as JSON: {"calibration", "truth" (with --sim), "verification"}.
    #[arg(long)]
    pub json: bool,
}

pub async fn run(args: RunArgs, cfg: Config) -> Result<ExitCode> {
    let ctx = cfg.context();
    let procedure = Procedure::load(&args.procedure, &ctx)?;
    safety::check_procedure(&procedure, &cfg.limits)?;
    let crate::links::Links {
        table_uri,
        imu_uri,
        sim,
    } = args
        .links
        .links(&cfg, procedure.sample_rate_hz)
        .with_context(|| format!("procedure '{}'", procedure.name))?;
    let truth: Option<Calibration> = sim.as_ref().map(|h| h.truth());

    let reply_timeout = Duration::from_millis(cfg.table.reply_timeout_ms);
    let table = ratectl_drivers::open_table(&table_uri, reply_timeout).await?;
    let mut imu = ratectl_drivers::open_imu(&imu_uri).await?;
    let mut table = safety::Supervised::new(table, cfg.limits.clone());

    let record_path = args
        .record
        .clone()
        .unwrap_or_else(|| default_record_path(&procedure.name));
    let mut extra = BTreeMap::from([
        ("table".to_string(), table_uri.clone()),
        ("imu".to_string(), imu_uri.clone()),
    ]);
    if args.links.sim {
        extra.insert("sim_seed".into(), args.links.seed.to_string());
        extra.insert("sim_time_scale".into(), args.links.time_scale.to_string());
    }
    let meta = RunMeta {
        procedure: procedure.name.clone(),
        sample_rate_hz: procedure.sample_rate_hz,
        extra,
    };
    let recorder = RecorderThread::start(&record_path, meta)?;
    let rec = recorder.handle();

    let cancel = CancellationToken::new();
    spawn_signal_handler(cancel.clone());

    let (tx, rx) = mpsc::unbounded_channel();
    let imu_rec = rec.clone();
    let imu_task = tokio::spawn(async move {
        let mut buf = Vec::with_capacity(4096);
        loop {
            match imu.read_samples(&mut buf).await {
                Ok(()) => {
                    let batch = std::mem::take(&mut buf);
                    imu_rec.imu(batch.clone());
                    if tx.send(ImuMsg::Samples(batch)).is_err() {
                        break;
                    }
                }
                Err(e) => {
                    let _ = tx.send(ImuMsg::Failed(e.to_string()));
                    break;
                }
            }
        }
        imu.stats()
    });

    let mut seq = Sequencer::new(&mut table, rx, rec.clone(), &procedure, &cfg, cancel.clone());
    let (outcome, rest) = run_safely(&mut seq).await;
    drop(seq);
    imu_task.abort();
    let stats = imu_task.await.ok();
    if let Some(s) = &stats {
        tracing::info!(
            "IMU link: {} frames, {} CRC errors, {} bytes dropped, {} gaps ({} samples missing)",
            s.frames,
            s.crc_errors,
            s.bytes_dropped,
            s.gaps,
            s.samples_missing
        );
    }

    let at_rest = match &rest {
        Ok(()) => "the table is at rest with its interlocks open".to_string(),
        Err(e) => format!(
            "the table could NOT be brought to rest ({e:#}); its host watchdog ({} ms) stops it",
            cfg.table.watchdog_ms
        ),
    };
    let outcome = match (outcome, rest) {
        (Ok(_), Err(e)) => Err(Stop::Failed(e.context("after the last step"))),
        (o, _) => o,
    };
    let steps = match outcome {
        Ok(steps) => steps,
        Err(stop) => {
            drop(rec);
            let path = recorder.finish();
            if let Some(h) = sim {
                h.shutdown();
            }
            let saved = match &path {
                Ok(p) => format!("the recording {} is closed and readable", p.display()),
                Err(e) => format!("the recording could not be closed: {e:#}"),
            };
            return match stop {
                Stop::Interrupted => {
                    eprintln!("interrupted: {at_rest}; {saved}");
                    Ok(ExitCode::from(130))
                }
                Stop::Failed(e) => Err(e.context(format!("run aborted: {at_rest}; {saved}"))),
            };
        }
    };

    let result = rec.fit_and_attach(&steps);
    rec.attach_truth(truth.as_ref());
    drop(rec);
    let path = recorder.finish()?;
    if let Some(h) = sim {
        h.shutdown();
    }
    let (cal, ver) = result.context("the fit failed")?;
    report::print_result(&cal, &ver, truth.as_ref(), Some(&path), args.json)?;
    Ok(ExitCode::SUCCESS)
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

/// Ctrl-C and SIGTERM cancel the run; the sequencer then brings the table to rest.
fn spawn_signal_handler(cancel: CancellationToken) {
    tokio::spawn(async move {
        #[cfg(unix)]
        {
            let mut term = match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
                Ok(s) => s,
                Err(e) => {
                    tracing::error!("cannot install the SIGTERM handler: {e}");
                    return;
                }
            };
            tokio::select! {
                _ = tokio::signal::ctrl_c() => {}
                _ = term.recv() => {}
            }
        }
        #[cfg(not(unix))]
        let _ = tokio::signal::ctrl_c().await;
        tracing::warn!("stop requested: bringing the table to rest");
        cancel.cancel();
    });
}
