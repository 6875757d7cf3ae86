//! The station configuration (`--config FILE.toml`): where the table stands, how the IMU is mounted, the
//! table's motion limits and the link tolerances. Every field has a default, so no file is needed on the
//! simulator.

use anyhow::{bail, Context as _, Result};
use ratectl_procedures::geometry::cube::Cube;
use ratectl_procedures::geometry::frames::Mount;
use ratectl_procedures::geometry::site::Site;
use ratectl_procedures::procedure::adapt::Reach;
use ratectl_procedures::procedure::Context;
use serde::Deserialize;
use std::path::Path;

#[derive(Debug, Clone, Default, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Config {
    pub site: Site,
    pub imu: ImuConfig,
    pub table: TableConfig,
    pub limits: Limits,
    /// The temperature chamber's register map and limits (see docs/src/hardware/chamber.md).
    pub chamber: ratectl_drivers::chamber::ChamberConfig,
    /// The production station: its name, and the results database every calibration is stored in.
    pub results: ResultsConfig,
    /// The cube fixture the IMU sits in on a table with fewer axes, turned by hand between steps (see
    /// `ratectl_procedures::geometry::cube`). Needed by a run with re-mounts.
    pub cube: Option<Cube>,
    /// `[links]`: the table and IMU URIs, as `ratectl discover --write` records them; `--table` and `--imu`
    /// take their place when given.
    pub links: LinksConfig,
    /// `[recording]`: how recordings are written.
    pub recording: RecordingConfig,
}

/// `[recording]` of a station file.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RecordingConfig {
    /// When the recording is forced onto the disk (`fsync`): `flush` (the default: at every chunk the
    /// recorder closes, at least once a second, and at the end), `finish` (at the end only) or `never`.
    pub fsync: ratectl_recordings::Fsync,
}

/// `[links]` of a station file.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LinksConfig {
    pub table: Option<String>,
    pub imu: Option<String>,
    pub chamber: Option<String>,
}

/// `[results]`: who calibrates where, and where the results go (see docs/src/guide/results-database.md).
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ResultsConfig {
    /// `sqlite://FILE` or `postgres://USER:PASSWORD@HOST/DB`: every completed calibration is stored there.
    /// Unset: nothing is stored (and `ratectl db` reads `sqlite://ratectl-results.db`).
    pub database: Option<String>,
    /// The station's name on records and certificates; default the host name.
    pub station: Option<String>,
}

#[derive(Debug, Clone, Default, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ImuConfig {
    /// `[roll, pitch, yaw]` of the IMU on the inner platform, degrees (see docs/src/method/frames.md).
    pub mount_rpy_deg: [f64; 3],
}

#[derive(Debug, Clone, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TableConfig {
    /// How long to wait for each ACL reply.
    pub reply_timeout_ms: u64,
    /// The table's own host watchdog, armed for the run and fed by every poll. 0 = leave it off.
    pub watchdog_ms: u32,
    /// A position axis is at its target within this, and at rest below `rate_tolerance_dps`.
    pub position_tolerance_deg: f64,
    /// A rate axis is at its demanded rate within this.
    pub rate_tolerance_dps: f64,
    /// Start the guardian (`engine/guardian.rs`) beside `run` and `tui`: it stops the table if ratectl dies or
    /// hangs, which ACL's lack of a host timeout leaves to the host (on CAN it adds to the drives' heartbeat).
    pub guardian: bool,
}

impl Default for TableConfig {
    fn default() -> Self {
        TableConfig {
            reply_timeout_ms: 1000,
            watchdog_ms: 500,
            position_tolerance_deg: 1e-3,
            rate_tolerance_dps: 1e-3,
            guardian: true,
        }
    }
}

/// Per-axis motion limits (index 0 = axis 1 = inner). The controller refuses anything beyond them before it
/// reaches the table, and sets them on the table at the start of a run. The same type the procedure timing
/// model (`ratectl_procedures::procedure::timing`) plans with.
pub type Limits = ratectl_procedures::procedure::timing::MotionLimits;

impl Config {
    pub fn load(path: Option<&Path>) -> Result<Config> {
        let Some(path) = path else { return Ok(Config::default()) };
        let text = std::fs::read_to_string(path).with_context(|| format!("cannot read config {}", path.display()))?;
        let cfg: Config =
            toml::from_str(&text).map_err(|e| anyhow::anyhow!("{}: {}", path.display(), e.to_string().trim_end()))?;
        cfg.validate()
            .with_context(|| format!("{}: invalid configuration", path.display()))?;
        Ok(cfg)
    }

    pub fn validate(&self) -> Result<()> {
        self.site.validate().map_err(|e| anyhow::anyhow!("[site] {e}"))?;
        self.limits.validate().map_err(|e| anyhow::anyhow!("[limits] {e}"))?;
        self.chamber.validate().map_err(|e| anyhow::anyhow!("[chamber] {e}"))?;
        if self.imu.mount_rpy_deg.iter().any(|x| !x.is_finite()) {
            bail!("[imu] mount_rpy_deg must be finite");
        }
        if let Some(c) = &self.cube {
            c.validate().map_err(anyhow::Error::msg)?;
        }
        Ok(())
    }

    /// What a table of `axes` axes reaches with this station's cube (a nominal one without `[cube]`).
    pub fn reach(&self, axes: u8) -> Reach {
        Reach {
            axes,
            cube: self.cube.unwrap_or(Cube::NOMINAL),
        }
    }

    pub fn context(&self) -> Context {
        Context {
            site: self.site,
            mount: Mount {
                rpy_deg: self.imu.mount_rpy_deg,
            },
        }
    }
}
