//! The ACL (ACUTROL Command Language) subset the simulated table speaks: parser and executor on lines of
//! text, so it is testable without I/O. [`crate::serve`] puts it on a pseudo-terminal and on TCP.
//!
//! Every message line gets exactly one reply ([`Reply`]), framed as the ACUTROL3000 frames it (error code and
//! length, little-endian, then the text: [`ratectl_drivers::acl::frame`]): error 0 and CR/LF when the line
//! held no query, otherwise the values of its queries joined by `;` and CR/LF. The first failing command
//! stops the line; the reply then carries its code and a short text, and the error is also pushed on the
//! (bounded) error queue. The terminator is counted in the length.
//!
//! The syntax is TM-8004 §2's: headers are case-insensitive and every keyword may be cut to any unambiguous
//! prefix (`:D:P` = `:Demand:Position`), as may mode words (`P`, `rate`, `synt`) and limit sets (`P`, `S`);
//! `;` stays in the current subsystem (`:Mode:Position 1;Rate 2`) and `;:` goes back to the root; the first
//! colon is optional; spaces may follow commas; the `?` is optional on `:Read:` queries. Commands:
//! `*IDN?` (TM-8004 §3.4's four fields), `*STB?` ([`stb`]), `:Interlock:{Close,Open} <ax|ALL>`,
//! `:Interlock:Reset [<ax>]` (all axes), `:Interlock? <ax>`, `:Mode <ax|ALL>,<mode>`,
//! `:Mode:{Position,Rate,Synthesis,Off} <ax|ALL>` (Position or Rate before the interlock closes is the mode
//! the axis takes when it does), `:Mode? <ax>`, `:Demand:{Position,Rate} <ax|ALL>,<value>`,
//! `:Demand:DeltaPosition[?] <ax>[,<deg>]` (at most 180°), `:Demand:Oscillator[?] <ax>[,<amp>,<Hz>,<phase>]`,
//! `:Configure:Oscillator[?] <ax>[,Disable,<amp_slew>,<freq_slew>,Pos,<Lin|Log>]` (see
//! [`crate::oscillator`]), `:Limit:{Rate,Acceleration} <P|R|S>,<ax|ALL>,<value>` and their
//! `? <P|R|S>,<ax>` queries, `:Limit:Absolute? <ax>` (rate and acceleration; the set form is refused),
//! `:Query:System?`, `:Utility:Lockout ON|OFF[?]`, `:Read:{Position,Rate,Acceleration,Vector}[?] <ax>`,
//! `:Query:Error? <code>` (the code's text); and, not ACUTROL's, `:Query:Error?` without a code (pops the
//! simulator's error queue) and `:Configure:Watchdog <ms>` (its host watchdog, off until armed).
//!
//! Numbers are printed with `{}` of f64: the shortest text that parses back to the same value, so static
//! positions read back exactly.
//!
//! Any command with a known header feeds the host watchdog (wall clock), even one that is refused; a line
//! whose first command is unknown (100) does not.

use crate::oscillator::{FreqSlew, OscConfig, OscDemand};
use crate::table::{LimitKind, LimitSet, Mode, Table, TableError};
use std::collections::VecDeque;
use std::time::{Duration, Instant};

/// ACL error codes, shared with the client driver.
pub use ratectl_drivers::acl::codes;

/// Depth of the error queue; the oldest error is dropped when it overflows.
pub const ERROR_QUEUE_LEN: usize = 16;

/// Longest line accepted; a longer one is answered with a syntax error instead of growing memory.
pub const MAX_LINE_LEN: usize = 4096;

/// The reply to one message: the error code of its header (0 for success) and its text, without the
/// terminator (empty for a success without data).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Reply {
    pub code: u32,
    pub text: String,
}

impl Reply {
    /// The reply's text as sent, terminator included.
    pub fn wire_text(&self) -> Vec<u8> {
        format!("{}\r\n", self.text).into_bytes()
    }

    /// The whole frame, header and text.
    pub fn encode(&self) -> Vec<u8> {
        ratectl_drivers::acl::frame::encode(self.code, &self.wire_text())
    }
}

/// One ACL error: code and text.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{code},\"{text}\"")]
pub struct AclError {
    pub code: u32,
    pub text: String,
}

fn err(code: u32, text: impl Into<String>) -> AclError {
    // Quotes inside the text would break `<code>,"<text>"` parsing on the host.
    AclError {
        code,
        text: text.into().replace('"', "'"),
    }
}

/// The header tree: root keywords and their sub-keywords, in canonical spelling.
const ROOTS: &[(&str, &[&str])] = &[
    ("INTERLOCK", &["CLOSE", "OPEN", "RESET"]),
    ("MODE", &["POSITION", "RATE", "OFF", "SYNTHESIS"]),
    ("DEMAND", &["POSITION", "RATE", "DELTAPOSITION", "OSCILLATOR"]),
    ("LIMIT", &["RATE", "ACCELERATION", "ABSOLUTE"]),
    ("READ", &["POSITION", "RATE", "ACCELERATION", "VECTOR"]),
    ("QUERY", &["ERROR", "SYSTEM"]),
    ("UTILITY", &["LOCKOUT"]),
    ("CONFIGURE", &["WATCHDOG", "OSCILLATOR"]),
];

/// Largest `:Demand:DeltaPosition` step, degrees.
pub const MAX_DELTA_DEG: f64 = 180.0;

