//! A procedure on a table with fewer axes: what the table cannot reach by itself becomes a re-mount of the
//! IMU in its cube fixture, by hand, between steps.
//!
//! A table of `n` axes has the gimbal's outermost ones (`frames::gimbal_axis`): one axis turns about the
//! vertical; two add the horizontal middle axis. A step asks for an IMU direction held vertical (a static
//! step's "up", or the axis a rate step turns about). Of the 24 ways the cube can sit on the platter, the
//! adapted step takes the one nearest the start placement with which the table's own axes point that
//! direction up, and the outer angle that keeps the step's heading (so that Earth rate falls on the IMU as in
//! the step asked for). Its reference inputs are computed again for that mount.
//!
//! Steps are then grouped by placement, in the order each placement first occurs, so that the operator turns
//! the cube once per placement. Every step of an adapted procedure carries its mount ([`Step::mount`]): the
//! sequencer asks for a re-mount wherever the IMU is not in it, a re-measure at the end of the run included.
//!
//! `thesis` on a single-axis table is its own design ([`thesis_on_one_axis`]): a cube on a vertical axis puts
//! only the six faces up, so the 27 static positions become the six faces at four headings each, and the
//! 60 rates are kept, about each IMU axis held up.

use crate::geometry::cube::{self, Cube};
use crate::geometry::frames::{self, Mount};
use crate::procedure::{AxisDemand, Builder, Context, Procedure, Step, THESIS_RATES_DPS};
use crate::{Error, Result};
use nalgebra::{Rotation3, Vector3};

/// What the table can do by itself: its axis count and the cube the IMU sits in.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reach {
    /// 1, 2 or 3.
    pub axes: u8,
    pub cube: Cube,
}

impl Reach {
    pub const THREE_AXES: Reach = Reach {
        axes: 3,
        cube: Cube::NOMINAL,
    };
}

/// How far from 0° a position on an axis the table has not may be and still need nothing.
const AT_ZERO_DEG: f64 = 1e-9;

/// The cube placement (as the IMU's mount) and the table angles of gimbal axes 1..3 that point the IMU
/// direction `up` vertical on a table of `axes` axes, with the outer angle that gives the IMU the heading of
/// `wanted` (R_BI) where it can. `None` when no placement does.
fn placement(ctx: &Context, axes: u8, up: &Vector3<f64>, wanted: &Rotation3<f64>) -> Option<(Mount, [f64; 3])> {
    let start = ctx.mount.rotation();
    let mut candidates = cube::rotations();
    // Nearest the start placement first (the identity), ties in the fixed order of `rotations`.
    candidates.sort_by(|a, b| a.angle().total_cmp(&b.angle()));
    for q in candidates {
        let m = q * start;
        let u = m * up;
        let middle = match axes {
            1 if (u - Vector3::z()).amax() < 1e-9 => 0.0,
            2 if u.y.abs() < 1e-9 => frames::wrap_deg((-u.x).atan2(u.z).to_degrees()),
            _ => continue,
        };
        // R_BP = Rz(ψ)·Ry(middle): ψ from what remains of the wanted orientation, a turn about the vertical.
        let r = wanted * m.inverse() * frames::ry(middle.to_radians()).inverse();
        let outer = frames::wrap_deg(r[(1, 0)].atan2(r[(0, 0)]).to_degrees());
        let clean = |a: f64| if a.abs() < 1e-9 { 0.0 } else { (a * 1e9).round() / 1e9 };
        // The start placement as the station gave it, not as Euler angles recomputed.
        let mount = if q.angle() < 1e-12 {
            ctx.mount
        } else {
            cube::mount_of(&m)
        };
        return Some((mount, [0.0, clean(middle), clean(outer)]));
    }
    None
}

/// Whether `step` runs on a table of `axes` axes as it is: every axis the table has not at 0°, none turning.
fn reachable_as_is(step: &Step, axes: u8) -> bool {
    let locked = usize::from(3 - axes.min(3));
    step.demand.iter().take(locked).all(|d| match *d {
        AxisDemand::PositionDeg(p) => frames::wrap_deg(p).abs() <= AT_ZERO_DEG,
        AxisDemand::RateDps(_) => false,
    })
}

