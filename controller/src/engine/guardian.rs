//! The guardian: a small process that stops the table if the controller dies or hangs.
//!
//! ACL has no host timeout (TM-8004; only the real-time interfaces have one), so a controller killed over
//! TCP or serial leaves an ACUTROL doing what it was last told. `ratectl run` and `ratectl tui` therefore
//! start `ratectl guardian` beside themselves, holding a duplicate of the table link:
//!
//! - TCP: the connection itself, duplicated, as the guardian's stdout (it prints nothing there; its logs
//!   go to stderr). Both processes then share one connection, which outlives the controller.
//! - Serial: the guardian opens the same port too; both hold it with a shared lock (without a guardian the
//!   controller's lock is exclusive), so a program that asks for the port exclusively is still kept out.
//! - CAN (CiA 402): a bus any process may send on; the guardian opens the table from its URI when it acts.
//!   The drives' own heartbeat consumer still stops them when the controller's heartbeat ends; the guardian
//!   adds the stop sequence for drives whose consumer time is long, or off.
//!
//! The controller writes a heartbeat byte to the guardian's stdin every [`BEAT`]. If the pipe closes without
//! the dismissal byte (the controller died: `kill -9`, a panic, an exit with the table not known at rest),
//! or no byte comes for [`SILENCE`] (hung, or `SIGSTOP`), the guardian kills the controller if it is still
//! there, then sends the stop sequence itself ([`crate::engine::safety::stop_sequence`]): every rate axis to
//! zero rate and held, then every interlock open. It logs what it did and exits. The controller dismisses it
//! once the table is at rest ([`Guardian::dismiss`]).
//!
//! What it does not cover: a power cut or a cut cable (the table's own interlocks do), and a guardian killed
//! together with the controller (it runs in its own process group, so a Ctrl-C of the terminal does not
//! reach it).

use std::io::{Read, Write};
use std::os::fd::OwnedFd;
use std::process::{Child, ChildStdin, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context as _, Result};
use tokio_util::sync::CancellationToken;

/// How often the controller beats.
pub const BEAT: Duration = Duration::from_millis(100);
/// How long a silence makes the guardian act.
pub const SILENCE: Duration = Duration::from_millis(500);
/// The byte that dismisses the guardian.
const DISMISS: u8 = b'q';
/// The guardian's own check interval: a longer gap between two checks is the guardian (or the machine)
/// not running, which is not counted against the controller.
const CHECK: Duration = Duration::from_millis(20);

/// The table link the guardian is to hold.
pub enum Link {
    /// A TCP connection, duplicated.
    Tcp(OwnedFd),
    /// A serial port, which the guardian opens too (both with a shared lock).
    Serial { path: String, baud: u32 },
    /// A CAN table, which the guardian opens from its URI when it acts.
    Can,
}

/// The controller's side: the running guardian and the heartbeat that keeps it quiet.
pub struct Guardian {
    child: Child,
    beats: CancellationToken,
    stdin: std::sync::Arc<std::sync::Mutex<ChildStdin>>,
}

impl Guardian {
    /// Starts `ratectl guardian` for `link` (a serial one: and waits until it holds the port). Beats from a
    /// tokio task, so that a hung runtime falls silent too.
    pub fn spawn(link: Link, uri: &str, reply_timeout: Duration, rate_accel_dps2: [f64; 3]) -> Result<Guardian> {
        use std::os::unix::process::CommandExt as _;
        let exe = std::env::current_exe().context("cannot find ratectl's own executable for the guardian")?;
        let mut cmd = Command::new(exe);
        cmd.arg("guardian")
            .arg("--controller-pid")
            .arg(std::process::id().to_string())
            .arg("--reply-timeout-ms")
            .arg(reply_timeout.as_millis().to_string())
            // The protocol to speak on the link, and a CAN table's interface.
            .arg("--uri")
            .arg(uri)
            // What the stop brakes at: a table whose driver holds the limits (not the table) needs them.
            .arg("--rate-accel-dps2")
            .arg(rate_accel_dps2.map(|a| a.to_string()).join(","))
            .stdin(Stdio::piped())
            .stderr(Stdio::inherit())
            // Its own process group: a Ctrl-C of the terminal is the controller's to handle.
            .process_group(0);
        match link {
            Link::Tcp(fd) => {
                cmd.arg("--link").arg("tcp").stdout(Stdio::from(fd));
            }
            Link::Serial { path, baud } => {
                cmd.arg("--link")
                    .arg("serial")
                    .arg("--serial")
                    .arg(&path)
                    .arg("--baud")
                    .arg(baud.to_string())
                    .stdout(Stdio::piped());
            }
            Link::Can => {
                cmd.arg("--link").arg("can").stdout(Stdio::null());
            }
        }
        let mut child = cmd.spawn().context("cannot start the guardian")?;
        // A serial guardian says `ready` on stdout once it holds the port.
        if let Some(mut out) = child.stdout.take() {
            let mut b = [0u8; 6];
            out.read_exact(&mut b)
                .ok()
                .filter(|()| &b == b"ready\n")
                .ok_or_else(|| anyhow::anyhow!("the guardian could not open the table's serial port"))?;
        }
        let stdin = std::sync::Arc::new(std::sync::Mutex::new(child.stdin.take().expect("piped stdin")));
        let beats = CancellationToken::new();
        let (s, stop) = (stdin.clone(), beats.clone());
        tokio::spawn(async move {
            let mut tick = tokio::time::interval(BEAT);
            loop {
                tokio::select! {
                    _ = stop.cancelled() => return,
                    _ = tick.tick() => {
                        let w = s.lock().map(|mut w| w.write_all(b".").and_then(|()| w.flush()));
                        if !matches!(w, Ok(Ok(()))) {
                            tracing::warn!("the guardian is gone: nothing stops the table if ratectl dies");
                            return;
                        }
                    }
                }
            }
        });
        tracing::info!(
            pid = child.id(),
            "guardian started: it stops the table if ratectl dies or hangs"
        );
        Ok(Guardian { child, beats, stdin })
    }

