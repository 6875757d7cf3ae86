//! The rate table as the controller sees it: an object-safe async [`Table`] trait, its value types, and
//! [`AclTable`], the implementation that speaks ACL through an [`AclClient`].

use std::fmt;
use std::str::FromStr;

use async_trait::async_trait;
use serde::{Deserialize, Serialize};
use tokio::io::{AsyncRead, AsyncWrite};

use crate::acl::{parse_code_text, protocol, AclClient};
use crate::error::{Error, Result};

/// Number of axes: 1 = inner, 2 = middle, 3 = outer.
pub const AXES: u8 = 3;

/// Axis names, indexed by axis number − 1.
pub const AXIS_NAMES: [&str; 3] = ["inner", "middle", "outer"];

/// Servo mode of one axis.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Mode {
    Off,
    Position,
    Rate,
    /// A sinusoid about the position demand (ACL's `:Mode:Synthesis`). ratectl reads it from a table
    /// that is in it, and stops it, but never commands it: the safety layer refuses it.
    Synthesis,
}

/// Interlock state of one axis: closed means the servo may drive it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Interlock {
    Open,
    Close,
    Fault,
}

/// One axis (1..=3) or all of them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum AxisSel {
    One(u8),
    All,
}

/// Which limit set a limit command changes: the one used in position mode or in rate mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum LimitMode {
    Position,
    Rate,
}

/// Measured state of one axis.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AxisState {
    pub position_deg: f64,
    pub rate_dps: f64,
    pub accel_dps2: f64,
    pub mode: Mode,
    pub interlock: Interlock,
}

impl AxisState {
    /// At rest at zero, servo off, interlock open: where a state read starts before its fields are filled in.
    pub const AT_REST_OPEN: AxisState = AxisState {
        position_deg: 0.0,
        rate_dps: 0.0,
        accel_dps2: 0.0,
        mode: Mode::Off,
        interlock: Interlock::Open,
    };
}

impl fmt::Display for Mode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Mode::Off => "Off",
            Mode::Position => "Position",
            Mode::Rate => "Rate",
            Mode::Synthesis => "Synthesis",
        })
    }
}

impl FromStr for Mode {
    type Err = Error;
    /// Accepts the ACL words in any case, and the one-letter forms a real `:Mode?` answers (TM-8004 §4.7).
    fn from_str(s: &str) -> Result<Self> {
        match s.trim().to_ascii_lowercase().as_str() {
            "off" | "o" => Ok(Mode::Off),
            "position" | "p" | "pos" => Ok(Mode::Position),
            "rate" | "r" => Ok(Mode::Rate),
            "synthesis" | "s" | "synt" => Ok(Mode::Synthesis),
            _ => Err(Error::InvalidArgument(format!(
                "unknown mode `{s}`, expected Off, Position, Rate or Synthesis"
            ))),
        }
    }
}

impl fmt::Display for Interlock {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Interlock::Open => "Open",
            Interlock::Close => "Close",
            Interlock::Fault => "Fault",
        })
    }
}

impl FromStr for Interlock {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s.trim().to_ascii_lowercase().as_str() {
            "open" | "o" => Ok(Interlock::Open),
            "close" | "closed" | "c" => Ok(Interlock::Close),
            "fault" | "f" => Ok(Interlock::Fault),
            _ => Err(Error::InvalidArgument(format!(
                "unknown interlock state `{s}`, expected Open, Close or Fault"
            ))),
        }
    }
}

impl AxisSel {
    /// Checked constructor: `axis` must be 1..=3.
    pub fn one(axis: u8) -> Result<Self> {
        check_axis(axis)?;
        Ok(AxisSel::One(axis))
    }

    fn checked(self) -> Result<Self> {
        if let AxisSel::One(a) = self {
            check_axis(a)?;
        }
        Ok(self)
    }
}

impl fmt::Display for AxisSel {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            AxisSel::One(a) => write!(f, "{a}"),
            AxisSel::All => f.write_str("ALL"),
        }
    }
}

impl FromStr for AxisSel {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        let s = s.trim();
        if s.eq_ignore_ascii_case("all") {
            return Ok(AxisSel::All);
        }
        let axis = s
            .parse()
            .map_err(|_| Error::InvalidArgument(format!("bad axis `{s}`, expected 1, 2, 3 or ALL")))?;
        AxisSel::one(axis)
    }
}

