//! The table and IMU links of `run` and `tui`: given URIs, or the in-process simulator behind two
//! pseudo-terminals, which the same real drivers then open.

use crate::config::Config;
use anyhow::{bail, Context as _, Result};
use clap::Args;
use std::path::PathBuf;

#[derive(Args)]
pub struct LinkArgs {
    /// Table link: acl+serial:///dev/ttyUSB0?baud=115200 or acl+tcp://HOST:PORT.
    #[arg(long, value_name = "URI")]
    pub table: Option<String>,
    /// IMU link: spibridge+serial:///dev/ttyACM0?baud=921600 or spibridge+tcp://HOST:PORT; spidev:///dev/spidev0.0;
    /// j1939+can://can0?sa=0x80 or dbc+can://can0; Linux IIO: iio:///adis16505-2 (this machine) or
    /// iio+tcp://HOST[:30431]/adis16505-2 (through iiod); a ROS 2 driver's sensor_msgs/msg/Imu topic:
    /// ros2:///imu?domain=0 (docs/src/hardware/ros2.md). For a fixture of
    /// several units, repeat it as 'NAME=URI [mount=ROLL,PITCH,YAW | mount=R11,…,R33] [serial=SN]' (one
    /// quoted value per unit).
    #[arg(long, value_name = "URI")]
    pub imu: Vec<String>,
    /// A fixture TOML of several units (`[[unit]]` with name, uri, mount_rpy_deg or mount, serial; see
    /// docs/src/guide/production.md), instead of repeated --imu NAME=URI. With --sim the simulator serves its units.
    #[arg(long, value_name = "FILE", conflicts_with = "imu")]
    pub fixture: Option<PathBuf>,
    /// Temperature chamber link, for a thermal procedure: modbus+tcp://HOST:PORT?unit=1 or
    /// modbus+serial:///dev/ttyUSB1?baud=9600&unit=1. With --sim the simulator serves one.
    #[arg(long, value_name = "URI")]
    #[cfg_attr(feature = "sim", arg(conflicts_with = "sim"))]
    pub chamber: Option<String>,
    /// The in-process simulator (with the default `sim` feature).
    #[cfg(feature = "sim")]
    #[command(flatten)]
    pub sim: crate::engine::sim::SimArgs,
    /// The live view of the recording (`--foxglove`).
    #[command(flatten)]
    pub live: crate::live::LiveArgs,
}

/// The URIs to open, and the simulator behind them (kept alive as long as this lives).
pub struct Links {
    pub table_uri: String,
    pub imu_uri: String,
    pub sim: Option<crate::engine::sim::SimHandle>,
    /// The simulated IMU's profile, with `sim`.
    pub sim_profile: Option<ratectl_procedures::model::profile::ImuProfile>,
    /// The temperature chamber, when there is one.
    pub chamber_uri: Option<String>,
    /// A fixture's units, each with its link (`imu_uri` is then the first's); empty for a single IMU.
    pub units: Vec<LinkUnit>,
}

/// One unit of a fixture, ready to open.
#[derive(Debug, Clone)]
pub struct LinkUnit {
    pub name: String,
    pub uri: String,
    pub mount: ratectl_procedures::geometry::frames::Mount,
    pub serial: Option<String>,
    /// On the simulator: what its calibration should find, and its profile (noise model).
    pub truth: Option<ratectl_procedures::model::Calibration>,
    pub profile: Option<ratectl_procedures::model::profile::ImuProfile>,
}

impl LinkArgs {
    /// Starts the simulator if asked (checking its IMU samples at `sample_rate_hz`; with a chamber when
    /// `chamber`), and names the links.
    pub fn links(&self, cfg: &Config, chamber: bool) -> Result<Links> {
        let fixture = self.fixture()?;
        if self.simulated().is_none() {
            let units = match fixture {
                None => Vec::new(),
                Some(fx) => fx
                    .units
                    .into_iter()
                    .map(|u| {
                        let uri = u.uri.with_context(|| {
                            format!("unit `{}` has no uri (only the simulator serves units)", u.name)
                        })?;
                        Ok(LinkUnit {
                            name: u.name,
                            uri,
                            mount: u.mount,
                            serial: u.serial,
                            truth: None,
                            profile: None,
                        })
                    })
                    .collect::<Result<Vec<_>>>()?,
            };
            // A station file's `[links]` stand in for the options not given.
            let imu_uri = units
                .first()
                .map(|u| u.uri.clone())
                .or_else(|| self.imu.first().cloned())
                .or_else(|| cfg.links.imu.clone());
            let table_uri = self.table.clone().or_else(|| cfg.links.table.clone());
            let (Some(table_uri), Some(imu_uri)) = (table_uri, imu_uri) else {
                bail!("give the links, --table URI and --imu URI, or --sim for the simulator (or `[links]` in the --config station file, which `ratectl discover --write` writes; several units: --imu NAME=URI … or --fixture FILE)");
            };
            return Ok(Links {
                table_uri,
                imu_uri,
                sim: None,
                sim_profile: None,
                chamber_uri: self.chamber.clone().or_else(|| cfg.links.chamber.clone()),
                units,
            });
        }
        #[cfg(feature = "sim")]
        return self.sim.start(cfg, fixture, chamber);
        #[cfg(not(feature = "sim"))]
        {
            let _ = (cfg, chamber);
            unreachable!("without the sim feature there is no --sim")
        }
    }

    /// The fixture asked for: a fixture file, repeated `--imu NAME=URI`, or `--sim-units N`; `None` for a
    /// single IMU.
    pub fn fixture(&self) -> Result<Option<crate::engine::fixture::Fixture>> {
        use crate::engine::fixture::{is_unit_spec, Fixture};
        if let Some(p) = &self.fixture {
            return Fixture::load(p).map(Some);
        }
        #[cfg(feature = "sim")]
        if let Some(fx) = self.sim.fixture() {
            return fx.map(Some);
        }
        match self.imu.as_slice() {
            [] => Ok(None),
            [one] if !is_unit_spec(one) => Ok(None),
            specs => {
                if let Some(bad) = specs.iter().find(|s| !is_unit_spec(s)) {
                    bail!("--imu `{bad}`: with several IMUs every --imu is NAME=URI [mount=…] [serial=…]");
                }
                Fixture::from_args(specs).map(Some)
            }
        }
    }

    /// How the run's recording is written: the station's `[recording]`, and `--sim-disk-stall-s`; with
    /// `--foxglove`, the live view is started here and shown every recording made with these options.
    pub fn record_options(
        &self,
        cfg: &crate::config::RecordingConfig,
    ) -> anyhow::Result<crate::engine::recorder::RecordOptions> {
        Ok(crate::engine::recorder::RecordOptions {
            fsync: cfg.fsync,
            #[cfg(feature = "sim")]
            stall_after: self.sim.disk_stall()?,
            #[cfg(not(feature = "sim"))]
            stall_after: None,
            live: self.live.start()?.map(std::sync::Arc::new),
        })
    }

    /// The simulator's seed and time scale when the links are the in-process simulator (`--sim`).
    pub fn simulated(&self) -> Option<(u64, f64)> {
        #[cfg(feature = "sim")]
        return self.sim.sim.then_some((self.sim.seed, self.sim.time_scale));
        #[cfg(not(feature = "sim"))]
        None
    }
}
