//! The safety layer between the sequencer and every table driver.
//!
//! [`Supervised`] wraps any [`Table`] and refuses, before sending, every demand beyond the configured limits,
//! whatever asks for it. [`check_procedure`] validates a whole procedure before anything moves, and
//! [`bring_to_rest`] is the one way the controller stops a table: interlocks open (the table decelerates to
//! rest within its limits and servos off), then wait until every axis reports rest.

use crate::config::Limits;
use async_trait::async_trait;
use ratectl_drivers::table::{AxisSel, AxisState, FactoryLimits, LimitMode, Mode, Table};
use ratectl_drivers::{Error as DriverError, Result as DriverResult};
use ratectl_procedures::procedure::{AxisDemand, Procedure};
use std::time::Duration;

/// The limits a run of `p` works to: the station's, lowered where the script's own `[limits]` ask (a script
/// can never raise them).
pub fn limits_for(p: &Procedure, station: &Limits) -> anyhow::Result<Limits> {
    station
        .tightened(&p.limits)
        .map_err(|e| anyhow::anyhow!("procedure '{}': {e}", p.name))
}

/// Checks every step of `p` against the limits; the error lists every violation with its step.
pub fn check_procedure(p: &Procedure, limits: &Limits) -> anyhow::Result<()> {
    let mut problems = Vec::new();
    for s in &p.steps {
        let at = |i: usize| format!("step {} ({}): axis {}", s.index, s.label, i + 1);
        for (i, d) in s.demand.iter().enumerate() {
            match *d {
                AxisDemand::RateDps(r) if !limits.continuous(i) => problems.push(format!(
                    "{}: a rate of {r} deg/s on an axis whose travel is limited to [{}, {}] deg",
                    at(i),
                    limits.position_min_deg[i],
                    limits.position_max_deg[i]
                )),
                AxisDemand::RateDps(r) if r.abs() > limits.rate_dps[i] => problems.push(format!(
                    "{}: rate {r} deg/s exceeds the limit {} deg/s",
                    at(i),
                    limits.rate_dps[i]
                )),
                AxisDemand::PositionDeg(p)
                    if !(limits.position_min_deg[i]..=limits.position_max_deg[i]).contains(&p) =>
                {
                    problems.push(format!(
                        "{}: position {p} deg is outside its travel [{}, {}] deg",
                        at(i),
                        limits.position_min_deg[i],
                        limits.position_max_deg[i]
                    ))
                }
                _ => {}
            }
        }
    }
    if problems.is_empty() {
        Ok(())
    } else {
        anyhow::bail!(
            "procedure '{}' violates the table limits:\n  {}",
            p.name,
            problems.join("\n  ")
        )
    }
}

/// Checks every chamber command of `p` against the chamber's limits before anything starts; the error lists
/// every violation with its step.
pub fn check_chamber_commands(p: &Procedure, limits: &ratectl_drivers::chamber::ChamberLimits) -> anyhow::Result<()> {
    let mut problems = Vec::new();
    for s in &p.steps {
        if let Some(c) = s.chamber_command() {
            for r in [
                limits.check_set_point(c.set_point_c),
                limits.check_ramp_rate(c.ramp_c_per_min),
            ] {
                if let Err(e) = r {
                    problems.push(format!("step {} ({}): {e}", s.index, s.label));
                }
            }
        }
    }
    if problems.is_empty() {
        Ok(())
    } else {
        anyhow::bail!(
            "procedure '{}' violates the chamber limits ([chamber.limits] of the station config):\n  {}",
            p.name,
            problems.join("\n  ")
        )
    }
}

/// A table whose demands are checked against the limits before they are sent.
pub struct Supervised {
    inner: Box<dyn Table>,
    limits: Limits,
}

impl Supervised {
    pub fn new(inner: Box<dyn Table>, limits: Limits) -> Self {
        Supervised { inner, limits }
    }

    fn refuse(what: String) -> DriverError {
        DriverError::InvalidArgument(format!("refused by the safety limits: {what}"))
    }

    fn axes(axis: AxisSel) -> Vec<usize> {
        match axis {
            AxisSel::All => vec![0, 1, 2],
            AxisSel::One(a) => vec![usize::from(a.clamp(1, 3)) - 1],
        }
    }

    fn check_limit(&self, what: &str, axis: AxisSel, value: f64, max: &[f64; 3]) -> DriverResult<()> {
        for i in Self::axes(axis) {
            if !(value.is_finite() && value > 0.0 && value <= max[i]) {
                return Err(Self::refuse(format!(
                    "{what} {value} on axis {} is outside (0, {}] of the configured limits",
                    i + 1,
                    max[i]
                )));
            }
        }
        Ok(())
    }
}