impl LimitMode {
    /// The ACL letter for this limit set.
    pub fn letter(self) -> char {
        match self {
            LimitMode::Position => 'P',
            LimitMode::Rate => 'R',
        }
    }
}

impl fmt::Display for LimitMode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.letter())
    }
}

fn check_axis(axis: u8) -> Result<()> {
    if (1..=AXES).contains(&axis) {
        Ok(())
    } else {
        Err(Error::InvalidArgument(format!(
            "axis {axis} out of range, expected 1..=3"
        )))
    }
}

pub(crate) fn check_finite(what: &str, v: f64) -> Result<()> {
    if v.is_finite() {
        Ok(())
    } else {
        Err(Error::InvalidArgument(format!("{what} must be finite, got {v}")))
    }
}

/// A limit a driver holds itself (the table has no command for it): finite and above zero.
pub(crate) fn check_positive(what: &str, v: f64) -> Result<()> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(Error::InvalidArgument(format!(
            "{what} must be positive and finite, got {v}"
        )))
    }
}

/// A table's own limits for one axis, which no limit set on it may exceed: an ACUTROL's factory limits
/// (`:Limit:Absolute?`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FactoryLimits {
    pub rate_dps: f64,
    pub accel_dps2: f64,
}

/// The table, whatever is behind it. Object safe: the controller holds a `Box<dyn Table>`.
#[async_trait]
pub trait Table: Send {
    /// `*IDN?`: the table's identification string.
    async fn identify(&mut self) -> Result<String>;
    /// Clears latched faults (`:Interlock:Reset`).
    async fn reset_faults(&mut self) -> Result<()>;
    async fn set_interlock(&mut self, axis: AxisSel, closed: bool) -> Result<()>;
    async fn set_mode(&mut self, axis: AxisSel, mode: Mode) -> Result<()>;
    async fn demand_position(&mut self, axis: u8, position_deg: f64) -> Result<()>;
    async fn demand_rate(&mut self, axis: u8, rate_dps: f64) -> Result<()>;
    async fn set_rate_limit(&mut self, mode: LimitMode, axis: AxisSel, rate_dps: f64) -> Result<()>;
    async fn set_accel_limit(&mut self, mode: LimitMode, axis: AxisSel, accel_dps2: f64) -> Result<()>;
    /// Host watchdog: the table opens the interlocks if no command arrives for `ms` milliseconds.
    async fn set_watchdog_ms(&mut self, ms: u32) -> Result<()>;
    /// Position, rate, acceleration, mode and interlock of all axes, from one request so the values
    /// are from the same instant.
    async fn read_state(&mut self) -> Result<[AxisState; 3]>;
    /// Pops the oldest entry of the table's error queue; `None` when it is empty.
    async fn pop_error(&mut self) -> Result<Option<(u32, String)>>;
    /// The table's factory limits per axis, where it reports them (`None`: it does not).
    async fn factory_limits(&mut self) -> Result<Option<[FactoryLimits; 3]>>;
    /// Keeps the table's other interfaces (its operator panel) from commanding it while on
    /// (`:Utility:Lockout`); a table without such interfaces takes it as done.
    async fn set_lockout(&mut self, on: bool) -> Result<()>;
    /// How many axes the table has, 1 to 3, axis 1 the inner one (ACL's `:Query:System?`). An axis beyond
    /// it reads at rest at 0° with its interlock open in [`Table::read_state`], and takes no command.
    async fn axis_count(&mut self) -> Result<u8> {
        Ok(AXES)
    }
}

/// The reply to `:Query:System?`, `<count>,<first>,<last>`, as the axis count: axes numbered from 1.
pub fn parse_system_reply(reply: &str) -> Result<u8> {
    let v: Vec<Option<u8>> = reply.split(',').map(|f| f.trim().parse().ok()).collect();
    match v[..] {
        [Some(n @ 1..=AXES), Some(1), Some(last)] if last == n => Ok(n),
        _ => Err(protocol(
            ":Query:System?",
            reply,
            "expected <count>,<first>,<last> for a table of 1 to 3 axes numbered from 1 (e.g. 3,1,3)",
        )),
    }
}

/// The chained query behind [`Table::read_state`] on a table of three axes.
pub const READ_STATE_COMMAND: &str = ":R:V? 1;:R:V? 2;:R:V? 3;:M? 1;:M? 2;:M? 3;:I? 1;:I? 2;:I? 3";

