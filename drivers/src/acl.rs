//! Client for the ACUTROL Command Language (ACL) subset the rate table speaks.
//!
//! ACL is line based: every request line gets exactly one reply line, `OK`, the queried value(s)
//! (chained queries' values joined by `;`), or `ERR <code>,"<text>"`. Replies end with CRLF; a bare LF
//! is accepted too. The client runs one request at a time, so a reply always belongs to the last
//! request sent.
//!
//! Stale input: a reply that arrives after its request timed out, or noise left on a serial line,
//! would be taken as the answer to the next request. Before every request the client therefore
//! discards whatever input has already arrived. That cannot catch a late reply that is still in
//! flight; on serial ports [`crate::open_table`] additionally flushes the OS input buffer
//! (`clear(ClearBuffer::Input)`) when it opens the port, which a generic `AsyncRead` cannot do.

use std::time::Duration;

use tokio::io::{AsyncBufReadExt, AsyncRead, AsyncWrite, AsyncWriteExt, BufReader};

use crate::error::{io_error, Error, Result};

/// ACL error codes, as the table reports them.
pub mod codes {
    pub const UNKNOWN_COMMAND: u16 = 100;
    pub const SYNTAX: u16 = 101;
    pub const BAD_AXIS: u16 = 102;
    pub const OUT_OF_RANGE: u16 = 103;
    pub const BEYOND_ABSOLUTE_LIMIT: u16 = 104;
    pub const NOT_READY: u16 = 201;
    pub const FAULT_LATCHED: u16 = 202;
    pub const WATCHDOG_EXPIRED: u16 = 301;
}

/// How often a request is sent when a byte was corrupted on the line (a reply that is not ASCII, or the
/// table's syntax error for a request line that reached it not ASCII), in all.
pub const CORRUPTION_ATTEMPTS: u32 = 3;

/// True for the errors of a byte corrupted on the line: ACL is ASCII, so a byte with bit 7 set (what a
/// parity or framing error delivers) cannot be part of a good reply, and the table refuses a request that
/// arrives with one without running any of it.
fn corrupted(e: &Error) -> bool {
    match e {
        Error::NotAscii { .. } => true,
        Error::Acl { code, text, .. } => *code == codes::SYNTAX && text.contains("not ASCII"),
        _ => false,
    }
}

/// Longest reply line accepted; a peer that never sends a newline must not grow memory forever.
const MAX_REPLY_LEN: usize = 64 * 1024;

/// One ACL connection.
#[derive(Debug)]
pub struct AclClient<T> {
    io: BufReader<T>,
    reply_timeout: Duration,
    line: Vec<u8>,
}

impl<T: AsyncRead + AsyncWrite + Unpin + Send> AclClient<T> {
    pub fn new(io: T, reply_timeout: Duration) -> Self {
        AclClient {
            io: BufReader::new(io),
            reply_timeout,
            line: Vec::new(),
        }
    }

    pub fn reply_timeout(&self) -> Duration {
        self.reply_timeout
    }

    pub fn into_inner(self) -> T {
        self.io.into_inner()
    }

    /// Sends `line` (without its newline) and returns the reply line without CR/LF.
    ///
    /// `ERR` replies become [`Error::Acl`]; no reply within the timeout is [`Error::Timeout`], EOF is
    /// [`Error::Disconnected`].
    ///
    /// A request whose reply or request line was corrupted on the way (see [`corrupted`]) is sent again,
    /// [`CORRUPTION_ATTEMPTS`] times in all; the requests of [`crate::table::AclTable`] are idempotent
    /// (settings, demands, reads), except `:Query:Error?`, where a repeat can cost one queued error.
    pub async fn request(&mut self, line: &str) -> Result<String> {
        let mut attempt = 1;
        loop {
            match self.request_once(line).await {
                Err(e) if attempt < CORRUPTION_ATTEMPTS && corrupted(&e) => {
                    tracing::warn!(command = line, attempt, error = %e, "ACL line corrupted: sending again");
                    attempt += 1;
                }
                r => return r,
            }
        }
    }

    async fn request_once(&mut self, line: &str) -> Result<String> {
        if !line.is_ascii() || line.contains(['\r', '\n']) {
            return Err(Error::InvalidArgument(format!(
                "ACL request must be one line of ASCII: {line:?}"
            )));
        }
        self.discard_stale_input().await?;
        let reply_timeout = self.reply_timeout;
        let exchange = async {
            let mut out = Vec::with_capacity(line.len() + 1);
            out.extend_from_slice(line.as_bytes());
            out.push(b'\n');
            self.io.write_all(&out).await.map_err(io_error)?;
            self.io.flush().await.map_err(io_error)?;
            self.read_line(line).await
        };
        let reply = match tokio::time::timeout(reply_timeout, exchange).await {
            Ok(reply) => reply?,
            Err(_) => {
                tracing::warn!(command = line, timeout = ?reply_timeout, "ACL reply timeout");
                return Err(Error::Timeout {
                    command: line.to_string(),
                });
            }
        };
        tracing::trace!(command = line, reply = %reply, "ACL");
        if !reply.is_ascii() {
            return Err(Error::NotAscii {
                command: line.to_string(),
                reply: reply.to_string(),
            });
        }
        if let Some(err) = parse_err(line, &reply)? {
            tracing::debug!(error = %err, "ACL error reply");
            return Err(err);
        }
        Ok(reply)
    }

