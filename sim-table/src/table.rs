//! Table physics: three servoed gimbal axes stepped at a fixed dt.
//!
//! Index 0 is ACL axis 1 (inner), 1 the middle, 2 the outer axis. Axes are continuous (no travel limits);
//! positions are kept wrapped to (−180, 180] with `frames::wrap_deg`, which is also what is reported.
//!
//! Position moves take the least path and a time-optimal-ish profile within the position-mode limits, and
//! they END EXACTLY on the target with rate and acceleration exactly 0: the calibration fit relies on exact
//! static positions. Rate mode slews the rate to the demand within the rate-mode acceleration limit and ends
//! exactly on the demand. Synthesis mode adds the sinusoid of [`crate::oscillator`] to the position the axis
//! held when it entered the mode.

use crate::oscillator::{OscConfig, OscDemand, Oscillator};
use ratectl_procedures::geometry::frames::{gimbal_axis, wrap_deg, AxisTriple};
use serde::{Deserialize, Serialize};

// The same words as the controller's driver reads them, so both ends of the link share one definition.
pub use ratectl_drivers::table::{Interlock, Mode};

/// Which mode's limit set a `:Limit` command addresses (`P`, `R` or `S`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LimitSet {
    Position,
    Rate,
    Synthesis,
}

/// Which quantity a limit bounds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LimitKind {
    Rate,
    Acceleration,
}

/// The smallest rate (deg/s) or acceleration (deg/s²) limit taken. Below it a move would not end in the
/// table's life anyway, and braking distances (`v²/2a`) overflow: a limit of 5e-324 made a position NaN.
pub const MIN_LIMIT: f64 = 1e-6;

/// A rate and an acceleration limit.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Limits {
    pub rate_dps: f64,
    pub accel_dps2: f64,
}

/// Limits and start state of the table.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TableConfig {
    /// Hard limits no settable limit or demand may exceed, per axis.
    pub absolute: [Limits; 3],
    /// Initial position-mode limits, per axis.
    pub position_mode: [Limits; 3],
    /// Initial rate-mode limits, per axis.
    pub rate_mode: [Limits; 3],
    /// Initial Synthesis-mode limits, per axis: what the oscillator's peaks are checked against.
    pub synthesis_mode: [Limits; 3],
    /// Where the axes start, degrees.
    pub initial_position_deg: AxisTriple,
    /// How many axes the table has, 1 to 3. A table with fewer has the outermost ones: its axis 1 is the
    /// outer (vertical) gimbal axis when it has one, the middle when it has two (`frames::gimbal_axis`).
    /// The gimbal axes it has not stay where they start, and its protocols number only its own.
    pub axes: u8,
}

impl Default for TableConfig {
    fn default() -> Self {
        TableConfig {
            absolute: [Limits {
                rate_dps: 500.0,
                accel_dps2: 1000.0,
            }; 3],
            position_mode: [Limits {
                rate_dps: 100.0,
                accel_dps2: 100.0,
            }; 3],
            rate_mode: [Limits {
                rate_dps: 300.0,
                accel_dps2: 100.0,
            }; 3],
            synthesis_mode: [Limits {
                rate_dps: 100.0,
                accel_dps2: 100.0,
            }; 3],
            initial_position_deg: [0.0; 3],
            axes: 3,
        }
    }
}

impl TableConfig {
    /// Checks every limit is positive, finite and within the absolute limits.
    pub fn validate(&self) -> Result<(), String> {
        if !(1..=3).contains(&self.axes) {
            return Err(format!("axes {}: a table has 1, 2 or 3 axes", self.axes));
        }
        for ax in 0..3 {
            let abs = self.absolute[ax];
            let ok = |v: f64| v.is_finite() && v >= MIN_LIMIT;
            if !ok(abs.rate_dps) || !ok(abs.accel_dps2) {
                return Err(format!(
                    "axis {}: absolute limits must be finite and at least {MIN_LIMIT}",
                    ax + 1
                ));
            }
            for (name, l) in [
                ("position-mode", self.position_mode[ax]),
                ("rate-mode", self.rate_mode[ax]),
                ("synthesis-mode", self.synthesis_mode[ax]),
            ] {
                if !ok(l.rate_dps) || !ok(l.accel_dps2) || l.rate_dps > abs.rate_dps || l.accel_dps2 > abs.accel_dps2 {
                    return Err(format!(
                        "axis {}: {name} limits must be at least {MIN_LIMIT} and within the absolute limits",
                        ax + 1
                    ));
                }
            }
            if !self.initial_position_deg[ax].is_finite() {
                return Err(format!("axis {}: initial position must be finite", ax + 1));
            }
        }
        Ok(())
    }
}

/// Why the table refused a command. Each maps to one ACL error code.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TableError {
    #[error("axis {0} not ready: {1}")]
    NotReady(u8, &'static str),
    #[error("axis {0} fault latched")]
    FaultLatched(u8),
    #[error("host watchdog expired")]
    WatchdogExpired,
    #[error("{0} out of range")]
    OutOfRange(String),
    #[error("{0} beyond absolute limit")]
    BeyondAbsolute(String),
    #[error("axis {0}: the table has no such axis")]
    NoSuchAxis(u8),
}

impl TableError {
    /// The ACL error code.
    pub fn code(&self) -> u32 {
        match self {
            TableError::NotReady(..) => 201,
            TableError::FaultLatched(_) => 202,
            TableError::WatchdogExpired => 301,
            TableError::OutOfRange(_) => 103,
            TableError::BeyondAbsolute(_) => 104,
            TableError::NoSuchAxis(_) => 102,
        }
    }
}

