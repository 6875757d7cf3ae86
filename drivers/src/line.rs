//! A link of text lines: what the Actidyn and Ideal Aerosmith drivers share.
//!
//! Both controllers speak ASCII: the host sends one command line, the controller answers with text ended by
//! a delimiter (LF for Actidyn, the `>` prompt for Ideal Aerosmith). [`LineLink`] sends lines and reads up
//! to a delimiter, within the reply timeout. Reading is cancel-safe: bytes read stay in its buffer, so a
//! reply cut in two by a dropped request (an E-stop) is completed by the next read, not misread; the
//! drivers count the replies they are owed to drop such a late one ([`crate::actidyn`], [`crate::aerosmith`]).
//!
//! Framing is split into [`check`] (is a whole reply in these bytes?) and the drivers' parsers of the text,
//! both on byte slices, so tests feed bytes cut anywhere.

use std::time::Duration;

use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt};

use crate::error::{io_error, Error, Result};

/// The longest reply taken: more bytes without a delimiter are a link out of step, not a reply.
pub const MAX_REPLY: usize = 4096;

/// Where the first whole reply in `buf` ends: `Some(n)` when `buf[..n]` is its text and `buf[n]` one of
/// `delims`; `None` when more bytes are needed. A reply longer than [`MAX_REPLY`] is an error.
pub fn check(buf: &[u8], delims: &[u8]) -> std::result::Result<Option<usize>, String> {
    match buf.iter().position(|b| delims.contains(b)) {
        Some(n) if n <= MAX_REPLY => Ok(Some(n)),
        None if buf.len() <= MAX_REPLY => Ok(None),
        _ => Err(format!(
            "more than {MAX_REPLY} bytes without a line end: the link is out of step"
        )),
    }
}

/// Appends to `buf` what `io` has ready now, without waiting: what a driver drops as stale before a request.
/// EOF is [`Error::Disconnected`].
pub(crate) fn take_ready<T: AsyncRead + Unpin>(io: &mut T, buf: &mut Vec<u8>) -> Result<()> {
    let mut more = [0u8; 256];
    loop {
        // Polled once with a no-op waker: this takes only what is already there.
        let mut rb = tokio::io::ReadBuf::new(&mut more);
        let mut cx = std::task::Context::from_waker(std::task::Waker::noop());
        match std::pin::Pin::new(&mut *io).poll_read(&mut cx, &mut rb) {
            std::task::Poll::Ready(Ok(())) if rb.filled().is_empty() => return Err(Error::Disconnected),
            std::task::Poll::Ready(Ok(())) => buf.extend_from_slice(rb.filled()),
            std::task::Poll::Ready(Err(e)) => return Err(io_error(e)),
            std::task::Poll::Pending => return Ok(()),
        }
    }
}

/// One line link; `protocol` names it in logs.
#[derive(Debug)]
pub struct LineLink<T> {
    io: T,
    buf: Vec<u8>,
    reply_timeout: Duration,
    protocol: &'static str,
}

impl<T: AsyncRead + AsyncWrite + Unpin + Send> LineLink<T> {
    pub fn new(io: T, reply_timeout: Duration, protocol: &'static str) -> Self {
        LineLink {
            io,
            buf: Vec::new(),
            reply_timeout,
            protocol,
        }
    }

    pub fn reply_timeout(&self) -> Duration {
        self.reply_timeout
    }

    /// Sends `line` and then `end`. The line must be one line of ASCII: a line end inside it would be two
    /// commands to the controller.
    pub async fn send(&mut self, line: &str, end: &[u8]) -> Result<()> {
        if !line.is_ascii() || line.contains(['\r', '\n']) {
            return Err(Error::InvalidArgument(format!(
                "{} command must be one line of ASCII: {line:?}",
                self.protocol
            )));
        }
        let mut out = Vec::with_capacity(line.len() + end.len());
        out.extend_from_slice(line.as_bytes());
        out.extend_from_slice(end);
        tracing::trace!(protocol = self.protocol, command = line, "sent");
        self.io.write_all(&out).await.map_err(io_error)?;
        self.io.flush().await.map_err(io_error)
    }

    /// Reads the next reply, up to one of `delims` (which is consumed), and returns its text trimmed of
    /// spaces and line ends. No whole reply within the reply timeout is [`Error::Timeout`]; `command` names
    /// the request in errors.
    pub async fn read_reply(&mut self, command: &str, delims: &[u8]) -> Result<String> {
        let timeout = self.reply_timeout;
        match tokio::time::timeout(timeout, self.read_until(command, delims)).await {
            Ok(r) => r,
            Err(_) => Err(Error::Timeout {
                command: command.to_string(),
                arrived: self.describe_partial(),
            }),
        }
    }

