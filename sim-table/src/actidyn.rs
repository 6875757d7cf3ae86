//! The Actidyn controller's protocol, as the simulated table speaks it (the host side is
//! `ratectl_drivers::actidyn`, whose documentation gives the sources and what they leave open).
//!
//! A line is one or more commands chained by `:`, each `MNEMONIC axis,args` (mnemonics in any case; the
//! axis a number, `&` for all, `0` for the controller itself). A query (`?` as the last argument) adds
//! its values to the line's reply; a line with queries is answered by one line, the count of values and
//! then the values, each after a comma and a space (`" 2, POS, OFF"`), ended by LF. A line without one is
//! not answered. A command that fails stops its line: it raises an alarm (kept until `ALC 0`, at most
//! [`MAX_ALARMS`]) and the line is answered by `ALM <text>` instead.
//!
//! Commands: `RMT 0` (remote), `LOC 0` (local), `USR 0,<level>,<code>` (log in: level 1 with code 1234, or
//! 2 with 4321, as the example program), `USR 0,?` (the level logged in, 0 for none), `ALC 0` (clear the
//! alarms and the latched faults), `MOD <ax>,OFF|1|POS|RAT|SIN|STP` (servo off, servo on holding,
//! position, rate, sine, stop and hold), `MOD <ax>,?` (`OFF`, `POS`, `RAT`, `SIN`, `STP`, or `FLT` for a
//! latched fault), `POS <ax>,<deg>,<deg/s>` (a move at that rate; the axis must be in POS), `POS <ax>,?`,
//! `RAT <ax>,<deg/s>,<deg/s²>` (in RAT), `RAT <ax>,?`, `SIN <ax>,<amp deg>,<Hz>,<phase deg>`, `RMS
//! <ax>,<amp slew deg/s>,<freq slew Hz/s>`, `PRV <ax>,?` (position, rate and acceleration per axis).
//! Commands that move the table need remote control and a login.

use std::collections::VecDeque;

use crate::oscillator::{FreqSlew, OscConfig, OscDemand};
use crate::protocol::quoted;
use crate::table::{Interlock, LimitKind, LimitSet, Mode, Table, TableError};

/// Alarms kept until `ALC 0`; the oldest goes when there are more.
pub const MAX_ALARMS: usize = 16;

/// The logins the simulated controller takes: (level, code).
const USERS: [(u8, &str); 2] = [(1, "1234"), (2, "4321")];

/// The protocol state shared by every connection.
#[derive(Debug, Default)]
pub struct ActidynServer {
    remote: bool,
    user_level: u8,
    alarms: VecDeque<String>,
    /// Axes told `MOD <ax>,STP`, which report `STP` until told another mode.
    stopping: [bool; 3],
}

/// Which axes a command addresses.
fn axes(table: &Table, field: &str) -> Result<Vec<u8>, String> {
    let n = table.axis_count();
    match field.trim() {
        "&" => Ok((1..=n).collect()),
        f => match f.parse::<u8>() {
            Ok(a) if (1..=n).contains(&a) => Ok(vec![a]),
            _ => Err(format!("bad axis `{f}`: this table has axes 1 to {n}, or & for all")),
        },
    }
}

fn num(field: &str) -> Result<f64, String> {
    field
        .trim()
        .parse::<f64>()
        .ok()
        .filter(|v| v.is_finite())
        .ok_or_else(|| format!("`{}` is not a number", field.trim()))
}

/// `{}` of f64: the shortest text that reads back to the same value.
fn value(v: f64) -> String {
    format!("{v}")
}

impl ActidynServer {
    pub fn new() -> Self {
        Self::default()
    }

    pub fn alarms(&self) -> &VecDeque<String> {
        &self.alarms
    }