/// One axis at one instant, for tests and the controller's in-process checks.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AxisSnapshot {
    /// Wrapped to (−180, 180].
    pub position_deg: f64,
    pub rate_dps: f64,
    pub accel_dps2: f64,
    pub mode: Mode,
    pub interlock: Interlock,
}

#[derive(Debug, Clone)]
struct Axis {
    pos_deg: f64,
    rate_dps: f64,
    accel_dps2: f64,
    mode: Mode,
    servo: bool,
    fault: bool,
    /// Braking to rest, then mode Off (interlock open, fault, or `:Mode Off` while moving).
    stopping: bool,
    /// Seized (an injected fault): holds its position whatever it is told, reports no fault.
    stuck: bool,
    /// A quick stop's deceleration, used instead of the mode's limit while `stopping`.
    quick_decel_dps2: Option<f64>,
    target_deg: f64,
    rate_demand_dps: f64,
    /// A mode chosen while the interlock was open, taken when it closes (TM-8004 lets `:Mode` come first).
    mode_on_close: Option<Mode>,
    /// Synthesis mode's generator, and the position it oscillates about.
    osc: Oscillator,
    synth_center_deg: f64,
    /// Index by [`LimitSet`]: 0 position mode, 1 rate mode, 2 Synthesis mode.
    limits: [Limits; 3],
    absolute: Limits,
}

/// Wraps to (−180, 180] but returns values already inside unchanged, bit for bit, so a demanded
/// position is reached exactly (wrap_deg's rem_euclid can move the last bit of a negative angle).
fn wrap_exact(a_deg: f64) -> f64 {
    if a_deg > -180.0 && a_deg <= 180.0 {
        a_deg
    } else {
        wrap_deg(a_deg)
    }
}

impl Axis {
    fn at_target(&self) -> bool {
        match self.mode {
            _ if self.stopping => false,
            Mode::Position => self.pos_deg == self.target_deg && self.rate_dps == 0.0,
            Mode::Rate => self.rate_dps == self.rate_demand_dps,
            Mode::Off => self.rate_dps == 0.0,
            Mode::Synthesis => self.osc.at_demand(),
        }
    }

    fn interlock(&self) -> Interlock {
        if self.fault {
            Interlock::Fault
        } else if self.servo {
            Interlock::Close
        } else {
            Interlock::Open
        }
    }

    fn active_limits(&self) -> Limits {
        match self.mode {
            Mode::Rate => self.limits[1],
            Mode::Synthesis => self.limits[2],
            _ => self.limits[0],
        }
    }

    /// Where the axis comes to rest when braking at `accel_dps2` from now.
    fn stop_point(&self, accel_dps2: f64) -> f64 {
        wrap_deg(self.pos_deg + self.rate_dps * self.rate_dps.abs() / (2.0 * accel_dps2))
    }

    /// Puts the axis in Position mode holding where it comes to rest.
    fn brake_and_hold(&mut self) {
        let a = self.limits[0].accel_dps2;
        self.target_deg = if self.rate_dps == 0.0 {
            self.pos_deg
        } else {
            self.stop_point(a)
        };
        self.mode = Mode::Position;
        self.stopping = false;
        self.quick_decel_dps2 = None;
    }

    fn advance(&mut self, v_new: f64, dt: f64) {
        // Trapezoidal integration: braking from v at a covers exactly v²/2a, matching the profile.
        let dpos = 0.5 * (self.rate_dps + v_new) * dt;
        self.accel_dps2 = (v_new - self.rate_dps) / dt;
        self.rate_dps = v_new;
        if dpos != 0.0 {
            self.pos_deg = wrap_exact(self.pos_deg + dpos);
        }
    }

    /// Slews the rate toward `demand` by at most `a·dt`, landing exactly on it.
    fn slew_to(&mut self, demand: f64, a: f64, dt: f64) {
        let dv = demand - self.rate_dps;
        let v_new = if dv.abs() <= a * dt {
            demand
        } else {
            self.rate_dps + dv.signum() * a * dt
        };
        self.advance(v_new, dt);
    }

    fn step(&mut self, dt: f64) {
        if self.stuck {
            self.rate_dps = 0.0;
            self.accel_dps2 = 0.0;
            if self.stopping {
                self.stopping = false;
                self.mode = Mode::Off;
            }
            return;
        }
        if self.stopping {
            let a = self.quick_decel_dps2.unwrap_or(self.active_limits().accel_dps2);
            self.slew_to(0.0, a, dt);
            if self.rate_dps == 0.0 {
                self.stopping = false;
                self.quick_decel_dps2 = None;
                self.mode = Mode::Off;
                self.accel_dps2 = 0.0;
            }
            return;
        }
        match self.mode {
            Mode::Off => {
                self.rate_dps = 0.0;
                self.accel_dps2 = 0.0;
            }
            Mode::Rate => {
                let l = self.limits[1];
                self.slew_to(self.rate_demand_dps, l.accel_dps2, dt);
            }
            Mode::Position => self.step_position(dt),
            Mode::Synthesis => {
                let s = self.osc.step(dt);
                self.pos_deg = wrap_exact(self.synth_center_deg + s.offset_deg);
                self.rate_dps = s.rate_dps;
                self.accel_dps2 = s.accel_dps2;
            }
        }
    }