    async fn read_until(&mut self, command: &str, delims: &[u8]) -> Result<String> {
        loop {
            match check(&self.buf, delims) {
                Ok(Some(n)) => {
                    let text = String::from_utf8_lossy(&self.buf[..n]).trim().to_string();
                    self.buf.drain(..=n);
                    if !text.is_ascii() {
                        return Err(Error::NotAscii {
                            command: command.to_string(),
                            reply: text,
                        });
                    }
                    tracing::trace!(protocol = self.protocol, command, reply = %text, "reply");
                    return Ok(text);
                }
                Ok(None) => {}
                Err(what) => {
                    let seen = self.describe_partial();
                    self.buf.clear();
                    return Err(crate::acl::protocol(command, &seen, &what));
                }
            }
            let n = self.io.read_buf(&mut self.buf).await.map_err(io_error)?;
            if n == 0 {
                if self.buf.iter().all(u8::is_ascii_whitespace) {
                    return Err(Error::Disconnected);
                }
                let seen = self.describe_partial();
                self.buf.clear();
                return Err(crate::acl::protocol(
                    command,
                    &seen,
                    "the link closed in the middle of the reply",
                ));
            }
        }
    }

    /// Drops what is already readable: with no reply owed it cannot be the reply to a request not yet sent
    /// (noise on a serial line, or a controller's unsolicited text). Returns how many bytes went.
    pub fn discard_stale_input(&mut self) -> Result<usize> {
        take_ready(&mut self.io, &mut self.buf)?;
        let n = self.buf.len();
        if self.buf.iter().any(|b| !b.is_ascii_whitespace()) {
            tracing::warn!(protocol = self.protocol, bytes = n, arrived = %self.describe_partial(), "discarded stale input");
        }
        self.buf.clear();
        Ok(n)
    }

    /// What of a reply is in the buffer, for an error message.
    fn describe_partial(&self) -> String {
        const SHOWN: usize = 48;
        let b = &self.buf;
        if b.is_empty() {
            return "nothing arrived".into();
        }
        let shown: String = b[..b.len().min(SHOWN)]
            .iter()
            .map(|&c| std::ascii::escape_default(c).to_string())
            .collect();
        let more = if b.len() > SHOWN { "…" } else { "" };
        format!("{} byte(s) arrived: `{shown}{more}`", b.len())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn check_finds_the_first_delimiter_and_refuses_an_endless_line() {
        assert_eq!(check(b"", b"\n"), Ok(None));
        assert_eq!(check(b" 1, 2", b"\n"), Ok(None));
        assert_eq!(check(b" 1, 2\n 3\n", b"\n"), Ok(Some(5)));
        assert_eq!(check(b"12.5\r\n>", b">"), Ok(Some(6)));
        assert_eq!(check(b"x\ry\n", b"\r\n"), Ok(Some(1)));
        assert!(check(&[b'a'; MAX_REPLY + 1], b"\n").is_err());
        assert_eq!(check(&[b'a'; MAX_REPLY], b"\n"), Ok(None));
    }

    #[tokio::test]
    async fn a_reply_cut_anywhere_reads_the_same_and_eof_is_named() {
        let text = b" 3, 1.5, -2, 0\n".to_vec();
        for cut in 0..text.len() {
            let (c, mut s) = tokio::io::duplex(256);
            let mut link = LineLink::new(c, Duration::from_secs(1), "test");
            let (a, b) = text.split_at(cut);
            let (a, b) = (a.to_vec(), b.to_vec());
            let w = tokio::spawn(async move {
                s.write_all(&a).await.unwrap();
                tokio::task::yield_now().await;
                s.write_all(&b).await.unwrap();
                s
            });
            assert_eq!(link.read_reply("Q", b"\n").await.unwrap(), "3, 1.5, -2, 0");
            drop(w.await.unwrap());
            assert!(matches!(link.read_reply("Q", b"\n").await, Err(Error::Disconnected)));
        }
        // Closed in the middle of a reply: what arrived is in the message.
        let (c, mut s) = tokio::io::duplex(256);
        let mut link = LineLink::new(c, Duration::from_secs(1), "test");
        s.write_all(b" 3, 1.5").await.unwrap();
        drop(s);
        let e = link.read_reply("PRV &,?", b"\n").await.unwrap_err().to_string();
        assert!(
            e.contains("closed in the middle") && e.contains("1.5") && e.contains("PRV &,?"),
            "{e}"
        );
    }

    #[tokio::test(start_paused = true)]
    async fn no_delimiter_in_time_is_a_timeout_saying_what_came() {
        let (c, mut s) = tokio::io::duplex(256);
        let mut link = LineLink::new(c, Duration::from_millis(200), "test");
        s.write_all(b"12.5").await.unwrap();
        let e = link.read_reply("PPO", b">").await.unwrap_err();
        assert!(matches!(e, Error::Timeout { .. }), "{e:?}");
        assert!(e.to_string().contains("4 byte(s) arrived: `12.5`"), "{e}");
        // The bytes stay: the rest completes the reply.
        s.write_all(b"\r\n>").await.unwrap();
        assert_eq!(link.read_reply("PPO", b">").await.unwrap(), "12.5");
    }

    #[tokio::test]
    async fn commands_must_be_one_line() {
        let (c, _s) = tokio::io::duplex(256);
        let mut link = LineLink::new(c, Duration::from_secs(1), "test");
        assert!(matches!(
            link.send("MOD 1,POS\nMOD 2,POS", b"\n").await,
            Err(Error::InvalidArgument(_))
        ));
        assert!(matches!(link.send("VEL°", b"\r").await, Err(Error::InvalidArgument(_))));
    }
}
