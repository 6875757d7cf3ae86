//! The sinusoid generator behind ACL's Synthesis mode (TM-8004 §4.7.6, §4.3.4 `:Demand:Oscillator`,
//! §4.2.19 `:Configure:Oscillator`): a position offset `A·sin θ` about the centre the axis held when it
//! entered the mode.
//!
//! As on the real controller, a new amplitude is reached by a linear slew (deg/s) and a new frequency by a
//! linear (Hz/s) or logarithmic (decades/s) one, so changing the demand while the axis oscillates never
//! makes the position jump; the phase runs on continuously. The demanded phase is the phase the sinusoid
//! starts from: it is taken whenever the amplitude is zero, as is the demanded frequency, since neither
//! then moves the axis.
//!
//! Position, rate and acceleration are the generator's exact derivatives at the end of each step, not a
//! servo's finite differences: with `A`, `ω = 2πf` and their slopes `Ȧ`, `ω̇` (`Ä = 0` between corners),
//! `p = A sin θ`, `v = Ȧ sin θ + A ω cos θ`, `a = 2 Ȧ ω cos θ + A ω̇ cos θ − A ω² sin θ`. Only the rate has
//! corners, of at most the amplitude slew, where a slew starts or ends. The amplitude mode is position's
//! alone (the manual also has rate and acceleration amplitudes, which the simulator refuses).

use std::f64::consts::{LN_10, TAU};

/// How the frequency slews to a new demand.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FreqSlew {
    /// At a constant rate, Hz/s.
    Linear,
    /// At a constant rate in decades/s, from at least [`MIN_LOG_FREQ_HZ`].
    Log,
}

/// The lowest frequency of a logarithmic slew (TM-8004 §4.2.19).
pub const MIN_LOG_FREQ_HZ: f64 = 0.001;

/// `:Demand:Oscillator`: amplitude (deg, at steady state), frequency (Hz) and initial phase (deg).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OscDemand {
    pub amplitude_deg: f64,
    pub frequency_hz: f64,
    pub phase_deg: f64,
}

/// `:Configure:Oscillator`'s slews. The defaults are the manual's example (2 deg/s, 0.1 Hz/s, linear).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OscConfig {
    pub amp_slew_dps: f64,
    /// Hz/s when linear, decades/s when logarithmic.
    pub freq_slew: f64,
    pub freq_mode: FreqSlew,
}

impl Default for OscConfig {
    fn default() -> Self {
        OscConfig {
            amp_slew_dps: 2.0,
            freq_slew: 0.1,
            freq_mode: FreqSlew::Linear,
        }
    }
}

/// Position offset (deg), rate (deg/s) and acceleration (deg/s²) of the generator at one instant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OscState {
    pub offset_deg: f64,
    pub rate_dps: f64,
    pub accel_dps2: f64,
}

/// The generator of one axis: its demand, its slews, and where the sinusoid is now.
#[derive(Debug, Clone)]
pub struct Oscillator {
    pub demand: OscDemand,
    pub config: OscConfig,
    amplitude_deg: f64,
    frequency_hz: f64,
    /// θ, kept in [0, 2π).
    phase_rad: f64,
}

impl Default for Oscillator {
    fn default() -> Self {
        Oscillator {
            demand: OscDemand {
                amplitude_deg: 0.0,
                frequency_hz: 0.0,
                phase_deg: 0.0,
            },
            config: OscConfig::default(),
            amplitude_deg: 0.0,
            frequency_hz: 0.0,
            phase_rad: 0.0,
        }
    }
}

/// Moves `x` toward `target` by at most `max_step`, landing exactly on it; returns the new value and its slope
/// sign (−1, 0, +1: 0 once landed).
fn slew(x: f64, target: f64, max_step: f64) -> (f64, f64) {
    let d = target - x;
    if d.abs() <= max_step {
        (target, 0.0)
    } else {
        (x + d.signum() * max_step, d.signum())
    }
}

impl Oscillator {
    /// Starts from the centre: amplitude zero, so the demanded frequency and phase are taken as they are.
    pub fn start(&mut self) {
        self.amplitude_deg = 0.0;
        self.frequency_hz = self.demand.frequency_hz;
        self.phase_rad = self.demand.phase_deg.to_radians().rem_euclid(TAU);
    }

    /// At its demanded amplitude and frequency (TM-8004's "Synthesizer at Amplitude" and "at Frequency").
    pub fn at_demand(&self) -> bool {
        self.amplitude_deg == self.demand.amplitude_deg && self.frequency_hz == self.demand.frequency_hz
    }