    fn step_position(&mut self, dt: f64) {
        let Limits {
            rate_dps: vmax,
            accel_dps2: a,
        } = self.limits[0];
        let v = self.rate_dps;
        let err = wrap_deg(self.target_deg - self.pos_deg);
        if err == 0.0 && v == 0.0 {
            self.pos_deg = self.target_deg;
            self.accel_dps2 = 0.0;
            return;
        }
        let dv_max = a * dt;
        // Within one step of the target and slow enough to stop in one step: snap. The jump is at most
        // (|v| + a·dt)·dt and the implied deceleration |v|/dt is within the limit.
        if v.abs() <= dv_max && err.abs() <= (v.abs() + dv_max) * dt {
            self.pos_deg = self.target_deg;
            self.accel_dps2 = -v / dt;
            self.rate_dps = 0.0;
            return;
        }
        // The fastest rate after this step from which braking at `a` still stops at the target: with
        // trapezoidal integration the step covers (v + v')·dt/2 and braking from v' covers v'²/2a, so
        // v'²/2a + v'·dt/2 ≤ |err| − v·dt/2, solved for v'. Without the dt terms the profile lags and
        // overshoots.
        let s = err.signum();
        let room = (err.abs() - s * v * dt * 0.5).max(0.0);
        let h = 0.5 * a * dt;
        let v_des = s * vmax.min((h * h + 2.0 * a * room).sqrt() - h);
        self.slew_to(v_des, a, dt);
    }

    fn snapshot(&self) -> AxisSnapshot {
        AxisSnapshot {
            position_deg: self.pos_deg,
            rate_dps: self.rate_dps,
            accel_dps2: self.accel_dps2,
            mode: self.mode,
            interlock: self.interlock(),
        }
    }
}

/// The three-axis table.
#[derive(Debug, Clone)]
pub struct Table {
    axes: [Axis; 3],
    /// How many of them the table has (see [`TableConfig::axes`]).
    fitted: u8,
    watchdog_latched: bool,
    /// See [`Table::take_profile_completed`].
    profile_completed: bool,
}

/// Refuses an oscillator whose peaks could exceed the Synthesis limits (103) or the absolute limits (104).
fn check_oscillator(axis: u8, osc: &Oscillator, limits: Limits, absolute: Limits) -> Result<(), TableError> {
    let (rate, accel) = osc.peak_bounds();
    let error_of: [fn(String) -> TableError; 2] = [TableError::BeyondAbsolute, TableError::OutOfRange];
    for (lim, error) in [absolute, limits].into_iter().zip(error_of) {
        for (q, v, unit, max) in [
            ("rate", rate, "deg/s", lim.rate_dps),
            ("acceleration", accel, "deg/s^2", lim.accel_dps2),
        ] {
            if v > max {
                return Err(error(format!(
                    "axis {axis}: oscillator peak {q} {v:.6} {unit} (slews included) vs limit {max}"
                )));
            }
        }
    }
    Ok(())
}

impl Table {
    pub fn new(config: &TableConfig) -> Self {
        let axis = |i: usize| Axis {
            pos_deg: wrap_exact(config.initial_position_deg[i]),
            rate_dps: 0.0,
            accel_dps2: 0.0,
            mode: Mode::Off,
            servo: false,
            fault: false,
            stopping: false,
            stuck: false,
            quick_decel_dps2: None,
            target_deg: wrap_exact(config.initial_position_deg[i]),
            rate_demand_dps: 0.0,
            mode_on_close: None,
            osc: Oscillator::default(),
            synth_center_deg: 0.0,
            limits: [config.position_mode[i], config.rate_mode[i], config.synthesis_mode[i]],
            absolute: config.absolute[i],
        };
        Table {
            axes: [axis(0), axis(1), axis(2)],
            fitted: config.axes.clamp(1, 3),
            watchdog_latched: false,
            profile_completed: false,
        }
    }

    /// Advances every axis by `dt_s`.
    pub fn step(&mut self, dt_s: f64) {
        for a in &mut self.axes {
            let before = a.at_target();
            a.step(dt_s);
            if a.servo && !before && a.at_target() {
                self.profile_completed = true;
            }
        }
    }

    /// Whether a servoed axis completed a profile (reached its position or rate demand, or the oscillator's)
    /// since the last call: the event behind `*STB?`'s ACP bit.
    pub fn take_profile_completed(&mut self) -> bool {
        std::mem::take(&mut self.profile_completed)
    }

    /// Gimbal angles (deg, wrapped) and rates (deg/s), index 0 = inner: the input of `frames::imu_inputs`.
    pub fn kinematics(&self) -> (AxisTriple, AxisTriple) {
        (
            self.axes.each_ref().map(|a| a.pos_deg),
            self.axes.each_ref().map(|a| a.rate_dps),
        )
    }

    pub fn snapshot(&self) -> [AxisSnapshot; 3] {
        self.axes.each_ref().map(Axis::snapshot)
    }

    /// Snapshot of one axis (1..=3); `None` for a bad axis number.
    pub fn axis(&self, axis: u8) -> Option<AxisSnapshot> {
        self.idx(axis).map(|i| self.axes[i].snapshot())
    }

    /// The current rate or acceleration limit of one axis.
    pub fn limit(&self, axis: u8, set: LimitSet, kind: LimitKind) -> Option<f64> {
        let a = &self.axes[self.idx(axis)?];
        let l = a.limits[set as usize];
        Some(match kind {
            LimitKind::Rate => l.rate_dps,
            LimitKind::Acceleration => l.accel_dps2,
        })
    }

    pub fn fault_latched(&self) -> bool {
        self.axes.iter().any(|a| a.fault)
    }

    pub fn watchdog_latched(&self) -> bool {
        self.watchdog_latched
    }

    pub fn any_moving(&self) -> bool {
        self.axes.iter().any(|a| a.rate_dps != 0.0)
    }

    /// Every servoed axis is where it was told to be (vacuously true when none is servoed).
    pub fn all_at_target(&self) -> bool {
        self.axes.iter().filter(|a| a.servo).all(Axis::at_target)
    }

