//! The in-process simulator behind `--sim`: its options, and starting it behind pseudo-terminals (and TCP,
//! CAN or Modbus where asked), which the same real drivers as on hardware then open.
//!
//! It is here only with the default `sim` feature. A build without it (`cargo build -p ratectl
//! --no-default-features`) has neither the simulator crate nor any `--sim` option; [`SimHandle`] is then a
//! type with no values, so the code that would use a simulator compiles and never runs.

#[cfg(feature = "sim")]
pub use with_sim::*;
#[cfg(not(feature = "sim"))]
pub use without_sim::*;

#[cfg(feature = "sim")]
mod with_sim {
    use crate::config::Config;
    use crate::engine::fixture::Fixture;
    use crate::engine::links::{LinkUnit, Links};
    use anyhow::{bail, Context as _, Result};
    use clap::Args;
    use sim_table::Varied as _;
    use std::net::SocketAddr;
    use std::path::PathBuf;

    pub use sim_table::SimHandle;

    /// The CiA 402 node ids of the simulated drives with `--sim-can`: inner, middle, outer.
    const SIM_CAN_NODES: [u8; 3] = [1, 2, 3];

    /// The simulator's bias truth in the recording's sample counters. The IMU frame counter is 16 bits: the
    /// controller unwraps it from the first frame it sees, so its counters may differ from the simulator's
    /// sample index by a multiple of 65536, found from the last counter received and the simulator's sample count
    /// taken at the same moment (the pipeline lags the simulator by far less than 65536 samples).
    pub fn bias_truth(h: &SimHandle, (next_index, last_counter): (u64, u64)) -> crate::cli::analysis::BiasTruth {
        let now = next_index.saturating_sub(1);
        let wraps = now.saturating_sub(last_counter) / 65_536;
        let offset = wraps * 65_536;
        let rows = h.bias_truth(offset, last_counter + offset);
        crate::cli::analysis::BiasTruth {
            sample: rows.iter().map(|r| r.0 - offset).collect(),
            bias: rows.iter().map(|r| r.1).collect(),
        }
    }