    /// Reads up to LF, keeping partial input in `self.line` so a timeout does not lose bytes.
    async fn read_line(&mut self, command: &str) -> Result<String> {
        loop {
            let buf = self.io.fill_buf().await.map_err(io_error)?;
            if buf.is_empty() {
                return Err(Error::Disconnected);
            }
            let (used, done) = match buf.iter().position(|&b| b == b'\n') {
                Some(i) => (i + 1, true),
                None => (buf.len(), false),
            };
            self.line.extend_from_slice(&buf[..used]);
            self.io.consume(used);
            if done {
                let raw = std::mem::take(&mut self.line);
                let text = String::from_utf8_lossy(&raw);
                return Ok(text.trim_end_matches(['\r', '\n']).to_string());
            }
            if self.line.len() > MAX_REPLY_LEN {
                let start = String::from_utf8_lossy(&self.line[..80]).into_owned();
                self.line.clear();
                return Err(Error::Protocol {
                    command: command.to_string(),
                    reply: start,
                    what: format!("reply longer than {MAX_REPLY_LEN} bytes without a newline"),
                });
            }
        }
    }

    /// Drops input that is already readable: it cannot be the reply to a request not yet sent.
    async fn discard_stale_input(&mut self) -> Result<()> {
        let mut dropped = std::mem::take(&mut self.line).len();
        loop {
            // A zero timeout still polls the read once, so this takes only what is already there.
            match tokio::time::timeout(Duration::ZERO, self.io.fill_buf()).await {
                Ok(Ok([])) => return Err(Error::Disconnected),
                Ok(Ok(buf)) => {
                    let n = buf.len();
                    self.io.consume(n);
                    dropped += n;
                }
                Ok(Err(e)) => return Err(io_error(e)),
                Err(_) => break,
            }
        }
        if dropped > 0 {
            tracing::warn!(bytes = dropped, "discarded stale ACL input");
        }
        Ok(())
    }
}

/// Recognises `ERR <code>,"<text>"`; `Ok(None)` for any other reply. Public as the pure entry point the fuzz
/// targets drive.
pub fn parse_err(command: &str, reply: &str) -> Result<Option<Error>> {
    let Some(rest) = reply
        .get(..4)
        .filter(|p| p.eq_ignore_ascii_case("ERR "))
        .map(|_| &reply[4..])
    else {
        if reply.eq_ignore_ascii_case("ERR") {
            return Err(protocol(command, reply, "ERR without a code"));
        }
        return Ok(None);
    };
    let (code, text) =
        parse_code_text(rest).ok_or_else(|| protocol(command, reply, "expected ERR <code>,\"<text>\""))?;
    Ok(Some(Error::Acl {
        code,
        text,
        command: command.to_string(),
    }))
}

/// Parses `<code>,"<text>"` (the quotes are optional, to be lenient with the server).
pub fn parse_code_text(s: &str) -> Option<(u16, String)> {
    let (code, text) = s.split_once(',').unwrap_or((s, ""));
    let code = code.trim().parse().ok()?;
    let text = text.trim();
    let text = text.strip_prefix('"').and_then(|t| t.strip_suffix('"')).unwrap_or(text);
    Some((code, text.to_string()))
}