    /// One axis (1..=3) is where it was told to be: at its position target at rest, at its rate
    /// demand, or at rest in Off; false while braking and for a bad axis number.
    pub fn axis_at_target(&self, axis: u8) -> bool {
        self.idx(axis).is_some_and(|i| self.axes[i].at_target())
    }

    /// The absolute limits of one axis (1..=3).
    pub fn absolute_limits(&self, axis: u8) -> Option<Limits> {
        self.idx(axis).map(|i| self.axes[i].absolute)
    }

    /// Quick stop of one axis (1..=3), as a CiA 402 drive does it: servo off, brake to rest at
    /// `decel_dps2` (clamped to the absolute acceleration limit; `None` brakes at that limit), then Off.
    pub fn quick_stop(&mut self, axis: u8, decel_dps2: Option<f64>) -> Result<(), TableError> {
        let i = self.index(axis)?;
        let a = &mut self.axes[i];
        let abs = a.absolute.accel_dps2;
        let d = decel_dps2
            .filter(|d| d.is_finite() && *d > 0.0)
            .map_or(abs, |d| d.min(abs));
        a.servo = false;
        if a.mode != Mode::Off {
            a.stopping = true;
            a.quick_decel_dps2 = Some(d);
        }
        Ok(())
    }

    /// Clears the latched fault of one axis (1..=3) only; it stays servo-off until closed again.
    pub fn reset_axis(&mut self, axis: u8) -> Result<(), TableError> {
        let i = self.index(axis)?;
        self.axes[i].fault = false;
        Ok(())
    }

    fn motion_allowed(&self, i: usize) -> Result<(), TableError> {
        if self.watchdog_latched {
            return Err(TableError::WatchdogExpired);
        }
        if self.axes[i].fault {
            return Err(TableError::FaultLatched(i as u8 + 1));
        }
        Ok(())
    }

    /// The index of an axis the table has. The protocol layers check axis numbers too; this keeps the
    /// library API panic-free on its own, and refuses the axes a table with fewer has not.
    fn index(&self, axis: u8) -> Result<usize, TableError> {
        match self.idx(axis) {
            Some(i) => Ok(i),
            None if (1..=3).contains(&axis) => Err(TableError::NoSuchAxis(axis)),
            None => Err(TableError::OutOfRange(format!("axis {axis}"))),
        }
    }

    /// The index in `axes` (the gimbal's, physical) of the table's own axis `axis`: a table with fewer
    /// axes has the outermost ones (`frames::gimbal_axis`).
    fn idx(&self, axis: u8) -> Option<usize> {
        gimbal_axis(axis, self.fitted).map(|g| usize::from(g - 1))
    }

    /// How many axes the table has.
    pub fn axis_count(&self) -> u8 {
        self.fitted
    }

    /// Servo on. An axis in Off becomes Position holding its position.
    pub fn interlock_close(&mut self, axis: u8) -> Result<(), TableError> {
        let i = self.index(axis)?;
        self.motion_allowed(i)?;
        let a = &mut self.axes[i];
        if a.stopping || a.mode == Mode::Off {
            a.brake_and_hold();
            if a.mode_on_close == Some(Mode::Rate) {
                a.rate_demand_dps = 0.0;
                a.mode = Mode::Rate;
            }
        }
        a.mode_on_close = None;
        a.servo = true;
        Ok(())
    }

    /// Servo off: brake to rest within the acceleration limit, then mode Off. Always allowed.
    pub fn interlock_open(&mut self, axis: u8) -> Result<(), TableError> {
        let i = self.index(axis)?;
        let a = &mut self.axes[i];
        a.servo = false;
        if a.mode != Mode::Off {
            a.stopping = true;
        }
        Ok(())
    }

    /// Clears latched faults and the watchdog latch. Faulted axes stay servo-off until closed again.
    pub fn reset(&mut self) {
        self.watchdog_latched = false;
        for a in &mut self.axes {
            a.fault = false;
        }
    }

    /// Latches a fault on an axis (1..=3): it brakes to rest and goes servo-off.
    pub fn inject_fault(&mut self, axis: u8) -> Result<(), TableError> {
        let i = self.index(axis)?;
        let a = &mut self.axes[i];
        a.fault = true;
        a.servo = false;
        if a.mode != Mode::Off {
            a.stopping = true;
        }
        Ok(())
    }

    /// Seizes an axis (1..=3), for good: it stops where it is and no longer follows demands, while it
    /// accepts them and reports no fault, like a jammed bearing the drive does not notice.
    pub fn seize(&mut self, axis: u8) -> Result<(), TableError> {
        let i = self.index(axis)?;
        self.axes[i].stuck = true;
        Ok(())
    }

    /// Host watchdog expired: every servoed axis brakes to rest and holds; motion commands are refused
    /// until [`Table::reset`].
    pub fn watchdog_expire(&mut self) {
        self.watchdog_latched = true;
        for a in self.axes.iter_mut().filter(|a| a.servo && !a.stopping) {
            match a.mode {
                Mode::Position | Mode::Synthesis => a.brake_and_hold(),
                Mode::Rate => a.rate_demand_dps = 0.0,
                Mode::Off => {}
            }
        }
    }