/// Resolves an abbreviation to the one keyword it is a prefix of (case-insensitive).
fn resolve<'a>(word: &str, choices: impl IntoIterator<Item = &'a str>) -> Option<&'a str> {
    if word.is_empty() {
        return None;
    }
    let w = word.to_ascii_uppercase();
    let mut found = None;
    for c in choices {
        if c == w {
            return Some(c);
        }
        if c.starts_with(&w) {
            if found.is_some() {
                return None;
            }
            found = Some(c);
        }
    }
    found
}

/// Which axes a command addresses.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Axes {
    One(u8),
    All,
}

impl Axes {
    /// The axes addressed on a table of `count` axes.
    fn list(self, count: u8) -> std::ops::RangeInclusive<u8> {
        match self {
            Axes::One(a) => a..=a,
            Axes::All => 1..=count,
        }
    }
}

/// The ACL state shared by every connection: error queue and host watchdog.
#[derive(Debug)]
pub struct AclServer {
    errors: VecDeque<AclError>,
    watchdog: Option<Duration>,
    last_feed: Instant,
    /// When the watchdog was last checked: a longer silence of the simulator's own is not the host's.
    last_check: Option<Instant>,
    /// `:Utility:Lockout`: the operator panel is locked out (the simulator has none; the state is kept).
    lockout: bool,
    /// The last `:Demand:DeltaPosition` step of each axis, degrees.
    last_delta_deg: [f64; 3],
}

/// A gap between two watchdog checks longer than this is the simulator itself not running (a starved
/// machine): the physics loop checks every millisecond or so. The gap is not counted against the host, whose
/// requests waited in the socket meanwhile.
const SIM_STALL: Duration = Duration::from_millis(50);

impl Default for AclServer {
    fn default() -> Self {
        Self::new()
    }
}

/// The parsed pieces of one command.
struct Command<'a> {
    text: &'a str,
    path: Vec<&'static str>,
    query: bool,
    args: Vec<&'a str>,
}

impl AclServer {
    pub fn new() -> Self {
        AclServer {
            errors: VecDeque::new(),
            watchdog: None,
            last_feed: Instant::now(),
            last_check: None,
            lockout: false,
            last_delta_deg: [0.0; 3],
        }
    }

    pub fn error_queue_len(&self) -> usize {
        self.errors.len()
    }

    /// Checks the host watchdog at wall-clock `now`; on expiry the table brakes and 301 latches.
    /// Returns true when it expired on this call.
    pub fn check_watchdog(&mut self, table: &mut Table, now: Instant) -> bool {
        let Some(timeout) = self.watchdog else {
            return false;
        };
        if let Some(stall) = self.last_check.replace(now).map(|t| now.saturating_duration_since(t)) {
            if stall > SIM_STALL {
                self.last_feed = (self.last_feed + stall).min(now);
            }
        }
        if table.watchdog_latched() || now.saturating_duration_since(self.last_feed) <= timeout {
            return false;
        }
        tracing::warn!(
            timeout_ms = timeout.as_millis() as u64,
            "host watchdog expired: braking all axes"
        );
        table.watchdog_expire();
        self.push(err(codes::WATCHDOG_EXPIRED, "host watchdog expired"));
        true
    }

    fn push(&mut self, e: AclError) {
        if self.errors.len() == ERROR_QUEUE_LEN {
            self.errors.pop_front();
        }
        self.errors.push_back(e);
    }

    /// Executes one message line (without its line end) at wall-clock `now` and returns its reply.
    pub fn handle_line(&mut self, table: &mut Table, line: &str, now: Instant) -> Reply {
        match self.execute(table, line, now) {
            Ok(values) => Reply {
                code: 0,
                text: values.join(";"),
            },
            Err(e) => {
                tracing::debug!(line, code = e.code, text = %e.text, "ACL error");
                let reply = Reply {
                    code: e.code,
                    text: e.text.clone(),
                };
                self.push(e);
                reply
            }
        }
    }

    fn execute(&mut self, table: &mut Table, line: &str, now: Instant) -> Result<Vec<String>, AclError> {
        if line.len() > MAX_LINE_LEN {
            return Err(err(codes::SYNTAX, "line too long"));
        }
        // Nothing of a line with a corrupted byte is run: it could have been any command.
        if !line.is_ascii() {
            return Err(err(codes::SYNTAX, "line not ASCII (a corrupted byte?)"));
        }
        let mut values = Vec::new();
        // The subsystem the parser is in: after `:Mode:Position 1`, `;Rate 2` is `:Mode:Rate 2` (TM-8004
        // §2.3); a leading colon goes back to the root.
        let mut subsystem = None;
        // Commands run in order; the first failure stops the rest (those before it stay done).
        for text in line.split(';') {
            let c = parse(text.trim(), subsystem)?;
            subsystem = (c.path.len() == 2).then(|| c.path[0]);
            // A well-formed command proves the host is alive, even if the table refuses it.
            self.last_feed = now;
            if let Some(v) = self.run(table, &c, now)? {
                values.push(v);
            }
        }
        Ok(values)
    }

