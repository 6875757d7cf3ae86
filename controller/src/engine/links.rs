//! The table and IMU links of `run` and `tui`: given URIs, or the in-process simulator behind two
//! pseudo-terminals, which the same real drivers then open.

use crate::config::Config;
use anyhow::{bail, Context as _, Result};
use clap::Args;
use sim_table::Varied as _;
use std::net::SocketAddr;
use std::path::PathBuf;

#[derive(Args)]
pub struct LinkArgs {
    /// Table link: acl+serial:///dev/ttyUSB0?baud=115200 or acl+tcp://HOST:PORT.
    #[arg(long, value_name = "URI")]
    pub table: Option<String>,
    /// IMU link: spibridge+serial:///dev/ttyACM0?baud=921600 or spibridge+tcp://HOST:PORT. For a fixture of
    /// several units, repeat it as 'NAME=URI [mount=ROLL,PITCH,YAW | mount=R11,…,R33] [serial=SN]' (one
    /// quoted value per unit).
    #[arg(long, value_name = "URI")]
    pub imu: Vec<String>,
    /// A fixture TOML of several units (`[[unit]]` with name, uri, mount_rpy_deg or mount, serial; see
    /// docs/src/guide/production.md), instead of repeated --imu NAME=URI. With --sim the simulator serves its units.
    #[arg(long, value_name = "FILE", conflicts_with = "imu")]
    pub fixture: Option<PathBuf>,
    /// With --sim: a fixture of N simulated units u1..uN, on eight different mounts, each with its own error
    /// parameters; the odd-numbered on pseudo-terminals, the even-numbered on TCP.
    #[arg(long, value_name = "N", requires = "sim", conflicts_with = "fixture")]
    pub sim_units: Option<usize>,
    /// With --sim and a fixture: unit NAME's link goes down at simulator sample SAMPLE. Repeatable.
    #[arg(long, value_name = "NAME:SAMPLE", requires = "sim")]
    pub sim_unit_link_down: Vec<String>,
    /// Temperature chamber link, for a thermal procedure: modbus+tcp://HOST:PORT?unit=1 or
    /// modbus+serial:///dev/ttyUSB1?baud=9600&unit=1. With --sim the simulator serves one.
    #[arg(long, value_name = "URI", conflicts_with = "sim")]
    pub chamber: Option<String>,
    /// Start the simulated table and IMU in-process and connect to them over pseudo-terminals.
    #[arg(long, conflicts_with_all = ["table", "imu"])]
    pub sim: bool,
    /// Simulator noise seed.
    #[arg(long, requires = "sim", default_value_t = 1)]
    pub seed: u64,
    /// Simulator speed: physics and IMU stream run K times faster than real time.
    #[arg(long, value_name = "K", requires = "sim", default_value_t = 1.0)]
    pub time_scale: f64,
    /// Simulated IMU profile (TOML); the thesis IMU (Tables 6 and 7) without it.
    #[arg(long, value_name = "FILE", requires = "sim")]
    pub sim_profile: Option<PathBuf>,
    /// Also serve the simulator's ACL on TCP at ADDR, so another client (a test) can read its state.
    #[arg(long, value_name = "ADDR", requires = "sim")]
    pub sim_acl_tcp: Option<SocketAddr>,
    /// Disturb the simulated IMU like a knock on the fixture: from sample START (the simulator's sample index,
    /// which is the recording's sample counter) for SAMPLES samples, every accelerometer reads ACCEL_MG more
    /// and every gyroscope GYRO_DPS more. Repeatable. For testing the step diagnostics.
    #[arg(
        long,
        value_name = "START,SAMPLES,ACCEL_MG,GYRO_DPS",
        requires = "sim",
        allow_hyphen_values = true
    )]
    pub sim_bump: Vec<sim_table::Bump>,
    /// Inject a fault into the simulator, as `sim-table --fault SPEC` does (see "Fault injection" in
    /// docs/src/formats/simulator.md): e.g. `imu-crc:at=close+16000,samples=25` or
    /// `bias-step:at=close+5000,gz_dps=0.05`. Repeatable.
    #[arg(long, value_name = "SPEC", requires = "sim")]
    pub sim_fault: Vec<sim_table::Fault>,
    /// Serve the simulated table as three CiA 402 drives (nodes 1, 2, 3) on this SocketCAN interface, e.g.
    /// vcan0, and drive it over CAN (Linux).
    #[arg(long, value_name = "IFACE", requires = "sim")]
    pub sim_can: Option<String>,
    /// The simulated chamber (served on Modbus TCP when the procedure commands one): time constants of its air
    /// and of the IMU's temperature, simulated seconds.
    #[arg(long, value_name = "S", requires = "sim")]
    pub sim_chamber_tau_air_s: Option<f64>,
    #[arg(long, value_name = "S", requires = "sim")]
    pub sim_chamber_tau_imu_s: Option<f64>,
    /// A simulated chamber fault, as `sim-table --chamber-fault`: alarm:at_s=S[,code=C] or
    /// link-down:at_s=S[,for_s=D] (simulated seconds). Repeatable.
    #[arg(long, value_name = "SPEC", requires = "sim")]
    pub sim_chamber_fault: Vec<sim_table::chamber::ChamberFault>,
    /// Put the simulated IMU on the --sim-can interface too: j1939, j1939:sa=ADDR, dbc or dbc-fd.
    #[arg(long, value_name = "FORMAT", requires = "sim_can")]
    pub sim_can_imu: Option<sim_table::can_imu::CanImuFormat>,
}