/// The chained query behind [`Table::read_state`] on a table of `axes` axes: vectors, modes, interlocks.
pub fn read_state_command(axes: u8) -> String {
    let each = |q: &str| (1..=axes).map(|a| format!(":{q}? {a}")).collect::<Vec<_>>().join(";");
    format!("{};{};{}", each("R:V"), each("M"), each("I"))
}

/// [`Table`] over ACL.
#[derive(Debug)]
pub struct AclTable<T> {
    acl: AclClient<T>,
    /// The axis count, once `:Query:System?` gave it.
    axes: Option<u8>,
}

impl<T: AsyncRead + AsyncWrite + Unpin + Send> AclTable<T> {
    pub fn new(acl: AclClient<T>) -> Self {
        AclTable { acl, axes: None }
    }

    pub fn client(&mut self) -> &mut AclClient<T> {
        &mut self.acl
    }

    pub fn into_client(self) -> AclClient<T> {
        self.acl
    }

    /// Sends a command whose only good answer is a success without data: an empty text (CR/LF), or `OK`.
    async fn command(&mut self, line: &str) -> Result<()> {
        let reply = self.acl.request(line).await?;
        if reply.is_empty() || reply.eq_ignore_ascii_case("ok") {
            Ok(())
        } else {
            Err(protocol(line, &reply, "expected OK"))
        }
    }
}

/// Parses the reply to [`READ_STATE_COMMAND`]: nine numbers, three modes, three interlock states.
pub fn parse_state_reply(reply: &str) -> Result<[AxisState; 3]> {
    parse_state_reply_of(reply, AXES)
}

/// Parses the reply to [`read_state_command`] for `axes` axes; the axes beyond read at rest, interlock open.
pub fn parse_state_reply_of(reply: &str, axes: u8) -> Result<[AxisState; 3]> {
    let command = read_state_command(axes);
    let bad = |what: String| protocol(&command, reply, &what);
    let n = usize::from(axes);
    let fields: Vec<&str> = reply.split(';').map(str::trim).collect();
    if fields.len() != 5 * n {
        return Err(bad(format!(
            "expected {} `;`-separated values, got {}",
            5 * n,
            fields.len()
        )));
    }
    let num = |i: usize| -> Result<f64> {
        fields[i]
            .parse::<f64>()
            .ok()
            .filter(|v| v.is_finite())
            .ok_or_else(|| bad(format!("value {} `{}` is not a number", i + 1, fields[i])))
    };
    let mut out = [AxisState::AT_REST_OPEN; 3];
    for (i, s) in out.iter_mut().enumerate().take(n) {
        s.position_deg = num(3 * i)?;
        s.rate_dps = num(3 * i + 1)?;
        s.accel_dps2 = num(3 * i + 2)?;
        s.mode = fields[3 * n + i]
            .parse()
            .map_err(|_| bad(format!("axis {} mode `{}` unknown", i + 1, fields[3 * n + i])))?;
        s.interlock = fields[4 * n + i]
            .parse()
            .map_err(|_| bad(format!("axis {} interlock `{}` unknown", i + 1, fields[4 * n + i])))?;
    }
    Ok(out)
}

#[async_trait]
impl<T: AsyncRead + AsyncWrite + Unpin + Send> Table for AclTable<T> {
    async fn identify(&mut self) -> Result<String> {
        self.acl.request("*IDN?").await
    }

    async fn reset_faults(&mut self) -> Result<()> {
        self.command(":Interlock:Reset").await
    }

    async fn set_interlock(&mut self, axis: AxisSel, closed: bool) -> Result<()> {
        let axis = axis.checked()?;
        let verb = if closed { "Close" } else { "Open" };
        self.command(&format!(":Interlock:{verb} {axis}")).await
    }

    async fn set_mode(&mut self, axis: AxisSel, mode: Mode) -> Result<()> {
        let axis = axis.checked()?;
        self.command(&format!(":Mode {axis},{mode}")).await
    }

    async fn demand_position(&mut self, axis: u8, position_deg: f64) -> Result<()> {
        check_axis(axis)?;
        check_finite("position demand", position_deg)?;
        self.command(&format!(":Demand:Position {axis},{position_deg}")).await
    }

    async fn demand_rate(&mut self, axis: u8, rate_dps: f64) -> Result<()> {
        check_axis(axis)?;
        check_finite("rate demand", rate_dps)?;
        self.command(&format!(":Demand:Rate {axis},{rate_dps}")).await
    }