    fn run(&mut self, table: &mut Table, c: &Command<'_>, now: Instant) -> Result<Option<String>, AclError> {
        let t = c.text;
        let table_err = |e: TableError| err(e.code(), format!("{t}: {e}"));
        let p: Vec<&str> = c.path.clone();
        match (p.as_slice(), c.query) {
            (["*IDN"], true) => {
                args_n::<0>(c)?;
                Ok(Some(identification()))
            }
            (["*STB"], true) => {
                args_n::<0>(c)?;
                Ok(Some(status_byte(table, !self.errors.is_empty()).to_string()))
            }
            (["INTERLOCK", verb @ ("CLOSE" | "OPEN")], false) => {
                let [ax] = args_n(c)?;
                for a in axes(t, ax, true)?.list(table.axis_count()) {
                    let r = if *verb == "CLOSE" {
                        table.interlock_close(a)
                    } else {
                        table.interlock_open(a)
                    };
                    r.map_err(table_err)?;
                }
                Ok(None)
            }
            (["INTERLOCK", "RESET"], false) => {
                // With no axis it resets all (TM-8004); host programs also send one, which resets all too:
                // the simulator's reset is global, as the manual describes the real one's.
                if !c.args.is_empty() {
                    let [ax] = args_n(c)?;
                    axes(t, ax, true)?;
                }
                table.reset();
                self.last_feed = now;
                Ok(None)
            }
            (["INTERLOCK"], true) => {
                let a = one_axis(c)?;
                Ok(Some(snapshot(table, a)?.interlock.to_string()))
            }
            (["MODE"], false) => {
                let [ax, m] = args_n(c)?;
                let mode = mode_word(t, m)?;
                for a in axes(t, ax, true)?.list(table.axis_count()) {
                    table.set_mode(a, mode).map_err(table_err)?;
                }
                Ok(None)
            }
            (["MODE", m], false) => {
                let [ax] = args_n(c)?;
                let mode = mode_word(t, m)?;
                for a in axes(t, ax, true)?.list(table.axis_count()) {
                    table.set_mode(a, mode).map_err(table_err)?;
                }
                Ok(None)
            }
            (["MODE"], true) => {
                let a = one_axis(c)?;
                Ok(Some(snapshot(table, a)?.mode.to_string()))
            }
            (["DEMAND", what @ ("POSITION" | "RATE")], false) => {
                let [ax, v] = args_n(c)?;
                let sel = axes(t, ax, true)?;
                let v = number(t, v)?;
                for a in sel.list(table.axis_count()) {
                    let r = if *what == "POSITION" {
                        table.demand_position(a, v)
                    } else {
                        table.demand_rate(a, v)
                    };
                    r.map_err(table_err)?;
                }
                Ok(None)
            }
            (["DEMAND", "DELTAPOSITION"], false) => {
                let [ax, v] = args_n(c)?;
                let a = query_axis(t, ax)?;
                let v = number(t, v)?;
                if v.abs() > MAX_DELTA_DEG {
                    return Err(err(
                        codes::OUT_OF_RANGE,
                        format!("{t}: a step of {v} deg is more than {MAX_DELTA_DEG}"),
                    ));
                }
                table.demand_delta(a, v).map_err(table_err)?;
                self.last_delta_deg[usize::from(a - 1)] = v;
                Ok(None)
            }
            (["DEMAND", "OSCILLATOR"], false) => {
                let [ax, amp, freq, phase] = args_n(c)?;
                let sel = axes(t, ax, true)?;
                let demand = OscDemand {
                    amplitude_deg: number(t, amp)?,
                    frequency_hz: number(t, freq)?,
                    phase_deg: number(t, phase)?,
                };
                for a in sel.list(table.axis_count()) {
                    table.demand_oscillator(a, demand).map_err(table_err)?;
                }
                Ok(None)
            }
            (["DEMAND", "OSCILLATOR"], true) => {
                let a = one_axis(c)?;
                let d = oscillator(table, a)?.demand;
                // TM-8004 §4.3.4's example separates the three with `;`.
                Ok(Some(format!(
                    "{};{};{}",
                    num(d.amplitude_deg),
                    num(d.frequency_hz),
                    num(d.phase_deg)
                )))
            }
            (["CONFIGURE", "OSCILLATOR"], false) => {
                let [ax, enable, amp_slew, freq_slew, amp_mode, freq_mode] = args_n(c)?;
                let sel = axes(t, ax, true)?;
                if word(t, enable, &["ENABLE", "DISABLE"])? != "DISABLE" {
                    return Err(err(
                        codes::OUT_OF_RANGE,
                        format!("{t}: the simulator does not sum the oscillator into other modes (use Disable)"),
                    ));
                }
                if word(t, amp_mode, &["POSITION", "RATE", "ACCELERATION"])? != "POSITION" {
                    return Err(err(
                        codes::OUT_OF_RANGE,
                        format!("{t}: the simulator's oscillator regulates position amplitudes only"),
                    ));
                }
                let freq_mode = match word(t, freq_mode, &["LINEAR", "LOGARITHMIC"])? {
                    "LINEAR" => FreqSlew::Linear,
                    _ => FreqSlew::Log,
                };
                let config = OscConfig {
                    amp_slew_dps: number(t, amp_slew)?,
                    freq_slew: number(t, freq_slew)?,
                    freq_mode,
                };
                for a in sel.list(table.axis_count()) {
                    table.configure_oscillator(a, config).map_err(table_err)?;
                }
                Ok(None)
            }
            (["CONFIGURE", "OSCILLATOR"], true) => {
                let a = one_axis(c)?;
                let k = oscillator(table, a)?.config;
                let mode = match k.freq_mode {
                    FreqSlew::Linear => "Linear",
                    FreqSlew::Log => "Logarithmic",
                };
                Ok(Some(format!(
                    "Disable,{},{},Position,{mode}",
                    num(k.amp_slew_dps),
                    num(k.freq_slew)
                )))
            }
            (["DEMAND", "DELTAPOSITION"], true) => {
                let a = one_axis(c)?;
                Ok(Some(num(self.last_delta_deg[usize::from(a - 1)])))
            }
            (["LIMIT", "ABSOLUTE"], true) => {
                let a = one_axis(c)?;
                let l = table
                    .absolute_limits(a)
                    .ok_or_else(|| err(codes::BAD_AXIS, format!("{t}: bad axis")))?;
                // The real reply goes on with jerk, position and trip limits, which the simulator has not.
                Ok(Some(format!("{},{}", num(l.rate_dps), num(l.accel_dps2))))
            }
            (["LIMIT", "ABSOLUTE"], false) => Err(err(
                codes::BEYOND_ABSOLUTE_LIMIT,
                format!("{t}: the factory limits cannot be changed from this interface"),
            )),
            (["QUERY", "SYSTEM"], true) => {
                args_n::<0>(c)?;
                let n = table.axis_count();
                Ok(Some(format!("{n},1,{n}")))
            }
            (["UTILITY", "LOCKOUT"], false) => {
                let [on] = args_n(c)?;
                self.lockout = match on.to_ascii_uppercase().as_str() {
                    "ON" | "1" => true,
                    "OFF" | "0" => false,
                    _ => return Err(err(codes::SYNTAX, format!("{t}: `{on}` is not ON or OFF"))),
                };
                tracing::info!(lockout = self.lockout, "panel lockout");
                Ok(None)
            }
            (["UTILITY", "LOCKOUT"], true) => {
                args_n::<0>(c)?;
                Ok(Some(if self.lockout { "ON" } else { "OFF" }.to_string()))
            }
            (["LIMIT", kind @ ("RATE" | "ACCELERATION")], query) => {
                let kind = if *kind == "RATE" {
                    LimitKind::Rate
                } else {
                    LimitKind::Acceleration
                };
                if query {
                    let [set, ax] = args_n(c)?;
                    let set = limit_set(t, set)?;
                    let a = query_axis(t, ax)?;
                    let v = table
                        .limit(a, set, kind)
                        .ok_or_else(|| err(codes::BAD_AXIS, format!("{t}: bad axis")))?;
                    Ok(Some(num(v)))
                } else {
                    let [set, ax, v] = args_n(c)?;
                    let set = limit_set(t, set)?;
                    let sel = axes(t, ax, true)?;
                    let v = number(t, v)?;
                    for a in sel.list(table.axis_count()) {
                        table.set_limit(a, set, kind, v).map_err(table_err)?;
                    }
                    Ok(None)
                }
            }
            // For Act2000 compatibility the `?` is optional on the Read queries (TM-8004).
            (["READ", what], _) => {
                let a = one_axis(c)?;
                let s = snapshot(table, a)?;
                Ok(Some(match *what {
                    "POSITION" => num(s.position_deg),
                    "RATE" => num(s.rate_dps),
                    "ACCELERATION" => num(s.accel_dps2),
                    _ => format!("{};{};{}", num(s.position_deg), num(s.rate_dps), num(s.accel_dps2)),
                }))
            }
            (["QUERY", "ERROR"], true) if !c.args.is_empty() => {
                // TM-8004: the text of an error code; the queue is untouched.
                let [code] = args_n(c)?;
                let code: u32 = code
                    .parse()
                    .map_err(|_| err(codes::SYNTAX, format!("{t}: error code `{code}` is not a number")))?;
                let text = error_text(code)
                    .ok_or_else(|| err(codes::OUT_OF_RANGE, format!("{t}: no error has code {code}")))?;
                Ok(Some(text.to_string()))
            }
            (["QUERY", "ERROR"], true) => {
                // Without a code, the simulator's own: pops its error queue.
                Ok(Some(match self.errors.pop_front() {
                    Some(e) => e.to_string(),
                    None => "0,\"No error\"".to_string(),
                }))
            }
            (["CONFIGURE", "WATCHDOG"], false) => {
                let [ms] = args_n(c)?;
                let ms = number(t, ms)?;
                if !(0.0..=3_600_000.0).contains(&ms) {
                    return Err(err(
                        codes::OUT_OF_RANGE,
                        format!("{t}: watchdog {ms} ms not in 0..3600000"),
                    ));
                }
                self.watchdog = (ms > 0.0).then(|| Duration::from_secs_f64(ms / 1000.0));
                self.last_feed = now;
                tracing::info!(ms, "host watchdog configured");
                Ok(None)
            }
            _ => Err(err(codes::UNKNOWN_COMMAND, format!("unknown command {t}"))),
        }
    }
}