/// The CiA 402 node ids of the simulated drives with `--sim-can`: inner, middle, outer.
const SIM_CAN_NODES: [u8; 3] = [1, 2, 3];

/// The URIs to open, and the simulator behind them (kept alive as long as this lives).
pub struct Links {
    pub table_uri: String,
    pub imu_uri: String,
    pub sim: Option<sim_table::SimHandle>,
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
    pub fn links(&self, cfg: &Config, sample_rate_hz: f64, chamber: bool) -> Result<Links> {
        let fixture = self.fixture()?;
        if !self.sim {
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
            let imu_uri = units
                .first()
                .map(|u| u.uri.clone())
                .or_else(|| self.imu.first().cloned());
            let (Some(table_uri), Some(imu_uri)) = (self.table.clone(), imu_uri) else {
                bail!("give the links, --table URI and --imu URI, or --sim for the simulator (several units: --imu NAME=URI … or --fixture FILE)");
            };
            return Ok(Links {
                table_uri,
                imu_uri,
                sim: None,
                sim_profile: None,
                chamber_uri: self.chamber.clone(),
                units,
            });
        }
        if !(self.time_scale.is_finite() && self.time_scale > 0.0) {
            bail!("--time-scale must be a positive number, got {}", self.time_scale);
        }
        let profile = match &self.sim_profile {
            Some(p) => ratectl_procedures::model::profile::ImuProfile::from_file(p)?,
            None => ratectl_procedures::model::profile::ImuProfile::default(),
        };
        if (profile.sample_rate_hz - sample_rate_hz).abs() > 1e-9 {
            bail!(
                "the simulated IMU samples at {} Hz, but {} Hz is expected",
                profile.sample_rate_hz,
                sample_rate_hz
            );
        }
        let ctx = cfg.context();
        let sim_units = match &fixture {
            Some(fx) => self.sim_units(fx, &profile, sample_rate_hz)?,
            None => Vec::new(),
        };
        let config = sim_table::SimConfig {
            site: ctx.site,
            mount: ctx.mount,
            profile: profile.clone(),
            seed: self.seed,
            time_scale: self.time_scale,
            bumps: self.sim_bump.clone(),
            faults: self.sim_fault.clone(),
            units: sim_units.clone(),
            ..Default::default()
        };
        let serve = sim_table::ServeOptions {
            ptys: true,
            acl_tcp: self.sim_acl_tcp,
            imu_tcp: None,
            can: self.sim_can.as_ref().map(|iface| sim_table::CanServe {
                iface: iface.clone(),
                nodes: Some(SIM_CAN_NODES),
                counts_per_deg: ratectl_drivers::can::cia402::Cia402Config::default().counts_per_deg,
                imu: self.sim_can_imu,
            }),
            chamber: chamber.then(|| {
                let mut c = sim_table::chamber::ChamberServe {
                    config: cfg.chamber,
                    faults: self.sim_chamber_fault.clone(),
                    ..Default::default()
                };
                if let Some(t) = self.sim_chamber_tau_air_s {
                    c.thermal.tau_air_s = t;
                }
                if let Some(t) = self.sim_chamber_tau_imu_s {
                    c.thermal.tau_imu_s = t;
                }
                c
            }),
        };
        let h = sim_table::start(config, serve)?;
        if let Some(addr) = h.acl_tcp() {
            tracing::info!("simulator ACL also on acl+tcp://{addr}");
        }
        let table_uri = match &self.sim_can {
            Some(iface) => format!(
                "cia402+can://{iface}?nodes={}",
                SIM_CAN_NODES.map(|n| n.to_string()).join(",")
            ),
            None => format!(
                "acl+serial://{}",
                h.acl_pty().context("the simulator has no ACL pty")?.display()
            ),
        };
        let units: Vec<LinkUnit> = h
            .units()
            .iter()
            .zip(fixture.iter().flat_map(|f| &f.units))
            .zip(&sim_units)
            .map(|((u, f), su)| LinkUnit {
                name: u.name.clone(),
                uri: u.uri.clone(),
                mount: u.mount,
                serial: f.serial.clone(),
                truth: Some(u.truth),
                profile: Some(su.profile.clone()),
            })
            .collect();
        let imu_uri = match (&self.sim_can, &self.sim_can_imu, units.first()) {
            (_, _, Some(u)) => u.uri.clone(),
            (Some(iface), Some(f), None) => f.uri(iface),
            _ => format!(
                "spibridge+serial://{}",
                h.imu_pty().context("the simulator has no IMU pty")?.display()
            ),
        };
        let chamber_uri = h.chamber_tcp().map(|a| format!("modbus+tcp://{a}?unit=1"));
        Ok(Links {
            table_uri,
            imu_uri,
            chamber_uri,
            sim: Some(h),
            sim_profile: Some(profile),
            units,
        })
    }

