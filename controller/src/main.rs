//! `ratectl`: the rate-table hardware-in-the-loop IMU calibration controller.
//!
//! Subcommands: `run` (sequence a procedure on a table and fit the IMU on the spot), `fit` (offline, from a
//! recording or a CSV), `verify` (apply a calibration to a recording), `export` and `apply` (calibration
//! files for other tools, compensated copies), `procedure show` and `procedure plan` (the steps; the
//! predicted σ and duration), `tui` (the terminal UI for manual control), the noise analyses `allan`,
//! `stats`, `kalman`, `modulation`, and `bench` (speed, procedure time, the accuracy Monte Carlo).

mod cli;
mod conclude;
mod config;
mod engine;
mod live;
mod output;
mod tui;

use anyhow::Result;
use clap::{Parser, Subcommand};
use cli::{analysis, apply, bench, db, export, mag_fit, plan, recover, run};
use output::progress;
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Parser)]
#[command(name = "ratectl", version, about = "Rate-table IMU calibration controller")]
struct Cli {
    /// Station configuration: site, IMU mount, table limits (TOML). Defaults apply without it.
    #[arg(long, global = true, value_name = "FILE")]
    config: Option<PathBuf>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run a procedure on a table, record it, fit and verify the calibration.
    Run(Box<run::RunArgs>),
    /// Query the results database: list, show SERIAL, trend PARAM --product P, export --csv.
    Db(db::DbArgs),
    /// Fit a calibration offline, from a recording or from CSV data.
    Fit(cli::fit::FitCommand),
    /// Apply a calibration to a recording and report the residuals before and after.
    Verify(cli::verify::VerifyArgs),
    /// Find the tables and IMUs this machine reaches (read-only probes) and write the station file.
    Discover(cli::discover::DiscoverArgs),
    /// Copy everything readable out of a recording cut short (a killed run) into a well-formed MCAP file.
    Recover(recover::RecoverArgs),
    /// The terminal UI: live table and IMU state, manual control with an E-stop.
    Tui(Box<tui::TuiArgs>),
    /// Allan deviation and noise parameters of static data.
    Allan(analysis::AllanArgs),
    /// Statistical tests of static data: normality, stationarity, equal variances, whiteness, PSD slope,
    /// strapdown error growth.
    Stats(analysis::StatsArgs),
    /// Kalman estimation of the Gauss-Markov bias instability (thesis chapter 6) on compensated data.
    Kalman(analysis::KalmanArgs),
    /// The rotation-modulation comparison: ADEV of x and y static against turning about z.
    Modulation(analysis::ModulationArgs),
    /// Speed benchmarks (see scripts/bench-allan.sh).
    Bench {
        #[command(subcommand)]
        command: bench::BenchCommand,
    },
    /// The ellipsoid fit of magnetometer readings without attitude (hard and soft iron from the field norm).
    /// A table run of the `magnetometer` procedure also gives the table-referenced fit.
    MagFit(mag_fit::MagFitArgs),
    /// Write a calibration in another tool's format: json, toml, kalibr (imu.yaml) or c-header.
    Export(export::ExportArgs),
    /// Write a compensated copy of a recording or CSV with a calibration applied.
    Apply(apply::ApplyArgs),
    /// Procedure definitions.
    Procedure {
        #[command(subcommand)]
        command: ProcedureCommand,
    },
    /// The command reference of the book (docs/src/reference/commands.md) as Markdown, from these clap
    /// definitions, so that the book cannot drift from the binary; scripts/command-reference.sh writes it.
    /// Hidden: it is for the docs, not for operators.
    #[command(name = "command-reference", hide = true)]
    Reference,
    /// The guardian `run` and `tui` start beside themselves (engine/guardian.rs). Hidden: not for operators.
    #[command(hide = true)]
    Guardian(GuardianArgs),
}

#[derive(clap::Args)]
struct GuardianArgs {
    #[arg(long)]
    controller_pid: u32,
    /// `tcp` (the connection is stdout), `serial` or `can`.
    #[arg(long)]
    link: String,
    #[arg(long)]
    serial: Option<String>,
    /// The table's URI, for `can`.
    #[arg(long)]
    uri: Option<String>,
    #[arg(long, default_value_t = 9600)]
    baud: u32,
    #[arg(long, default_value_t = 1000)]
    reply_timeout_ms: u64,
    /// The station's rate-mode acceleration limits, A,B,C deg/s²: what the stop brakes rate axes at.
    #[arg(long, value_name = "A,B,C")]
    rate_accel_dps2: Option<String>,
}

