//! A table with fewer than three axes, as a run sees it: the gimbal's outermost axes, the inner ones it has
//! not locked at 0°.
//!
//! The procedures, the reference inputs and the sequencer all think in three gimbal axes. A single-axis
//! table (an Ideal Aerosmith 1270VS, `sim-table --axes 1`) turns about the vertical: it is the gimbal's
//! outer axis, with the inner and middle axes locked at 0° (`frames::gimbal_axis`: the table's own axis
//! `k` of `n` is gimbal axis `3 − n + k`). [`LockedAxes`] shows the run exactly that, in gimbal numbering,
//! so nothing else needs to know: a locked axis reads at rest at 0°, servoed in Position while any of the
//! table's own axes is servoed and open when none is (so an E-stop reads "every interlock open"), and takes
//! the commands that leave it there (servo, Position mode, a 0° demand, limits) as done. Anything else is
//! refused, naming the axis. [`check_procedure`] refuses a procedure that would turn one, before anything
//! moves: the last guard, after `ratectl_procedures::procedure::adapt` has turned what the table cannot
//! reach into re-mounts of the IMU by hand (which the sequencer's `remount` carries out).

use async_trait::async_trait;
use ratectl_drivers::table::{AxisSel, AxisState, FactoryLimits, Interlock, LimitMode, Mode, AXES};
use ratectl_drivers::{Error as DriverError, Result as DriverResult, Table};
use ratectl_procedures::geometry::frames::{table_axis, wrap_deg};
use ratectl_procedures::procedure::{AxisDemand, Procedure};

/// How far from 0° a demand on a locked axis may be and still be 0°.
const AT_ZERO_DEG: f64 = 1e-9;

/// The state a locked axis reads: at rest at 0°, servoed (in Position) when `servoed`.
fn locked(servoed: bool) -> AxisState {
    let (mode, interlock) = if servoed {
        (Mode::Position, Interlock::Close)
    } else {
        (Mode::Off, Interlock::Open)
    };
    AxisState {
        mode,
        interlock,
        ..AxisState::AT_REST_OPEN
    }
}

/// A table of `axes` axes, seen as the gimbal's outermost ones with the others locked at 0°.
pub struct LockedAxes {
    inner: Box<dyn Table>,
    axes: u8,
}

impl LockedAxes {
    /// Asks the table how many axes it has, and returns it with that count; a three-axis table is returned
    /// as it is.
    pub async fn wrap(mut inner: Box<dyn Table>) -> DriverResult<(Box<dyn Table>, u8)> {
        let axes = inner.axis_count().await?;
        if axes >= AXES {
            return Ok((inner, axes));
        }
        tracing::info!(
            "the table has {axes} axis(es): {}, the inner ones locked at 0°",
            if axes == 1 {
                "the outer (vertical) gimbal axis"
            } else {
                "the middle and outer gimbal axes"
            }
        );
        Ok((Box::new(LockedAxes { inner, axes }), axes))
    }

    /// The table's own number of gimbal axis `axis`; `None` for a locked one.
    fn own(&self, axis: u8) -> Option<u8> {
        table_axis(axis, self.axes)
    }

    fn refuse(&self, axis: u8, what: &str) -> DriverError {
        DriverError::InvalidArgument(format!(
            "axis {axis}: the table has {} axis(es) (the outermost), and {what} would turn one it has not",
            self.axes
        ))
    }
}

/// A procedure as a table with fewer axes runs it, with what its re-mounts mean for the run.
pub struct Adapted {
    pub procedure: Procedure,
    /// "procedure 'P' on this 1-axis table re-mounts the IMU by hand 5 time(s), first before step 4", when
    /// it has re-mounts.
    pub remounts: Option<String>,
    /// Why it cannot run on this station (no `[cube]`), when it cannot.
    pub refused: Option<String>,
}