    /// The fixture asked for: a fixture file, repeated `--imu NAME=URI`, or `--sim-units N`; `None` for a
    /// single IMU.
    pub fn fixture(&self) -> Result<Option<crate::engine::fixture::Fixture>> {
        use crate::engine::fixture::{is_unit_spec, Fixture, SimUnitSpec, Unit};
        if let Some(p) = &self.fixture {
            return Fixture::load(p).map(Some);
        }
        if let Some(n) = self.sim_units {
            if !(1..=64).contains(&n) {
                bail!("--sim-units must be 1 to 64, got {n}");
            }
            let mounts = sim_table::default_unit_mounts();
            let units = (0..n)
                .map(|k| Unit {
                    name: format!("u{}", k + 1),
                    uri: None,
                    mount: mounts[k % mounts.len()],
                    serial: Some(format!("SIM-{:04}", k + 1)),
                    sim: SimUnitSpec {
                        link: Some(if k % 2 == 0 { "pty" } else { "tcp" }.into()),
                        ..Default::default()
                    },
                })
                .collect();
            return Ok(Some(Fixture { units }));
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

    /// The simulator's units of a fixture: each unit's profile (its file, or the run's with errors drawn for
    /// the unit), seed, link and link failure.
    fn sim_units(
        &self,
        fx: &crate::engine::fixture::Fixture,
        base: &ratectl_procedures::model::profile::ImuProfile,
        sample_rate_hz: f64,
    ) -> Result<Vec<sim_table::SimUnit>> {
        let mut down: std::collections::BTreeMap<String, u64> = Default::default();
        for spec in &self.sim_unit_link_down {
            let (name, at) = spec
                .split_once(':')
                .with_context(|| format!("--sim-unit-link-down `{spec}`: expected NAME:SAMPLE"))?;
            let at: u64 = at
                .parse()
                .with_context(|| format!("--sim-unit-link-down `{spec}`: `{at}` is not a sample index"))?;
            if !fx.units.iter().any(|u| u.name == name) {
                bail!("--sim-unit-link-down `{spec}`: the fixture has no unit `{name}`");
            }
            down.insert(name.to_string(), at);
        }
        fx.units
            .iter()
            .enumerate()
            .map(|(k, u)| {
                if let Some(uri) = &u.uri {
                    bail!(
                        "unit `{}` has uri {uri}: with --sim the simulator serves every unit",
                        u.name
                    );
                }
                let profile = match &u.sim.profile {
                    Some(p) => ratectl_procedures::model::profile::ImuProfile::from_file(p)
                        .with_context(|| format!("unit `{}`", u.name))?,
                    None => base.varied(self.seed.wrapping_add(1 + k as u64)),
                };
                if (profile.sample_rate_hz - sample_rate_hz).abs() > 1e-9 {
                    bail!(
                        "unit `{}`: its simulated IMU samples at {} Hz, but {sample_rate_hz} Hz is expected",
                        u.name,
                        profile.sample_rate_hz
                    );
                }
                let link = match u.sim.link.as_deref() {
                    Some("tcp") => sim_table::UnitLink::Tcp(SocketAddr::from(([127, 0, 0, 1], 0))),
                    _ => sim_table::UnitLink::Pty,
                };
                Ok(sim_table::SimUnit {
                    name: u.name.clone(),
                    mount: u.mount,
                    profile,
                    seed: self.seed.wrapping_add(1000 + k as u64),
                    link,
                    link_down_at_sample: down.get(&u.name).copied().or(u.sim.link_down_at_sample),
                })
            })
            .collect()
    }
}
