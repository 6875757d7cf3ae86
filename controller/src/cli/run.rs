//! `ratectl run`: connect (or start the simulator), record, sequence, fit, verify, report. A calibration run
//! measures the steps its fit flags once more before it ends, and fits again with their new dwells. The run
//! itself is the session's (`engine/session.rs`): its phases prepare, connect, acquire and conclude; this file
//! holds the command line, the dry run and the signal handler.

use crate::config::Config;
use crate::engine::session;
use anyhow::{Context as _, Result};
use clap::Args;
use ratectl_procedures::procedure::Procedure;
use std::path::PathBuf;
use std::process::ExitCode;
use tokio_util::sync::CancellationToken;

#[derive(Args)]
pub struct RunArgs {
    /// A built-in procedure (thesis, six-position, noise, rotation-modulation) or a TOML file.
    pub procedure: String,
    /// Dwell this long at every step instead of the procedure's own dwell (e.g. a shorter noise run).
    #[arg(long, value_name = "S")]
    pub dwell_s: Option<f64>,
    #[command(flatten)]
    pub links: crate::engine::links::LinkArgs,
    /// The MCAP recording; default ratectl-<procedure>-<unix time>.mcap in the current directory.
    #[arg(long, value_name = "FILE.mcap")]
    pub record: Option<PathBuf>,
    /// Print the result as JSON: {"calibration", "truth" (with --sim), "verification", "fit", "remeasured"}.
    #[arg(long)]
    pub json: bool,
    /// For lab automation: one JSON event per line on stdout (run_start, step_start, phase, step_done,
    /// flagged, alarm, holding, resumed, run_end; see docs/src/guide/unattended.md) and nothing else there:
    /// the result is in the run report that run_end names.
    #[arg(long, value_name = "FORMAT", conflicts_with_all = ["json", "dry_run"])]
    pub events: Option<crate::output::progress::EventsFormat>,
    /// No progress bar (by default one is drawn on stderr when it is a terminal).
    #[arg(long)]
    pub no_progress: bool,
    /// Do not re-measure the steps that the fit flags (by default each is measured once more at the end of the
    /// run and the fit redone with its new dwell).
    #[arg(long)]
    pub no_remeasure: bool,
    /// Validate the procedure against the limits, print the plan and the estimated duration, and stop:
    /// nothing is opened and nothing moves.
    #[arg(long)]
    pub dry_run: bool,
    /// Run the steps in the order `procedure plan --optimize-order` finds (lower σ for the same steps).
    #[arg(long)]
    pub optimize_order: bool,
    /// Continue the run recorded in FILE (cut short: killed, link lost, interrupted) from its first step without
    /// a complete dwell, recording into a new part (default FILE's name with .part2, .part3, …); the run's
    /// fit takes every part. Give the same procedure and options as the first run. A file cut short is
    /// recovered first (`ratectl recover`).
    #[arg(long, value_name = "FILE.mcap", conflicts_with = "optimize_order")]
    pub resume: Option<PathBuf>,
    /// With --optimize-order: the reordered procedure may take at most this many times as long.
    #[arg(long, value_name = "RATIO", default_value_t = 1.5, requires = "optimize_order")]
    pub max_time_ratio: f64,
    #[command(flatten)]
    pub fit: crate::cli::fit::FitArgs,
    #[command(flatten)]
    pub production: crate::conclude::production::ProductionArgs,
}

/// Runs the procedure; whatever the outcome, once the recording was opened, writes the run report beside
/// it, and with `--events` ends with the `run_end` event.
pub async fn run(args: RunArgs, cfg: Config) -> Result<ExitCode> {
    let sim = args.links.simulated();
    let mut out = crate::output::progress::RunOutput::new(args.events, !args.no_progress, &args.procedure, sim);
    let r = run_procedure(args, cfg, &mut out).await;
    out.finish(r).await
}

/// The session's phases in order; the dry run stops after prepare, before anything opens.
async fn run_procedure(args: RunArgs, cfg: Config, out: &mut crate::output::progress::RunOutput) -> Result<ExitCode> {
    let prepared = session::prepare(&args.procedure, args.dwell_s, args.resume.as_deref(), cfg)?;
    if args.dry_run {
        return dry_run(&args, &prepared.cfg, prepared.procedure);
    }
    let req = session::Request {
        links: &args.links,
        record: args.record.as_deref(),
        json: args.json,
        no_remeasure: args.no_remeasure,
        optimize_order: args.optimize_order,
        max_time_ratio: args.max_time_ratio,
        fit: &args.fit,
        production: &args.production,
        operator: args.production.operator_mode(),
    };
    let mut session = session::connect(&req, prepared, out).await?;
    let cancel = CancellationToken::new();
    spawn_signal_handler(cancel.clone());
    let acquired = session.acquire(&req, out, cancel).await;
    session.conclude(&req, acquired, out).await
}

/// `run --dry-run`: the validated plan, in the order it would run, with its predicted timing.
fn dry_run(args: &RunArgs, cfg: &Config, mut procedure: Procedure) -> Result<ExitCode> {
    let table = crate::cli::plan::table(cfg);
    if args.optimize_order {
        let noise = crate::cli::plan::plan_noise(&args.fit)?;
        let opts = crate::cli::fit::options(&args.fit, Some(noise), cfg.site, procedure.sample_rate_hz)?;
        let best = ratectl_procedures::procedure::plan::optimize_order(&procedure, &table, &opts, args.max_time_ratio)?;
        procedure = ratectl_procedures::procedure::plan::reordered(&procedure, &best.order)?;
    }
    let schedule =
        ratectl_procedures::procedure::timing::schedule(&procedure, &table.limits, table.start_deg, &table.settle)
            .with_context(|| format!("procedure '{}'", procedure.name))?;
    if args.json {
        let mut doc = procedure.to_json();
        doc["duration_s"] = serde_json::json!(schedule.duration_s);
        doc["minimum_s"] = serde_json::json!(schedule.minimum_s);
        doc["valid"] = serde_json::json!(true);
        println!("{}", serde_json::to_string_pretty(&doc)?);
    } else {
        crate::cli::procedure::print_plan(&procedure, cfg);
        println!(
            "valid: every step within the limits; estimated duration {:.1} s (physical minimum {:.1} s); \
             dry run, nothing moved",
            schedule.duration_s, schedule.minimum_s
        );
        let soaks = procedure
            .steps
            .iter()
            .filter(|s| s.chamber_command().is_some_and(|c| c.soak.is_some()))
            .count();
        if soaks > 0 {
            println!("plus {soaks} chamber soaks, which last as long as the temperatures take to settle");
        }
    }
    Ok(ExitCode::SUCCESS)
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
