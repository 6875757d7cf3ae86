//! What "at target" means for a step, and how the table's state is put in words when it is not.

use crate::config::TableConfig;
use ratectl_drivers::table::{AxisState, Interlock, Mode};
use ratectl_procedures::geometry::frames::wrap_deg;
use ratectl_procedures::procedure::{AxisDemand, Step};

/// True when every axis does what the step asks, within the configured tolerances.
pub fn at_target(step: &Step, st: &[AxisState; 3], tol: &TableConfig) -> bool {
    step.demand.iter().zip(st).all(|(d, a)| axis_at_target(d, a, tol))
}

fn axis_at_target(d: &AxisDemand, a: &AxisState, tol: &TableConfig) -> bool {
    match *d {
        AxisDemand::PositionDeg(p) => {
            a.mode == Mode::Position
                && wrap_deg(a.position_deg - p).abs() <= tol.position_tolerance_deg
                && a.rate_dps.abs() <= tol.rate_tolerance_dps
        }
        AxisDemand::RateDps(r) => a.mode == Mode::Rate && (a.rate_dps - r).abs() <= tol.rate_tolerance_dps,
    }
}

/// Names the axes that are not where the step wants them, with their demands ("axis 2 did not reach
/// -90 deg"), so a stuck axis is named.
pub(super) fn off_target(step: &Step, st: &[AxisState; 3], tol: &TableConfig) -> String {
    let off: Vec<String> = step
        .demand
        .iter()
        .zip(st)
        .enumerate()
        .filter(|(_, (d, a))| !axis_at_target(d, a, tol))
        .map(|(i, (d, _))| match *d {
            AxisDemand::PositionDeg(p) => format!("axis {} did not reach {p} deg", i + 1),
            AxisDemand::RateDps(r) => format!("axis {} did not reach {r} deg/s", i + 1),
        })
        .collect();
    if off.is_empty() {
        // On target at the last poll, but the data never settled.
        "the IMU data did not settle".to_string()
    } else {
        off.join(", ")
    }
}

/// Axes whose interlock is no longer closed (the run closed them all): the table opened them itself (a
/// safety interlock) or latched a fault (a tracking-error trip, a drive fault).
pub(super) fn interlock_lost(st: &[AxisState; 3]) -> Option<String> {
    let lost: Vec<String> = st
        .iter()
        .enumerate()
        .filter_map(|(i, a)| match a.interlock {
            Interlock::Close => None,
            Interlock::Open => Some(format!("axis {} interlock opened by the table", i + 1)),
            Interlock::Fault => Some(format!(
                "axis {} faulted (interlock Fault: a tracking-error trip or drive fault)",
                i + 1
            )),
        })
        .collect();
    (!lost.is_empty()).then(|| lost.join(", "))
}

pub(super) fn describe(st: &[AxisState; 3]) -> String {
    st.iter()
        .enumerate()
        .map(|(i, a)| {
            format!(
                "axis {} {:?}/{:?} at {:.4} deg, {:.4} deg/s",
                i + 1,
                a.mode,
                a.interlock,
                a.position_deg,
                a.rate_dps
            )
        })
        .collect::<Vec<_>>()
        .join("; ")
}