/// The procedure `name` (its dwells `dwell_s` where given) as a table of `axes` axes runs it, checked against
/// the limits (`cfg.limits` become those it runs under): what the table cannot reach becomes a re-mount by
/// hand (`ratectl_procedures::procedure::adapt`). `ratectl run` and the TUI both take it from here.
pub fn adapt(name: &str, dwell_s: Option<f64>, axes: u8, cfg: &mut crate::config::Config) -> anyhow::Result<Adapted> {
    let ctx = cfg.context();
    let mut p = Procedure::load_for(name, &ctx, &cfg.reach(axes))?;
    if let Some(d) = dwell_s {
        p.set_dwell_s(d)?;
    }
    cfg.limits = crate::engine::safety::limits_for(&p, &cfg.limits)?;
    crate::engine::safety::check_procedure(&p, &cfg.limits)?;
    check_procedure(&p, axes).map_err(anyhow::Error::msg)?;
    let list = p.remounts(&ctx);
    let remounts = list.first().map(|first| {
        format!(
            "procedure '{}' on this {axes}-axis table re-mounts the IMU by hand {} time(s), first before step {}",
            p.name,
            list.len(),
            first.index
        )
    });
    let refused = match (&remounts, cfg.cube) {
        (Some(what), None) => Some(format!(
            "{what}: describe the cube fixture in the station configuration's [cube] (squareness_arcsec at \
             least; see docs/src/hardware/serial-tcp-spi.md)"
        )),
        _ => None,
    };
    Ok(Adapted {
        procedure: p,
        remounts,
        refused,
    })
}

/// Refuses a procedure with a step that turns an axis a table of `axes` axes has not: every such step is
/// named with what it asks.
pub fn check_procedure(procedure: &Procedure, axes: u8) -> Result<(), String> {
    let mut turns = Vec::new();
    for step in &procedure.steps {
        let locked = usize::from(AXES.saturating_sub(axes));
        for (i, d) in step.demand.iter().enumerate().take(locked) {
            let what = match *d {
                AxisDemand::PositionDeg(p) if wrap_deg(p).abs() <= AT_ZERO_DEG => continue,
                AxisDemand::PositionDeg(p) => format!("to {p}°"),
                AxisDemand::RateDps(r) => format!("at {r} deg/s"),
            };
            turns.push(format!(
                "step {} (`{}`) turns axis {} {what}",
                step.index,
                step.label,
                i + 1
            ));
        }
    }
    if turns.is_empty() {
        return Ok(());
    }
    let n = turns.len();
    turns.truncate(3);
    Err(format!(
        "procedure `{}` needs axes this table ({axes} axis(es)) has not: {}{}. On a table with fewer axes the \
         IMU is re-mounted by hand where a cube placement reaches the step; this one none does: run a procedure \
         that turns only {}",
        procedure.name,
        turns.join("; "),
        if n > 3 {
            format!(" (and {} more)", n - 3)
        } else {
            String::new()
        },
        if axes == 1 {
            "axis 3, the outer (vertical) one"
        } else {
            "axes 2 and 3"
        }
    ))
}