/// `procedure` on the table `reach` describes: unchanged on three axes, or where every step already runs
/// there; else every step re-mounted as needed (see the module). Refuses, naming the steps, what no cube
/// placement reaches.
pub fn for_table(procedure: &Procedure, ctx: &Context, reach: &Reach) -> Result<Procedure> {
    let err = |message: String| Error::Procedure {
        path: procedure.name.clone(),
        message,
    };
    if reach.axes >= 3 || procedure.steps.iter().all(|s| reachable_as_is(s, reach.axes)) {
        return Ok(procedure.clone());
    }
    reach.cube.validate().map_err(err)?;
    if !cube::axis_aligned(&ctx.mount) {
        return Err(err(format!(
            "the IMU must be re-mounted by hand on this {}-axis table, and its mount {:?} (roll, pitch, yaw) does \
             not put its axes along the cube's faces: a cube fixture needs multiples of 90°",
            reach.axes, ctx.mount.rpy_deg
        )));
    }
    if procedure.steps.iter().any(|s| s.thermal.is_some()) {
        return Err(err(format!(
            "a thermal procedure cannot be re-mounted by hand step by step inside the chamber; on this {}-axis \
             table run one whose steps turn only the table's own axes",
            reach.axes
        )));
    }
    if !matches!(
        procedure.analysis,
        super::Analysis::Calibration | super::Analysis::Noise
    ) {
        return Err(err(format!(
            "its {:?} analysis takes the IMU's mount as fixed: on this {}-axis table run one whose steps turn \
             only the table's own axes",
            procedure.analysis, reach.axes
        )));
    }
    let mut adapted: Vec<Step> = Vec::with_capacity(procedure.steps.len());
    let mut unreachable = Vec::new();
    for s in &procedure.steps {
        match adapt_step(s, ctx, reach.axes) {
            Ok(step) => adapted.push(step),
            Err(why) => unreachable.push(format!("step {} (`{}`) {why}", s.index, s.label)),
        }
    }
    if !unreachable.is_empty() {
        let n = unreachable.len();
        unreachable.truncate(3);
        return Err(err(format!(
            "no placement of the cube on this {}-axis table reaches {}{}",
            reach.axes,
            unreachable.join("; "),
            if n > 3 {
                format!(" (and {} more)", n - 3)
            } else {
                String::new()
            }
        )));
    }
    // Group by placement, each group where its placement first occurs; the start placement's first, as it
    // needs no re-mount.
    let mut order: Vec<Mount> = vec![ctx.mount];
    for s in &adapted {
        let m = s.mount.expect("adapted steps carry their mount");
        if !order.iter().any(|o| cube::same(o, &m)) {
            order.push(m);
        }
    }
    if !adapted
        .iter()
        .any(|s| s.mount.is_some_and(|m| cube::same(&m, &ctx.mount)))
    {
        order.remove(0);
    }
    let mut steps: Vec<Step> = order
        .iter()
        .flat_map(|m| {
            adapted
                .iter()
                .filter(move |s| s.mount.is_some_and(|sm| cube::same(&sm, m)))
                .cloned()
        })
        .collect();
    for (i, s) in steps.iter_mut().enumerate() {
        s.index = i as u32 + 1;
    }
    Ok(Procedure {
        steps,
        ..procedure.clone()
    })
}

