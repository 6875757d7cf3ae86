//! The Ideal Aerosmith single-axis rate-table controller (the 1270VS), on a serial line (9600 8N1) or the
//! same bytes through a serial-to-Ethernet converter.
//!
//! What public host programs show (actigraph/RateTableSweepGUI, see `docs/src/hardware/serial-tcp-spi.md`): a
//! command is three letters and a number without a space (`VEL100`, `MOV90`, `ACL50`, `JOG10`), ended by
//! CR; the controller answers with a reply line and a `>` prompt, and a `?` in the reply means an error.
//! Commands: `VEL` (the rate of a move), `MOV` (a move to a position), `ACL` (acceleration), `JOG`
//! (constant rate), `STA` (status), `STO` (stop), `HOM` (home), `ZER` (set the zero), `PPO` and `PVE`
//! (position and velocity read-back).
//!
//! **What no source settles, and how this driver copes** (said in the reference too):
//! - Where the reply ends and what comes around the prompt: the driver reads up to the `>` and takes the
//!   last non-empty line before it, so CR, CR LF, an echo of the command and a line end after the prompt
//!   all read the same.
//! - The status word's bits: ratectl reads bit 0 as servo on, bit 1 as moving and bit 2 as a fault, as its
//!   simulator sets them. Position and rate come from `PPO` and `PVE`; the acceleration is not read
//!   (reported 0).
//! - Servo off: no command is known. Opening the interlock is `STO`, which brakes to rest and holds there;
//!   the axis then reads Open (released: it does nothing until told to move again) whatever the servo bit.
//!   A move (`MOV` to the present position) closes it.
//! - No host watchdog, error queue or factory-limit query is known; the guardian covers a host that dies.
//!
//! Replies owed: every command is answered by a prompt, so the driver counts the prompts it is owed; a
//! reply that came after its request timed out or was dropped is read and thrown away by the next request.

use std::time::Duration;

use async_trait::async_trait;
use tokio::io::{AsyncRead, AsyncWrite};

use crate::acl::protocol;
use crate::error::{Error, Result};
use crate::line::LineLink;
use crate::table::{
    check_finite, check_positive, AxisSel, AxisState, FactoryLimits, Interlock, LimitMode, Mode, Table,
};

/// Serial settings of the example program and the 1270VS: 9600 8N1.
pub const DEFAULT_BAUD: u32 = 9600;

/// Status bits, as ratectl reads `STA` (see the module's documentation).
pub mod status {
    pub const SERVO_ON: u32 = 1;
    pub const MOVING: u32 = 2;
    pub const FAULT: u32 = 4;
}

/// The text of a reply: the last non-empty line before the prompt. `Err` carries a refusal (a `?`).
pub fn parse_reply(text: &str) -> std::result::Result<&str, &str> {
    let line = text
        .split(['\r', '\n'])
        .map(str::trim)
        .rfind(|l| !l.is_empty())
        .unwrap_or("");
    if line.contains('?') {
        Err(line)
    } else {
        Ok(line)
    }
}

/// A position in (−180, 180], as every ratectl table reports it.
fn wrap(deg: f64) -> f64 {
    let w = deg.rem_euclid(360.0);
    if w > 180.0 {
        w - 360.0
    } else {
        w
    }
}

/// [`Table`] over the Ideal Aerosmith protocol: one axis, axis 1.
#[derive(Debug)]
pub struct AerosmithTable<T> {
    link: LineLink<T>,
    /// Prompts still owed.
    owed: u32,
    /// What the axis was last told: Position (a move or a hold) or Rate (a jog).
    mode: Mode,
    position_rate_dps: f64,
    position_accel_dps2: f64,
    rate_accel_dps2: f64,
    /// The `VEL` and `ACL` last sent, not to send them again.
    sent_vel: Option<f64>,
    sent_acl: Option<f64>,
    /// Told to open its interlock (`STO`) and not told to move since: it reads Open.
    released: bool,
}