pub(crate) fn protocol(command: &str, reply: &str, what: &str) -> Error {
    Error::Protocol {
        command: command.to_string(),
        reply: reply.to_string(),
        what: what.to_string(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tokio::io::{AsyncReadExt, DuplexStream};

    /// Fake server: for each step, reads one request line, checks it byte for byte, sends the reply.
    fn serve(mut server: DuplexStream, script: Vec<(&'static str, &'static str)>) -> tokio::task::JoinHandle<()> {
        tokio::spawn(async move {
            for (want, reply) in script {
                let mut got = Vec::new();
                let mut b = [0u8];
                while !got.ends_with(b"\n") {
                    assert_eq!(server.read(&mut b).await.unwrap(), 1, "client hung up");
                    got.push(b[0]);
                }
                assert_eq!(String::from_utf8(got).unwrap(), want);
                server.write_all(reply.as_bytes()).await.unwrap();
            }
        })
    }

    #[tokio::test]
    async fn sends_line_and_reads_crlf_and_lf_replies() {
        let (c, s) = tokio::io::duplex(1024);
        let server = serve(
            s,
            vec![
                ("*IDN?\n", "ACUTROL,3-axis,SIM,1.0\r\n"),
                (":D:P 1,10\n", "OK\n"),
                (":R:P? 1;:R:P? 2\n", "1.5;-2.25\r\n"),
            ],
        );
        let mut acl = AclClient::new(c, Duration::from_secs(1));
        assert_eq!(acl.request("*IDN?").await.unwrap(), "ACUTROL,3-axis,SIM,1.0");
        assert_eq!(acl.request(":D:P 1,10").await.unwrap(), "OK");
        assert_eq!(acl.request(":R:P? 1;:R:P? 2").await.unwrap(), "1.5;-2.25");
        server.await.unwrap();
    }

    #[tokio::test]
    async fn corrupted_lines_are_sent_again_then_fail_clearly() {
        let (c, s) = tokio::io::duplex(1024);
        let bad_reply = "1\u{00b2}.5\r\n";
        let bad_request = "ERR 101,\"line not ASCII (a corrupted byte?)\"\r\n";
        let server = serve(
            s,
            vec![
                (":R:P? 1\n", bad_reply),
                (":R:P? 1\n", "1.5\r\n"),
                (":D:P 1,10\n", bad_request),
                (":D:P 1,10\n", "OK\r\n"),
                (":M? 1\n", bad_reply),
                (":M? 1\n", bad_request),
                (":M? 1\n", bad_reply),
                // A genuine syntax error is not repeated.
                (":X\n", "ERR 101,\"syntax\"\r\n"),
            ],
        );
        let mut acl = AclClient::new(c, Duration::from_secs(1));
        assert_eq!(acl.request(":R:P? 1").await.unwrap(), "1.5");
        assert_eq!(acl.request(":D:P 1,10").await.unwrap(), "OK");
        let e = acl.request(":M? 1").await.unwrap_err();
        assert!(
            matches!(&e, Error::NotAscii { command, .. } if command == ":M? 1")
                && e.to_string().contains("reply not ASCII (corrupted on the line?)"),
            "{e:?}"
        );
        let e = acl.request(":X").await.unwrap_err();
        assert!(matches!(e, Error::Acl { code: 101, .. }), "{e:?}");
        server.await.unwrap();
    }

    #[tokio::test]
    async fn err_reply_maps_to_acl_error() {
        let (c, s) = tokio::io::duplex(1024);
        let server = serve(s, vec![(":Mode 4,Rate\n", "ERR 102,\"Bad axis\"\r\n")]);
        let mut acl = AclClient::new(c, Duration::from_secs(1));
        match acl.request(":Mode 4,Rate").await {
            Err(Error::Acl { code, text, command }) => {
                assert_eq!(code, codes::BAD_AXIS);
                assert_eq!(text, "Bad axis");
                assert_eq!(command, ":Mode 4,Rate");
            }
            other => panic!("expected Acl error, got {other:?}"),
        }
        server.await.unwrap();
    }

    #[tokio::test]
    async fn malformed_err_is_protocol_error() {
        let (c, s) = tokio::io::duplex(1024);
        let server = serve(s, vec![("X\n", "ERR oops\r\n")]);
        let mut acl = AclClient::new(c, Duration::from_secs(1));
        let e = acl.request("X").await.unwrap_err();
        assert!(matches!(e, Error::Protocol { .. }), "{e:?}");
        assert!(e.to_string().contains("ERR oops"), "{e}");
        server.await.unwrap();
    }

    #[tokio::test(start_paused = true)]
    async fn timeout_then_stale_reply_is_discarded() {
        let (c, mut s) = tokio::io::duplex(1024);
        let mut acl = AclClient::new(c, Duration::from_millis(200));
        let e = acl.request(":Read:Rate? 1").await.unwrap_err();
        assert!(
            matches!(&e, Error::Timeout { command } if command == ":Read:Rate? 1"),
            "{e:?}"
        );
        // The late reply arrives; the next request must not take it as its answer.
        let mut got = vec![0u8; 14];
        s.read_exact(&mut got).await.unwrap();
        assert_eq!(&got, b":Read:Rate? 1\n");
        s.write_all(b"12.5\r\n").await.unwrap();
        tokio::task::yield_now().await;
        let server = serve(s, vec![("*STB?\n", "0\r\n")]);
        assert_eq!(acl.request("*STB?").await.unwrap(), "0");
        server.await.unwrap();
    }

    #[tokio::test]
    async fn eof_is_disconnected() {
        let (c, s) = tokio::io::duplex(1024);
        let server = serve(s, vec![]);
        server.await.unwrap();
        let mut acl = AclClient::new(c, Duration::from_secs(1));
        assert!(matches!(acl.request("*IDN?").await, Err(Error::Disconnected)));
    }

    #[tokio::test]
    async fn rejects_multi_line_request() {
        let (c, _s) = tokio::io::duplex(1024);
        let mut acl = AclClient::new(c, Duration::from_secs(1));
        assert!(matches!(
            acl.request("*IDN?\n:Interlock:Open ALL").await,
            Err(Error::InvalidArgument(_))
        ));
    }
}