    pub fn set_mode(&mut self, axis: u8, mode: Mode) -> Result<(), TableError> {
        let i = self.index(axis)?;
        if mode == Mode::Off {
            // Going to Off is always safe: brake, then Off.
            let a = &mut self.axes[i];
            a.mode_on_close = None;
            if a.mode != Mode::Off {
                a.stopping = true;
            }
            return Ok(());
        }
        self.motion_allowed(i)?;
        let a = &mut self.axes[i];
        if !a.servo {
            // Chosen before the interlock closes (`:Mode:Position ALL` first): the axis takes it on closing.
            // It holds still either way; Synthesis needs a servoed axis at rest to start from.
            if mode == Mode::Synthesis {
                return Err(TableError::NotReady(axis, "interlock open"));
            }
            a.mode_on_close = Some(mode);
            return Ok(());
        }
        match mode {
            Mode::Position if a.mode != Mode::Position || a.stopping => a.brake_and_hold(),
            Mode::Rate if a.mode != Mode::Rate || a.stopping => {
                // Start from the demand 0, so a position move in progress brakes instead of running on.
                a.rate_demand_dps = 0.0;
                a.mode = Mode::Rate;
                a.stopping = false;
            }
            Mode::Synthesis if a.mode != Mode::Synthesis => {
                // The centre is where the axis holds: it must be at rest there (TM-8004: best entered from
                // Position mode, whose demand is the centre).
                let at_rest = a.at_target() && a.rate_dps == 0.0;
                if !at_rest {
                    return Err(TableError::NotReady(
                        axis,
                        "Synthesis starts from rest (Position mode at its demand)",
                    ));
                }
                let mut osc = a.osc.clone();
                osc.start();
                check_oscillator(axis, &osc, a.limits[2], a.absolute)?;
                a.osc = osc;
                a.synth_center_deg = a.pos_deg;
                a.mode = Mode::Synthesis;
            }
            _ => {}
        }
        Ok(())
    }

    /// Stop: a servoed axis brakes to rest at its position-mode acceleration and holds there in Position
    /// mode, whatever mode it was in (an Ideal Aerosmith `STO`, an Actidyn `MOD <ax>,STP`).
    pub fn stop_and_hold(&mut self, axis: u8) -> Result<(), TableError> {
        let i = self.index(axis)?;
        let a = &mut self.axes[i];
        if a.servo {
            a.brake_and_hold();
        }
        Ok(())
    }

    /// `:Demand:Oscillator`: the sinusoid Synthesis mode runs, or slews to if it runs already. Refused when its
    /// peak rate or acceleration, slews included, could exceed the Synthesis limits.
    pub fn demand_oscillator(&mut self, axis: u8, demand: OscDemand) -> Result<(), TableError> {
        let i = self.index(axis)?;
        let OscDemand {
            amplitude_deg,
            frequency_hz,
            phase_deg,
        } = demand;
        if !(amplitude_deg.is_finite() && phase_deg.is_finite() && frequency_hz.is_finite() && frequency_hz >= 0.0) {
            return Err(TableError::OutOfRange(format!(
                "oscillator {amplitude_deg} deg, {frequency_hz} Hz, {phase_deg} deg"
            )));
        }
        let a = &self.axes[i];
        if a.mode == Mode::Synthesis {
            self.motion_allowed(i)?;
        }
        let a = &mut self.axes[i];
        let mut osc = a.osc.clone();
        osc.demand = demand;
        check_oscillator(axis, &osc, a.limits[2], a.absolute)?;
        a.osc = osc;
        Ok(())
    }

    /// `:Configure:Oscillator`'s slews; checked as [`Table::demand_oscillator`] is.
    pub fn configure_oscillator(&mut self, axis: u8, config: OscConfig) -> Result<(), TableError> {
        let i = self.index(axis)?;
        let positive = |v: f64| v.is_finite() && v > 0.0;
        if !(positive(config.amp_slew_dps) && positive(config.freq_slew)) {
            return Err(TableError::OutOfRange(format!(
                "oscillator slews {} deg/s, {}",
                config.amp_slew_dps, config.freq_slew
            )));
        }
        let a = &mut self.axes[i];
        let mut osc = a.osc.clone();
        osc.config = config;
        check_oscillator(axis, &osc, a.limits[2], a.absolute)?;
        a.osc = osc;
        Ok(())
    }

    /// The oscillator of one axis (1..=3): its demand and slews.
    pub fn oscillator(&self, axis: u8) -> Option<&Oscillator> {
        self.idx(axis).map(|i| &self.axes[i].osc)
    }

    fn demand_ready(&self, axis: u8, i: usize, mode: Mode) -> Result<(), TableError> {
        self.motion_allowed(i)?;
        let a = &self.axes[i];
        if !a.servo {
            return Err(TableError::NotReady(axis, "interlock open"));
        }
        if a.mode != mode || a.stopping {
            return Err(TableError::NotReady(
                axis,
                if mode == Mode::Position {
                    "not in Position mode"
                } else {
                    "not in Rate mode"
                },
            ));
        }
        Ok(())
    }

    /// Moves to `position_deg` by the least path.
    pub fn demand_position(&mut self, axis: u8, position_deg: f64) -> Result<(), TableError> {
        let i = self.index(axis)?;
        if !position_deg.is_finite() {
            return Err(TableError::OutOfRange(format!("position {position_deg}")));
        }
        self.demand_ready(axis, i, Mode::Position)?;
        self.axes[i].target_deg = wrap_exact(position_deg);
        Ok(())
    }

    /// Moves the position demand by `delta_deg` (TM-8004's DeltaPosition): the new demand is the old one
    /// plus the step, wrapped, so repeated steps add up even while the axis is still on its way.
    pub fn demand_delta(&mut self, axis: u8, delta_deg: f64) -> Result<(), TableError> {
        let i = self.index(axis)?;
        if !delta_deg.is_finite() {
            return Err(TableError::OutOfRange(format!("position step {delta_deg}")));
        }
        self.demand_ready(axis, i, Mode::Position)?;
        let a = &mut self.axes[i];
        a.target_deg = wrap_exact(a.target_deg + delta_deg);
        Ok(())
    }