#[async_trait]
impl Table for Supervised {
    async fn identify(&mut self) -> DriverResult<String> {
        self.inner.identify().await
    }
    async fn reset_faults(&mut self) -> DriverResult<()> {
        self.inner.reset_faults().await
    }
    async fn set_interlock(&mut self, axis: AxisSel, closed: bool) -> DriverResult<()> {
        self.inner.set_interlock(axis, closed).await
    }
    async fn set_mode(&mut self, axis: AxisSel, mode: Mode) -> DriverResult<()> {
        // The oscillator's motion is not checked against the configured limits here, so it is not commanded.
        if mode == Mode::Synthesis {
            return Err(Self::refuse(format!(
                "Synthesis mode on axis {axis}: ratectl does not command it"
            )));
        }
        self.inner.set_mode(axis, mode).await
    }
    async fn demand_position(&mut self, axis: u8, position_deg: f64) -> DriverResult<()> {
        let i = usize::from(axis.clamp(1, 3)) - 1;
        let (lo, hi) = (self.limits.position_min_deg[i], self.limits.position_max_deg[i]);
        if !(position_deg.is_finite() && (lo..=hi).contains(&position_deg)) {
            return Err(Self::refuse(format!(
                "position {position_deg} deg on axis {axis} is outside its travel [{lo}, {hi}] deg"
            )));
        }
        self.inner.demand_position(axis, position_deg).await
    }
    async fn demand_rate(&mut self, axis: u8, rate_dps: f64) -> DriverResult<()> {
        let i = usize::from(axis.clamp(1, 3)) - 1;
        let max = self.limits.rate_dps[i];
        if !self.limits.continuous(i) && rate_dps != 0.0 {
            return Err(Self::refuse(format!(
                "rate {rate_dps} deg/s on axis {axis}, whose travel is limited to [{}, {}] deg",
                self.limits.position_min_deg[i], self.limits.position_max_deg[i]
            )));
        }
        if !(rate_dps.is_finite() && rate_dps.abs() <= max) {
            return Err(Self::refuse(format!(
                "rate {rate_dps} deg/s on axis {axis} exceeds the configured limit {max} deg/s"
            )));
        }
        self.inner.demand_rate(axis, rate_dps).await
    }
    async fn set_rate_limit(&mut self, mode: LimitMode, axis: AxisSel, rate_dps: f64) -> DriverResult<()> {
        let max = match mode {
            LimitMode::Position => self.limits.position_rate_dps,
            LimitMode::Rate => self.limits.rate_dps,
        };
        self.check_limit("rate limit", axis, rate_dps, &max)?;
        self.inner.set_rate_limit(mode, axis, rate_dps).await
    }
    async fn set_accel_limit(&mut self, mode: LimitMode, axis: AxisSel, accel_dps2: f64) -> DriverResult<()> {
        let max = match mode {
            LimitMode::Position => self.limits.position_accel_dps2,
            LimitMode::Rate => self.limits.rate_accel_dps2,
        };
        self.check_limit("acceleration limit", axis, accel_dps2, &max)?;
        self.inner.set_accel_limit(mode, axis, accel_dps2).await
    }
    async fn set_watchdog_ms(&mut self, ms: u32) -> DriverResult<()> {
        self.inner.set_watchdog_ms(ms).await
    }
    async fn read_state(&mut self) -> DriverResult<[AxisState; 3]> {
        self.inner.read_state().await
    }
    async fn pop_error(&mut self) -> DriverResult<Option<(u32, String)>> {
        self.inner.pop_error().await
    }
    async fn factory_limits(&mut self) -> DriverResult<Option<[ratectl_drivers::table::FactoryLimits; 3]>> {
        self.inner.factory_limits().await
    }
    async fn set_lockout(&mut self, on: bool) -> DriverResult<()> {
        self.inner.set_lockout(on).await
    }

    async fn axis_count(&mut self) -> DriverResult<u8> {
        self.inner.axis_count().await
    }
}

