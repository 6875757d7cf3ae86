//! The Ideal Aerosmith single-axis controller's protocol, as the simulated table speaks it on axis 1 (the
//! host side is `ratectl_drivers::aerosmith`, whose documentation gives the sources and what they leave
//! open).
//!
//! A command is three letters and, for some, a number without a space (`VEL100`, `MOV-90`), in any case,
//! ended by CR (or LF, or CR LF). Every command is answered by its reply line, then the prompt:
//! `<reply>\r\n>\r\n`. A refused command's reply starts with `?`.
//!
//! Commands: `VEL<deg/s>` (the rate of moves), `ACL<deg/s²>` (acceleration, of moves and jogs), `MOV<deg>`
//! (move there), `RMO<deg>` (move by), `JOG<deg/s>` (constant rate), `STO` (brake to rest and hold),
//! `HOM` (move to 0), `ZER<deg>` (the present position reads as that from now on), `PPO` (position, in
//! (−180, 180]), `PVE` (rate), `STA` (status: 1 servo on, 2 moving, 4 fault latched), `MCO<deg>` (1 when at
//! rest within that of the move's target, else 0). A move or a jog turns the servo on.

use crate::protocol::quoted;
use crate::table::{Interlock, LimitKind, LimitSet, Mode, Table, TableError};
use ratectl_drivers::aerosmith::status;
use ratectl_procedures::geometry::frames::wrap_deg;

/// The protocol state shared by every connection.
#[derive(Debug, Default)]
pub struct AerosmithServer {
    /// Table position of the protocol's zero (`ZER`).
    zero_deg: f64,
    /// The last move's target, in the protocol's degrees.
    target_deg: f64,
}

const AXIS: u8 = 1;

impl AerosmithServer {
    pub fn new() -> Self {
        Self::default()
    }

    /// Runs one command (without its end) and returns the whole answer: reply line and prompt.
    pub fn handle_line(&mut self, table: &mut Table, line: &str) -> String {
        let reply = match self.execute(table, line.trim()) {
            Ok(r) => r,
            Err(e) => {
                tracing::debug!(line, error = %e, "Aerosmith refusal");
                format!("?{e}")
            }
        };
        format!("{reply}\r\n>\r\n")
    }

    /// Servo on, in `mode`.
    fn servo(table: &mut Table, mode: Mode) -> Result<(), TableError> {
        if table.axis(AXIS).expect("axis 1").interlock != Interlock::Close {
            table.interlock_close(AXIS)?;
        }
        table.set_mode(AXIS, mode)
    }