#[async_trait]
impl Table for LockedAxes {
    async fn identify(&mut self) -> DriverResult<String> {
        self.inner.identify().await
    }
    async fn reset_faults(&mut self) -> DriverResult<()> {
        self.inner.reset_faults().await
    }
    async fn set_interlock(&mut self, axis: AxisSel, closed: bool) -> DriverResult<()> {
        match axis {
            AxisSel::All => self.inner.set_interlock(axis, closed).await,
            AxisSel::One(a) => match self.own(a) {
                Some(t) => self.inner.set_interlock(AxisSel::One(t), closed).await,
                None => Ok(()),
            },
        }
    }
    async fn set_mode(&mut self, axis: AxisSel, mode: Mode) -> DriverResult<()> {
        match axis {
            AxisSel::All => self.inner.set_mode(axis, mode).await,
            AxisSel::One(a) => match self.own(a) {
                Some(t) => self.inner.set_mode(AxisSel::One(t), mode).await,
                None if mode == Mode::Position => Ok(()),
                None => Err(self.refuse(a, &format!("{mode} mode"))),
            },
        }
    }
    async fn demand_position(&mut self, axis: u8, position_deg: f64) -> DriverResult<()> {
        match self.own(axis) {
            Some(t) => self.inner.demand_position(t, position_deg).await,
            None if wrap_deg(position_deg).abs() <= AT_ZERO_DEG => Ok(()),
            None => Err(self.refuse(axis, &format!("a position of {position_deg}°"))),
        }
    }
    async fn demand_rate(&mut self, axis: u8, rate_dps: f64) -> DriverResult<()> {
        match self.own(axis) {
            Some(t) => self.inner.demand_rate(t, rate_dps).await,
            None => Err(self.refuse(axis, &format!("a rate of {rate_dps} deg/s"))),
        }
    }
    async fn set_rate_limit(&mut self, mode: LimitMode, axis: AxisSel, rate_dps: f64) -> DriverResult<()> {
        match axis {
            AxisSel::All => self.inner.set_rate_limit(mode, axis, rate_dps).await,
            AxisSel::One(a) => match self.own(a) {
                Some(t) => self.inner.set_rate_limit(mode, AxisSel::One(t), rate_dps).await,
                None => Ok(()),
            },
        }
    }
    async fn set_accel_limit(&mut self, mode: LimitMode, axis: AxisSel, accel_dps2: f64) -> DriverResult<()> {
        match axis {
            AxisSel::All => self.inner.set_accel_limit(mode, axis, accel_dps2).await,
            AxisSel::One(a) => match self.own(a) {
                Some(t) => self.inner.set_accel_limit(mode, AxisSel::One(t), accel_dps2).await,
                None => Ok(()),
            },
        }
    }
    async fn set_watchdog_ms(&mut self, ms: u32) -> DriverResult<()> {
        self.inner.set_watchdog_ms(ms).await
    }
    /// The table's axes in their gimbal places, the others locked.
    async fn read_state(&mut self) -> DriverResult<[AxisState; 3]> {
        let own = self.inner.read_state().await?;
        let servoed = own[..usize::from(self.axes)]
            .iter()
            .any(|a| a.interlock == Interlock::Close);
        Ok(std::array::from_fn(|i| match self.own(i as u8 + 1) {
            Some(t) => own[usize::from(t - 1)],
            None => locked(servoed),
        }))
    }
    async fn pop_error(&mut self) -> DriverResult<Option<(u32, String)>> {
        self.inner.pop_error().await
    }
    /// In gimbal places; a locked axis has no limit.
    async fn factory_limits(&mut self) -> DriverResult<Option<[FactoryLimits; 3]>> {
        let Some(own) = self.inner.factory_limits().await? else {
            return Ok(None);
        };
        let none = FactoryLimits {
            rate_dps: f64::INFINITY,
            accel_dps2: f64::INFINITY,
        };
        Ok(Some(std::array::from_fn(|i| match self.own(i as u8 + 1) {
            Some(t) => own[usize::from(t - 1)],
            None => none,
        })))
    }
    async fn set_lockout(&mut self, on: bool) -> DriverResult<()> {
        self.inner.set_lockout(on).await
    }
    /// Three, in gimbal numbering: the locked axes take every command that leaves them at 0°.
    async fn axis_count(&mut self) -> DriverResult<u8> {
        Ok(AXES)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ratectl_procedures::procedure::{Context, Procedure};

    /// A one-axis table whose own axis is servoed or not, and records what it was told.
    struct One {
        servoed: bool,
        told: std::sync::Arc<std::sync::Mutex<Vec<String>>>,
    }

    impl One {
        fn tell(&self, what: String) {
            self.told.lock().unwrap().push(what);
        }
    }

    #[async_trait]
    impl Table for One {
        async fn identify(&mut self) -> DriverResult<String> {
            Ok("one".into())
        }
        async fn reset_faults(&mut self) -> DriverResult<()> {
            Ok(())
        }
        async fn set_interlock(&mut self, axis: AxisSel, closed: bool) -> DriverResult<()> {
            self.tell(format!("interlock {axis} {closed}"));
            self.servoed = closed;
            Ok(())
        }
        async fn set_mode(&mut self, axis: AxisSel, mode: Mode) -> DriverResult<()> {
            self.tell(format!("mode {axis} {mode}"));
            Ok(())
        }
        async fn demand_position(&mut self, axis: u8, p: f64) -> DriverResult<()> {
            self.tell(format!("position {axis} {p}"));
            Ok(())
        }
        async fn demand_rate(&mut self, axis: u8, r: f64) -> DriverResult<()> {
            self.tell(format!("rate {axis} {r}"));
            Ok(())
        }
        async fn set_rate_limit(&mut self, _: LimitMode, axis: AxisSel, v: f64) -> DriverResult<()> {
            self.tell(format!("rate limit {axis} {v}"));
            Ok(())
        }
        async fn set_accel_limit(&mut self, _: LimitMode, axis: AxisSel, v: f64) -> DriverResult<()> {
            self.tell(format!("accel limit {axis} {v}"));
            Ok(())
        }
        async fn set_watchdog_ms(&mut self, _: u32) -> DriverResult<()> {
            Ok(())
        }
        async fn read_state(&mut self) -> DriverResult<[AxisState; 3]> {
            let mut st = [AxisState::AT_REST_OPEN; 3];
            st[0].position_deg = 45.0;
            if self.servoed {
                st[0].interlock = Interlock::Close;
                st[0].mode = Mode::Rate;
            }
            Ok(st)
        }
        async fn pop_error(&mut self) -> DriverResult<Option<(u32, String)>> {
            Ok(None)
        }
        async fn factory_limits(&mut self) -> DriverResult<Option<[FactoryLimits; 3]>> {
            Ok(None)
        }
        async fn set_lockout(&mut self, _: bool) -> DriverResult<()> {
            Ok(())
        }
        async fn axis_count(&mut self) -> DriverResult<u8> {
            Ok(1)
        }
    }

    #[tokio::test]
    async fn a_one_axis_table_is_the_outer_axis_with_the_others_locked() {
        let told = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
        let one = One {
            servoed: false,
            told: told.clone(),
        };
        let (mut t, axes) = LockedAxes::wrap(Box::new(one)).await.unwrap();
        assert_eq!((axes, t.axis_count().await.unwrap()), (1, 3));
        let st = t.read_state().await.unwrap();
        assert_eq!(st[2].position_deg, 45.0, "the table's axis is the outer one");
        assert_eq!(
            (st[0].interlock, st[1].mode),
            (Interlock::Open, Mode::Off),
            "released with it"
        );
        t.set_interlock(AxisSel::All, true).await.unwrap();
        let st = t.read_state().await.unwrap();
        assert_eq!(
            (st[0], st[1].interlock),
            (locked(true), Interlock::Close),
            "servoed with it"
        );
        // The locked axes take what leaves them at 0°, and refuse what would turn them.
        t.set_mode(AxisSel::One(1), Mode::Position).await.unwrap();
        t.demand_position(2, 360.0).await.unwrap();
        t.set_rate_limit(LimitMode::Rate, AxisSel::One(1), 5.0).await.unwrap();
        let e = t.demand_position(1, 90.0).await.unwrap_err().to_string();
        assert!(e.contains("axis 1") && e.contains("1 axis(es)"), "{e}");
        assert!(t.demand_rate(2, 1.0).await.is_err());
        assert!(t.set_mode(AxisSel::One(2), Mode::Rate).await.is_err());
        // The outer axis reaches the table's axis 1.
        t.set_mode(AxisSel::One(3), Mode::Rate).await.unwrap();
        t.demand_rate(3, 20.0).await.unwrap();
        t.set_accel_limit(LimitMode::Rate, AxisSel::One(3), 50.0).await.unwrap();
        t.set_interlock(AxisSel::All, false).await.unwrap();
        let st = t.read_state().await.unwrap();
        assert!(st.iter().all(|a| a.interlock == Interlock::Open), "{st:?}");
        assert_eq!(
            *told.lock().unwrap(),
            [
                "interlock ALL true",
                "mode 1 Rate",
                "rate 1 20",
                "accel limit 1 50",
                "interlock ALL false"
            ],
            "the locked axes' commands never reach the table; the outer axis's reach its axis 1"
        );
    }

    #[test]
    fn a_procedure_that_turns_a_missing_axis_is_refused_naming_its_steps() {
        let ctx = Context::default();
        let six = Procedure::load("six-position", &ctx).unwrap();
        let e = check_procedure(&six, 1).unwrap_err();
        assert!(
            e.contains("`six-position`") && e.contains("1 axis(es)") && e.contains("turns axis"),
            "{e}"
        );
        assert!(e.contains("more)"), "{e}");
        assert!(check_procedure(&six, 3).is_ok());
        let toml = "name = \"spin\"\nsample_rate_hz = 1000\ndwell_samples = 100\n\n[[step]]\nposition_deg = [0, 0, 90]\n\n[[step]]\nposition_deg = [0, 0, 0]\nrate_dps = 20\nrate_axis = 3\n";
        let spin = Procedure::from_toml(toml, "spin.toml", &ctx).unwrap();
        assert!(check_procedure(&spin, 1).is_ok(), "the outer axis alone");
        let tilt = Procedure::from_toml(&toml.replace("[0, 0, 90]", "[0, 45, 90]"), "tilt.toml", &ctx).unwrap();
        let e = check_procedure(&tilt, 1).unwrap_err();
        assert!(
            e.contains("step 1 (`") && e.contains("turns axis 2 to 45°") && e.contains("only axis 3, the outer"),
            "{e}"
        );
        assert!(check_procedure(&tilt, 2).is_ok(), "middle and outer");
    }
}