impl<T: AsyncRead + AsyncWrite + Unpin + Send> AerosmithTable<T> {
    /// Reads the status once, to know the controller answers.
    pub async fn open(io: T, reply_timeout: Duration) -> Result<Self> {
        let mut t = AerosmithTable {
            link: LineLink::new(io, reply_timeout, "Aerosmith"),
            owed: 0,
            mode: Mode::Off,
            // Until the controller sets its limits: slow.
            position_rate_dps: 10.0,
            position_accel_dps2: 10.0,
            rate_accel_dps2: 10.0,
            sent_vel: None,
            sent_acl: None,
            released: false,
        };
        let sta = t.status().await?;
        if sta & status::SERVO_ON != 0 {
            t.mode = Mode::Position;
        }
        Ok(t)
    }

    /// Sends one command and returns its reply (see [`parse_reply`]); a `?` is [`Error::Refused`].
    pub async fn request(&mut self, command: &str) -> Result<String> {
        if self.owed == 0 {
            self.link.discard_stale_input()?;
        }
        // Owed from the first byte sent: a command cut short by a cancellation may still be answered.
        self.owed += 1;
        self.link.send(command, b"\r").await?;
        loop {
            let text = self.link.read_reply(command, b">").await?;
            self.owed -= 1;
            if self.owed == 0 {
                return match parse_reply(&text) {
                    Ok(r) => Ok(r.to_string()),
                    Err(r) => Err(Error::Refused {
                        command: command.to_string(),
                        reply: r.to_string(),
                    }),
                };
            }
            tracing::warn!(command, reply = %text, "Aerosmith: dropped a late reply to an earlier command");
        }
    }

    async fn number(&mut self, command: &str) -> Result<f64> {
        let r = self.request(command).await?;
        r.parse::<f64>()
            .ok()
            .filter(|v| v.is_finite())
            .ok_or_else(|| protocol(command, &r, "expected a number"))
    }

    async fn status(&mut self) -> Result<u32> {
        let r = self.request("STA").await?;
        r.parse::<u32>()
            .map_err(|_| protocol("STA", &r, "expected a status number"))
    }

    /// Sends `VEL`/`ACL` when they differ from what the controller last took.
    async fn ensure(&mut self, vel: Option<f64>, acl: f64) -> Result<()> {
        if let Some(v) = vel.filter(|&v| self.sent_vel != Some(v)) {
            self.request(&format!("VEL{v}")).await?;
            self.sent_vel = Some(v);
        }
        if self.sent_acl != Some(acl) {
            self.request(&format!("ACL{acl}")).await?;
            self.sent_acl = Some(acl);
        }
        Ok(())
    }

    /// Brake to rest and hold (`STO`).
    async fn stop(&mut self) -> Result<()> {
        self.request("STO").await?;
        self.mode = Mode::Position;
        Ok(())
    }
}

fn check_axis(axis: u8) -> Result<()> {
    if axis == 1 {
        Ok(())
    } else {
        Err(Error::InvalidArgument(format!(
            "axis {axis} out of range: an Ideal Aerosmith table has one axis, axis 1"
        )))
    }
}

fn check_sel(axis: AxisSel) -> Result<()> {
    match axis {
        AxisSel::All => Ok(()),
        AxisSel::One(a) => check_axis(a),
    }
}

#[async_trait]
impl<T: AsyncRead + AsyncWrite + Unpin + Send> Table for AerosmithTable<T> {
    async fn identify(&mut self) -> Result<String> {
        let sta = self.status().await?;
        Ok(format!("Ideal Aerosmith controller, 1 axis (status {sta})"))
    }

    /// No command to clear a fault is known: nothing is sent.
    async fn reset_faults(&mut self) -> Result<()> {
        Ok(())
    }

