//! The live view: a run served to Foxglove (its WebSocket protocol) while it goes on, with the recording's
//! own channels, schemas and bytes. Read-only, loopback unless another address is given.

pub mod protocol;
mod server;

pub use server::LiveView;

use anyhow::{anyhow, Context as _, Result};
use std::net::{SocketAddr, ToSocketAddrs};

/// Where the live view listens unless told.
pub const DEFAULT_ADDR: &str = "127.0.0.1:8765";

#[derive(clap::Args, Debug, Clone, Default)]
pub struct LiveArgs {
    /// Serve the run live to Foxglove (its WebSocket protocol, read-only) on ADDR (HOST:PORT), 127.0.0.1:8765
    /// when none is given. An address other than loopback serves every host that can reach it: see
    /// docs/src/guide/live.md.
    #[arg(long, value_name = "ADDR", num_args = 0..=1, default_missing_value = DEFAULT_ADDR)]
    pub foxglove: Option<String>,
}

impl LiveArgs {
    /// Starts the live view if asked; must be called within a Tokio runtime.
    pub fn start(&self) -> Result<Option<LiveView>> {
        let Some(a) = &self.foxglove else { return Ok(None) };
        let addr = parse_addr(a)?;
        let view = LiveView::start(addr).with_context(|| format!("--foxglove {a}: cannot listen"))?;
        let scope = if view.local_addr().ip().is_loopback() {
            "this machine only"
        } else {
            "every host that can reach it"
        };
        tracing::info!("live view (Foxglove WebSocket) on ws://{} ({scope})", view.local_addr());
        Ok(Some(view))
    }
}

fn parse_addr(a: &str) -> Result<SocketAddr> {
    let bad = || anyhow!("--foxglove `{a}`: not an address to listen on (HOST:PORT, for example {DEFAULT_ADDR})");
    a.to_socket_addrs().map_err(|_| bad())?.next().ok_or_else(bad)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn addresses_parse_and_bad_ones_are_named() {
        assert_eq!(parse_addr("127.0.0.1:8765").unwrap(), DEFAULT_ADDR.parse().unwrap());
        assert_eq!(parse_addr("[::1]:9000").unwrap().port(), 9000);
        for bad in ["thesis", "127.0.0.1", "127.0.0.1:99999", ""] {
            let e = parse_addr(bad).unwrap_err().to_string();
            assert!(e.contains(&format!("`{bad}`")) && e.contains("HOST:PORT"), "{e}");
        }
    }
}
