//! Client for the ACUTROL3000 Command Language (ACL), over TCP or serial.
//!
//! A message is one line of ASCII ending in LF; the controller answers every message, query or not, with one
//! reply frame ([`frame`]: error code, length, text). A query's values come back `;`-separated; a non-zero
//! error code is [`Error::Acl`].
//!
//! **Which reply is whose.** The controller answers messages in order, one reply each, so the client counts
//! the replies it is owed: one more as a message goes out, one less as a reply frame is read. A request
//! whose reply did not come in time (a timeout), or whose future was dropped (an E-stop cancels what is in
//! flight), leaves its reply owed; the next request first reads and drops every owed reply, then takes the
//! one after as its own. A late reply is therefore never taken for the next request's answer, whenever it
//! arrives. Bytes already read stay in the client's buffer across a cancellation, so a frame cut in two by
//! one is completed, not misread. Only with nothing owed are bytes already waiting thrown away before a
//! request: noise on a serial line, or a terminator sent after its frame.
//!
//! **A terminator after the counted text.** Whether the length counts a trailing CR/LF or NUL is not
//! settled by any source. After the first reply whose counted text ends without one, the client waits a
//! moment ([`TRAILER_GRACE`]) to learn which terminator this controller sends uncounted (none, CR, LF,
//! CR LF or NUL), and from then on skips exactly that between a frame and the next.

pub mod frame;

use std::time::Duration;

use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt};

use crate::error::{io_error, Error, Result};

/// The ACUTROL3000's TCP port (TM-9384C).
pub const DEFAULT_TCP_PORT: u16 = 9878;

/// ACL error codes, as the simulator sends them. TM-8004 leaves its error list "TBD" (§6.1); these are
/// ratectl's own, and a real controller's other codes come through as they are.
pub mod codes {
    pub const UNKNOWN_COMMAND: u32 = 100;
    pub const SYNTAX: u32 = 101;
    pub const BAD_AXIS: u32 = 102;
    pub const OUT_OF_RANGE: u32 = 103;
    pub const BEYOND_ABSOLUTE_LIMIT: u32 = 104;
    pub const NOT_READY: u32 = 201;
    pub const FAULT_LATCHED: u32 = 202;
    pub const WATCHDOG_EXPIRED: u32 = 301;
}

/// How often a request is sent when a byte was corrupted on the line (a reply that is not ASCII, or the
/// table's syntax error for a request line that reached it not ASCII), in all.
pub const CORRUPTION_ATTEMPTS: u32 = 3;

/// How long the client waits, once per connection, for a terminator sent after a frame's counted text.
pub const TRAILER_GRACE: Duration = Duration::from_millis(20);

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

/// What this controller sends after a frame whose counted text has no terminator.
#[derive(Debug, Clone, PartialEq, Eq)]
enum Trailer {
    /// Not seen yet.
    Unknown,
    /// These bytes (possibly none).
    Known(Vec<u8>),
}

/// One ACL connection.
#[derive(Debug)]
pub struct AclClient<T> {
    io: T,
    /// Bytes read and not yet taken.
    buf: Vec<u8>,
    reply_timeout: Duration,
    /// Replies the controller still owes (see the module's documentation).
    owed: u32,
    trailer: Trailer,
    /// What of the last frame's trailer may still come.
    pending: Pending,
}

/// The trailer still to come after the last frame.
#[derive(Debug, Clone, PartialEq, Eq)]
enum Pending {
    None,
    /// These bytes of the known trailer.
    Known(Vec<u8>),
    /// Whatever CR and LF come first (the trailer is not known yet).
    Unknown,
}

/// One reply: its error code and its text, without the terminator.
struct Reply {
    code: u32,
    text: String,
    /// Whether every byte of the counted text was ASCII.
    ascii: bool,
}