/// Sets the configured limits on the table, for both modes and every axis, after checking them against the
/// table's factory limits where it reports them: a limit beyond them is refused before anything is set,
/// naming the axis, the value and the table's limit.
pub async fn apply_limits(table: &mut dyn Table, limits: &Limits) -> DriverResult<()> {
    if let Some(factory) = table.factory_limits().await? {
        check_factory(limits, &factory)?;
    }
    // The axes a table has not take no command.
    for i in 0..table.axis_count().await? {
        let ax = AxisSel::One(i + 1);
        let k = usize::from(i);
        table
            .set_rate_limit(LimitMode::Position, ax, limits.position_rate_dps[k])
            .await?;
        table
            .set_accel_limit(LimitMode::Position, ax, limits.position_accel_dps2[k])
            .await?;
        table.set_rate_limit(LimitMode::Rate, ax, limits.rate_dps[k]).await?;
        table
            .set_accel_limit(LimitMode::Rate, ax, limits.rate_accel_dps2[k])
            .await?;
    }
    Ok(())
}

/// Every station limit against the table's factory limits.
fn check_factory(limits: &Limits, factory: &[FactoryLimits; 3]) -> DriverResult<()> {
    for (i, f) in factory.iter().enumerate() {
        let rates = [
            ("position_rate_dps", limits.position_rate_dps[i]),
            ("rate_dps", limits.rate_dps[i]),
        ];
        let accels = [
            ("position_accel_dps2", limits.position_accel_dps2[i]),
            ("rate_accel_dps2", limits.rate_accel_dps2[i]),
        ];
        let beyond = rates
            .iter()
            .map(|&(k, v)| (k, v, f.rate_dps, "deg/s"))
            .chain(accels.iter().map(|&(k, v)| (k, v, f.accel_dps2, "deg/s²")))
            .find(|&(_, v, max, _)| v > max);
        if let Some((key, v, max, unit)) = beyond {
            return Err(DriverError::InvalidArgument(format!(
                "[limits] {key} of axis {} is {v} {unit}, beyond the table's factory limit of {max} {unit} \
                 (:Limit:Absolute? {}): lower it in the station configuration",
                i + 1,
                i + 1
            )));
        }
    }
    Ok(())
}

/// The stop sequence of a controller taking over a table it did not command (the guardian): every axis in
/// Rate mode to zero rate, at its rate-mode acceleration limit, and held in Position mode once at rest;
/// then every interlock open ([`bring_to_rest`]). Returns the last state read.
pub async fn stop_sequence(table: &mut dyn Table, timeout: Duration) -> anyhow::Result<[AxisState; 3]> {
    let st = table.read_state().await?;
    let in_mode = |m: Mode| -> Vec<u8> { (1..=3u8).filter(|&a| st[usize::from(a - 1)].mode == m).collect() };
    let rate_axes = in_mode(Mode::Rate);
    for &a in &rate_axes {
        table.demand_rate(a, 0.0).await?;
    }
    // An oscillating axis (left so by another program) stops by leaving Synthesis: Position brakes and holds.
    let synthesis_axes = in_mode(Mode::Synthesis);
    hold(table, &synthesis_axes, "left in Synthesis").await;
    let stopped = |st: &[AxisState; 3]| {
        rate_axes
            .iter()
            .chain(&synthesis_axes)
            .all(|&a| st[usize::from(a - 1)].rate_dps == 0.0)
    };
    if let Err(st) = poll_until(table, timeout, stopped).await? {
        tracing::warn!(
            "the rate axes did not reach zero rate in {timeout:?} (rates {:?} deg/s): opening the interlocks",
            st.map(|a| a.rate_dps)
        );
    }
    hold(table, &rate_axes, "not held").await;
    let st = bring_to_rest(table, timeout).await?;
    if let Err(e) = table.set_lockout(false).await {
        tracing::warn!("the panel lockout not released: {}", ratectl_drivers::chain(&e));
    }
    Ok(st)
}

/// Puts `axes` in Position mode, which brakes and holds; a refusal is logged (`failed` says what it leaves)
/// and the stop sequence goes on.
async fn hold(table: &mut dyn Table, axes: &[u8], failed: &str) {
    for &a in axes {
        if let Err(e) = table.set_mode(AxisSel::One(a), Mode::Position).await {
            tracing::warn!("axis {a} {failed}: {}", ratectl_drivers::chain(&e));
        }
    }
}

/// Opens every interlock and waits (polling every 10 ms, up to `timeout`) until every axis is at rest.
/// Returns the last state read.
pub async fn bring_to_rest(table: &mut dyn Table, timeout: Duration) -> anyhow::Result<[AxisState; 3]> {
    table.set_interlock(AxisSel::All, false).await?;
    poll_until(table, timeout, |st| st.iter().all(|a| a.rate_dps == 0.0))
        .await?
        .map_err(|st| {
            anyhow::anyhow!(
                "the table still moves {} s after the interlocks opened (rates {:?} deg/s)",
                timeout.as_secs_f64(),
                st.map(|a| a.rate_dps)
            )
        })
}