    /// Advances by `dt_s` and returns the state at the end of the step.
    pub fn step(&mut self, dt_s: f64) -> OscState {
        if self.amplitude_deg == 0.0 {
            // Nothing moves at zero amplitude: take the demanded frequency and phase at once.
            self.start();
        }
        let (amplitude, amp_dir) = slew(
            self.amplitude_deg,
            self.demand.amplitude_deg,
            self.config.amp_slew_dps * dt_s,
        );
        let f0 = self.frequency_hz;
        let (f1, f_dot) = match self.config.freq_mode {
            FreqSlew::Linear => {
                let (f, dir) = slew(f0, self.demand.frequency_hz, self.config.freq_slew * dt_s);
                (f, dir * self.config.freq_slew)
            }
            FreqSlew::Log => self.log_slew(f0, dt_s),
        };
        // Exact for a linear slew, and to second order in dt for a logarithmic one.
        self.phase_rad = (self.phase_rad + TAU * 0.5 * (f0 + f1) * dt_s).rem_euclid(TAU);
        self.amplitude_deg = amplitude;
        self.frequency_hz = f1;
        let a_dot = amp_dir * self.config.amp_slew_dps;
        let (w, w_dot) = (TAU * f1, TAU * f_dot);
        let (s, c) = self.phase_rad.sin_cos();
        OscState {
            offset_deg: amplitude * s,
            rate_dps: a_dot * s + amplitude * w * c,
            accel_dps2: 2.0 * a_dot * w * c + amplitude * w_dot * c - amplitude * w * w * s,
        }
    }

    /// One step of a logarithmic frequency slew: the frequency and its slope (Hz/s).
    fn log_slew(&self, f0: f64, dt_s: f64) -> (f64, f64) {
        let target = self.demand.frequency_hz;
        if f0 == target {
            return (f0, 0.0);
        }
        let factor = 10f64.powf(self.config.freq_slew * dt_s);
        let from = f0.max(MIN_LOG_FREQ_HZ);
        let f = if target > f0 {
            (from * factor).min(target)
        } else {
            let f = from / factor;
            // Below the slew's floor the rest is one jump (to zero, say).
            if f <= target.max(MIN_LOG_FREQ_HZ) {
                target
            } else {
                f
            }
        };
        let slope = if f == target {
            0.0
        } else {
            (f - f0).signum() * f * LN_10 * self.config.freq_slew
        };
        (f, slope)
    }

    /// Bounds on the peak rate (deg/s) and acceleration (deg/s²) on the way from the present state to the
    /// demand and at it, slews included: what the Synthesis limits are checked against.
    pub fn peak_bounds(&self) -> (f64, f64) {
        let amp = self.amplitude_deg.abs().max(self.demand.amplitude_deg.abs());
        let f = self.frequency_hz.max(self.demand.frequency_hz);
        let w = TAU * f;
        let s_a = self.config.amp_slew_dps;
        let f_dot = match self.config.freq_mode {
            FreqSlew::Linear => self.config.freq_slew,
            FreqSlew::Log => f.max(MIN_LOG_FREQ_HZ) * LN_10 * self.config.freq_slew,
        };
        let rate = s_a + amp * w;
        let accel = 2.0 * s_a * w + amp * TAU * f_dot + amp * w * w;
        (rate, accel)
    }