impl<T: AsyncRead + AsyncWrite + Unpin + Send> AclClient<T> {
    pub fn new(io: T, reply_timeout: Duration) -> Self {
        AclClient {
            io,
            buf: Vec::new(),
            reply_timeout,
            owed: 0,
            trailer: Trailer::Unknown,
            pending: Pending::None,
        }
    }

    pub fn reply_timeout(&self) -> Duration {
        self.reply_timeout
    }

    pub fn into_inner(self) -> T {
        self.io
    }

    /// Sends `line` (without its newline) and returns the reply's text, without its terminator: empty, or
    /// `OK`, for a success without data.
    ///
    /// A non-zero error code is [`Error::Acl`]; no reply within the timeout is [`Error::Timeout`], EOF is
    /// [`Error::Disconnected`], a frame that cannot be one is [`Error::Protocol`].
    ///
    /// A request whose reply or request line was corrupted on the way (see [`corrupted`]) is sent again,
    /// [`CORRUPTION_ATTEMPTS`] times in all; the requests of [`crate::table::AclTable`] are idempotent
    /// (settings, demands, reads).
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
        if self.owed == 0 {
            self.discard_stale_input()?;
        }
        let reply_timeout = self.reply_timeout;
        let exchange = async {
            let mut out = Vec::with_capacity(line.len() + 1);
            out.extend_from_slice(line.as_bytes());
            out.push(b'\n');
            // Owed from the first byte sent: a message cut short by a cancellation may still be answered.
            self.owed += 1;
            self.io.write_all(&out).await.map_err(io_error)?;
            self.io.flush().await.map_err(io_error)?;
            loop {
                let reply = self.read_frame(line).await?;
                self.owed -= 1;
                if self.owed == 0 {
                    return Ok::<_, Error>(reply);
                }
                tracing::warn!(
                    command = line,
                    code = reply.code,
                    reply = %reply.text,
                    "dropped a late ACL reply to an earlier request"
                );
            }
        };
        let reply = match tokio::time::timeout(reply_timeout, exchange).await {
            Ok(reply) => reply?,
            Err(_) => {
                tracing::warn!(command = line, timeout = ?reply_timeout, owed = self.owed, "ACL reply timeout");
                return Err(Error::Timeout {
                    command: line.to_string(),
                    arrived: self.describe_partial(),
                });
            }
        };
        tracing::trace!(command = line, code = reply.code, reply = %reply.text, "ACL");
        if !reply.ascii {
            return Err(Error::NotAscii {
                command: line.to_string(),
                reply: reply.text,
            });
        }
        if reply.code != 0 {
            let e = Error::Acl {
                code: reply.code,
                text: reply.text,
                command: line.to_string(),
            };
            tracing::debug!(error = %e, "ACL error reply");
            return Err(e);
        }
        Ok(reply.text)
    }

    /// Reads more bytes into the buffer; EOF is [`Error::Disconnected`], or, in the middle of a frame, an
    /// error naming `command` and what had come. Cancel-safe: what was read stays.
    async fn fill(&mut self, command: &str) -> Result<()> {
        let n = self.io.read_buf(&mut self.buf).await.map_err(io_error)?;
        if n == 0 {
            if self.buf.is_empty() {
                return Err(Error::Disconnected);
            }
            let arrived = self.describe_partial();
            self.buf.clear();
            return Err(protocol(
                command,
                &arrived,
                "the link closed in the middle of the reply",
            ));
        }
        Ok(())
    }

    /// What of a reply is in the buffer, for an error message.
    fn describe_partial(&self) -> String {
        const SHOWN: usize = 48;
        let b = &self.buf;
        if b.is_empty() {
            return "nothing arrived".into();
        }
        let of = frame::announced_len(b).map(|n| format!(" of {n}")).unwrap_or_default();
        let shown: String = b[..b.len().min(SHOWN)]
            .iter()
            .map(|&c| std::ascii::escape_default(c).to_string())
            .collect();
        let more = if b.len() > SHOWN { "…" } else { "" };
        format!("{} byte(s){of} arrived: `{shown}{more}`", b.len())
    }

    /// Reads one whole frame, and what this controller sends after it.
    async fn read_frame(&mut self, command: &str) -> Result<Reply> {
        while self.pending != Pending::None {
            if self.buf.is_empty() {
                self.fill(command).await?;
            }
            self.eat_trailer();
        }
        let total = loop {
            match frame::check(&self.buf) {
                Ok(Some(n)) => break n,
                Ok(None) => self.fill(command).await?,
                Err(e) => {
                    let seen = self.describe_partial();
                    // Out of step: nothing in the buffer can be trusted any more.
                    self.buf.clear();
                    return Err(protocol(command, &seen, &e.to_string()));
                }
            }
        };
        let f = frame::parse(&self.buf[..total]);
        let reply = Reply {
            code: f.code,
            text: String::from_utf8_lossy(f.text()).trim().to_string(),
            ascii: f.raw.is_ascii(),
        };
        self.pending = match (&self.trailer, f.terminated()) {
            (_, true) => Pending::None,
            (Trailer::Known(t), false) if t.is_empty() => Pending::None,
            (Trailer::Known(t), false) => Pending::Known(t.clone()),
            (Trailer::Unknown, false) => Pending::Unknown,
        };
        self.buf.drain(..total);
        if self.pending == Pending::Unknown && self.owed == 1 {
            self.learn_trailer(command).await?;
        }
        Ok(reply)
    }

    /// Waits [`TRAILER_GRACE`] for what follows a frame without a counted terminator, when nothing else can
    /// follow it (no reply is owed after this one), and keeps up to two terminator bytes as this
    /// controller's trailer.
    async fn learn_trailer(&mut self, command: &str) -> Result<()> {
        let grace = tokio::time::sleep(TRAILER_GRACE);
        tokio::pin!(grace);
        while self.buf.len() < 2 {
            tokio::select! {
                r = self.fill(command) => r?,
                _ = &mut grace => break,
            }
        }
        let n = self
            .buf
            .iter()
            .take(2)
            .take_while(|&&b| frame::is_terminator(b))
            .count();
        let t: Vec<u8> = self.buf.drain(..n).collect();
        tracing::debug!(trailer = ?t, "ACL: the controller's terminator after uncounted text");
        self.trailer = Trailer::Known(t);
        self.pending = Pending::None;
        Ok(())
    }

    /// Takes what of the pending trailer is at the front of the buffer. A known trailer is taken byte by
    /// byte as it comes; a byte that is not the next of it ends it (this reply had none). An unknown one
    /// (the first unterminated frame was an owed one, so the client could not wait for it) is taken as any
    /// CR and LF: a header's first byte is a NUL for every error code below 256.
    fn eat_trailer(&mut self) {
        if self.buf.is_empty() {
            return;
        }
        match &mut self.pending {
            Pending::None => {}
            Pending::Known(rest) => {
                let n = self.buf.iter().zip(rest.iter()).take_while(|(a, b)| a == b).count();
                self.buf.drain(..n);
                rest.drain(..n);
                if rest.is_empty() || !self.buf.is_empty() {
                    self.pending = Pending::None;
                }
            }
            Pending::Unknown => {
                let n = self
                    .buf
                    .iter()
                    .take(2)
                    .take_while(|&&b| b == b'\r' || b == b'\n')
                    .count();
                self.buf.drain(..n);
                self.pending = Pending::None;
            }
        }
    }

    /// Drops input that is already readable, but for the last frame's trailer: with no reply owed it cannot
    /// be the reply to a request not yet sent.
    fn discard_stale_input(&mut self) -> Result<()> {
        crate::line::take_ready(&mut self.io, &mut self.buf)?;
        self.eat_trailer();
        if !self.buf.is_empty() {
            tracing::warn!(bytes = self.buf.len(), "discarded stale ACL input");
            self.buf.clear();
            self.pending = Pending::None;
        }
        Ok(())
    }
}