    async fn set_rate_limit(&mut self, mode: LimitMode, axis: AxisSel, rate_dps: f64) -> Result<()> {
        let axis = axis.checked()?;
        check_finite("rate limit", rate_dps)?;
        self.command(&format!(":Limit:Rate {mode},{axis},{rate_dps}")).await
    }

    async fn set_accel_limit(&mut self, mode: LimitMode, axis: AxisSel, accel_dps2: f64) -> Result<()> {
        let axis = axis.checked()?;
        check_finite("acceleration limit", accel_dps2)?;
        self.command(&format!(":Limit:Acceleration {mode},{axis},{accel_dps2}"))
            .await
    }

    /// `:Configure:Watchdog` is the simulator's: ACL has no host timeout, and a real ACUTROL refuses the
    /// command. A refusal is therefore a table without a host watchdog, said in a warning, not a failure.
    async fn set_watchdog_ms(&mut self, ms: u32) -> Result<()> {
        match self.command(&format!(":Configure:Watchdog {ms}")).await {
            Err(e @ Error::Acl { .. }) => {
                tracing::warn!(
                    "the table has no host watchdog ({e}): a host that dies leaves it doing what it was last told"
                );
                Ok(())
            }
            r => r,
        }
    }

    async fn read_state(&mut self) -> Result<[AxisState; 3]> {
        match self.axes {
            Some(n) if n < AXES => {
                let reply = self.acl.request(&read_state_command(n)).await?;
                parse_state_reply_of(&reply, n)
            }
            _ => {
                let reply = self.acl.request(READ_STATE_COMMAND).await?;
                parse_state_reply(&reply)
            }
        }
    }

    async fn axis_count(&mut self) -> Result<u8> {
        let reply = self.acl.request(":Query:System?").await?;
        let n = parse_system_reply(&reply)?;
        self.axes = Some(n);
        Ok(n)
    }

    /// The axes the table has not are given no limit.
    async fn factory_limits(&mut self) -> Result<Option<[FactoryLimits; 3]>> {
        let n = usize::from(self.axis_count().await?);
        let mut out = [FactoryLimits {
            rate_dps: f64::INFINITY,
            accel_dps2: f64::INFINITY,
        }; 3];
        for (i, l) in out.iter_mut().enumerate().take(n) {
            let cmd = format!(":Limit:Absolute? {}", i + 1);
            let reply = self.acl.request(&cmd).await?;
            // Rate and acceleration first; a real controller goes on with jerk, position and trip limits.
            let v: Vec<Option<f64>> = reply.split(',').take(2).map(|f| f.trim().parse().ok()).collect();
            match v[..] {
                [Some(rate_dps), Some(accel_dps2)] if rate_dps > 0.0 && accel_dps2 > 0.0 => {
                    *l = FactoryLimits { rate_dps, accel_dps2 }
                }
                _ => {
                    return Err(protocol(
                        &cmd,
                        &reply,
                        "expected <rate limit>,<acceleration limit>,… (positive numbers)",
                    ))
                }
            }
        }
        Ok(Some(out))
    }

    async fn set_lockout(&mut self, on: bool) -> Result<()> {
        self.command(if on {
            ":Utility:Lockout ON"
        } else {
            ":Utility:Lockout OFF"
        })
        .await
    }