    #[derive(Args)]
    pub struct SimArgs {
        /// With --sim: a fixture of N simulated units u1..uN, on eight different mounts, each with its own error
        /// parameters; the odd-numbered on pseudo-terminals, the even-numbered on TCP.
        #[arg(long, value_name = "N", requires = "sim", conflicts_with = "fixture")]
        pub sim_units: Option<usize>,
        /// With --sim and a fixture: unit NAME's link goes down at simulator sample SAMPLE. Repeatable.
        #[arg(long, value_name = "NAME:SAMPLE", requires = "sim")]
        pub sim_unit_link_down: Vec<String>,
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
        /// The controller the simulated table is, as `sim-table --table-protocol`: acutrol3000 (ACL),
        /// actidyn or aerosmith; ratectl drives it over its pty in that protocol.
        #[arg(
            long,
            value_name = "PROTOCOL",
            requires = "sim",
            conflicts_with = "sim_can",
            default_value = "acutrol3000"
        )]
        pub sim_table_protocol: sim_table::TableProtocol,
        /// What the simulated IMU speaks on its pty, as `sim-table --imu-protocol`: spibridge (the default),
        /// stim300, xsens, vectornav, kvh1750 or epson; ratectl reads it with that unit's driver. The
        /// simulator's sample rate (the profile's `sample_rate_hz`) must be one the unit can output.
        #[arg(long, value_name = "PROTOCOL", requires = "sim", default_value = "spibridge")]
        pub sim_imu_protocol: sim_table::imu_protocol::ImuProtocol,
        /// Fault injection for the recorder's bound: S seconds (wall time) into the run the recorder stops
        /// writing and never resumes, as on a disk that stalls. The run must stop with the table at rest.
        #[arg(long, value_name = "S", requires = "sim", allow_negative_numbers = true)]
        pub sim_disk_stall_s: Option<f64>,
        /// How many axes the simulated table has, 1 to 3 (the outermost; default 3, and 1 for aerosmith).
        #[arg(long, value_name = "N", requires = "sim", conflicts_with = "sim_can", value_parser = clap::value_parser!(u8).range(1..=3))]
        pub sim_axes: Option<u8>,
    }

    impl SimArgs {
        /// `--sim-disk-stall-s`, checked.
        pub fn disk_stall(&self) -> Result<Option<std::time::Duration>> {
            match self.sim_disk_stall_s {
                Some(s) if !(s.is_finite() && s >= 0.0) => {
                    bail!("--sim-disk-stall-s must be a number of seconds, 0 or more, got {s}")
                }
                s => Ok(s.map(std::time::Duration::from_secs_f64)),
            }
        }

        /// Starts the simulator (with a chamber when `chamber`) with the fixture asked for, and names its
        /// links. Its IMU samples at its profile's rate, which the run then takes for its own.
        pub fn start(&self, cfg: &Config, fixture: Option<Fixture>, chamber: bool) -> Result<Links> {
            if !(self.time_scale.is_finite() && self.time_scale > 0.0) {
                bail!("--time-scale must be a positive number, got {}", self.time_scale);
            }
            let profile = match &self.sim_profile {
                Some(p) => ratectl_procedures::model::profile::ImuProfile::from_file(p)?,
                None => ratectl_procedures::model::profile::ImuProfile::default(),
            };
            let sample_rate_hz = profile.sample_rate_hz;
            let ctx = cfg.context();
            let sim_units = match &fixture {
                Some(fx) => self.units(fx, &profile, sample_rate_hz)?,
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
                table: sim_table::TableConfig {
                    axes: self.sim_axes.unwrap_or(self.sim_table_protocol.default_axes()),
                    ..Default::default()
                },
            };
            let serve = sim_table::ServeOptions {
                command_log: None,
                ptys: true,
                table_protocol: self.sim_table_protocol,
                acl_tcp: self.sim_acl_tcp,
                imu_tcp: None,
                can: self.sim_can.as_ref().map(|iface| sim_table::CanServe {
                    iface: iface.clone(),
                    nodes: Some(SIM_CAN_NODES),
                    counts_per_deg: ratectl_drivers::can::cia402::Cia402Config::default().counts_per_deg,
                    heartbeat_ms: 0,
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
                // A table with fewer axes has the operator re-mount the IMU: the port plays those hands.
                control_tcp: (config.table.axes < 3).then(|| std::net::SocketAddr::from(([127, 0, 0, 1], 0))),
                iiod: None,
                imu_protocol: self.sim_imu_protocol,
            };
            let h = sim_table::start(config, serve)?;
            if let Some(addr) = h.control_tcp() {
                tracing::info!("simulator control port on tcp://{addr} (`mount R,P,Y` re-mounts the IMU)");
            }
            if let Some(addr) = h.acl_tcp() {
                let what = match self.sim_table_protocol {
                    sim_table::TableProtocol::Acutrol3000 => "ACL",
                    _ => "table link",
                };
                tracing::info!(
                    "simulator {what} also on {}://{addr}",
                    self.sim_table_protocol.scheme("tcp")
                );
            }
            let table_uri = match &self.sim_can {
                Some(iface) => format!(
                    "cia402+can://{iface}?nodes={}",
                    SIM_CAN_NODES.map(|n| n.to_string()).join(",")
                ),
                None => format!(
                    "{}://{}",
                    self.sim_table_protocol.scheme("serial"),
                    h.acl_pty().context("the simulator has no table pty")?.display()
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
                _ => crate::engine::sim::sim_imu_uri(
                    self.sim_imu_protocol,
                    h.imu_pty().context("the simulator has no IMU pty")?,
                    sample_rate_hz,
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

        /// `--sim-units N`: a fixture of N simulated units; `None` without it.
        pub fn fixture(&self) -> Option<Result<Fixture>> {
            use crate::engine::fixture::{SimUnitSpec, Unit};
            let n = self.sim_units?;
            if !(1..=64).contains(&n) {
                return Some(Err(anyhow::anyhow!("--sim-units must be 1 to 64, got {n}")));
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
            Some(Ok(Fixture { units }))
        }

        /// The simulator's units of a fixture: each unit's profile (its file, or the run's with errors drawn for
        /// the unit), seed, link and link failure.
        fn units(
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
                        protocol: match &u.sim.protocol {
                            Some(p) => p
                                .parse()
                                .map_err(|e: String| anyhow::anyhow!("unit `{}`: sim {e}", u.name))?,
                            None => Default::default(),
                        },
                    })
                })
                .collect()
        }
    }
}

#[cfg(not(feature = "sim"))]
mod without_sim {
    /// No simulator in this build: a type with no values, so `Option<SimHandle>` is always `None`.
    pub enum SimHandle {}

    impl SimHandle {
        pub fn truth(&self) -> ratectl_procedures::model::Calibration {
            match *self {}
        }

        pub fn samples(&self) -> u64 {
            match *self {}
        }

        pub fn shutdown(&self) {
            match *self {}
        }
    }

    pub fn bias_truth(h: &SimHandle, _sync: (u64, u64)) -> crate::cli::analysis::BiasTruth {
        match *h {}
    }
}

#[cfg(feature = "sim")]
/// The URI of the simulated IMU's pty in `protocol`; a unit's own protocol is told the rate it outputs at
/// (its counter's step, and the rate a configurable unit is set to at connect).
fn sim_imu_uri(protocol: sim_table::imu_protocol::ImuProtocol, pty: &std::path::Path, rate_hz: f64) -> String {
    let uri = format!("{}://{}", protocol.scheme("serial"), pty.display());
    match protocol {
        sim_table::imu_protocol::ImuProtocol::SpiBridge => uri,
        sim_table::imu_protocol::ImuProtocol::Unit(_) => format!("{uri}?rate={rate_hz}"),
    }
}
