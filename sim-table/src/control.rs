//! The simulator's control port (`--control-tcp ADDR`): what a person at the table does by hand, for tests
//! and demonstrations that play the operator. It cannot move the table.
//!
//! One command per line, LF-ended (a CR before it is ignored), one reply line each:
//!
//! ```text
//! mount R,P,Y     re-mount the IMU on the platform at roll, pitch, yaw degrees  → ok
//! mount?          the IMU's mount                                              → mount R,P,Y
//! ```
//!
//! Anything else is answered `error: <why>`. The mount is that of `frames::Mount` (R_PI = Rz·Ry·Rx); it
//! takes effect from the next sample. A fixture of several units has no single IMU to re-mount: there the
//! port refuses `mount`.

use ratectl_procedures::geometry::frames::Mount;
use std::io::{ErrorKind, Read, Write};
use std::net::{TcpListener, TcpStream};
use std::time::Duration;

/// What the control port acts on.
pub trait Hands: Send + Sync {
    fn mount(&self) -> Option<Mount>;
    /// `false` when there is no single IMU to re-mount.
    fn set_mount(&self, m: Mount) -> bool;
}

/// The reply to one command line (without its line end).
pub fn reply(line: &str, hands: &dyn Hands) -> String {
    let line = line.trim();
    if line == "mount?" {
        return match hands.mount() {
            Some(m) => format!("mount {},{},{}", m.rpy_deg[0], m.rpy_deg[1], m.rpy_deg[2]),
            None => "error: a fixture of several units has no single IMU mount".into(),
        };
    }
    let Some(args) = line.strip_prefix("mount ") else {
        let shown: String = line
            .chars()
            .take(40)
            .map(|c| if c.is_ascii_graphic() || c == ' ' { c } else { '?' })
            .collect();
        return format!("error: unknown command `{shown}`: expected `mount R,P,Y` or `mount?`");
    };
    let v: Vec<Option<f64>> = args.split(',').map(|x| x.trim().parse::<f64>().ok()).collect();
    match v.as_slice() {
        [Some(r), Some(p), Some(y)] if [r, p, y].iter().all(|x| x.is_finite()) => {
            if hands.set_mount(Mount { rpy_deg: [*r, *p, *y] }) {
                "ok".into()
            } else {
                "error: a fixture of several units has no single IMU to re-mount".into()
            }
        }
        _ => "error: `mount` takes three finite numbers R,P,Y (degrees)".into(),
    }
}

/// Serves the control port until `stopped()`; one client at a time.
pub fn serve(listener: TcpListener, hands: &dyn Hands, stopped: &dyn Fn() -> bool) {
    while !stopped() {
        match listener.accept() {
            Ok((stream, peer)) => {
                if let Err(e) = client(stream, hands, stopped) {
                    tracing::info!(%peer, error = %e, "control client error");
                }
            }
            Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::Interrupted) => {
                std::thread::sleep(Duration::from_millis(5))
            }
            Err(e) => {
                tracing::warn!(error = %e, "control accept");
                std::thread::sleep(Duration::from_millis(50));
            }
        }
    }
}

/// Longest command line kept; a longer one is answered as an error once its end arrives.
const MAX_LINE: usize = 256;

fn client(mut stream: TcpStream, hands: &dyn Hands, stopped: &dyn Fn() -> bool) -> std::io::Result<()> {
    stream.set_nonblocking(false)?;
    stream.set_read_timeout(Some(Duration::from_millis(50)))?;
    stream.set_write_timeout(Some(Duration::from_secs(5)))?;
    let mut line: Vec<u8> = Vec::new();
    let mut too_long = false;
    let mut buf = [0u8; 512];
    while !stopped() {
        let n = match stream.read(&mut buf) {
            Ok(0) => return Ok(()),
            Ok(n) => n,
            Err(e)
                if matches!(
                    e.kind(),
                    ErrorKind::WouldBlock | ErrorKind::TimedOut | ErrorKind::Interrupted
                ) =>
            {
                continue
            }
            Err(e) => return Err(e),
        };
        for &b in &buf[..n] {
            if b != b'\n' {
                if line.len() < MAX_LINE {
                    line.push(b);
                } else {
                    too_long = true;
                }
                continue;
            }
            let text = String::from_utf8_lossy(&line).trim_end_matches('\r').to_string();
            let r = if too_long {
                format!("error: a command line is at most {MAX_LINE} bytes")
            } else {
                reply(&text, hands)
            };
            stream.write_all(format!("{r}\n").as_bytes())?;
            line.clear();
            too_long = false;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Mutex;

    struct One(Mutex<Mount>);
    impl Hands for One {
        fn mount(&self) -> Option<Mount> {
            Some(*self.0.lock().unwrap())
        }
        fn set_mount(&self, m: Mount) -> bool {
            *self.0.lock().unwrap() = m;
            true
        }
    }

    #[test]
    fn mount_sets_and_reads_back_and_bad_lines_are_named() {
        let h = One(Mutex::new(Mount::default()));
        assert_eq!(reply("mount?", &h), "mount 0,0,0");
        assert_eq!(reply("mount 90, 0,-90", &h), "ok");
        assert_eq!(reply("mount?", &h), "mount 90,0,-90");
        assert!(reply("mount 1,2", &h).contains("three finite numbers"));
        assert!(reply("mount 1,2,inf", &h).contains("three finite numbers"));
        assert!(reply("spin 100", &h).contains("unknown command `spin 100`"));
        assert_eq!(reply("mount?", &h), "mount 90,0,-90");
    }
}
