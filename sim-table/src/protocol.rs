//! Which table controller the simulator is: the protocol its table link speaks, chosen with
//! `--table-protocol`, on the same pty and TCP transports whichever it is.
//!
//! - [`TableProtocol::Acutrol3000`]: ACL with binary reply headers ([`crate::acl`]), the default.
//! - [`TableProtocol::Actidyn`]: LF-ended `MNEMONIC axis,args` lines ([`crate::actidyn`]).
//! - [`TableProtocol::Aerosmith`]: CR-ended three-letter commands with a `>` prompt, one axis
//!   ([`crate::aerosmith`]).

use std::fmt;
use std::str::FromStr;
use std::time::Instant;

use crate::acl::AclServer;
use crate::actidyn::ActidynServer;
use crate::aerosmith::AerosmithServer;
use crate::table::Table;

/// The controller the simulated table is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum TableProtocol {
    #[default]
    Acutrol3000,
    Actidyn,
    Aerosmith,
}

impl TableProtocol {
    /// The axes a table of this controller has when none is asked for: the Ideal Aerosmith's is one.
    pub fn default_axes(self) -> u8 {
        match self {
            TableProtocol::Aerosmith => 1,
            _ => 3,
        }
    }

    /// Whether it drives a table of `axes` axes.
    pub fn check_axes(self, axes: u8) -> Result<(), String> {
        if self == TableProtocol::Aerosmith && axes != 1 {
            return Err(format!(
                "a table of {axes} axes: the Ideal Aerosmith protocol drives one axis (the 1270VS); no public \
                 source shows how it addresses more"
            ));
        }
        Ok(())
    }

    /// The URI scheme of ratectl's driver for it, over `transport` (`serial` or `tcp`).
    pub fn scheme(self, transport: &str) -> String {
        let service = match self {
            TableProtocol::Acutrol3000 => "acl",
            TableProtocol::Actidyn => "actidyn",
            TableProtocol::Aerosmith => "aerosmith",
        };
        format!("{service}+{transport}")
    }
}

impl fmt::Display for TableProtocol {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            TableProtocol::Acutrol3000 => "acutrol3000",
            TableProtocol::Actidyn => "actidyn",
            TableProtocol::Aerosmith => "aerosmith",
        })
    }
}

impl FromStr for TableProtocol {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s.to_ascii_lowercase().as_str() {
            "acutrol3000" | "acutrol" | "acl" => Ok(TableProtocol::Acutrol3000),
            "actidyn" => Ok(TableProtocol::Actidyn),
            "aerosmith" => Ok(TableProtocol::Aerosmith),
            _ => Err(format!(
                "unknown table protocol `{s}`, expected acutrol3000, actidyn or aerosmith"
            )),
        }
    }
}

/// A command as a reply may quote it: printable ASCII only (anything else, and the characters that frame a
/// reply, `>` and `?`, become `.`), at most 40 characters. A corrupted byte in a command must not become one
/// in the reply, nor a prompt.
pub fn quoted(command: &str) -> String {
    let mut q: String = command
        .chars()
        .take(40)
        .map(|c| {
            if c.is_ascii_graphic() && c != '>' && c != '?' || c == ' ' {
                c
            } else {
                '.'
            }
        })
        .collect();
    if command.chars().count() > 40 {
        q.push_str("...");
    }
    q
}

/// The protocol state shared by every connection to the table link.
#[derive(Debug)]
pub enum Server {
    Acl(AclServer),
    Actidyn(ActidynServer),
    Aerosmith(AerosmithServer),
}

impl Server {
    pub fn new(protocol: TableProtocol) -> Self {
        match protocol {
            TableProtocol::Acutrol3000 => Server::Acl(AclServer::new()),
            TableProtocol::Actidyn => Server::Actidyn(ActidynServer::new()),
            TableProtocol::Aerosmith => Server::Aerosmith(AerosmithServer::new()),
        }
    }

    /// The simulator's own host watchdog, which only its ACL has.
    pub fn check_watchdog(&mut self, table: &mut Table, now: Instant) {
        if let Server::Acl(acl) = self {
            acl.check_watchdog(table, now);
        }
    }

    /// Runs one line (without its end) at wall-clock `now` and returns the bytes to send back.
    /// `corrupt` may change the reply's text (an injected fault) before it is framed.
    pub fn handle_line(
        &mut self,
        table: &mut Table,
        line: &str,
        now: Instant,
        corrupt: impl FnOnce(&mut Vec<u8>),
    ) -> Vec<u8> {
        match self {
            Server::Acl(acl) => {
                let reply = acl.handle_line(table, line, now);
                // A corrupted byte lands in the text: one in the header would put the stream out of step,
                // which the driver's tests cover with bytes of their own.
                let mut text = reply.wire_text();
                corrupt(&mut text);
                ratectl_drivers::acl::frame::encode(reply.code, &text)
            }
            Server::Actidyn(s) => {
                let mut out = s.handle_line(table, line).into_bytes();
                corrupt(&mut out);
                out
            }
            Server::Aerosmith(s) => {
                let mut out = s.handle_line(table, line).into_bytes();
                corrupt(&mut out);
                out
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::quoted;

    #[test]
    fn a_quoted_command_is_printable_ascii_without_a_prompt() {
        assert_eq!(quoted("MOD 1,POS"), "MOD 1,POS");
        assert_eq!(quoted("X>Y?\u{fffd}\t"), "X.Y...");
        assert_eq!(quoted(&"A".repeat(50)), format!("{}...", "A".repeat(40)));
    }
}