/// The description of an error code, as `:Query:Error? <code>` gives it.
pub fn error_text(code: u32) -> Option<&'static str> {
    Some(match code {
        0 => "No error",
        codes::UNKNOWN_COMMAND => "Unknown command",
        codes::SYNTAX => "Syntax error",
        codes::BAD_AXIS => "Bad axis",
        codes::OUT_OF_RANGE => "Parameter out of range",
        codes::BEYOND_ABSOLUTE_LIMIT => "Beyond the absolute limit",
        codes::NOT_READY => "Axis not ready (not servoed, interlock open or wrong mode)",
        codes::FAULT_LATCHED => "Fault latched",
        codes::WATCHDOG_EXPIRED => "Host watchdog expired (the simulator's)",
        _ => return None,
    })
}

/// Splits a command into header path, query flag and arguments; resolves abbreviations. `subsystem` is the
/// root keyword the parser stays in after a command of the same message (none at its start): a header
/// without a leading colon is then one of its sub-keywords.
fn parse<'a>(text: &'a str, subsystem: Option<&'static str>) -> Result<Command<'a>, AclError> {
    if text.is_empty() {
        return Err(err(codes::SYNTAX, "empty command"));
    }
    let (header, rest) = match text.find(|c: char| c.is_ascii_whitespace()) {
        Some(i) => (&text[..i], text[i..].trim()),
        None => (text, ""),
    };
    let (header, query) = match header.strip_suffix('?') {
        Some(h) => (h, true),
        None => (header, false),
    };
    let unknown = || err(codes::UNKNOWN_COMMAND, format!("unknown command {text}"));
    let mut path = Vec::new();
    if let Some(common) = header.strip_prefix('*') {
        let name = resolve(common, ["IDN", "STB"]).ok_or_else(unknown)?;
        path.push(if name == "IDN" { "*IDN" } else { "*STB" });
    } else {
        let subs_of = |root: &str| ROOTS.iter().find(|r| r.0 == root).map(|r| r.1).unwrap_or(&[]);
        match (header.strip_prefix(':'), subsystem) {
            (None, Some(root)) => {
                // In a subsystem: one sub-keyword of it; anything else is not in it (a parsing error).
                if header.contains(':') {
                    return Err(unknown());
                }
                path.push(root);
                path.push(resolve(header, subs_of(root).iter().copied()).ok_or_else(|| {
                    err(
                        codes::UNKNOWN_COMMAND,
                        format!("unknown command {text} in :{root} (a leading `:` goes back to the root)"),
                    )
                })?);
            }
            (absolute, _) => {
                // From the root; the first colon is optional.
                let words: Vec<&str> = absolute.unwrap_or(header).split(':').collect();
                if words.len() > 2 {
                    return Err(unknown());
                }
                let root = resolve(words[0], ROOTS.iter().map(|r| r.0)).ok_or_else(unknown)?;
                path.push(root);
                if let Some(sub) = words.get(1) {
                    path.push(resolve(sub, subs_of(root).iter().copied()).ok_or_else(unknown)?);
                }
            }
        }
    }
    let args = if rest.is_empty() {
        Vec::new()
    } else {
        rest.split(',').map(str::trim).collect()
    };
    Ok(Command {
        text,
        path,
        query,
        args,
    })
}