    /// The table is at rest: the guardian leaves without touching it.
    pub fn dismiss(mut self) {
        self.beats.cancel();
        if let Ok(mut w) = self.stdin.lock() {
            let _ = w.write_all(&[DISMISS]).and_then(|()| w.flush());
        }
        let _ = self.child.wait();
    }
}

impl Drop for Guardian {
    /// Not dismissed: the beats stop and the pipe closes when the controller exits, and the guardian acts.
    fn drop(&mut self) {
        self.beats.cancel();
    }
}

/// A guardian ready to start on a table link that is open: started once the set-up that cannot fail with
/// the table moving is done, so that a run refused at set-up does not leave a guardian to stop a table at
/// rest and report a death that was an error message.
pub struct PendingGuardian {
    link: Link,
    uri: String,
    reply_timeout: Duration,
}

impl PendingGuardian {
    /// Starts it; its stop brakes rate axes at the station's rate-mode acceleration limits.
    pub fn spawn(self, limits: &crate::config::Limits) -> Result<Guardian> {
        Guardian::spawn(self.link, &self.uri, self.reply_timeout, limits.rate_accel_dps2)
    }
}

/// Opens the table at `uri` and, where `guarded`, readies its guardian ([`PendingGuardian::spawn`] starts it:
/// before the first command that can move the table or lock its panel out).
pub async fn open_guarded(
    uri: &str,
    reply_timeout: Duration,
    guarded: bool,
) -> Result<(Box<dyn ratectl_drivers::Table>, Option<PendingGuardian>)> {
    use ratectl_drivers::transport::{open_table_guardable, GuardHold};
    if !guarded {
        return Ok((ratectl_drivers::open_table(uri, reply_timeout).await?, None));
    }
    let (table, hold) = open_table_guardable(uri, reply_timeout).await?;
    let link = match hold {
        GuardHold::Tcp(fd) => Link::Tcp(fd),
        GuardHold::Serial { path, baud } => Link::Serial { path, baud },
        GuardHold::Can => Link::Can,
        GuardHold::None => return Ok((table, None)),
    };
    let uri = uri.to_string();
    Ok((
        table,
        Some(PendingGuardian {
            link,
            uri,
            reply_timeout,
        }),
    ))
}

/// Why the guardian acts.
#[derive(Debug, PartialEq, Eq)]
enum Trigger {
    Dismissed,
    /// The pipe closed without the dismissal.
    Died,
    /// No beat for [`SILENCE`].
    Silent,
}

/// Waits on the heartbeat pipe until it is dismissed, closes or falls silent.
fn watch(mut beats: impl Read + Send + 'static) -> Trigger {
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let mut b = [0u8; 64];
        loop {
            match beats.read(&mut b) {
                Ok(0) | Err(_) => {
                    let _ = tx.send(None);
                    return;
                }
                Ok(n) => {
                    if tx.send(Some(b[..n].contains(&DISMISS))).is_err() {
                        return;
                    }
                }
            }
        }
    });
    let mut last_beat = Instant::now();
    let mut last_check = Instant::now();
    loop {
        match rx.recv_timeout(CHECK) {
            Ok(Some(true)) => return Trigger::Dismissed,
            Ok(Some(false)) => last_beat = Instant::now(),
            Ok(None) | Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => return Trigger::Died,
            Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {}
        }
        // The guardian's own stall (a starved machine) is not the controller's silence.
        let now = Instant::now();
        let gap = now - last_check;
        if gap > 5 * CHECK {
            last_beat += gap;
        }
        last_check = now;
        if now.saturating_duration_since(last_beat) > SILENCE {
            return Trigger::Silent;
        }
    }
}