    /// Closing holds the present position (`MOV` to it); opening is `STO` (see the module's documentation).
    async fn set_interlock(&mut self, axis: AxisSel, closed: bool) -> Result<()> {
        check_sel(axis)?;
        if !closed {
            self.stop().await?;
            self.released = true;
            return Ok(());
        }
        let p = self.number("PPO").await?;
        self.ensure(Some(self.position_rate_dps), self.position_accel_dps2)
            .await?;
        self.request(&format!("MOV{p}")).await?;
        self.mode = Mode::Position;
        self.released = false;
        Ok(())
    }

    async fn set_mode(&mut self, axis: AxisSel, mode: Mode) -> Result<()> {
        check_sel(axis)?;
        match mode {
            Mode::Position => self.stop().await,
            Mode::Off => {
                self.stop().await?;
                self.released = true;
                Ok(())
            }
            Mode::Rate => {
                self.ensure(None, self.rate_accel_dps2).await?;
                self.request("JOG0").await?;
                self.mode = Mode::Rate;
                self.released = false;
                Ok(())
            }
            Mode::Synthesis => Err(Error::InvalidArgument(
                "ratectl does not command the sine mode (SGO)".into(),
            )),
        }
    }

    async fn demand_position(&mut self, axis: u8, position_deg: f64) -> Result<()> {
        check_axis(axis)?;
        check_finite("position demand", position_deg)?;
        self.ensure(Some(self.position_rate_dps), self.position_accel_dps2)
            .await?;
        self.request(&format!("MOV{position_deg}")).await?;
        self.mode = Mode::Position;
        self.released = false;
        Ok(())
    }

    async fn demand_rate(&mut self, axis: u8, rate_dps: f64) -> Result<()> {
        check_axis(axis)?;
        check_finite("rate demand", rate_dps)?;
        self.ensure(None, self.rate_accel_dps2).await?;
        self.request(&format!("JOG{rate_dps}")).await?;
        self.mode = Mode::Rate;
        self.released = false;
        Ok(())
    }

    /// The position-mode rate is `VEL`, sent before the next move; the rate mode's is the jog rate itself,
    /// which the controller's safety layer bounds.
    async fn set_rate_limit(&mut self, mode: LimitMode, axis: AxisSel, rate_dps: f64) -> Result<()> {
        check_sel(axis)?;
        check_positive("rate limit", rate_dps)?;
        if mode == LimitMode::Position {
            self.position_rate_dps = rate_dps;
        }
        Ok(())
    }

    /// `ACL`, sent before the next move or jog with the limit of its mode.
    async fn set_accel_limit(&mut self, mode: LimitMode, axis: AxisSel, accel_dps2: f64) -> Result<()> {
        check_sel(axis)?;
        check_positive("acceleration limit", accel_dps2)?;
        match mode {
            LimitMode::Position => self.position_accel_dps2 = accel_dps2,
            LimitMode::Rate => self.rate_accel_dps2 = accel_dps2,
        }
        Ok(())
    }

    async fn set_watchdog_ms(&mut self, ms: u32) -> Result<()> {
        tracing::warn!(
            ms,
            "Ideal Aerosmith: no host watchdog is known: a host that dies leaves the table doing what it was last told"
        );
        Ok(())
    }

    /// `PPO`, `PVE` and `STA`; axes 2 and 3, which the table has not, read at rest with the interlock open.
    async fn read_state(&mut self) -> Result<[AxisState; 3]> {
        let position_deg = wrap(self.number("PPO").await?);
        let rate_dps = self.number("PVE").await?;
        let sta = self.status().await?;
        let interlock = if sta & status::FAULT != 0 {
            Interlock::Fault
        } else if sta & status::SERVO_ON != 0 && !self.released {
            Interlock::Close
        } else {
            Interlock::Open
        };
        let mode = if interlock == Interlock::Close {
            self.mode
        } else {
            Mode::Off
        };
        let mut out = [AxisState::AT_REST_OPEN; 3];
        out[0] = AxisState {
            position_deg,
            rate_dps,
            accel_dps2: 0.0,
            mode,
            interlock,
        };
        Ok(out)
    }