fn args_n<'a, const N: usize>(c: &Command<'a>) -> Result<[&'a str; N], AclError> {
    let got: Result<[&str; N], _> = c.args.clone().try_into();
    match got {
        Ok(a) if a.iter().all(|s| !s.is_empty()) => Ok(a),
        _ => Err(err(
            codes::SYNTAX,
            format!("{}: expected {N} argument(s), got {}", c.text, c.args.len()),
        )),
    }
}

fn axes(t: &str, s: &str, allow_all: bool) -> Result<Axes, AclError> {
    if s.eq_ignore_ascii_case("ALL") {
        return if allow_all {
            Ok(Axes::All)
        } else {
            Err(err(codes::BAD_AXIS, format!("{t}: ALL not allowed in a query")))
        };
    }
    match s.parse::<u8>() {
        Ok(a @ 1..=3) => Ok(Axes::One(a)),
        Ok(_) => Err(err(codes::BAD_AXIS, format!("{t}: bad axis {s}, expected 1..3 or ALL"))),
        // Any other number is a bad axis; words are a syntax error.
        Err(_) if s.parse::<f64>().is_ok() => {
            Err(err(codes::BAD_AXIS, format!("{t}: bad axis {s}, expected 1..3 or ALL")))
        }
        Err(_) => Err(err(codes::SYNTAX, format!("{t}: axis `{s}` is not a number"))),
    }
}

fn query_axis(t: &str, s: &str) -> Result<u8, AclError> {
    match axes(t, s, false)? {
        Axes::One(a) => Ok(a),
        Axes::All => Err(err(codes::BAD_AXIS, format!("{t}: ALL not allowed in a query"))),
    }
}

fn one_axis(c: &Command<'_>) -> Result<u8, AclError> {
    let [ax] = args_n(c)?;
    query_axis(c.text, ax)
}

fn snapshot(table: &Table, a: u8) -> Result<crate::table::AxisSnapshot, AclError> {
    table
        .axis(a)
        .ok_or_else(|| err(codes::BAD_AXIS, format!("bad axis {a}")))
}

fn number(t: &str, s: &str) -> Result<f64, AclError> {
    let v: f64 = s
        .parse()
        .map_err(|_| err(codes::SYNTAX, format!("{t}: `{s}` is not a number")))?;
    if v.is_nan() {
        return Err(err(codes::OUT_OF_RANGE, format!("{t}: NaN")));
    }
    Ok(v)
}

