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
    /// A CAN table's URI, which the guardian opens when it acts.
    Can { uri: String },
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
    pub fn spawn(link: Link, reply_timeout: Duration) -> Result<Guardian> {
        use std::os::unix::process::CommandExt as _;
        let exe = std::env::current_exe().context("cannot find ratectl's own executable for the guardian")?;
        let mut cmd = Command::new(exe);
        cmd.arg("guardian")
            .arg("--controller-pid")
            .arg(std::process::id().to_string())
            .arg("--reply-timeout-ms")
            .arg(reply_timeout.as_millis().to_string())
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
            Link::Can { uri } => {
                cmd.arg("--link").arg("can").arg("--uri").arg(uri).stdout(Stdio::null());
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
    reply_timeout: Duration,
}

impl PendingGuardian {
    pub fn spawn(self) -> Result<Guardian> {
        Guardian::spawn(self.link, self.reply_timeout)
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
        GuardHold::Can { uri } => Link::Can { uri },
        GuardHold::None => return Ok((table, None)),
    };
    Ok((table, Some(PendingGuardian { link, reply_timeout })))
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
) -> Result<()> {
    // A CAN table is opened only when the guardian acts: opening it runs the drives' set-up over SDO, which
    // is the controller's business while it lives.
    let table: Option<Box<dyn ratectl_drivers::Table>> = match (link, serial, &uri) {
        ("can", _, Some(_)) => None,
        ("tcp", _, _) => {
            let fd = std::os::fd::AsFd::as_fd(&std::io::stdout())
                .try_clone_to_owned()
                .context("the guardian's stdout is not the table's connection")?;
            let std_stream = std::net::TcpStream::from(fd);
            std_stream.set_nonblocking(true)?;
            let stream = tokio::net::TcpStream::from_std(std_stream)?;
            Some(Box::new(ratectl_drivers::table::AclTable::new(
                ratectl_drivers::acl::AclClient::new(stream, reply_timeout),
            )))
        }
        ("serial", Some((path, baud)), _) => {
            let t = ratectl_drivers::transport::open_serial_shared(&format!("acl+serial://{path}"), &path, baud)?;
            let mut out = std::io::stdout();
            out.write_all(b"ready\n")?;
            out.flush()?;
            Some(Box::new(ratectl_drivers::table::AclTable::new(
                ratectl_drivers::acl::AclClient::new(t, reply_timeout),
            )))
        }
        _ => anyhow::bail!(
            "guardian: --link tcp, --link serial with --serial PATH --baud N, or --link can with --uri URI"
        ),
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
    let table = match (table, uri) {
        (Some(mut table), _) => {
            // A message the controller left half-written is ended here, and a reply it was owed is let
            // through and dropped, before the first command of the guardian's own.
            let _ = tokio::time::timeout(Duration::from_millis(300), table.identify()).await;
            tokio::time::sleep(Duration::from_millis(200)).await;
            table
        }
        (None, Some(uri)) => ratectl_drivers::open_table(&uri, reply_timeout)
            .await
            .with_context(|| format!("guardian: cannot open the table at {uri} to stop it"))?,
        (None, None) => unreachable!("checked above"),
    };
    stop(table).await
}

/// Stops the table of a controller that is gone.
async fn stop(mut table: Box<dyn ratectl_drivers::Table>) -> Result<()> {
    tracing::warn!("guardian: stopping the table: rate axes to zero rate and held, then the interlocks open");
    let st = crate::engine::safety::stop_sequence(table.as_mut(), Duration::from_secs(60)).await?;
    tracing::warn!(
        "guardian: the table is at rest with its interlocks open (positions {:?} deg)",
        st.map(|a| a.position_deg)
    );
    Ok(())
}