    fn execute(&mut self, table: &mut Table, cmd: &str) -> Result<String, String> {
        if !cmd.is_ascii() || cmd.len() < 3 {
            return Err(format!("UNKNOWN COMMAND {}", quoted(cmd)));
        }
        let (mnemonic, arg) = cmd.split_at(3);
        let mnemonic = mnemonic.to_ascii_uppercase();
        let arg = arg.trim();
        let number = || -> Result<f64, String> {
            arg.parse::<f64>()
                .ok()
                .filter(|v| v.is_finite())
                .ok_or_else(|| format!("BAD NUMBER {}", quoted(arg)))
        };
        let none = || -> Result<(), String> {
            if arg.is_empty() {
                Ok(())
            } else {
                Err(format!("{mnemonic} TAKES NO NUMBER"))
            }
        };
        let tab = |e: TableError| e.to_string().to_ascii_uppercase();
        let s = table.axis(AXIS).expect("axis 1");
        match mnemonic.as_str() {
            "VEL" => {
                table
                    .set_limit(AXIS, LimitSet::Position, LimitKind::Rate, number()?)
                    .map_err(tab)?;
            }
            "ACL" => {
                let a = number()?;
                table
                    .set_limit(AXIS, LimitSet::Position, LimitKind::Acceleration, a)
                    .map_err(tab)?;
                table
                    .set_limit(AXIS, LimitSet::Rate, LimitKind::Acceleration, a)
                    .map_err(tab)?;
            }
            "MOV" | "RMO" | "HOM" => {
                let to = match mnemonic.as_str() {
                    "MOV" => number()?,
                    "RMO" => self.target_deg + number()?,
                    _ => none().map(|()| 0.0)?,
                };
                Self::servo(table, Mode::Position).map_err(tab)?;
                table.demand_position(AXIS, to + self.zero_deg).map_err(tab)?;
                self.target_deg = to;
            }
            "JOG" => {
                let r = number()?;
                Self::servo(table, Mode::Rate).map_err(tab)?;
                table.demand_rate(AXIS, r).map_err(tab)?;
            }
            "STO" => {
                none()?;
                table.stop_and_hold(AXIS).map_err(tab)?;
                self.target_deg = wrap_deg(s.position_deg - self.zero_deg);
            }
            "ZER" => {
                // The present position reads as the number from now on.
                self.zero_deg = s.position_deg - number()?;
            }
            "PPO" => {
                none()?;
                return Ok(format!("{}", wrap_deg(s.position_deg - self.zero_deg)));
            }
            "PVE" => {
                none()?;
                return Ok(format!("{}", s.rate_dps));
            }
            "STA" => {
                none()?;
                let mut sta = 0;
                if s.interlock == Interlock::Close {
                    sta |= status::SERVO_ON;
                }
                if s.rate_dps != 0.0 {
                    sta |= status::MOVING;
                }
                if s.interlock == Interlock::Fault {
                    sta |= status::FAULT;
                }
                return Ok(sta.to_string());
            }
            "MCO" => {
                let tol = number()?;
                let done = s.rate_dps == 0.0 && wrap_deg(s.position_deg - self.zero_deg - self.target_deg).abs() <= tol;
                return Ok(u8::from(done).to_string());
            }
            _ => return Err(format!("UNKNOWN COMMAND {}", quoted(cmd))),
        }
        Ok(String::new())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::table::TableConfig;

    fn step(table: &mut Table, seconds: f64) {
        for _ in 0..(seconds * 1000.0) as usize {
            table.step(0.001);
        }
    }

    #[test]
    fn moves_jogs_stops_and_reads_back() {
        let (mut s, mut t) = (
            AerosmithServer::new(),
            Table::new(&TableConfig {
                axes: 1,
                ..Default::default()
            }),
        );
        let mut say = |t: &mut Table, c: &str| s.handle_line(t, c);
        assert_eq!(say(&mut t, "STA"), "0\r\n>\r\n");
        assert_eq!(say(&mut t, "VEL45"), "\r\n>\r\n");
        assert_eq!(say(&mut t, "acl90"), "\r\n>\r\n");
        assert_eq!(say(&mut t, "MOV-90"), "\r\n>\r\n");
        assert_eq!(say(&mut t, "STA"), "1\r\n>\r\n", "servo on, not moving yet");
        step(&mut t, 0.1);
        assert_eq!(say(&mut t, "STA"), "3\r\n>\r\n", "moving");
        assert_eq!(say(&mut t, "MCO0.01"), "0\r\n>\r\n");
        step(&mut t, 4.0);
        assert_eq!(say(&mut t, "PPO"), "-90\r\n>\r\n");
        assert_eq!(say(&mut t, "MCO0.01"), "1\r\n>\r\n");
        assert_eq!(say(&mut t, "ZER0"), "\r\n>\r\n");
        assert_eq!(say(&mut t, "PPO"), "0\r\n>\r\n", "the present position is the new zero");
        assert_eq!(say(&mut t, "JOG30"), "\r\n>\r\n");
        step(&mut t, 1.0);
        assert_eq!(say(&mut t, "PVE"), "30\r\n>\r\n");
        assert_eq!(say(&mut t, "STO"), "\r\n>\r\n");
        step(&mut t, 1.0);
        assert_eq!(say(&mut t, "PVE"), "0\r\n>\r\n");
        assert_eq!(t.axis(1).unwrap().mode, Mode::Position, "held");
        assert_eq!(say(&mut t, "HOM"), "\r\n>\r\n");
        step(&mut t, 3.0);
        assert_eq!(say(&mut t, "PPO"), "0\r\n>\r\n");
        assert_eq!(
            t.axis(1).unwrap().position_deg,
            -90.0,
            "the table itself is at the old -90"
        );
    }

    #[test]
    fn refusals_start_with_a_question_mark() {
        let (mut s, mut t) = (
            AerosmithServer::new(),
            Table::new(&TableConfig {
                axes: 1,
                ..Default::default()
            }),
        );
        for (cmd, says) in [
            ("XYZ", "?UNKNOWN COMMAND XYZ"),
            ("VE", "?UNKNOWN COMMAND VE"),
            ("VELfast", "?BAD NUMBER fast"),
            ("VEL-5", "?RATE LIMIT -5 OUT OF RANGE"),
            ("JOG1e6", "?RATE 1000000"),
            ("PPO5", "?PPO TAKES NO NUMBER"),
            ("MOVnan", "?BAD NUMBER nan"),
        ] {
            let r = s.handle_line(&mut t, cmd);
            assert!(r.starts_with(says) && r.ends_with("\r\n>\r\n"), "{cmd}: {r:?}");
        }
    }
}