/// The guardian process (`ratectl guardian`): watches the heartbeat on stdin, and on a death or a silence
/// stops the table over the link it holds.
pub async fn run(
    controller_pid: u32,
    link: &str,
    serial: Option<(String, u32)>,
    uri: Option<String>,
    reply_timeout: Duration,
    rate_accel_dps2: Option<[f64; 3]>,
) -> Result<()> {
    // A CAN table is opened only when the guardian acts: opening it runs the drives' set-up over SDO, which
    // is the controller's business while it lives. A table on TCP or serial is driven on the link held now,
    // in the protocol of its URI, once the guardian acts.
    let Some(uri) = uri else {
        anyhow::bail!("guardian: --uri URI is required (the table's, for its protocol)");
    };
    let link: Option<Box<dyn Held>> = match (link, serial) {
        ("can", _) => None,
        ("tcp", _) => {
            let fd = std::os::fd::AsFd::as_fd(&std::io::stdout())
                .try_clone_to_owned()
                .context("the guardian's stdout is not the table's connection")?;
            let std_stream = std::net::TcpStream::from(fd);
            std_stream.set_nonblocking(true)?;
            Some(Box::new(tokio::net::TcpStream::from_std(std_stream)?))
        }
        ("serial", Some((path, baud))) => {
            let t = ratectl_drivers::transport::open_serial_shared(&uri, &path, baud)?;
            let mut out = std::io::stdout();
            out.write_all(b"ready\n")?;
            out.flush()?;
            Some(Box::new(t))
        }
        _ => anyhow::bail!("guardian: --link tcp, --link serial with --serial PATH --baud N, or --link can"),
    };
    let trigger = tokio::task::spawn_blocking(|| watch(std::io::stdin())).await?;
    if trigger == Trigger::Dismissed {
        return Ok(());
    }
    let pid = nix::unistd::Pid::from_raw(controller_pid as i32);
    match trigger {
        Trigger::Silent => {
            tracing::error!("guardian: ratectl (pid {controller_pid}) fell silent for {SILENCE:?}: killing it");
            let _ = nix::sys::signal::kill(pid, nix::sys::signal::Signal::SIGKILL);
        }
        _ => tracing::error!("guardian: ratectl (pid {controller_pid}) exited without dismissing its guardian"),
    }
    let table = match link {
        Some(io) => on_held_link(&uri, io, reply_timeout)
            .await
            .with_context(|| format!("guardian: cannot drive the table at {uri} to stop it"))?,
        None => ratectl_drivers::open_table(&uri, reply_timeout)
            .await
            .with_context(|| format!("guardian: cannot open the table at {uri} to stop it"))?,
    };
    stop(table, rate_accel_dps2).await
}

/// The link the guardian holds for a table on TCP or serial.
trait Held: tokio::io::AsyncRead + tokio::io::AsyncWrite + Unpin + Send {}
impl<T: tokio::io::AsyncRead + tokio::io::AsyncWrite + Unpin + Send> Held for T {}

/// Takes over a link a dead controller may have left mid-message: a line end finishes whatever line it
/// was writing, the answers owed to it are let through and dropped, and then the driver of the table's
/// protocol starts on it (an ACUTROL's driver needs nothing more; the others log in or read the status).
async fn on_held_link<S>(uri: &str, mut io: S, reply_timeout: Duration) -> Result<Box<dyn ratectl_drivers::Table>>
where
    S: tokio::io::AsyncRead + tokio::io::AsyncWrite + Unpin + Send + 'static,
{
    use tokio::io::{AsyncReadExt as _, AsyncWriteExt as _};
    io.write_all(b"\r\n").await?;
    io.flush().await?;
    let mut sink = [0u8; 1024];
    let quiet = Duration::from_millis(200);
    let deadline = tokio::time::Instant::now() + Duration::from_secs(1);
    // Read until the link has been quiet for a moment (or a second has passed): what was owed is gone.
    while let Ok(Ok(n)) =
        tokio::time::timeout_at(deadline.min(tokio::time::Instant::now() + quiet), io.read(&mut sink)).await
    {
        if n == 0 {
            anyhow::bail!("guardian: the table's link closed");
        }
    }
    Ok(ratectl_drivers::transport::table_on(uri, io, reply_timeout).await?)
}

/// Stops the table of a controller that is gone, braking rate axes at `rate_accel_dps2` where given: an
/// ACUTROL holds the limits the controller set, but the Actidyn and Ideal Aerosmith drivers hold them
/// themselves, and the guardian's driver is a new one.
async fn stop(mut table: Box<dyn ratectl_drivers::Table>, rate_accel_dps2: Option<[f64; 3]>) -> Result<()> {
    for (i, a) in rate_accel_dps2.into_iter().flatten().enumerate() {
        let axis = ratectl_drivers::table::AxisSel::One(i as u8 + 1);
        if let Err(e) = table
            .set_accel_limit(ratectl_drivers::table::LimitMode::Rate, axis, a)
            .await
        {
            tracing::debug!("guardian: axis {}: rate-mode acceleration not set: {e}", i + 1);
        }
    }
    tracing::warn!("guardian: stopping the table: rate axes to zero rate and held, then the interlocks open");
    let st = crate::engine::safety::stop_sequence(table.as_mut(), Duration::from_secs(60)).await?;
    tracing::warn!(
        "guardian: the table is at rest with its interlocks open (positions {:?} deg)",
        st.map(|a| a.position_deg)
    );
    Ok(())
}
