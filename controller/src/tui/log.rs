//! Logging while the TUI owns the screen: tracing goes to a file (never to the terminal), and every line
//! is also handed to the log panel through a channel.

use std::io::Write;
use std::path::Path;
use std::sync::{Arc, Mutex, OnceLock};
use tokio::sync::mpsc;

static LINES: OnceLock<Mutex<Option<mpsc::UnboundedReceiver<String>>>> = OnceLock::new();

/// Writes to the log file and sends each complete line to the log panel.
#[derive(Clone)]
struct Tee {
    file: Arc<Mutex<std::fs::File>>,
    tx: mpsc::UnboundedSender<String>,
}

impl Write for Tee {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.file.lock().unwrap_or_else(|p| p.into_inner()).write_all(buf)?;
        for line in String::from_utf8_lossy(buf).lines() {
            if !line.trim().is_empty() {
                let _ = self.tx.send(line.to_string());
            }
        }
        Ok(buf.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.file.lock().unwrap_or_else(|p| p.into_inner()).flush()
    }
}

/// Sends tracing to `path` (appending) and to the log panel. Call once, before the TUI starts.
pub fn init(path: &Path) -> anyhow::Result<()> {
    use anyhow::Context as _;
    let file = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .with_context(|| format!("cannot open the log file {}", path.display()))?;
    let (tx, rx) = mpsc::unbounded_channel();
    let tee = Tee {
        file: Arc::new(Mutex::new(file)),
        tx,
    };
    tracing_subscriber::fmt()
        .with_writer(move || tee.clone())
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_env("RATECTL_LOG").unwrap_or_else(|_| "info".into()))
        .with_target(false)
        .with_ansi(false)
        .init();
    let _ = LINES.set(Mutex::new(Some(rx)));
    Ok(())
}

/// The log panel's feed; `None` if [`init`] was not called (or the feed was taken already).
pub fn take_lines() -> Option<mpsc::UnboundedReceiver<String>> {
    LINES.get()?.lock().unwrap_or_else(|p| p.into_inner()).take()
}