#[derive(Subcommand)]
enum ProcedureCommand {
    /// Predict the σ of every parameter and the duration, before anything moves; reorder the steps for a
    /// lower σ or find the dwell for a target σ.
    Plan(plan::PlanArgs),
    /// Print a procedure's steps, table demands and reference inputs.
    Show(cli::procedure::ShowArgs),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    if !matches!(cli.command, Command::Run(_) | Command::Tui(_) | Command::Guardian(_)) {
        // Output piped into `head` ends quietly, as other Unix tools do, instead of a panic on the closed
        // pipe. Not for `run` and `tui`: they own the table's link, and must see every write error.
        sigpipe::reset();
    }
    if let Command::Tui(args) = &cli.command {
        // The TUI owns the screen: logs go to a file and the log panel.
        if let Err(e) = tui::log::init(&args.log) {
            eprintln!("error: {e:#}");
            return ExitCode::FAILURE;
        }
    } else {
        init_stderr_logging();
    }
    match dispatch(cli) {
        Ok(code) => code,
        Err(e) => {
            // The error and its causes, `: `-separated: the library errors keep their causes in `source()`.
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn init_stderr_logging() {
    tracing_subscriber::fmt()
        .with_writer(progress::log_writer)
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_env("RATECTL_LOG").unwrap_or_else(|_| "info,rustdds=warn".into()),
        )
        .with_target(false)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
}

fn dispatch(cli: Cli) -> Result<ExitCode> {
    let cfg = config::Config::load(cli.config.as_deref())?;
    match cli.command {
        Command::Run(args) => {
            let rt = tokio::runtime::Runtime::new()?;
            rt.block_on(run::run(*args, cfg))
        }
        Command::Db(args) => {
            let url = args.database_url(cfg.results.database.as_deref());
            let rt = tokio::runtime::Runtime::new()?;
            rt.block_on(db::run(args, &url))
        }
        Command::Tui(args) => {
            let rt = tokio::runtime::Runtime::new()?;
            rt.block_on(tui::run(*args, cfg))
        }
        Command::Fit(args) => cli::fit::fit_cmd(args, &cfg),
        Command::Verify(args) => cli::verify::verify_cmd(args).map(|_| ExitCode::SUCCESS),
        Command::Discover(args) => {
            let rt = tokio::runtime::Runtime::new()?;
            rt.block_on(cli::discover::discover_cmd(args, &cfg))
                .map(|_| ExitCode::SUCCESS)
        }
        Command::Recover(args) => recover::recover_cmd(args).map(|_| ExitCode::SUCCESS),
        Command::Allan(args) => analysis::allan(args).map(|_| ExitCode::SUCCESS),
        Command::Stats(args) => analysis::stats(args).map(|_| ExitCode::SUCCESS),
        Command::Kalman(args) => analysis::kalman_cmd(args).map(|_| ExitCode::SUCCESS),
        Command::Modulation(args) => analysis::modulation(args).map(|_| ExitCode::SUCCESS),
        Command::Bench { command } => bench::run(command, &cfg).map(|_| ExitCode::SUCCESS),
        Command::Export(args) => export::export(args).map(|_| ExitCode::SUCCESS),
        Command::MagFit(args) => mag_fit::mag_fit_cmd(args, &cfg).map(|_| ExitCode::SUCCESS),
        Command::Apply(args) => apply::apply(args, &cfg).map(|_| ExitCode::SUCCESS),
        Command::Procedure {
            command: ProcedureCommand::Plan(args),
        } => plan::plan_cmd(args, &cfg).map(|_| ExitCode::SUCCESS),
        Command::Procedure {
            command: ProcedureCommand::Show(args),
        } => cli::procedure::show_cmd(args, &cfg).map(|_| ExitCode::SUCCESS),
        Command::Guardian(a) => {
            let rt = tokio::runtime::Runtime::new()?;
            let serial = a.serial.map(|p| (p, a.baud));
            let rate_accel_dps2 = a
                .rate_accel_dps2
                .map(|s| {
                    let v: Vec<f64> = s.split(',').filter_map(|x| x.trim().parse().ok()).collect();
                    <[f64; 3]>::try_from(v)
                        .map_err(|_| anyhow::anyhow!("guardian: --rate-accel-dps2 `{s}`: expected three numbers A,B,C"))
                })
                .transpose()?;
            rt.block_on(engine::guardian::run(
                a.controller_pid,
                &a.link,
                serial,
                a.uri,
                std::time::Duration::from_millis(a.reply_timeout_ms),
                rate_accel_dps2,
            ))
            .map(|()| ExitCode::SUCCESS)
        }
        Command::Reference => {
            print!("{}", command_reference());
            Ok(ExitCode::SUCCESS)
        }
    }
}

/// Every subcommand's usage, arguments and help text as one Markdown page (hidden commands left out).
fn command_reference() -> String {
    let options = clap_markdown::MarkdownOptions::new()
        .title("Command reference".to_string())
        .show_footer(false);
    clap_markdown::help_markdown_custom::<Cli>(&options)
}

#[cfg(test)]
mod tests {
    /// clap's own consistency checks of the whole command line (two options of one name, say, which a
    /// release build would otherwise accept and resolve silently to one of them).
    #[test]
    fn the_command_line_is_consistent() {
        <super::Cli as clap::CommandFactory>::command().debug_assert();
    }
}