/// One step on a table of `axes` axes: its mount and demand, or why none reaches it.
fn adapt_step(s: &Step, ctx: &Context, axes: u8) -> std::result::Result<Step, String> {
    let turning = s.rate_axis();
    let outermost_missing = 3 - axes;
    if let Some(a) = turning {
        let inner_positions_zero = s.demand[..a].iter().all(|d| match *d {
            AxisDemand::PositionDeg(p) => frames::wrap_deg(p).abs() <= AT_ZERO_DEG,
            AxisDemand::RateDps(_) => false,
        });
        if a < 2 && (a < usize::from(outermost_missing) || !inner_positions_zero) {
            return Err(format!(
                "turns the {} axis: a turn about a horizontal axis cannot be made by re-mounting",
                frames::AXIS_NAMES[a]
            ));
        }
        if a < 2 {
            // A middle-axis turn on a two-axis table with the inner axis at 0°: runs as it is.
            return Ok(Step {
                mount: Some(ctx.mount),
                ..s.clone()
            });
        }
    }
    let mut angles = [0.0; 3];
    for (i, d) in s.demand.iter().enumerate() {
        if let AxisDemand::PositionDeg(p) = *d {
            angles[i] = p;
        }
    }
    let wanted = frames::platform_in_base(&angles) * ctx.mount.rotation();
    let up = wanted.inverse() * Vector3::z();
    let Some((mount, a)) = placement(ctx, axes, &up, &wanted) else {
        return Err(format!(
            "(IMU direction [{:.3}, {:.3}, {:.3}] up){}",
            up.x,
            up.y,
            up.z,
            if axes == 1 {
                ": a cube on a single axis puts only ±x, ±y or ±z up"
            } else {
                ": on two axes a cube needs one IMU axis horizontal"
            }
        ));
    };
    let demand = match turning {
        Some(_) => [
            AxisDemand::PositionDeg(a[0]),
            AxisDemand::PositionDeg(a[1]),
            s.demand[2],
        ],
        None => a.map(AxisDemand::PositionDeg),
    };
    let mctx = Context { mount, ..*ctx };
    let (specific_force_g, angular_rate_dps) = super::reference_inputs(&mctx, &demand);
    Ok(Step {
        demand,
        specific_force_g,
        angular_rate_dps,
        mount: Some(mount),
        ..s.clone()
    })
}

/// The fit's view of the cube's squareness for an adapted procedure: each step's placement (the index of its
/// mount among the procedure's distinct ones). `None` for a procedure without re-mounts.
pub fn fixture_tilt(procedure: &Procedure, cube: &Cube) -> Option<crate::estimate::fit::FixtureTilt> {
    let mut mounts: Vec<Mount> = Vec::new();
    let mut placement = std::collections::BTreeMap::new();
    for s in &procedure.steps {
        let m = s.mount?;
        let k = match mounts.iter().position(|o| cube::same(o, &m)) {
            Some(k) => k,
            None => {
                mounts.push(m);
                mounts.len() - 1
            }
        };
        placement.insert(s.index, k as u32);
    }
    (mounts.len() > 1).then(|| crate::estimate::fit::FixtureTilt {
        sigma_rad: cube.squareness_rad(),
        placement,
    })
}