    /// Runs one line (without its end) and returns the reply to send, LF included; empty for none.
    pub fn handle_line(&mut self, table: &mut Table, line: &str) -> String {
        let mut values = Vec::new();
        let mut queried = false;
        for cmd in line.split(':').map(str::trim).filter(|c| !c.is_empty()) {
            match self.execute(table, cmd) {
                Ok(Some(v)) => {
                    queried = true;
                    values.extend(v);
                }
                Ok(None) => {}
                Err(e) => {
                    let text = format!("{}: {e}", quoted(cmd));
                    tracing::debug!(line, alarm = %text, "Actidyn alarm");
                    if self.alarms.len() == MAX_ALARMS {
                        self.alarms.pop_front();
                    }
                    self.alarms.push_back(text.clone());
                    return format!("ALM {text}\n");
                }
            }
        }
        if !queried {
            return String::new();
        }
        let mut out = format!(" {}", values.len());
        for v in &values {
            out.push_str(", ");
            out.push_str(v);
        }
        out.push('\n');
        out
    }

    fn may_move(&self) -> Result<(), String> {
        if !self.remote {
            return Err("not in remote control (RMT 0)".into());
        }
        if self.user_level == 0 {
            return Err("no user logged in (USR 0,<level>,<code>)".into());
        }
        Ok(())
    }

    fn mode_word(&self, table: &Table, a: u8) -> String {
        let s = table.axis(a).expect("a checked axis");
        let w = match (s.interlock, s.mode) {
            (Interlock::Fault, _) => "FLT",
            (Interlock::Open, _) | (_, Mode::Off) => "OFF",
            _ if self.stopping[usize::from(a - 1)] => "STP",
            (_, Mode::Position) => "POS",
            (_, Mode::Rate) => "RAT",
            (_, Mode::Synthesis) => "SIN",
        };
        w.to_string()
    }