    async fn pop_error(&mut self) -> Result<Option<(u32, String)>> {
        const CMD: &str = ":Query:Error?";
        let reply = self.acl.request(CMD).await?;
        let (code, text) =
            parse_code_text(&reply).ok_or_else(|| protocol(CMD, &reply, "expected <code>,\"<text>\""))?;
        Ok((code != 0).then_some((code, text)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;
    use tokio::io::{AsyncBufReadExt, AsyncWriteExt, BufReader, DuplexStream};

    /// Scripted server: checks each request line exactly and answers with the scripted reply's text, framed
    /// as a success.
    fn serve(server: DuplexStream, script: Vec<(String, &'static str)>) -> tokio::task::JoinHandle<()> {
        tokio::spawn(async move {
            let mut server = BufReader::new(server);
            for (want, reply) in script {
                let mut got = String::new();
                server.read_line(&mut got).await.unwrap();
                assert_eq!(got, format!("{want}\n"));
                let reply = crate::acl::frame::encode(0, reply.as_bytes());
                server.get_mut().write_all(&reply).await.unwrap();
            }
        })
    }

    fn table() -> (AclTable<DuplexStream>, DuplexStream) {
        let (c, s) = tokio::io::duplex(4096);
        (AclTable::new(AclClient::new(c, Duration::from_secs(1))), s)
    }

    #[tokio::test]
    async fn commands_send_exact_lines() {
        let (mut t, s) = table();
        let ok = "\r\n";
        let server = serve(
            s,
            vec![
                ("*IDN?".into(), "Acutrol,Sim,0\r\n"),
                (":Interlock:Reset".into(), ok),
                (":Interlock:Close ALL".into(), ok),
                (":Interlock:Open 2".into(), ok),
                (":Mode 1,Rate".into(), ok),
                (":Mode ALL,Position".into(), ok),
                (":Demand:Position 3,-12.5".into(), ok),
                (":Demand:Rate 1,100".into(), ok),
                (":Limit:Rate R,ALL,500".into(), ok),
                (":Limit:Acceleration P,2,0.25".into(), ok),
                (":Configure:Watchdog 750".into(), ok),
                (":Query:Error?".into(), "0,\"No error\"\r\n"),
                (":Query:Error?".into(), "201,\"Interlock open\"\r\n"),
            ],
        );
        assert_eq!(t.identify().await.unwrap(), "Acutrol,Sim,0");
        t.reset_faults().await.unwrap();
        t.set_interlock(AxisSel::All, true).await.unwrap();
        t.set_interlock(AxisSel::One(2), false).await.unwrap();
        t.set_mode(AxisSel::One(1), Mode::Rate).await.unwrap();
        t.set_mode(AxisSel::All, Mode::Position).await.unwrap();
        t.demand_position(3, -12.5).await.unwrap();
        t.demand_rate(1, 100.0).await.unwrap();
        t.set_rate_limit(LimitMode::Rate, AxisSel::All, 500.0).await.unwrap();
        t.set_accel_limit(LimitMode::Position, AxisSel::One(2), 0.25)
            .await
            .unwrap();
        t.set_watchdog_ms(750).await.unwrap();
        assert_eq!(t.pop_error().await.unwrap(), None);
        assert_eq!(t.pop_error().await.unwrap(), Some((201, "Interlock open".to_string())));
        server.await.unwrap();
    }

    #[tokio::test]
    async fn read_state_parses_chained_reply() {
        let (mut t, s) = table();
        let server = serve(
            s,
            vec![(
                READ_STATE_COMMAND.into(),
                "10.5;0;0;-90;100.25;-3.5e1;0.001;0;0;Position;RATE;off;Close;Close;Open\r\n",
            )],
        );
        let st = t.read_state().await.unwrap();
        assert_eq!(st[0].position_deg, 10.5);
        assert_eq!(st[1].position_deg, -90.0);
        assert_eq!(st[1].rate_dps, 100.25);
        assert_eq!(st[1].accel_dps2, -35.0);
        assert_eq!(st[2].position_deg, 0.001);
        assert_eq!(
            [st[0].mode, st[1].mode, st[2].mode],
            [Mode::Position, Mode::Rate, Mode::Off]
        );
        assert_eq!(
            [st[0].interlock, st[1].interlock, st[2].interlock],
            [Interlock::Close, Interlock::Close, Interlock::Open]
        );
        server.await.unwrap();
    }

    #[tokio::test]
    async fn factory_limits_lockout_and_a_refused_watchdog() {
        let (mut t, s) = table();
        let (c2, s2) = tokio::io::duplex(4096);
        let server = serve(
            s,
            vec![
                (":Query:System?".into(), "3,1,3\r\n"),
                (":Limit:Absolute? 1".into(), "1000,8300,50000,-1e6,1e6,1100,10\r\n"),
                (":Limit:Absolute? 2".into(), "500,1000\r\n"),
                (":Limit:Absolute? 3".into(), " 250.5, 400\r\n"),
                (":Utility:Lockout ON".into(), "\r\n"),
                (":Utility:Lockout OFF".into(), "\r\n"),
            ],
        );
        let f = t.factory_limits().await.unwrap().unwrap();
        let l = |rate_dps, accel_dps2| FactoryLimits { rate_dps, accel_dps2 };
        assert_eq!(f, [l(1000.0, 8300.0), l(500.0, 1000.0), l(250.5, 400.0)]);
        t.set_lockout(true).await.unwrap();
        t.set_lockout(false).await.unwrap();
        server.await.unwrap();

        // A system reply that does not add up, and a watchdog the controller refuses (as a real ACUTROL does).
        let mut t2 = AclTable::new(AclClient::new(c2, Duration::from_secs(1)));
        let server = tokio::spawn(async move {
            let mut server = BufReader::new(s2);
            for reply in [
                crate::acl::frame::encode(0, b"2,1,3\r\n"),
                crate::acl::frame::encode(100, b"unknown command\r\n"),
            ] {
                let mut got = String::new();
                server.read_line(&mut got).await.unwrap();
                server.get_mut().write_all(&reply).await.unwrap();
            }
        });
        let e = t2.factory_limits().await.unwrap_err().to_string();
        assert!(e.contains("1 to 3 axes") && e.contains("2,1,3"), "{e}");
        t2.set_watchdog_ms(500).await.unwrap();
        server.await.unwrap();
    }

    #[test]
    fn a_table_with_fewer_axes_reads_its_own() {
        assert_eq!(read_state_command(3), READ_STATE_COMMAND);
        assert_eq!(read_state_command(1), ":R:V? 1;:M? 1;:I? 1");
        let st = parse_state_reply_of("10;20;0;Rate;Close", 1).unwrap();
        assert_eq!(
            (st[0].position_deg, st[0].rate_dps, st[0].mode),
            (10.0, 20.0, Mode::Rate)
        );
        assert_eq!(st[1], AxisState::AT_REST_OPEN);
        let e = parse_state_reply_of("10;20;0;Rate", 1).unwrap_err().to_string();
        assert!(e.contains("expected 5") && e.contains(":R:V? 1;:M? 1;:I? 1"), "{e}");
    }

    #[test]
    fn system_replies_give_the_axis_count() {
        assert_eq!(parse_system_reply("3,1,3").unwrap(), 3);
        assert_eq!(parse_system_reply(" 1, 1, 1").unwrap(), 1);
        assert_eq!(parse_system_reply("2,1,2").unwrap(), 2);
        for bad in ["4,1,4", "0,1,0", "3,0,2", "3", "two,1,2", ""] {
            assert!(parse_system_reply(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn malformed_state_replies_name_the_problem() {
        let e = parse_state_reply("1;2;3").unwrap_err();
        assert!(e.to_string().contains("expected 15"), "{e}");
        assert!(e.to_string().contains(":R:V? 1"), "{e}");
        let e = parse_state_reply("1;2;x;4;5;6;7;8;9;Off;Off;Off;Open;Open;Open").unwrap_err();
        assert!(e.to_string().contains("value 3 `x`"), "{e}");
        let e = parse_state_reply("1;2;3;4;5;6;7;8;9;Off;Spin;Off;Open;Open;Open").unwrap_err();
        assert!(e.to_string().contains("axis 2 mode `Spin`"), "{e}");
    }

    #[tokio::test]
    async fn non_ok_reply_and_bad_arguments_are_errors() {
        let (mut t, s) = table();
        let server = serve(s, vec![(":Demand:Rate 2,1".into(), "maybe\r\n")]);
        let e = t.demand_rate(2, 1.0).await.unwrap_err();
        assert!(matches!(e, Error::Protocol { .. }), "{e:?}");
        server.await.unwrap();
        assert!(matches!(t.demand_rate(4, 1.0).await, Err(Error::InvalidArgument(_))));
        assert!(matches!(
            t.demand_position(1, f64::NAN).await,
            Err(Error::InvalidArgument(_))
        ));
        assert!(matches!(
            t.set_mode(AxisSel::One(0), Mode::Off).await,
            Err(Error::InvalidArgument(_))
        ));
    }

    #[test]
    fn words_round_trip() {
        for m in [Mode::Off, Mode::Position, Mode::Rate] {
            assert_eq!(m.to_string().parse::<Mode>().unwrap(), m);
        }
        for i in [Interlock::Open, Interlock::Close, Interlock::Fault] {
            assert_eq!(i.to_string().to_uppercase().parse::<Interlock>().unwrap(), i);
        }
        assert_eq!("all".parse::<AxisSel>().unwrap(), AxisSel::All);
        assert_eq!("3".parse::<AxisSel>().unwrap(), AxisSel::One(3));
        assert!("4".parse::<AxisSel>().is_err());
        assert!("Spin".parse::<Mode>().is_err());
    }
}