    async fn axis_count(&mut self) -> Result<u8> {
        Ok(1)
    }

    async fn pop_error(&mut self) -> Result<Option<(u32, String)>> {
        Ok(None)
    }

    async fn factory_limits(&mut self) -> Result<Option<[FactoryLimits; 3]>> {
        Ok(None)
    }

    async fn set_lockout(&mut self, _on: bool) -> Result<()> {
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tokio::io::{AsyncReadExt, AsyncWriteExt, DuplexStream};

    /// Reads one CR-ended command from the fake controller's side.
    async fn read_command(s: &mut DuplexStream) -> String {
        let mut line = Vec::new();
        let mut b = [0u8; 1];
        loop {
            s.read_exact(&mut b).await.unwrap();
            if b[0] == b'\r' {
                return String::from_utf8(line).unwrap();
            }
            line.push(b[0]);
        }
    }

    /// Scripted controller: checks each command and answers with the scripted bytes, cut in two.
    fn serve(mut s: DuplexStream, script: Vec<(&'static str, &'static str)>) -> tokio::task::JoinHandle<DuplexStream> {
        tokio::spawn(async move {
            for (want, reply) in script {
                assert_eq!(read_command(&mut s).await, want);
                let (a, b) = reply.as_bytes().split_at(reply.len() / 2);
                s.write_all(a).await.unwrap();
                tokio::task::yield_now().await;
                s.write_all(b).await.unwrap();
            }
            s
        })
    }

    async fn opened(
        script: Vec<(&'static str, &'static str)>,
    ) -> (AerosmithTable<DuplexStream>, tokio::task::JoinHandle<DuplexStream>) {
        let (c, s) = tokio::io::duplex(4096);
        let server = serve(s, [("STA", "0\r\n>")].into_iter().chain(script).collect());
        (AerosmithTable::open(c, Duration::from_secs(1)).await.unwrap(), server)
    }

    #[test]
    fn replies_read_the_same_whatever_surrounds_the_prompt() {
        for text in ["12.5\r\n", "12.5\r", "\r\n12.5\r\n", "PPO\r\n12.5\r\n", "  12.5  "] {
            assert_eq!(parse_reply(text), Ok("12.5"), "{text:?}");
        }
        assert_eq!(parse_reply("\r\n"), Ok(""));
        assert_eq!(parse_reply("?OUT OF RANGE\r\n"), Err("?OUT OF RANGE"));
        assert_eq!(
            (wrap(270.0), wrap(-180.0), wrap(180.0), wrap(359.5)),
            (-90.0, 180.0, 180.0, -0.5)
        );
    }

    #[tokio::test]
    async fn moves_jogs_and_reads_send_the_commands_of_the_protocol() {
        let (mut t, server) = opened(vec![
            ("PPO", "\r\n370.25\r\n>"),
            ("VEL20", "\r\n>"),
            ("ACL40", "\r\n>"),
            ("MOV370.25", "\r\n>"),
            ("ACL5", "\r>"),
            ("JOG0", "\r>"),
            ("JOG-12.5", "\r>"),
            ("PPO", "10.5\r>"),
            ("PVE", "-12.5\r>"),
            ("STA", "3\r>"),
            ("ACL40", "\r>"),
            ("MOV-90", "\r>"),
            ("STO", "\r\n>\r\n"),
            ("PPO", "-90\r\n>"),
            ("PVE", "0\r\n>"),
            ("STA", "1\r\n>"),
        ])
        .await;
        t.set_rate_limit(LimitMode::Position, AxisSel::All, 20.0).await.unwrap();
        t.set_accel_limit(LimitMode::Position, AxisSel::One(1), 40.0)
            .await
            .unwrap();
        t.set_accel_limit(LimitMode::Rate, AxisSel::All, 5.0).await.unwrap();
        t.set_interlock(AxisSel::All, true).await.unwrap();
        // The mode change itself jogs at zero with the acceleration last sent.
        t.set_mode(AxisSel::One(1), Mode::Rate).await.unwrap();
        t.demand_rate(1, -12.5).await.unwrap();
        let st = t.read_state().await.unwrap();
        assert_eq!(
            (st[0].position_deg, st[0].rate_dps, st[0].mode, st[0].interlock),
            (10.5, -12.5, Mode::Rate, Interlock::Close)
        );
        assert_eq!(st[1], AxisState::AT_REST_OPEN);
        t.demand_position(1, -90.0).await.unwrap();
        t.set_interlock(AxisSel::All, false).await.unwrap();
        let st = t.read_state().await.unwrap();
        assert_eq!(
            (st[0].position_deg, st[0].rate_dps, st[0].mode, st[0].interlock),
            (-90.0, 0.0, Mode::Off, Interlock::Open),
            "released by the stop, though the servo holds (status 1)"
        );
        server.await.unwrap();
    }

    #[tokio::test(start_paused = true)]
    async fn a_missing_prompt_times_out_and_its_late_reply_is_not_the_next() {
        let (mut t, server) = opened(vec![]).await;
        let mut s = server.await.unwrap();
        let controller = tokio::spawn(async move {
            assert_eq!(read_command(&mut s).await, "PPO");
            // The value, and no prompt until after the timeout.
            s.write_all(b"1.5\r\n").await.unwrap();
            tokio::time::sleep(Duration::from_secs(2)).await;
            s.write_all(b">").await.unwrap();
            assert_eq!(read_command(&mut s).await, "PPO");
            s.write_all(b"2.5\r\n>").await.unwrap();
            s
        });
        let e = t.request("PPO").await.unwrap_err();
        assert!(
            matches!(e, Error::Timeout { .. }) && e.to_string().contains("1.5"),
            "{e}"
        );
        tokio::time::sleep(Duration::from_secs(3)).await;
        assert_eq!(t.number("PPO").await.unwrap(), 2.5);
        drop(controller.await.unwrap());
        assert!(matches!(t.request("STA").await, Err(Error::Disconnected)));
    }

    #[tokio::test]
    async fn refusals_garbage_and_bad_arguments_name_the_problem() {
        let (mut t, server) = opened(vec![
            ("ACL10", "\r\n>"),
            ("JOG0", "?NOT READY\r\n>"),
            ("PPO", "12,5 deg\r\n>"),
            ("STA", "busy\r\n>"),
        ])
        .await;
        let e = t.set_mode(AxisSel::All, Mode::Rate).await.unwrap_err();
        assert!(
            matches!(e, Error::Refused { .. }) && e.to_string().contains("?NOT READY"),
            "{e}"
        );
        // ACL went out before the refused jog and is not sent again.
        let e = t.read_state().await.unwrap_err().to_string();
        assert!(
            e.contains("PPO") && e.contains("expected a number") && e.contains("12,5 deg"),
            "{e}"
        );
        let e = t.identify().await.unwrap_err().to_string();
        assert!(e.contains("expected a status number"), "{e}");
        assert!(matches!(t.demand_rate(2, 1.0).await, Err(Error::InvalidArgument(_))));
        assert!(matches!(
            t.set_interlock(AxisSel::One(3), true).await,
            Err(Error::InvalidArgument(_))
        ));
        assert!(matches!(
            t.demand_position(1, f64::INFINITY).await,
            Err(Error::InvalidArgument(_))
        ));
        assert!(matches!(
            t.set_accel_limit(LimitMode::Rate, AxisSel::All, 0.0).await,
            Err(Error::InvalidArgument(_))
        ));
        drop(server.await.unwrap());
    }
}