    /// One command: `Ok(Some(values))` for a query.
    fn execute(&mut self, table: &mut Table, cmd: &str) -> Result<Option<Vec<String>>, String> {
        if !cmd.is_ascii() {
            return Err("not ASCII (a corrupted byte?)".into());
        }
        let (mnemonic, rest) = cmd.split_once(' ').unwrap_or((cmd, ""));
        let args: Vec<&str> = rest.split(',').map(str::trim).collect();
        let query = args.last() == Some(&"?");
        let mnemonic = mnemonic.to_ascii_uppercase();
        let tab = |e: TableError| e.to_string();
        let arity = |n: usize| -> Result<(), String> {
            if args.len() == n {
                Ok(())
            } else {
                Err(format!("expected {n} field(s) after {mnemonic}, got {}", args.len()))
            }
        };
        let controller = || -> Result<(), String> {
            if args.first() == Some(&"0") {
                Ok(())
            } else {
                Err(format!("{mnemonic} addresses the controller: axis 0"))
            }
        };
        match (mnemonic.as_str(), query) {
            ("RMT", false) => {
                arity(1)?;
                controller()?;
                self.remote = true;
                Ok(None)
            }
            ("RMT", true) => {
                arity(2)?;
                controller()?;
                Ok(Some(vec![u8::from(self.remote).to_string()]))
            }
            ("LOC", false) => {
                arity(1)?;
                controller()?;
                self.remote = false;
                Ok(None)
            }
            ("USR", false) => {
                arity(3)?;
                controller()?;
                let level: u8 = args[1].parse().map_err(|_| format!("bad user level `{}`", args[1]))?;
                if !USERS.contains(&(level, args[2])) {
                    self.user_level = 0;
                    return Err(format!("wrong code for user level {level}"));
                }
                self.user_level = level;
                Ok(None)
            }
            ("USR", true) => {
                arity(2)?;
                controller()?;
                Ok(Some(vec![self.user_level.to_string()]))
            }
            ("ALC", false) => {
                arity(1)?;
                controller()?;
                self.alarms.clear();
                table.reset();
                Ok(None)
            }
            ("MOD", true) => {
                arity(2)?;
                Ok(Some(
                    axes(table, args[0])?
                        .into_iter()
                        .map(|a| self.mode_word(table, a))
                        .collect(),
                ))
            }
            ("PRV", true) => {
                arity(2)?;
                let mut v = Vec::new();
                for a in axes(table, args[0])? {
                    let s = table.axis(a).expect("a checked axis");
                    v.extend([s.position_deg, s.rate_dps, s.accel_dps2].map(value));
                }
                Ok(Some(v))
            }
            ("POS", true) | ("RAT", true) => {
                arity(2)?;
                let v = axes(table, args[0])?.into_iter().map(|a| {
                    let s = table.axis(a).expect("a checked axis");
                    value(if mnemonic == "POS" { s.position_deg } else { s.rate_dps })
                });
                Ok(Some(v.collect()))
            }
            ("MOD", false) => {
                arity(2)?;
                let word = args[1].to_ascii_uppercase();
                let list = axes(table, args[0])?;
                if word != "OFF" {
                    self.may_move()?;
                }
                for a in list {
                    let i = usize::from(a - 1);
                    let open = table.axis(a).expect("a checked axis").interlock != Interlock::Close;
                    match word.as_str() {
                        "OFF" | "0" => table.interlock_open(a).map_err(tab)?,
                        "1" | "ON" => table.interlock_close(a).map_err(tab)?,
                        "POS" | "RAT" | "SIN" | "STP" if open => {
                            return Err(format!("axis {a}: servo off (MOD {a},1 first)"));
                        }
                        "POS" => table.set_mode(a, Mode::Position).map_err(tab)?,
                        "RAT" => table.set_mode(a, Mode::Rate).map_err(tab)?,
                        "SIN" => table.set_mode(a, Mode::Synthesis).map_err(tab)?,
                        "STP" => table.stop_and_hold(a).map_err(tab)?,
                        w => return Err(format!("unknown mode `{w}`, expected OFF, 1, POS, RAT, SIN or STP")),
                    }
                    self.stopping[i] = word == "STP";
                }
                Ok(None)
            }
            ("POS", false) | ("RAT", false) => {
                arity(3)?;
                self.may_move()?;
                let list = axes(table, args[0])?;
                let (demand, limit) = (num(args[1])?, num(args[2])?);
                for a in list {
                    if mnemonic == "POS" {
                        table
                            .set_limit(a, LimitSet::Position, LimitKind::Rate, limit)
                            .map_err(tab)?;
                        table.demand_position(a, demand).map_err(tab)?;
                    } else {
                        table
                            .set_limit(a, LimitSet::Rate, LimitKind::Acceleration, limit)
                            .map_err(tab)?;
                        table.demand_rate(a, demand).map_err(tab)?;
                    }
                }
                Ok(None)
            }
            ("SIN", false) => {
                arity(4)?;
                self.may_move()?;
                let demand = OscDemand {
                    amplitude_deg: num(args[1])?,
                    frequency_hz: num(args[2])?,
                    phase_deg: num(args[3])?,
                };
                for a in axes(table, args[0])? {
                    table.demand_oscillator(a, demand).map_err(tab)?;
                }
                Ok(None)
            }
            ("RMS", false) => {
                arity(3)?;
                self.may_move()?;
                let config = OscConfig {
                    amp_slew_dps: num(args[1])?,
                    freq_slew: num(args[2])?,
                    freq_mode: FreqSlew::Linear,
                };
                for a in axes(table, args[0])? {
                    table.configure_oscillator(a, config).map_err(tab)?;
                }
                Ok(None)
            }
            (m, q) => Err(format!("unknown {} `{m}`", if q { "query" } else { "command" })),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::table::TableConfig;

    fn run(server: &mut ActidynServer, table: &mut Table, line: &str) -> String {
        server.handle_line(table, line)
    }

    fn step(table: &mut Table, seconds: f64) {
        for _ in 0..(seconds * 1000.0) as usize {
            table.step(0.001);
        }
    }

    #[test]
    fn a_session_moves_the_table_and_reads_it_back() {
        let (mut s, mut t) = (ActidynServer::new(), Table::new(&TableConfig::default()));
        assert_eq!(run(&mut s, &mut t, "MOD &,?"), " 3, OFF, OFF, OFF\n");
        // No remote, no login: refused, with an alarm.
        assert!(run(&mut s, &mut t, "MOD 1,1").starts_with("ALM MOD 1,1: not in remote"));
        assert_eq!(run(&mut s, &mut t, "RMT 0"), "");
        assert!(run(&mut s, &mut t, "USR 0,1,9999").contains("wrong code"));
        assert_eq!(run(&mut s, &mut t, "USR 0,1,1234:USR 0,?"), " 1, 1\n");
        assert!(
            run(&mut s, &mut t, "POS 1,90,30").contains("not ready"),
            "a move with the servo off is refused"
        );
        assert_eq!(run(&mut s, &mut t, "MOD &,1"), "");
        assert_eq!(
            run(&mut s, &mut t, "MOD &,?"),
            " 3, POS, POS, POS\n",
            "servo on holds in position"
        );
        assert_eq!(run(&mut s, &mut t, "mod 1,pos:POS 1,90,30:MOD 2,RAT:RAT 2,-20,10"), "");
        step(&mut t, 6.0);
        assert_eq!(run(&mut s, &mut t, "MOD &,?:PRV 1,?"), " 6, POS, RAT, POS, 90, 0, 0\n");
        assert_eq!(run(&mut s, &mut t, "RAT 2,?"), " 1, -20\n");
        assert_eq!(t.limit(1, LimitSet::Position, LimitKind::Rate), Some(30.0));
        assert_eq!(t.limit(2, LimitSet::Rate, LimitKind::Acceleration), Some(10.0));
        // Stop: brakes and holds; STP until another mode.
        assert_eq!(run(&mut s, &mut t, "MOD 2,STP"), "");
        assert_eq!(run(&mut s, &mut t, "MOD 2,?"), " 1, STP\n");
        step(&mut t, 5.0);
        assert_eq!(t.axis(2).unwrap().rate_dps, 0.0);
        assert_eq!(run(&mut s, &mut t, "MOD &,OFF"), "");
        step(&mut t, 1.0);
        assert_eq!(run(&mut s, &mut t, "MOD &,?"), " 3, OFF, OFF, OFF\n");
        assert_eq!(s.alarms().len(), 3);
        assert_eq!(run(&mut s, &mut t, "ALC 0"), "");
        assert!(s.alarms().is_empty());
    }

    #[test]
    fn bad_lines_raise_an_alarm_and_run_nothing_after_the_failure() {
        let (mut s, mut t) = (
            ActidynServer::new(),
            Table::new(&TableConfig {
                axes: 2,
                ..Default::default()
            }),
        );
        run(&mut s, &mut t, "RMT 0:USR 0,2,4321");
        assert_eq!(run(&mut s, &mut t, "PRV &,?"), " 6, 0, 0, 0, 0, 0, 0\n", "two axes");
        for (line, says) in [
            ("MOD 3,1", "bad axis `3`"),
            ("MOD 1,SPIN", "unknown mode `SPIN`"),
            ("POS 1,x,10", "`x` is not a number"),
            ("POS 1,10", "expected 3 field(s)"),
            ("FRZ &,?", "unknown query `FRZ`"),
            ("RMT 1", "axis 0"),
            ("MOD 1,POS", "servo off"),
        ] {
            let r = run(&mut s, &mut t, line);
            assert!(r.starts_with("ALM ") && r.contains(says), "{line}: {r}");
        }
        // The failure stops the line: the servo-on after it is not run.
        assert!(run(&mut s, &mut t, "MOD 1,SPIN:MOD 1,1").starts_with("ALM"));
        assert_eq!(run(&mut s, &mut t, "MOD 1,?"), " 1, OFF\n");
        assert_eq!(s.alarms().len(), 8);
        for _ in 0..20 {
            run(&mut s, &mut t, "XYZ");
        }
        assert_eq!(s.alarms().len(), MAX_ALARMS);
    }
}