/// Parses `<code>,"<text>"` (the quotes are optional, to be lenient with the server).
pub fn parse_code_text(s: &str) -> Option<(u32, String)> {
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
    use super::frame::encode;
    use super::*;
    use tokio::io::{AsyncBufReadExt, BufReader, DuplexStream};

    /// One request line the fake controller expects, and the bytes it answers, written in pieces cut at
    /// `cuts` (offsets into the reply), with a pause between them.
    struct Step {
        want: &'static str,
        reply: Vec<u8>,
        cuts: Vec<usize>,
    }

    fn step(want: &'static str, reply: Vec<u8>) -> Step {
        Step {
            want,
            reply,
            cuts: vec![],
        }
    }

    fn serve(server: DuplexStream, script: Vec<Step>) -> tokio::task::JoinHandle<()> {
        tokio::spawn(async move {
            let mut server = BufReader::new(server);
            for s in script {
                let mut got = String::new();
                assert!(server.read_line(&mut got).await.unwrap() > 0, "client hung up");
                assert_eq!(got, format!("{}\n", s.want));
                let mut from = 0;
                for &c in s.cuts.iter().chain([&s.reply.len()]) {
                    server.get_mut().write_all(&s.reply[from..c]).await.unwrap();
                    from = c;
                    tokio::time::sleep(Duration::from_millis(1)).await;
                }
            }
        })
    }

    fn client(c: DuplexStream) -> AclClient<DuplexStream> {
        AclClient::new(c, Duration::from_secs(1))
    }

    #[tokio::test]
    async fn queries_commands_and_chains_read_their_frames() {
        let (c, s) = tokio::io::duplex(1024);
        let idn = "Acutronic USA, ACT3000, 1234567890, 01.02.12 (Build 1962)";
        let server = serve(
            s,
            vec![
                step("*IDN?", encode(0, format!("{idn}\r\n").as_bytes())),
                step(":D:P 1,10", encode(0, b"\r\n")),
                step(":R:P? 1;P? 2", encode(0, b" 1.5; -2.25\r\n")),
            ],
        );
        let mut acl = client(c);
        assert_eq!(acl.request("*IDN?").await.unwrap(), idn);
        assert_eq!(acl.request(":D:P 1,10").await.unwrap(), "");
        assert_eq!(acl.request(":R:P? 1;P? 2").await.unwrap(), "1.5; -2.25");
        server.await.unwrap();
    }

    /// Every variant the sources leave open, each reply cut at every offset: the same texts come out.
    #[tokio::test(start_paused = true)]
    async fn every_terminator_variant_split_anywhere_reads_the_same() {
        // (the text of a success without data, the terminator after a value, counted or not)
        let variants: &[(&[u8], &[u8], bool)] = &[
            (b"\r\n", b"\r\n", true),
            (b"OK\r\n", b"\r\n", true),
            (b"", b"", true),
            (b"OK", b"\r\n", false),
            (b"", b"\n", false),
            (b"OK", b"\r", false),
            (b"OK", b"\0", false),
            (b"\0", b"\0", true),
            (b"OK", b"", false),
        ];
        for &(ok, end, counted) in variants {
            let frame = |code: u32, text: &[u8]| {
                let mut f = if counted {
                    encode(code, &[text, end].concat())
                } else {
                    encode(code, text)
                };
                if !counted {
                    f.extend_from_slice(end);
                }
                f
            };
            let ok_frame = {
                let mut f = encode(0, ok);
                if !counted && !ok.last().is_some_and(|&b| frame::is_terminator(b)) {
                    f.extend_from_slice(end);
                }
                f
            };
            let value = frame(0, b"12.5");
            let error = frame(103, b"Value out of range");
            let longest = value.len().max(ok_frame.len()).max(error.len());
            for cut in 0..longest {
                let at = |f: &Vec<u8>| if cut < f.len() { vec![cut] } else { vec![] };
                let script = vec![
                    Step {
                        want: ":R:R? 1",
                        reply: value.clone(),
                        cuts: at(&value),
                    },
                    Step {
                        want: ":M:R 1",
                        reply: ok_frame.clone(),
                        cuts: at(&ok_frame),
                    },
                    Step {
                        want: ":D:R 1,1e9",
                        reply: error.clone(),
                        cuts: at(&error),
                    },
                    Step {
                        want: ":R:R? 1",
                        reply: value.clone(),
                        cuts: at(&value),
                    },
                ];
                let (c, s) = tokio::io::duplex(1024);
                let server = serve(s, script);
                let mut acl = client(c);
                let what = format!("success {ok:?}, end {end:?} counted {counted}, cut at {cut}");
                assert_eq!(acl.request(":R:R? 1").await.unwrap(), "12.5", "{what}");
                let r = acl.request(":M:R 1").await.unwrap();
                assert!(r.is_empty() || r == "OK", "{what}: {r:?}");
                match acl.request(":D:R 1,1e9").await {
                    Err(Error::Acl {
                        code: 103,
                        text,
                        command,
                    }) => {
                        assert_eq!(
                            (text.as_str(), command.as_str()),
                            ("Value out of range", ":D:R 1,1e9"),
                            "{what}"
                        )
                    }
                    other => panic!("{what}: {other:?}"),
                }
                assert_eq!(acl.request(":R:R? 1").await.unwrap(), "12.5", "{what}");
                server.await.unwrap();
            }
        }
    }

    #[tokio::test(start_paused = true)]
    async fn a_late_reply_after_a_timeout_is_not_the_next_ones() {
        let (c, s) = tokio::io::duplex(1024);
        let mut acl = AclClient::new(c, Duration::from_millis(200));
        let mut s = BufReader::new(s);
        let e = acl.request(":Read:Rate? 1").await.unwrap_err();
        assert!(
            matches!(&e, Error::Timeout { command, arrived } if command == ":Read:Rate? 1" && arrived == "nothing arrived"),
            "{e:?}"
        );
        // The next request goes out before the late reply comes: both replies follow, in order.
        let mut got = String::new();
        s.read_line(&mut got).await.unwrap();
        let next = tokio::spawn(async move { (acl.request(":Read:Position? 1").await, acl) });
        tokio::time::sleep(Duration::from_millis(50)).await;
        let mut got2 = String::new();
        s.read_line(&mut got2).await.unwrap();
        assert_eq!(
            (got.as_str(), got2.as_str()),
            (":Read:Rate? 1\n", ":Read:Position? 1\n")
        );
        s.get_mut().write_all(&encode(0, b"12.5\r\n")).await.unwrap();
        s.get_mut().write_all(&encode(0, b"90\r\n")).await.unwrap();
        let (r, _acl) = next.await.unwrap();
        assert_eq!(r.unwrap(), "90");
    }

    /// An E-stop drops the request future in flight, mid-reply: the rest of that reply, when it comes, is
    /// dropped, and the next request reads its own.
    #[tokio::test(start_paused = true)]
    async fn a_reply_cut_by_a_cancelled_request_is_not_the_next_ones() {
        let (c, s) = tokio::io::duplex(1024);
        let mut acl = client(c);
        let mut s = BufReader::new(s);
        let late = encode(0, b"12.5\r\n");
        {
            let req = acl.request(":Read:Rate? 1");
            tokio::pin!(req);
            let mut got = String::new();
            tokio::select! {
                _ = &mut req => panic!("answered without a reply"),
                _ = s.read_line(&mut got) => {}
            }
            s.get_mut().write_all(&late[..5]).await.unwrap();
            tokio::select! {
                _ = &mut req => panic!("answered with half a reply"),
                _ = tokio::time::sleep(Duration::from_millis(10)) => {}
            }
        }
        s.get_mut().write_all(&late[5..]).await.unwrap();
        let server = serve(s.into_inner(), vec![step("*STB?", encode(0, b"16\r\n"))]);
        assert_eq!(acl.request("*STB?").await.unwrap(), "16");
        server.await.unwrap();
    }

    #[tokio::test]
    async fn an_absurd_length_fails_at_once_naming_the_command() {
        let (c, s) = tokio::io::duplex(1024);
        let mut bad = 0u32.to_le_bytes().to_vec();
        bad.extend_from_slice(&40_000u32.to_le_bytes());
        let server = serve(s, vec![step("*IDN?", bad)]);
        let e = client(c).request("*IDN?").await.unwrap_err();
        assert!(
            matches!(&e, Error::Protocol { command, .. } if command == "*IDN?"),
            "{e:?}"
        );
        assert!(e.to_string().contains("40000 bytes"), "{e}");
        server.await.unwrap();
    }

    #[tokio::test(start_paused = true)]
    async fn a_truncated_reply_times_out_saying_what_arrived() {
        let (c, s) = tokio::io::duplex(1024);
        let f = encode(0, b"12.5\r\n");
        let server = serve(s, vec![step(":R:R? 1", f[..10].to_vec())]);
        let e = client(c).request(":R:R? 1").await.unwrap_err();
        let msg = e.to_string();
        assert!(
            msg.contains("`:R:R? 1`") && msg.contains("10 byte(s) of 14 arrived"),
            "{msg}"
        );
        server.await.unwrap();
    }

    #[tokio::test]
    async fn a_link_closed_mid_reply_says_so_and_what_arrived() {
        let (c, s) = tokio::io::duplex(1024);
        let f = encode(0, b"12.5\r\n");
        let server = serve(s, vec![step(":R:R? 1", f[..6].to_vec())]);
        let e = client(c).request(":R:R? 1").await.unwrap_err();
        server.await.unwrap();
        let msg = e.to_string();
        assert!(
            matches!(&e, Error::Protocol { command, .. } if command == ":R:R? 1")
                && msg.contains("closed in the middle of the reply")
                && msg.contains("6 byte(s)"),
            "{msg}"
        );
    }

    #[tokio::test]
    async fn corrupted_lines_are_sent_again_then_fail_clearly() {
        let (c, s) = tokio::io::duplex(1024);
        let bad_reply = || encode(0, "1\u{00b2}.5\r\n".as_bytes());
        let bad_request = || encode(codes::SYNTAX, b"line not ASCII (a corrupted byte?)\r\n");
        let server = serve(
            s,
            vec![
                step(":R:P? 1", bad_reply()),
                step(":R:P? 1", encode(0, b"1.5\r\n")),
                step(":D:P 1,10", bad_request()),
                step(":D:P 1,10", encode(0, b"\r\n")),
                step(":M? 1", bad_reply()),
                step(":M? 1", bad_request()),
                step(":M? 1", bad_reply()),
                // A genuine syntax error is not repeated.
                step(":X", encode(codes::SYNTAX, b"syntax\r\n")),
            ],
        );
        let mut acl = client(c);
        assert_eq!(acl.request(":R:P? 1").await.unwrap(), "1.5");
        assert_eq!(acl.request(":D:P 1,10").await.unwrap(), "");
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
    async fn eof_is_disconnected() {
        let (c, s) = tokio::io::duplex(1024);
        drop(s);
        assert!(matches!(client(c).request("*IDN?").await, Err(Error::Disconnected)));
    }

    #[tokio::test]
    async fn rejects_multi_line_request() {
        let (c, _s) = tokio::io::duplex(1024);
        assert!(matches!(
            client(c).request("*IDN?\n:Interlock:Open ALL").await,
            Err(Error::InvalidArgument(_))
        ));
    }
}
