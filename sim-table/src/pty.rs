//! Pseudo-terminals the simulator serves on, standing in for the table's RS-232 port and the SPI bridge's
//! USB serial port.
//!
//! The simulator keeps the slave side open for its whole life: otherwise the pty would hang up when a
//! client closes it, and a later client could not open the same path again. The master is non-blocking so
//! the serving threads can notice shutdown and never stall on a client that does not read.

use crate::Error;
use nix::fcntl::{fcntl, FcntlArg, OFlag};
use nix::sys::termios::{cfmakeraw, tcgetattr, tcsetattr, SetArg};
use std::fs::File;
use std::os::fd::OwnedFd;
use std::path::{Path, PathBuf};

/// One pseudo-terminal: the master the simulator reads and writes, the slave path clients open.
#[derive(Debug)]
pub struct Pty {
    master: File,
    // Held open only so the pty survives client disconnects.
    _slave: OwnedFd,
    path: PathBuf,
}

impl Pty {
    /// Opens a pty in raw mode (no echo, no line editing, no CR/LF translation).
    pub fn open() -> Result<Self, Error> {
        let pty_err = |what: &str, e: nix::Error| Error::Pty(format!("{what}: {e}"));
        let r = nix::pty::openpty(None, None).map_err(|e| pty_err("openpty", e))?;
        let mut t = tcgetattr(&r.slave).map_err(|e| pty_err("tcgetattr", e))?;
        cfmakeraw(&mut t);
        tcsetattr(&r.slave, SetArg::TCSANOW, &t).map_err(|e| pty_err("tcsetattr", e))?;
        let path = nix::unistd::ttyname(&r.slave).map_err(|e| pty_err("ttyname", e))?;
        let flags = fcntl(&r.master, FcntlArg::F_GETFL).map_err(|e| pty_err("fcntl", e))?;
        let flags = OFlag::from_bits_truncate(flags) | OFlag::O_NONBLOCK;
        fcntl(&r.master, FcntlArg::F_SETFL(flags)).map_err(|e| pty_err("fcntl", e))?;
        Ok(Pty {
            master: File::from(r.master),
            _slave: r.slave,
            path,
        })
    }

    /// The slave device path clients open, e.g. `/dev/pts/7`.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Another handle on the master (same open file description, so also non-blocking).
    pub fn master(&self) -> Result<File, Error> {
        self.master
            .try_clone()
            .map_err(|e| Error::Io(self.path.display().to_string(), e))
    }
}