    pub fn demand_rate(&mut self, axis: u8, rate_dps: f64) -> Result<(), TableError> {
        let i = self.index(axis)?;
        if !rate_dps.is_finite() {
            return Err(TableError::OutOfRange(format!("rate {rate_dps}")));
        }
        self.demand_ready(axis, i, Mode::Rate)?;
        let a = &mut self.axes[i];
        if rate_dps.abs() > a.absolute.rate_dps {
            return Err(TableError::BeyondAbsolute(format!(
                "rate {rate_dps} (absolute {})",
                a.absolute.rate_dps
            )));
        }
        if rate_dps.abs() > a.limits[1].rate_dps {
            return Err(TableError::OutOfRange(format!(
                "rate {rate_dps} (limit {})",
                a.limits[1].rate_dps
            )));
        }
        a.rate_demand_dps = rate_dps;
        Ok(())
    }

    /// Sets a rate (deg/s) or acceleration (deg/s²) limit: finite, at least [`MIN_LIMIT`], within the
    /// absolute limit.
    pub fn set_limit(&mut self, axis: u8, set: LimitSet, kind: LimitKind, value: f64) -> Result<(), TableError> {
        let i = self.index(axis)?;
        let a = &mut self.axes[i];
        let (abs, what) = match kind {
            LimitKind::Rate => (a.absolute.rate_dps, "rate limit"),
            LimitKind::Acceleration => (a.absolute.accel_dps2, "acceleration limit"),
        };
        // A zero limit would leave a move that can never end (and a zero acceleration divides by zero).
        if !(value.is_finite() && value >= MIN_LIMIT) {
            return Err(TableError::OutOfRange(format!("{what} {value}")));
        }
        if value > abs {
            return Err(TableError::BeyondAbsolute(format!("{what} {value} (absolute {abs})")));
        }
        let l = &mut a.limits[set as usize];
        match kind {
            LimitKind::Rate => l.rate_dps = value,
            LimitKind::Acceleration => l.accel_dps2 = value,
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const DT: f64 = 1e-3;

    fn servoed() -> Table {
        let mut t = Table::new(&TableConfig::default());
        for ax in 1..=3 {
            t.interlock_close(ax).unwrap();
        }
        t
    }

    /// Steps until axis 1 is at rest in Position mode at its target, checking the limits on every step.
    fn run_to_rest(t: &mut Table, max_steps: usize, limits: Limits) -> (usize, f64) {
        let mut max_travel = 0.0f64;
        for n in 0..max_steps {
            t.step(DT);
            let s = t.axis(1).unwrap();
            assert!(
                s.rate_dps.abs() <= limits.rate_dps * (1.0 + 1e-12),
                "rate {} at step {n}",
                s.rate_dps
            );
            assert!(
                s.accel_dps2.abs() <= limits.accel_dps2 * (1.0 + 1e-9),
                "acc {} at step {n}",
                s.accel_dps2
            );
            max_travel = max_travel.max(s.position_deg);
            if t.all_at_target() {
                return (n + 1, max_travel);
            }
        }
        panic!("did not settle in {max_steps} steps: {:?}", t.axis(1));
    }

    #[test]
    fn position_move_ends_exactly_at_target_within_limits() {
        let lim = Limits {
            rate_dps: 100.0,
            accel_dps2: 100.0,
        };
        for target in [90.0, 0.1, -33.333_333_333, 1e-9, 179.999, -179.75] {
            let mut t = servoed();
            t.demand_position(1, target).unwrap();
            let (steps, _) = run_to_rest(&mut t, 200_000, lim);
            let s = t.axis(1).unwrap();
            assert_eq!(s.position_deg, target);
            assert_eq!(s.rate_dps, 0.0);
            // One more step: still exactly there with zero acceleration.
            t.step(DT);
            let s = t.axis(1).unwrap();
            assert_eq!((s.position_deg, s.rate_dps, s.accel_dps2), (target, 0.0, 0.0));
            // Time-optimal-ish: a bang-bang (trapezoid) move takes |d|/v + v/a (or 2·sqrt(|d|/a)).
            let d = target.abs();
            let t_opt = if d > lim.rate_dps.powi(2) / lim.accel_dps2 {
                d / lim.rate_dps + lim.rate_dps / lim.accel_dps2
            } else {
                2.0 * (d / lim.accel_dps2).sqrt()
            };
            let t_took = steps as f64 * DT;
            assert!(
                t_took <= t_opt * 1.02 + 5.0 * DT,
                "target {target}: {t_took} s vs optimum {t_opt} s"
            );
        }
    }

    #[test]
    fn position_move_never_overshoots_materially() {
        let mut t = servoed();
        t.demand_position(1, 50.0).unwrap();
        let (_, max_pos) = run_to_rest(
            &mut t,
            100_000,
            Limits {
                rate_dps: 100.0,
                accel_dps2: 100.0,
            },
        );
        assert!(max_pos <= 50.0 + 1e-6, "overshoot to {max_pos}");
    }

    #[test]
    fn least_path_crosses_180() {
        let mut t = Table::new(&TableConfig {
            initial_position_deg: [170.0, 0.0, 0.0],
            ..TableConfig::default()
        });
        t.interlock_close(1).unwrap();
        t.demand_position(1, -170.0).unwrap();
        // Moves in + (through 180), never below 170 on the way.
        let mut total_deg = 0.0;
        let mut prev = 170.0;
        for _ in 0..10_000 {
            t.step(DT);
            let s = t.axis(1).unwrap();
            assert!(s.rate_dps >= 0.0);
            total_deg += wrap_deg(s.position_deg - prev);
            prev = s.position_deg;
            if t.all_at_target() {
                break;
            }
        }
        assert_eq!(t.axis(1).unwrap().position_deg, -170.0);
        assert!((total_deg - 20.0).abs() < 1e-9, "travelled {total_deg}");
    }

    #[test]
    fn rate_ramp_respects_acceleration_and_lands_on_demand() {
        let mut t = servoed();
        t.set_mode(1, Mode::Rate).unwrap();
        t.demand_rate(1, 123.4).unwrap();
        let mut steps = 0;
        while t.axis(1).unwrap().rate_dps != 123.4 {
            t.step(DT);
            let s = t.axis(1).unwrap();
            assert!(s.accel_dps2.abs() <= 100.0 * (1.0 + 1e-9));
            steps += 1;
            assert!(steps < 10_000);
        }
        // 123.4 deg/s at 100 deg/s² takes 1.234 s.
        // Floating-point steps of 0.1 deg/s may need one extra to land exactly.
        assert!((1234..=1235).contains(&steps), "{steps}");
        t.step(DT);
        assert_eq!(t.axis(1).unwrap().accel_dps2, 0.0);
        // Position integrates the ramp: v²/2a = 76.1378 deg, then 123.4·dt per step at the rate.
        let expect = wrap_deg(123.4 * 123.4 / 200.0 + (steps + 1 - 1234) as f64 * 123.4 * DT);
        assert!((t.axis(1).unwrap().position_deg - expect).abs() < 1e-6);
    }

    #[test]
    fn rate_to_position_brakes_and_holds() {
        let mut t = servoed();
        t.set_mode(1, Mode::Rate).unwrap();
        t.demand_rate(1, 50.0).unwrap();
        for _ in 0..2000 {
            t.step(DT);
        }
        let p0 = t.axis(1).unwrap().position_deg;
        t.set_mode(1, Mode::Position).unwrap();
        let (_, _) = run_to_rest(
            &mut t,
            10_000,
            Limits {
                rate_dps: 100.0,
                accel_dps2: 100.0,
            },
        );
        // Brakes from 50 at 100 deg/s²: 12.5 deg further.
        let s = t.axis(1).unwrap();
        assert!((wrap_deg(s.position_deg - p0) - 12.5).abs() < 0.01, "{s:?} from {p0}");
        assert_eq!(s.mode, Mode::Position);
    }

    #[test]
    fn interlock_open_brings_the_axis_to_rest_then_off() {
        let mut t = servoed();
        t.set_mode(3, Mode::Rate).unwrap();
        t.demand_rate(3, 100.0).unwrap();
        for _ in 0..1500 {
            t.step(DT);
        }
        assert_eq!(t.axis(3).unwrap().rate_dps, 100.0);
        t.interlock_open(3).unwrap();
        assert_eq!(t.axis(3).unwrap().interlock, Interlock::Open);
        let mut n = 0;
        while t.axis(3).unwrap().mode != Mode::Off {
            t.step(DT);
            assert!(t.axis(3).unwrap().accel_dps2.abs() <= 100.0 * (1.0 + 1e-9));
            n += 1;
            assert!(n < 5000);
        }
        assert!((1000..=1001).contains(&n), "{n}");
        assert_eq!(t.axis(3).unwrap().rate_dps, 0.0);
        let p = t.axis(3).unwrap().position_deg;
        t.step(DT);
        assert_eq!(t.axis(3).unwrap().position_deg, p);
        assert_eq!(t.demand_rate(3, 1.0).unwrap_err().code(), 201);
    }

    #[test]
    fn limits_are_checked_against_absolute() {
        let mut t = servoed();
        assert_eq!(
            t.set_limit(1, LimitSet::Rate, LimitKind::Rate, 600.0)
                .unwrap_err()
                .code(),
            104
        );
        assert_eq!(
            t.set_limit(1, LimitSet::Rate, LimitKind::Rate, -1.0)
                .unwrap_err()
                .code(),
            103
        );
        assert_eq!(
            t.set_limit(1, LimitSet::Rate, LimitKind::Acceleration, f64::NAN)
                .unwrap_err()
                .code(),
            103
        );
        // Found by the fuzzer: a subnormal acceleration limit, then braking from 1 deg/s, made the braking
        // distance infinite and the position NaN.
        assert_eq!(
            t.set_limit(1, LimitSet::Position, LimitKind::Acceleration, 5e-324)
                .unwrap_err()
                .code(),
            103
        );
        t.set_limit(1, LimitSet::Position, LimitKind::Acceleration, MIN_LIMIT)
            .unwrap();
        t.set_mode(1, Mode::Rate).unwrap();
        t.demand_rate(1, 1.0).unwrap();
        for _ in 0..100 {
            t.step(DT);
        }
        t.set_mode(1, Mode::Position).unwrap();
        t.step(DT);
        assert!(t.axis(1).unwrap().position_deg.is_finite());
        t.set_limit(1, LimitSet::Position, LimitKind::Acceleration, 100.0)
            .unwrap();
        t.interlock_open(1).unwrap();
        t.interlock_close(1).unwrap();
        t.set_limit(1, LimitSet::Position, LimitKind::Acceleration, 1000.0)
            .unwrap();
        assert_eq!(t.limit(1, LimitSet::Position, LimitKind::Acceleration), Some(1000.0));
        t.set_mode(1, Mode::Rate).unwrap();
        assert_eq!(t.demand_rate(1, 400.0).unwrap_err().code(), 103);
        assert_eq!(t.demand_rate(1, -501.0).unwrap_err().code(), 104);
    }

    #[test]
    fn quick_stop_brakes_one_axis_at_its_own_deceleration() {
        let mut t = servoed();
        for ax in [1, 2] {
            t.set_mode(ax, Mode::Rate).unwrap();
            t.demand_rate(ax, 100.0).unwrap();
        }
        for _ in 0..1500 {
            t.step(DT);
        }
        // 500 deg/s² from 100 deg/s: 0.2 s, 200 steps; the other axis runs on.
        t.quick_stop(1, Some(500.0)).unwrap();
        assert_eq!(t.axis(1).unwrap().interlock, Interlock::Open);
        let mut n = 0;
        while t.axis(1).unwrap().mode != Mode::Off {
            t.step(DT);
            let a = t.axis(1).unwrap().accel_dps2;
            // Braking all the way (the step that reaches rest reports 0).
            assert!(
                a.abs() <= 500.0 * (1.0 + 1e-9) && (a < 0.0 || t.axis(1).unwrap().rate_dps == 0.0),
                "{a}"
            );
            n += 1;
            assert!(n < 1000);
        }
        assert!((200..=201).contains(&n), "{n}");
        assert_eq!(t.axis(1).unwrap().rate_dps, 0.0);
        assert_eq!(t.axis(2).unwrap().rate_dps, 100.0);
        // Beyond the absolute limit it brakes at the absolute limit: 1000 deg/s², 100 steps.
        t.quick_stop(2, Some(1e9)).unwrap();
        let mut n = 0;
        while t.axis(2).unwrap().rate_dps != 0.0 {
            t.step(DT);
            n += 1;
        }
        assert!((100..=101).contains(&n), "{n}");
        // Closing again brakes at the mode's limits as before.
        t.interlock_close(1).unwrap();
        t.set_mode(1, Mode::Rate).unwrap();
        t.demand_rate(1, 10.0).unwrap();
        t.step(DT);
        assert!((t.axis(1).unwrap().accel_dps2 - 100.0).abs() < 1e-6);
    }

    #[test]
    fn reset_axis_clears_only_that_axis() {
        let mut t = servoed();
        t.inject_fault(1).unwrap();
        t.inject_fault(2).unwrap();
        t.reset_axis(1).unwrap();
        assert_eq!(t.axis(1).unwrap().interlock, Interlock::Open);
        assert_eq!(t.axis(2).unwrap().interlock, Interlock::Fault);
        assert!(t.reset_axis(4).is_err());
        assert!(t.axis_at_target(3) && !t.axis_at_target(0));
        assert_eq!(t.absolute_limits(3).unwrap().accel_dps2, 1000.0);
    }

    /// Every way out of Synthesis brings the axis to rest within the limits: Position mode, Rate mode, Off
    /// mode, the interlock opening, a fault, and the watchdog.
    #[test]
    fn every_way_out_of_synthesis_comes_to_rest() {
        type Exit = fn(&mut Table);
        let exits: [(&str, Exit); 6] = [
            ("position", |t| t.set_mode(1, Mode::Position).unwrap()),
            ("rate", |t| {
                t.set_mode(1, Mode::Rate).unwrap();
                t.demand_rate(1, 0.0).unwrap()
            }),
            ("off", |t| t.set_mode(1, Mode::Off).unwrap()),
            ("interlock", |t| t.interlock_open(1).unwrap()),
            ("fault", |t| t.inject_fault(1).unwrap()),
            ("watchdog", |t| t.watchdog_expire()),
        ];
        for (name, exit) in exits {
            let mut t = servoed();
            t.demand_oscillator(
                1,
                OscDemand {
                    amplitude_deg: 1.5,
                    frequency_hz: 1.0,
                    phase_deg: 0.0,
                },
            )
            .unwrap();
            t.set_mode(1, Mode::Synthesis).unwrap();
            for _ in 0..3000 {
                t.step(DT);
            }
            assert!(t.axis(1).unwrap().rate_dps.abs() > 1.0, "{name}: not moving");
            exit(&mut t);
            let mut n = 0;
            while t.axis(1).unwrap().rate_dps != 0.0 || !t.axis_at_target(1) {
                t.step(DT);
                let a = t.axis(1).unwrap();
                assert!(a.accel_dps2.abs() <= 100.0 * (1.0 + 1e-9), "{name}: {a:?}");
                n += 1;
                assert!(n < 5000, "{name}: still moving {a:?}");
            }
            assert_ne!(t.axis(1).unwrap().mode, Mode::Synthesis, "{name}");
        }
    }

    #[test]
    fn fault_and_watchdog_latch_until_reset() {
        let mut t = servoed();
        t.set_mode(2, Mode::Rate).unwrap();
        t.demand_rate(2, 20.0).unwrap();
        for _ in 0..300 {
            t.step(DT);
        }
        t.watchdog_expire();
        assert_eq!(t.demand_rate(2, 10.0).unwrap_err().code(), 301);
        for _ in 0..300 {
            t.step(DT);
        }
        assert_eq!(t.axis(2).unwrap().rate_dps, 0.0);
        t.reset();
        t.inject_fault(1).unwrap();
        assert_eq!(t.axis(1).unwrap().interlock, Interlock::Fault);
        assert_eq!(t.demand_position(1, 1.0).unwrap_err().code(), 202);
        assert_eq!(t.interlock_close(1).unwrap_err().code(), 202);
        t.reset();
        assert_eq!(t.axis(1).unwrap().interlock, Interlock::Open);
        t.interlock_close(1).unwrap();
        t.demand_position(1, 1.0).unwrap();
    }
}