/// Reads the table every 10 ms until `done` holds for its state (`Ok`) or `timeout` has passed (`Err`), and
/// returns the last state read.
async fn poll_until(
    table: &mut dyn Table,
    timeout: Duration,
    done: impl Fn(&[AxisState; 3]) -> bool,
) -> DriverResult<Result<[AxisState; 3], [AxisState; 3]>> {
    let start = tokio::time::Instant::now();
    loop {
        let st = table.read_state().await?;
        if done(&st) {
            return Ok(Ok(st));
        }
        if start.elapsed() > timeout {
            return Ok(Err(st));
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Against the simulator's ACUTROL over TCP: a station limit beyond the factory limits is refused before
    /// any limit reaches the table (the position-mode limits, sent first, stay as they were).
    #[cfg(feature = "sim")]
    #[tokio::test]
    async fn a_station_limit_beyond_the_factory_limits_is_refused_before_any_is_set() {
        use sim_table::{table::Limits as SimLimits, ServeOptions, SimConfig, TableConfig};
        let table = TableConfig {
            absolute: [SimLimits {
                rate_dps: 250.0,
                accel_dps2: 400.0,
            }; 3],
            position_mode: [SimLimits {
                rate_dps: 90.0,
                accel_dps2: 90.0,
            }; 3],
            rate_mode: [SimLimits {
                rate_dps: 200.0,
                accel_dps2: 90.0,
            }; 3],
            ..TableConfig::default()
        };
        let serve = ServeOptions {
            ptys: false,
            acl_tcp: Some("127.0.0.1:0".parse().unwrap()),
            ..ServeOptions::default()
        };
        let sim = sim_table::start(
            SimConfig {
                table,
                ..SimConfig::default()
            },
            serve,
        )
        .unwrap();
        let uri = format!("acl+tcp://{}", sim.acl_tcp().unwrap());
        let mut t = ratectl_drivers::open_table(&uri, Duration::from_secs(2)).await.unwrap();
        let mut limits = Limits {
            position_rate_dps: [80.0; 3],
            rate_dps: [200.0, 300.0, 200.0],
            ..Limits::default()
        };
        let e = apply_limits(t.as_mut(), &limits).await.unwrap_err().to_string();
        assert!(
            e.contains("rate_dps of axis 2 is 300 deg/s") && e.contains("factory limit of 250 deg/s"),
            "{e}"
        );
        let limit = t.factory_limits().await.unwrap().unwrap();
        assert_eq!(
            limit[1],
            FactoryLimits {
                rate_dps: 250.0,
                accel_dps2: 400.0
            }
        );
        // Nothing was set: the simulator still has its own position-mode rate limit.
        for a in 1..=3 {
            assert_eq!(sim.rate_limit_dps(a, sim_table::table::LimitSet::Position), Some(90.0));
        }
        limits.rate_dps[1] = 250.0;
        apply_limits(t.as_mut(), &limits).await.unwrap();
        assert_eq!(sim.rate_limit_dps(1, sim_table::table::LimitSet::Position), Some(80.0));
    }
    /// A table another program left oscillating in Synthesis (axis 2) and turning (axis 3): the stop sequence
    /// brings both to rest, interlocks open. (The driver once could not read a Synthesis axis's mode at all.)
    #[cfg(feature = "sim")]
    #[tokio::test]
    async fn the_stop_sequence_stops_an_oscillating_axis() {
        use ratectl_drivers::table::Interlock;
        use sim_table::{ServeOptions, SimConfig};
        let serve = ServeOptions {
            ptys: false,
            acl_tcp: Some("127.0.0.1:0".parse().unwrap()),
            ..ServeOptions::default()
        };
        let sim = sim_table::start(SimConfig::default(), serve).unwrap();
        let uri = format!("acl+tcp://{}", sim.acl_tcp().unwrap());
        // Raw ACL, as another host program would send it; the simulator serves one client at a time.
        let mut raw = ratectl_drivers::acl::AclClient::new(
            tokio::net::TcpStream::connect(sim.acl_tcp().unwrap()).await.unwrap(),
            Duration::from_secs(2),
        );
        raw.request(":I:C ALL;:D:O 2,1,1,0;:M:S 2;:M:R 3;:D:R 3,20")
            .await
            .unwrap();
        drop(raw);
        tokio::time::sleep(Duration::from_millis(300)).await;
        let mut t = ratectl_drivers::open_table(&uri, Duration::from_secs(2)).await.unwrap();
        let st = t.read_state().await.unwrap();
        assert_eq!((st[1].mode, st[2].mode), (Mode::Synthesis, Mode::Rate));
        assert!(st[1].rate_dps != 0.0 && st[2].rate_dps != 0.0, "{st:?}");
        let st = stop_sequence(t.as_mut(), Duration::from_secs(10)).await.unwrap();
        for a in st {
            // At rest, unservoed; the mode reads Off once the simulator has stepped past the opening.
            assert_eq!((a.rate_dps, a.interlock), (0.0, Interlock::Open), "{st:?}");
            assert!(matches!(a.mode, Mode::Position | Mode::Off), "{st:?}");
        }
    }
    use ratectl_drivers::table::Interlock;
    use ratectl_procedures::procedure::{thesis, Context};
    use std::sync::{Arc, Mutex};

    /// A table that only logs what reaches it.
    struct Logged(Arc<Mutex<Vec<String>>>);

    #[async_trait]
    impl Table for Logged {
        async fn identify(&mut self) -> DriverResult<String> {
            Ok("fake".into())
        }
        async fn reset_faults(&mut self) -> DriverResult<()> {
            Ok(())
        }
        async fn set_interlock(&mut self, axis: AxisSel, closed: bool) -> DriverResult<()> {
            self.0.lock().unwrap().push(format!("interlock {axis} {closed}"));
            Ok(())
        }
        async fn set_mode(&mut self, axis: AxisSel, mode: Mode) -> DriverResult<()> {
            self.0.lock().unwrap().push(format!("mode {axis} {mode}"));
            Ok(())
        }
        async fn demand_position(&mut self, axis: u8, p: f64) -> DriverResult<()> {
            self.0.lock().unwrap().push(format!("position {axis} {p}"));
            Ok(())
        }
        async fn demand_rate(&mut self, axis: u8, r: f64) -> DriverResult<()> {
            self.0.lock().unwrap().push(format!("rate {axis} {r}"));
            Ok(())
        }
        async fn set_rate_limit(&mut self, _: LimitMode, axis: AxisSel, v: f64) -> DriverResult<()> {
            self.0.lock().unwrap().push(format!("rate limit {axis} {v}"));
            Ok(())
        }
        async fn set_accel_limit(&mut self, _: LimitMode, axis: AxisSel, v: f64) -> DriverResult<()> {
            self.0.lock().unwrap().push(format!("accel limit {axis} {v}"));
            Ok(())
        }
        async fn set_watchdog_ms(&mut self, _: u32) -> DriverResult<()> {
            Ok(())
        }
        async fn read_state(&mut self) -> DriverResult<[AxisState; 3]> {
            let a = AxisState {
                position_deg: 0.0,
                rate_dps: 0.0,
                accel_dps2: 0.0,
                mode: Mode::Off,
                interlock: Interlock::Open,
            };
            Ok([a; 3])
        }
        async fn pop_error(&mut self) -> DriverResult<Option<(u32, String)>> {
            Ok(None)
        }
        async fn factory_limits(&mut self) -> DriverResult<Option<[ratectl_drivers::table::FactoryLimits; 3]>> {
            Ok(None)
        }
        async fn set_lockout(&mut self, _: bool) -> DriverResult<()> {
            Ok(())
        }
    }

    #[tokio::test]
    async fn demands_beyond_the_limits_never_reach_the_table() {
        let log = Arc::new(Mutex::new(Vec::new()));
        let limits = Limits {
            rate_dps: [300.0, 300.0, 150.0],
            ..Limits::default()
        };
        let mut t = Supervised::new(Box::new(Logged(log.clone())), limits);
        let e = t.demand_rate(3, 150.5).await.unwrap_err().to_string();
        assert!(e.contains("150.5") && e.contains("limit 150"), "{e}");
        assert!(t.demand_rate(3, -151.0).await.is_err());
        assert!(t.demand_rate(3, f64::NAN).await.is_err());
        assert!(t.demand_position(1, f64::INFINITY).await.is_err());
        assert!(
            t.set_rate_limit(LimitMode::Rate, AxisSel::All, 200.0).await.is_err(),
            "raising a limit"
        );
        assert!(t
            .set_accel_limit(LimitMode::Position, AxisSel::One(2), 0.0)
            .await
            .is_err());
        let e = t
            .set_mode(AxisSel::One(1), Mode::Synthesis)
            .await
            .unwrap_err()
            .to_string();
        assert!(e.contains("Synthesis mode on axis 1"), "{e}");
        assert!(
            log.lock().unwrap().is_empty(),
            "refused demands were sent: {:?}",
            log.lock().unwrap()
        );
        t.demand_rate(3, -150.0).await.unwrap();
        t.demand_rate(1, 299.0).await.unwrap();
        t.set_rate_limit(LimitMode::Rate, AxisSel::One(3), 120.0).await.unwrap();
        t.set_mode(AxisSel::All, Mode::Position).await.unwrap();
        assert_eq!(
            *log.lock().unwrap(),
            ["rate 3 -150", "rate 1 299", "rate limit 3 120", "mode ALL Position"]
        );
    }

    #[tokio::test]
    async fn an_axis_with_end_stops_gets_no_rate_and_no_position_beyond_them() {
        let log = Arc::new(Mutex::new(Vec::new()));
        let limits = Limits {
            position_min_deg: [f64::NEG_INFINITY, -95.0, f64::NEG_INFINITY],
            position_max_deg: [f64::INFINITY, 95.0, f64::INFINITY],
            ..Limits::default()
        };
        let mut t = Supervised::new(Box::new(Logged(log.clone())), limits);
        let e = t.demand_position(2, 95.5).await.unwrap_err().to_string();
        assert!(e.contains("95.5") && e.contains("[-95, 95]"), "{e}");
        let e = t.demand_rate(2, 1.0).await.unwrap_err().to_string();
        assert!(e.contains("axis 2") && e.contains("travel"), "{e}");
        assert!(log.lock().unwrap().is_empty(), "{:?}", log.lock().unwrap());
        t.demand_position(2, -95.0).await.unwrap();
        t.demand_position(1, 179.0).await.unwrap();
        t.demand_rate(3, 10.0).await.unwrap();
        // Rest is no motion: stopping an axis with end stops is always allowed.
        t.demand_rate(2, 0.0).await.unwrap();
        assert_eq!(
            *log.lock().unwrap(),
            ["position 2 -95", "position 1 179", "rate 3 10", "rate 2 0"]
        );

        // The thesis turns the middle axis through whole circles in its static group about y.
        let p = thesis(&Context::default());
        let e = check_procedure(&p, &limits).unwrap_err().to_string();
        assert!(
            e.contains("step 24 (group 3 (about y) θ = 112.5°): axis 2: position -112.5 deg is outside its travel"),
            "{e}"
        );
        let rate_on_2 = Limits {
            position_min_deg: [f64::NEG_INFINITY, f64::NEG_INFINITY, -180.0],
            position_max_deg: [f64::INFINITY, f64::INFINITY, 180.0],
            ..Limits::default()
        };
        let e = check_procedure(&p, &rate_on_2).unwrap_err().to_string();
        assert!(e.contains("axis 3: a rate of") && e.contains("[-180, 180]"), "{e}");
    }

    #[test]
    fn a_script_can_lower_the_limits_and_never_raise_them() {
        use ratectl_procedures::procedure::timing::LimitOverrides;
        let station = Limits::default();
        let lower = LimitOverrides {
            rate_dps: Some([50.0, 300.0, 20.0]),
            ..Default::default()
        };
        let l = station.tightened(&lower).unwrap();
        assert_eq!(l.rate_dps, [50.0, 300.0, 20.0]);
        assert_eq!(l.rate_accel_dps2, station.rate_accel_dps2);
        let higher = LimitOverrides {
            rate_accel_dps2: Some([100.0, 500.0, 100.0]),
            ..Default::default()
        };
        let e = station.tightened(&higher).unwrap_err();
        assert!(
            e.contains("rate_accel_dps2") && e.contains("axis 2 asks 500") && e.contains("absolute limit is 100"),
            "{e}"
        );
    }

    #[test]
    fn thesis_fits_the_default_limits_and_not_tight_ones() {
        let p = thesis(&Context::default());
        check_procedure(&p, &Limits::default()).unwrap();
        let tight = Limits {
            rate_dps: [300.0, 300.0, 150.0],
            ..Limits::default()
        };
        let e = check_procedure(&p, &tight).unwrap_err().to_string();
        assert!(e.contains("axis 3: rate 200 deg/s exceeds the limit 150"), "{e}");
        assert_eq!(e.matches("exceeds").count(), 6, "{e}");
    }
}