/// An argument that is one of `choices` (canonical spellings, upper case), abbreviated as keywords are; any
/// other word is a syntax error naming the choices.
fn word(t: &str, s: &str, choices: &[&'static str]) -> Result<&'static str, AclError> {
    resolve(s, choices.iter().copied()).ok_or_else(|| {
        err(
            codes::SYNTAX,
            format!("{t}: `{s}` is not one of {}", choices.join(", ")),
        )
    })
}

fn mode_word(t: &str, s: &str) -> Result<Mode, AclError> {
    Ok(match word(t, s, &["POSITION", "RATE", "OFF", "SYNTHESIS"])? {
        "POSITION" => Mode::Position,
        "RATE" => Mode::Rate,
        "SYNTHESIS" => Mode::Synthesis,
        _ => Mode::Off,
    })
}

/// A limit set by its mode word (TM-8004 §4.6's letters: those of the modes the simulator has limits for).
fn limit_set(t: &str, s: &str) -> Result<LimitSet, AclError> {
    Ok(match word(t, s, &["POSITION", "RATE", "SYNTHESIS"])? {
        "POSITION" => LimitSet::Position,
        "RATE" => LimitSet::Rate,
        _ => LimitSet::Synthesis,
    })
}

fn oscillator(table: &Table, a: u8) -> Result<&crate::oscillator::Oscillator, AclError> {
    table
        .oscillator(a)
        .ok_or_else(|| err(codes::BAD_AXIS, format!("bad axis {a}")))
}

/// `*IDN?`: TM-8004 §3.4's four fields, manufacturer, model, serial number and software level, in at most
/// 72 characters. The model is the controller's, so host programs that check it accept the simulator.
pub fn identification() -> String {
    format!(
        "ratectl,Acutrol3000 (simulated),0,sim-table {}",
        env!("CARGO_PKG_VERSION")
    )
}

/// `*STB?` bits (TM-8004 §3.10).
pub mod stb {
    /// System interlocks: an axis's fault is latched (or the simulator's own watchdog expired).
    pub const SI: u8 = 1 << 0;
    /// ACP processes: an axis completed a motion profile since the last read.
    pub const ACP: u8 = 1 << 1;
    /// Master summary status: any other bit is set.
    pub const MSS: u8 = 1 << 6;
    /// Error queue: it holds an error.
    pub const EQ: u8 = 1 << 7;
}

/// The status byte as `*STB?` reads it, and clears its events: SI and EQ summarise conditions and stay set
/// while they hold; ACP is the event of a profile completing and is cleared by the read. The simulator has
/// no supervisory processes (bit 2), remote-interface events (bit 3), output queue (bit 4, MAV: every reply
/// is sent at once) or standard events (bit 5).
fn status_byte(table: &mut Table, errors_queued: bool) -> u8 {
    let mut b = 0;
    if table.fault_latched() || table.watchdog_latched() {
        b |= stb::SI;
    }
    if table.take_profile_completed() {
        b |= stb::ACP;
    }
    if errors_queued {
        b |= stb::EQ;
    }
    if b != 0 {
        b |= stb::MSS;
    }
    b
}

/// Full precision: `{}` of f64 is the shortest text that parses back to the same value (never an
/// exponent), which the calibration fit needs for exact static positions.
fn num(v: f64) -> String {
    // -0 would print as "-0".
    if v == 0.0 {
        "0".to_string()
    } else {
        format!("{v}")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::table::TableConfig;

    /// A reply as these tests compare it: `OK` for a success without data, the text of one with data, and
    /// `ERR <code>,"<text>"` for an error.
    fn show(r: Reply) -> String {
        match r.code {
            0 if r.text.is_empty() => "OK".into(),
            0 => r.text,
            c => format!("ERR {c},\"{}\"", r.text),
        }
    }

    fn run(lines: &[&str]) -> Vec<String> {
        let mut t = Table::new(&TableConfig::default());
        let mut s = AclServer::new();
        lines
            .iter()
            .map(|l| show(s.handle_line(&mut t, l, Instant::now())))
            .collect()
    }

    #[test]
    fn abbreviations_chains_and_case() {
        let r = run(&[
            ":I:C ALL",
            ":M? 2",
            ":mode:rate 1;:MODE? 1;:m 3,r;:Mo? 3",
            ":D:P 2,10",
            ":Demand:Position 2,10",
            ":dem:pos 2,10.5",
            ":L:R? P,1",
            ":LIMIT:ACCELERATION R,ALL,50;:l:acc? rate,3",
            ":R:V? 1;:M? 2",
            "*idn?",
        ]);
        assert_eq!(r[0], "OK");
        assert_eq!(r[1], "Position");
        assert_eq!(r[2], "Rate;Rate");
        assert_eq!(r[3..6], ["OK", "OK", "OK"]);
        assert_eq!(r[6], "100");
        assert_eq!(r[7], "50");
        assert_eq!(r[8], "0;0;0;Position");
        assert_eq!(r[9], identification());
    }

    #[test]
    fn errors_stop_the_line_and_queue() {
        let r = run(&[
            ":I:C 1;:FOO 1;:I:O 1",
            ":I? 1",
            ":Q:E?",
            ":Q:E?",
            ":M? 4",
            ":M? ALL",
            ":M 1",
            ":D:R 1,abc",
            "*STB?",
        ]);
        assert!(r[0].starts_with("ERR 100,\""), "{}", r[0]);
        assert_eq!(r[1], "Close");
        assert!(r[2].starts_with("100,\""));
        assert_eq!(r[3], "0,\"No error\"");
        assert!(r[4].starts_with("ERR 102,"));
        assert!(r[5].starts_with("ERR 102,"));
        assert!(r[6].starts_with("ERR 101,"));
        assert!(r[7].starts_with("ERR 101,"));
        // Errors queued (EQ) and the master summary.
        assert_eq!(r[8], (stb::EQ | stb::MSS).to_string());
    }

    /// TM-8004 §3.4: four comma-separated fields, at most 72 characters, the model the controller's.
    #[test]
    fn identification_has_the_manuals_form() {
        let idn = identification();
        let fields: Vec<&str> = idn.split(',').collect();
        assert_eq!(fields.len(), 4, "{idn}");
        assert!(idn.len() <= 72 && fields.iter().all(|f| !f.trim().is_empty()), "{idn}");
        assert!(fields[1].starts_with("Acutrol3000"), "{idn}");
    }

    /// The manual's example: a latched interlock fault reads 65 (MSS and SI). SI lasts as long as the fault;
    /// a completed profile (ACP) is an event that one read clears.
    #[test]
    fn the_status_byte_has_the_manuals_bits() {
        let mut t = Table::new(&TableConfig::default());
        let mut s = AclServer::new();
        let now = Instant::now();
        let mut ask = |t: &mut Table, l: &str| show(s.handle_line(t, l, now));
        assert_eq!(ask(&mut t, "*STB?"), "0");
        assert_eq!(ask(&mut t, ":I:C 1;:D:P 1,1"), "OK");
        for _ in 0..5000 {
            t.step(0.001);
        }
        assert_eq!(ask(&mut t, "*STB?"), (stb::ACP | stb::MSS).to_string());
        assert_eq!(ask(&mut t, "*STB?"), "0");
        t.inject_fault(2).unwrap();
        assert_eq!(ask(&mut t, "*stb?"), "65");
        assert_eq!(ask(&mut t, "*stb?"), "65");
        assert_eq!(ask(&mut t, ":I:R;*STB?"), "0");
    }

    /// `:Mode:Position ALL` before the interlocks close is taken: each axis is in that mode once closed.
    #[test]
    fn a_mode_chosen_before_the_interlock_closes_is_taken_on_closing() {
        let r = run(&[
            ":m:p ALL;:m:r 2",
            ":M? 1;:M? 2",
            ":m:synt 3",
            ":I:C ALL",
            ":M? 1;:M? 2;:M? 3",
            ":D:R 2,5",
        ]);
        assert_eq!(r[0], "OK");
        assert_eq!(r[1], "Off;Off");
        assert!(r[2].starts_with("ERR 201,"), "{}", r[2]);
        assert_eq!(r[4], "Position;Rate;Position");
        assert_eq!(r[5], "OK");
    }

    /// Synthesis over ACL: the demand loaded first, the mode entered from rest, the sinusoid about the held
    /// position checked against its formula once the amplitude slew is done, and left by Position mode.
    #[test]
    fn synthesis_runs_the_demanded_sinusoid_about_the_held_position() {
        let mut t = Table::new(&TableConfig::default());
        let mut s = AclServer::new();
        let now = Instant::now();
        let mut ask = |t: &mut Table, l: &str| show(s.handle_line(t, l, now));
        let dt = 0.001;
        assert_eq!(ask(&mut t, ":I:C 1;:D:P 1,30"), "OK");
        for _ in 0..10_000 {
            t.step(dt);
        }
        assert_eq!(t.axis(1).unwrap().position_deg, 30.0);
        // Over the Synthesis limits (100 deg/s²): 10 deg at 1.5 Hz peaks at 888 deg/s².
        let r = ask(&mut t, ":D:O 1,10,1.5,0");
        // ASCII, as every reply: a `²` in the text once made the driver take it for a corrupted byte.
        assert!(
            r.starts_with("ERR 103,") && r.is_ascii() && r.contains("deg/s^2"),
            "{r}"
        );
        // Beyond the absolute rate limit (500 deg/s).
        assert!(ask(&mut t, ":D:O 1,50,2,0").starts_with("ERR 104,"));
        assert_eq!(ask(&mut t, ":L:R S,1,200;:L:Acc S,1,900;:L:R? synt,1"), "200");
        assert_eq!(
            ask(&mut t, ":Con:Osc 1,Disab,5,0.1,Pos,Lin;:Con:Osc? 1"),
            "Disable,5,0.1,Position,Linear"
        );
        assert_eq!(ask(&mut t, ":dem:osc 1, 2.0, 2.50, 90;:D:O? 1"), "2;2.5;90");
        assert_eq!(ask(&mut t, ":mode:synt 1;:M? 1"), "Synthesis");
        // 2 deg at 5 deg/s: 0.4 s of amplitude slew, then the sinusoid from where its phase has come to.
        let w = std::f64::consts::TAU * 2.5;
        for k in 1..=4000 {
            t.step(dt);
            if k <= 400 {
                continue;
            }
            let theta = 90f64.to_radians() + w * k as f64 * dt;
            let a = t.axis(1).unwrap();
            assert!((a.position_deg - (30.0 + 2.0 * theta.sin())).abs() < 1e-9, "{k}: {a:?}");
            assert!((a.rate_dps - 2.0 * w * theta.cos()).abs() < 1e-9, "{k}: {a:?}");
            assert!((a.accel_dps2 + 2.0 * w * w * theta.sin()).abs() < 1e-7, "{k}: {a:?}");
        }
        assert!(t.axis_at_target(1));
        // Demands are refused in Synthesis; Position mode brakes and holds.
        assert!(ask(&mut t, ":D:P 1,0").starts_with("ERR 201,"));
        assert_eq!(ask(&mut t, ":M:P 1"), "OK");
        for _ in 0..10_000 {
            t.step(dt);
        }
        let a = t.axis(1).unwrap();
        assert_eq!((a.rate_dps, a.mode), (0.0, Mode::Position));
        // The oscillator does not sum into other modes here, and regulates position amplitudes only.
        assert!(ask(&mut t, ":con:osc 1,Enable,2.0,0.1,Pos,Lin").starts_with("ERR 103,"));
        assert!(ask(&mut t, ":con:osc 1,Disable,2.0,0.1,Rate,Lin").starts_with("ERR 103,"));
        assert!(ask(&mut t, ":con:osc 1,Disable,2.0,0.1,Pos,L").starts_with("ERR 101,"));
    }

    /// Synthesis starts only from rest, and a running sinusoid slews to a new demand without a jump.
    #[test]
    fn synthesis_starts_from_rest_and_slews_to_new_demands() {
        let mut t = Table::new(&TableConfig::default());
        let mut s = AclServer::new();
        let now = Instant::now();
        let mut ask = |t: &mut Table, l: &str| show(s.handle_line(t, l, now));
        assert_eq!(ask(&mut t, ":I:C 1;:D:P 1,90"), "OK");
        t.step(0.001);
        assert!(ask(&mut t, ":M:S 1").starts_with("ERR 201,"));
        for _ in 0..10_000 {
            t.step(0.001);
        }
        // The IEAv-EFO program's stop(): Synthesis at zero amplitude changes nothing.
        assert_eq!(ask(&mut t, ":mode:synt 1;:dem:osc 1,0,0,0"), "OK");
        t.step(0.001);
        assert_eq!(t.axis(1).unwrap().position_deg, 90.0);
        assert_eq!(ask(&mut t, ":D:O 1,1,1,0"), "OK");
        let mut prev = t.axis(1).unwrap();
        for k in 0..8000 {
            if k == 3000 {
                assert_eq!(ask(&mut t, ":D:O 1,0.5,1.2,0"), "OK");
            }
            t.step(0.001);
            let a = t.axis(1).unwrap();
            assert!(
                (a.position_deg - prev.position_deg).abs() <= 0.02,
                "{k}: {prev:?} -> {a:?}"
            );
            assert!(a.rate_dps.abs() <= 100.0 && a.accel_dps2.abs() <= 100.0, "{k}: {a:?}");
            prev = a;
        }
        assert!(t.axis_at_target(1));
    }

    #[test]
    fn a_chain_stays_in_its_subsystem_and_delta_steps_add_up() {
        let r = run(&[
            "Interlock:Close 1;Close 2",
            ":Mode:Position 1;Rate 2;:Read:Position? 1;Rate 2",
            ":dem:delta 1, 100;delta 1,100;:Demand:DeltaPosition? 1",
            ":R:P? 1;Mode? 1",
            ":D:D 1,-180.5",
            ":U:L ON;:U:L?;:Q:S?;:L:Abs? 2",
        ]);
        assert_eq!(r[0], "OK");
        assert_eq!(r[1], "0;0");
        // Two steps of 100° from 0: the demand is 200°, wrapped to -160°, and the last step is kept.
        assert_eq!(r[2], "100");
        assert!(r[3].starts_with("ERR 100,") && r[3].contains("in :READ"), "{}", r[3]);
        assert!(r[4].starts_with("ERR 103,"), "{}", r[4]);
        let abs = TableConfig::default().absolute[1];
        assert_eq!(r[5], format!("ON;3,1,3;{},{}", num(abs.rate_dps), num(abs.accel_dps2)));
    }

    #[test]
    fn the_text_of_a_code_leaves_the_queue_alone() {
        let r = run(&[":M? 4", ":Q:E? 102", ":Q:E? 102;:Q:E?", ":Q:E?", ":Q:E? 999"]);
        assert_eq!(r[1], "Bad axis");
        assert!(r[2].starts_with("Bad axis;102,"), "{}", r[2]);
        assert_eq!(r[3], "0,\"No error\"");
        assert!(r[4].starts_with("ERR 103,"), "{}", r[4]);
    }

    #[test]
    fn a_delta_moves_the_demand_not_the_position() {
        let mut t = Table::new(&TableConfig::default());
        let mut s = AclServer::new();
        let now = Instant::now();
        assert_eq!(
            show(s.handle_line(&mut t, ":I:C 1;:M:P 1;:D:D 1,100;D 1,100", now)),
            "OK"
        );
        for _ in 0..20_000 {
            t.step(0.001);
        }
        let p = t.axis(1).unwrap().position_deg;
        assert!((p - -160.0).abs() < 1e-9, "{p}");
    }

    #[test]
    fn error_queue_is_bounded() {
        let lines: Vec<&str> = std::iter::repeat_n(":BAD", 20).chain([":Q:E?"]).collect();
        let mut t = Table::new(&TableConfig::default());
        let mut s = AclServer::new();
        for l in &lines {
            s.handle_line(&mut t, l, Instant::now());
        }
        assert_eq!(s.error_queue_len(), ERROR_QUEUE_LEN - 1);
    }

    #[test]
    fn watchdog_expires_in_wall_time() {
        let mut t = Table::new(&TableConfig::default());
        let mut s = AclServer::new();
        let t0 = Instant::now();
        assert_eq!(show(s.handle_line(&mut t, ":C:W 50;:I:C 1;:M:R 1;:D:R 1,10", t0)), "OK");
        assert!(!s.check_watchdog(&mut t, t0 + Duration::from_millis(40)));
        assert_eq!(
            show(s.handle_line(&mut t, "*STB?", t0 + Duration::from_millis(40))),
            "0"
        );
        assert!(!s.check_watchdog(&mut t, t0 + Duration::from_millis(80)));
        assert!(s.check_watchdog(&mut t, t0 + Duration::from_millis(100)));
        let now = t0 + Duration::from_millis(100);
        assert!(show(s.handle_line(&mut t, ":D:R 1,5", now)).starts_with("ERR 301,"));
        assert_eq!(show(s.handle_line(&mut t, ":I:R;:D:R 1,5", now)), "OK");
    }

    #[test]
    fn the_simulators_own_stall_is_not_the_hosts_silence() {
        let mut t = Table::new(&TableConfig::default());
        let mut s = AclServer::new();
        let t0 = Instant::now();
        let ms = |m: u64| t0 + Duration::from_millis(m);
        assert_eq!(show(s.handle_line(&mut t, ":C:W 50;:I:C 1;:M:R 1;:D:R 1,10", t0)), "OK");
        assert!(!s.check_watchdog(&mut t, ms(10)));
        // The simulator did not run for 300 ms: that does not expire the host's watchdog...
        assert!(!s.check_watchdog(&mut t, ms(310)));
        // ...but the host's own silence does: 10 ms before the stall and 41 ms after it are 51 ms.
        let expired: Vec<u64> = (311..=400).filter(|&m| s.check_watchdog(&mut t, ms(m))).collect();
        assert_eq!(expired, [351]);
    }
}