/// `thesis` as a cube on a single-axis table allows it: each face up at the headings 0°, 90°, 180° and 270°
/// (24 static positions in place of 27: the cube reaches no tilted one), and the 60 rates of the dynamic
/// test about each IMU axis held up, grouped so that the cube is turned six times.
pub fn thesis_on_one_axis(ctx: &Context, cube: &Cube) -> Result<Procedure> {
    let reach = Reach { axes: 1, cube: *cube };
    let mut b = Builder::new(ctx);
    let faces = [
        ("+z", Vector3::z()),
        ("-z", -Vector3::z()),
        ("+x", Vector3::x()),
        ("-x", -Vector3::x()),
        ("+y", Vector3::y()),
        ("-y", -Vector3::y()),
    ];
    for (name, up) in faces {
        for heading in [0.0, 90.0, 180.0, 270.0] {
            b.static_up(format!("{name} up, heading {heading}°"), up);
            let s = b.steps.last_mut().expect("just pushed");
            // The heading: the outer angle, on top of pointing `up` vertical.
            if let AxisDemand::PositionDeg(o) = &mut s.demand[2] {
                *o = frames::wrap_deg(*o + heading);
            }
        }
        if let Some(axis) = name.strip_prefix('+') {
            for sign in [1.0, -1.0] {
                for r in THESIS_RATES_DPS {
                    b.rate_about(format!("{axis} at {:+} deg/s", sign * r), up, sign * r);
                }
            }
        }
    }
    let three_axis = b.finish("thesis");
    // Each step's mount and single-axis demand, its references recomputed: the adaptation's own rules.
    for_table(&three_axis, ctx, &reach)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::procedure::{six_position, thesis, StepKind};

    fn ctx() -> Context {
        Context::default()
    }

    fn placements(p: &Procedure) -> usize {
        p.steps.windows(2).filter(|w| w[0].mount != w[1].mount).count() + 1
    }

    /// On the adapted table, each step's inputs as the exact kinematics give them with its mount equal the
    /// step's references, and the IMU sees the gravity direction the original step asked for.
    fn check_same_gravity(orig: &Procedure, adapted: &Procedure, axes: u8) {
        for s in &adapted.steps {
            assert!(reachable_as_is(s, axes), "step {} still turns a missing axis", s.index);
            let o = orig.steps.iter().find(|o| o.label == s.label).expect("same labels");
            assert!(
                (o.specific_force_g - s.specific_force_g).amax() < 1e-9,
                "step `{}`: {} vs {}",
                s.label,
                o.specific_force_g,
                s.specific_force_g
            );
            if s.kind == StepKind::Rate {
                // The rate about the IMU axis, Earth's vertical part aside, is the same.
                assert!(
                    (o.angular_rate_dps - s.angular_rate_dps).amax() < 0.01,
                    "step `{}`",
                    s.label
                );
            } else {
                // Static: the heading is kept, so Earth rate too.
                assert!(
                    (o.angular_rate_dps - s.angular_rate_dps).amax() < 1e-9,
                    "step `{}`",
                    s.label
                );
            }
        }
    }

    #[test]
    fn six_position_on_one_axis_turns_the_cube_six_times_and_keeps_every_reference() {
        let p = six_position(&ctx());
        let a = for_table(
            &p,
            &ctx(),
            &Reach {
                axes: 1,
                ..Reach::THREE_AXES
            },
        )
        .unwrap();
        assert_eq!(a.steps.len(), 12);
        assert_eq!(placements(&a), 6);
        check_same_gravity(&p, &a, 1);
        // The first placement is the start one: z up needs no re-mount.
        assert_eq!(a.steps[0].mount, Some(Mount::default()));
        assert_eq!(a.steps[0].label, "x up".replace('x', "z"));
        let idx: Vec<u32> = a.steps.iter().map(|s| s.index).collect();
        assert_eq!(idx, (1..=12).collect::<Vec<_>>());
    }

    #[test]
    fn thesis_on_two_axes_needs_three_placements_and_keeps_every_reference() {
        let p = thesis(&ctx());
        let a = for_table(
            &p,
            &ctx(),
            &Reach {
                axes: 2,
                ..Reach::THREE_AXES
            },
        )
        .unwrap();
        assert_eq!(a.steps.len(), 87);
        check_same_gravity(&p, &a, 2);
        assert!(placements(&a) <= 4, "{} placements", placements(&a));
    }

    #[test]
    fn thesis_on_one_axis_refused_as_is_but_its_cube_design_reaches_everything() {
        let p = thesis(&ctx());
        let e = for_table(
            &p,
            &ctx(),
            &Reach {
                axes: 1,
                ..Reach::THREE_AXES
            },
        )
        .unwrap_err()
        .to_string();
        assert!(
            e.contains("no placement of the cube on this 1-axis table reaches step 2"),
            "{e}"
        );
        assert!(e.contains("only ±x, ±y or ±z up"), "{e}");
        let t = thesis_on_one_axis(&ctx(), &Cube::NOMINAL).unwrap();
        assert_eq!(t.steps.len(), 24 + 60);
        assert_eq!(placements(&t), 6);
        for s in &t.steps {
            assert!(reachable_as_is(s, 1));
            // Exactly one IMU axis sees gravity (local gravity, in g0 units).
            let f = s.specific_force_g.normalize();
            let up = crate::geometry::cube::SignedAxis::nearest(&f);
            assert!((f - up.vector()).amax() < 1e-9, "step {}: {f}", s.index);
        }
        let statics = t.steps.iter().filter(|s| s.kind == StepKind::Static).count();
        assert_eq!(statics, 24);
    }

    #[test]
    fn a_three_axis_table_or_a_reachable_procedure_is_unchanged() {
        let p = thesis(&ctx());
        assert_eq!(for_table(&p, &ctx(), &Reach::THREE_AXES).unwrap(), p);
        let n = crate::procedure::noise(&ctx());
        assert_eq!(
            for_table(
                &n,
                &ctx(),
                &Reach {
                    axes: 1,
                    ..Reach::THREE_AXES
                }
            )
            .unwrap(),
            n
        );
    }
}
