//! The procedure TOML loader (`Procedure::from_toml`), fed arbitrary text.
//!
//! Invariants beyond "no panic": an error names the script; a loaded procedure has steps numbered 1..=n,
//! each with at least one dwell sample, finite demands with positions wrapped to (-180, 180], a rate step
//! exactly when an axis turns, and finite reference inputs whose specific force is at most 1 g-local
//! (exactly that for a static step); a step given as `imu_up` (and turning, if at all, about the outer,
//! vertical axis) sees gravity along the direction it asked for, as the TOML says independently of the loader;
//! the script's `[limits]` either lower the station's (each limit at most the station's, all still valid) or
//! are refused with a `[limits]` message.
#![no_main]

use libfuzzer_sys::fuzz_target;
use nalgebra::Vector3;
use ratectl_procedures::procedure::timing::MotionLimits;
use ratectl_procedures::procedure::{AxisDemand, Context, Procedure, StepKind};

const ORIGIN: &str = "fuzz.toml";

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let ctx = Context::default();
    let p = match Procedure::from_toml(text, ORIGIN, &ctx) {
        Ok(p) => p,
        Err(e) => {
            let msg = e.to_string();
            assert!(msg.starts_with("fuzz.toml: "), "error does not name the script: {msg}");
            return;
        }
    };
    let g = ctx.site.gravity_mps2() / ratectl_procedures::G0_MPS2;
    assert!(!p.steps.is_empty());
    assert!(p.sample_rate_hz.is_finite() && p.sample_rate_hz > 0.0);
    for (i, s) in p.steps.iter().enumerate() {
        assert_eq!(s.index as usize, i + 1);
        assert!(s.dwell_samples >= 1);
        for d in &s.demand {
            match *d {
                AxisDemand::PositionDeg(v) => assert!(v > -180.0 && v <= 180.0, "step {}: {v} deg", s.index),
                AxisDemand::RateDps(v) => assert!(v.is_finite(), "step {}: {v} deg/s", s.index),
            }
        }
        assert_eq!(s.kind == StepKind::Rate, s.rate_axis().is_some(), "step {}", s.index);
        assert!(s
            .specific_force_g
            .iter()
            .chain(s.angular_rate_dps.iter())
            .all(|v| v.is_finite()));
        let f = s.specific_force_g.norm();
        assert!(f <= g + 1e-9, "step {}: |f| = {f} g", s.index);
        if s.kind == StepKind::Static {
            assert!((f - g).abs() <= 1e-9, "step {}: |f| = {f} g", s.index);
        }
    }
    let station = MotionLimits::default();
    match station.tightened(&p.limits) {
        Ok(t) => {
            assert!(t.validate().is_ok(), "{:?} tightened to invalid limits {t:?}", p.limits);
            for i in 0..3 {
                assert!(t.position_rate_dps[i] <= station.position_rate_dps[i]);
                assert!(t.position_accel_dps2[i] <= station.position_accel_dps2[i]);
                assert!(t.rate_dps[i] <= station.rate_dps[i]);
                assert!(t.rate_accel_dps2[i] <= station.rate_accel_dps2[i]);
            }
        }
        Err(msg) => assert!(msg.starts_with("[limits] "), "{msg}"),
    }
    let json = p.to_json();
    assert_eq!(json["steps"].as_array().map(Vec::len), Some(p.steps.len()));

    // What the script asked for, read with the toml crate directly.
    let doc: toml::Table = toml::from_str(text).expect("the loader accepted it, so it is TOML");
    let steps = doc
        .get("step")
        .and_then(|s| s.as_array())
        .expect("the loader found steps");
    assert_eq!(steps.len(), p.steps.len());
    for (raw, s) in steps.iter().zip(&p.steps) {
        let Some(up) = raw.get("imu_up").and_then(|u| u.as_array()) else {
            continue;
        };
        let num = |v: &toml::Value| v.as_float().or_else(|| v.as_integer().map(|i| i as f64)).unwrap();
        let u = Vector3::new(num(&up[0]), num(&up[1]), num(&up[2]));
        let turns_outer = raw.get("rate_axis").and_then(|a| a.as_integer()).unwrap_or(3) == 3;
        if raw.get("rate_dps").is_some() && !turns_outer {
            continue;
        }
        // Scale before normalising: the loader may take any finite vector, however large or small.
        let scale = u.amax();
        let want = (u / scale).normalize() * g;
        assert!(
            (s.specific_force_g - want).norm() <= 1e-8,
            "step {} asked imu_up = {u:?} but sees f = {:?} g",
            s.index,
            s.specific_force_g
        );
    }
});