    /// The amplitude and frequency now.
    pub fn current(&self) -> (f64, f64) {
        (self.amplitude_deg, self.frequency_hz)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const DT: f64 = 1e-3;

    fn osc(amplitude_deg: f64, frequency_hz: f64, phase_deg: f64) -> Oscillator {
        let mut o = Oscillator {
            demand: OscDemand {
                amplitude_deg,
                frequency_hz,
                phase_deg,
            },
            ..Oscillator::default()
        };
        o.start();
        o
    }

    /// At steady state the motion is the sinusoid itself, rate and acceleration its exact derivatives.
    #[test]
    fn at_steady_state_it_is_the_sinusoid_and_its_derivatives() {
        let (amp, f, phase) = (10.0, 0.5, 30.0);
        let mut o = osc(amp, f, phase);
        let slew_s = amp / o.config.amp_slew_dps;
        let n_slew = (slew_s / DT).round() as usize;
        for _ in 0..n_slew {
            o.step(DT);
        }
        assert!(o.at_demand());
        let w = TAU * f;
        for k in 1..=3000 {
            let s = o.step(DT);
            let theta = phase.to_radians() + w * (n_slew + k) as f64 * DT;
            assert!((s.offset_deg - amp * theta.sin()).abs() < 1e-9, "step {k}: {s:?}");
            assert!((s.rate_dps - amp * w * theta.cos()).abs() < 1e-9, "step {k}: {s:?}");
            assert!(
                (s.accel_dps2 + amp * w * w * theta.sin()).abs() < 1e-9,
                "step {k}: {s:?}"
            );
        }
    }

    /// The reported rate and acceleration integrate to the reported position and rate, through the slews of
    /// amplitude and frequency (up and down, linear and logarithmic), and the position never jumps.
    #[test]
    fn rate_and_acceleration_integrate_to_position_through_every_slew() {
        for mode in [FreqSlew::Linear, FreqSlew::Log] {
            let mut o = osc(5.0, 0.2, 90.0);
            o.config = OscConfig {
                amp_slew_dps: 4.0,
                freq_slew: 0.5,
                freq_mode: mode,
            };
            let mut prev = o.step(DT);
            let mut pos = prev.offset_deg;
            let (bound_v, bound_a) = o.peak_bounds();
            let mut worst: f64 = 0.0;
            let mut corners = 0;
            for k in 0..20_000 {
                match k {
                    3000 => o.demand.frequency_hz = 1.0,
                    8000 => o.demand.amplitude_deg = 1.0,
                    12000 => o.demand.frequency_hz = 0.05,
                    _ => {}
                }
                let s = o.step(DT);
                // Trapezoidal integration of what the generator reports.
                pos += 0.5 * (prev.rate_dps + s.rate_dps) * DT;
                // The acceleration is the rate's slope (away from the rate's corners).
                let fd = (s.rate_dps - prev.rate_dps) / DT;
                if (fd - 0.5 * (prev.accel_dps2 + s.accel_dps2)).abs() > 0.01 {
                    corners += 1;
                }
                assert!((s.offset_deg - prev.offset_deg).abs() < 0.05, "{mode:?} step {k}: jump");
                worst = worst.max((pos - s.offset_deg).abs());
                assert!(
                    s.rate_dps.abs() <= bound_v.max(o.peak_bounds().0),
                    "{mode:?} {k}: {s:?}"
                );
                assert!(
                    s.accel_dps2.abs() <= bound_a.max(o.peak_bounds().1) + 1e-9,
                    "{mode:?} {k}"
                );
                prev = s;
            }
            // The integral drifts by the rate corners (≤ amp_slew·dt each) and O(dt²) per step.
            assert!(worst < 0.02, "{mode:?}: position and integrated rate differ by {worst}");
            // Seven slew ends and starts in the loop, each breaking the slope on a step or two; no other
            // step does.
            assert!(
                corners <= 14,
                "{mode:?}: {corners} steps where the rate's slope is not the acceleration"
            );
            assert!(o.at_demand(), "{mode:?}: {:?}", o.current());
        }
    }

    /// A zero amplitude takes a new frequency and phase at once; a running sinusoid keeps its phase.
    #[test]
    fn the_phase_is_taken_only_from_rest() {
        let mut o = osc(0.0, 0.0, 0.0);
        o.demand = OscDemand {
            amplitude_deg: 0.0,
            frequency_hz: 2.0,
            phase_deg: 90.0,
        };
        let s = o.step(DT);
        assert_eq!((s.offset_deg, s.rate_dps, s.accel_dps2), (0.0, 0.0, 0.0));
        assert!(o.at_demand());
        o.demand.amplitude_deg = 1.0;
        let s = o.step(DT);
        // First step of the slew: amplitude 2 mdeg at a phase just past 90°.
        assert!((s.offset_deg - 0.002 * (90f64.to_radians() + TAU * 2.0 * DT).sin()).abs() < 1e-12);
        o.demand.phase_deg = 0.0;
        let before = o.phase_rad;
        o.step(DT);
        assert!((o.phase_rad - before - TAU * 2.0 * DT).abs() < 1e-12);
    }

    #[test]
    fn a_log_slew_runs_in_decades_per_second_from_its_floor() {
        let mut o = osc(1.0, 0.0, 0.0);
        o.config.freq_mode = FreqSlew::Log;
        o.config.freq_slew = 1.0;
        for _ in 0..1000 {
            o.step(DT);
        }
        o.demand.frequency_hz = 1.0;
        // From 0.001 Hz at one decade per second: 3 s to 1 Hz.
        let mut n = 0;
        while o.current().1 != 1.0 {
            o.step(DT);
            n += 1;
            assert!(n < 10_000);
        }
        assert!((2999..=3001).contains(&n), "{n}");
    }
}
