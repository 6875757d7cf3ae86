//! `ratectl recover`: copies everything readable out of a recording cut short (a killed run) into a
//! well-formed MCAP file, and says which steps it holds complete.

use crate::engine::dataset;
use crate::engine::resume::recovered_path;
use anyhow::{Context as _, Result};
use std::path::PathBuf;

/// `ratectl recover`: a well-formed copy of a damaged recording.
#[derive(clap::Args)]
pub struct RecoverArgs {
    /// The recording of a run that was killed (or any damaged MCAP file).
    pub recording: PathBuf,
    /// The recovered copy; default `<recording>-recovered.mcap` beside it.
    #[arg(long, short, value_name = "FILE.mcap")]
    pub output: Option<PathBuf>,
    #[arg(long)]
    pub json: bool,
}

pub fn recover_cmd(args: RecoverArgs) -> Result<()> {
    let out = args.output.clone().unwrap_or_else(|| recovered_path(&args.recording));
    let r = ratectl_recordings::recover(&args.recording, &out)?;
    // The copy must be a ratectl recording that the offline commands take, not only valid MCAP.
    let rec = ratectl_recordings::read(&out).with_context(|| {
        format!(
            "{} was rescued as MCAP into {}, but it is not a usable ratectl recording",
            args.recording.display(),
            out.display()
        )
    })?;
    let dwells = dataset::dwells(&rec, &out.display().to_string())?;
    let steps: Vec<u32> = dwells.iter().map(|d| d.step).collect();
    if args.json {
        let doc = serde_json::json!({
            "recording": args.recording,
            "output": out,
            "messages": r.messages,
            "metadata": r.metadata,
            "attachments": r.attachments,
            "damage": r.damage,
            "file_bytes": r.file_bytes,
            "lost_bytes": r.lost_bytes,
            "imu_samples": rec.imu.len(),
            "complete_steps": steps,
        });
        println!("{}", serde_json::to_string_pretty(&doc)?);
        return Ok(());
    }
    match &r.damage {
        Some(why) => println!(
            "{}: the readable part ends there ({why}); lost: the last {} of its {} bytes",
            args.recording.display(),
            r.lost_bytes,
            r.file_bytes
        ),
        None => println!("{}: the file was whole", args.recording.display()),
    }
    println!(
        "recovered {} messages ({} IMU samples), {} metadata records and {} attachments into {}",
        r.messages,
        rec.imu.len(),
        r.metadata,
        r.attachments,
        out.display()
    );
    println!(
        "{} steps have a complete dwell{}",
        steps.len(),
        match (steps.first(), steps.last()) {
            (Some(a), Some(b)) => format!(
                " (steps {a}..{b}); `ratectl run … --resume {}` continues",
                out.display()
            ),
            _ => String::new(),
        }
    );
    Ok(())
}
