//! IMU health monitoring of a live dwell: bias steps (two-sided CUSUM), stuck channels and saturated channels.
//!
//! The sequencer feeds every dwell sample of the six channels (gyro x, y, z in deg/s, then accelerometer x,
//! y, z in g) to a [`HealthMonitor`]; it answers with [`Alarm`]s. Nothing here does I/O: it is the detector
//! state and its theory, so that it can be tested against an independent implementation and on synthetic data.
//!
//! # Bias steps: the two-sided CUSUM
//!
//! Gustafsson's two-sided CUSUM test (as applied to IMU residuals by Avram et al., IFAC SAFEPROCESS 2015) on a
//! residual `r_k` in units of the channel's white-noise σ:
//!
//! ```text
//! g⁺_k = max(0, g⁺_{k−1} + r_k − ν)      g⁻_k = max(0, g⁻_{k−1} − r_k − ν)
//! alarm when g⁺ > h (bias step up) or g⁻ > h (bias step down), then g⁺ = g⁻ = 0
//! ```
//!
//! The estimated change time is the sample after the alarming statistic's last zero; the estimated magnitude
//! is the mean residual since then, `g/n + ν` (times σ, in the channel's unit).
//!
//! **The residual.** During a dwell the table holds a position or a constant rate, so a healthy channel whose
//! input is constant has a constant mean. The residual is the sample minus a *moving reference*: the mean of
//! the dwell's samples from at most [`HealthConfig::reference_max_samples`] back up to
//! [`HealthConfig::guard_samples`] before the current one. The guard keeps a fresh step out of its own
//! reference until the CUSUM has detected it (the design's detection delay is a fraction of the guard); the
//! moving window, rather than a reference fixed at the dwell's start, keeps the slow bias wander of a real IMU
//! (the Gauss-Markov bias of thesis Table 7: 0.005 deg/s over 15 s) out of the residual in an hour-long noise
//! dwell. The CUSUM starts once the reference holds [`HealthConfig::reference_min_samples`]; a step within the
//! first `guard + reference_min` samples of a dwell may go unseen (the fit's step diagnostics still see it).
//! After an alarm the channel's reference starts afresh, so one step gives one alarm, and a transient (a knock
//! on the fixture) gives one at its start and one at its end.
//!
//! **Rate steps.** While an axis turns, the inputs that are not along the turning axis turn with the table:
//! gravity and the horizontal Earth rate become sinusoids in the IMU channels, and through misalignment and
//! g-sensitivity they leak into the others. Subtracting a predicted output would need the very calibration the
//! run is there to measure, so instead [`dwell_variation`] bounds, per channel, how far the expected output
//! moves over a revolution (its own input's swing, plus [`CROSS_COUPLING_BOUND`] of the other inputs' swings
//! and, for gyroscopes, [`G_SENSITIVITY_BOUND_DPS_PER_G`] of the specific force's swing). A channel is watched by
//! the CUSUM in a dwell only if that bound is below [`HealthConfig::steady_fraction`] of its σ; the others are
//! still checked for stuck and saturated values. In the thesis procedure every rate step turns about the
//! vertical, so gravity stays put and only the 0.003 deg/s horizontal Earth rate turns: every channel is watched.
//!
//! **Noise σ.** Per dwell and channel, robustly from the first `guard + reference_min` samples: the median
//! absolute deviation of the first differences, `σ = 1.4826 · MAD(Δx) / √2`. Differences remove the mean and any
//! slow trend, and the median ignores a step or spike among them. From 500 samples this estimate scatters by
//! about 5 %, and a σ too small by 5 % makes false alarms ten times likelier, so the σ used is the larger of the
//! dwell's and the median of the channel's earlier dwells in the run (a sensor's white noise does not change
//! between steps; a noisier dwell still gets its own). A channel whose dwell σ is below
//! [`HealthConfig::min_noise_lsb`] LSB (a noise-free simulator, a channel stuck from the dwell's start) is not
//! watched: a detector in σ units is meaningless there.
//!
//! **Thresholds** ([`CusumDesign::DEFAULT`]): ν = 0.5 σ and h = 25 σ. ν is half the smallest shift the design is
//! for (δ = 1 σ, e.g. 0.047 deg/s or 8.5 mg with the thesis noise of Table 7 at 1 kHz). Siegmund's
//! approximation of the average run length of a one-sided CUSUM whose increments `r − ν` have mean Δ and unit
//! variance, with `b = h + 1.166`,
//!
//! ```text
//! ARL(Δ) ≈ (exp(−2Δb) + 2Δb − 1) / (2Δ²)          (b² at Δ = 0)
//! ```
//!
//! gives, without a change (Δ = −ν), ARL₀ ≈ 4.6·10¹¹ samples per side for white noise. A real residual is not
//! quite white: the reference trails the sample by about a second, over which the Gauss-Markov bias moves
//! (thesis Table 7: 0.5 mg with τ = 1 s on the accelerometers), which with the reference's own noise leaves a
//! slowly varying offset ε of about s = 0.067 σ. Averaged over ε the false-alarm rate grows by
//! E[exp(2εb)] = exp(2b²s²) ≈ 470, to about one per 10⁹ samples per side. A thesis run watches about 2.6·10⁵
//! dwell samples on 6 channels × 2 sides: a false alarm about once in 300 runs. (With h = 21 σ, and σ from the
//! dwell alone, a run in four had one.) A 1 σ step (Δ = +0.5) is detected after 50 samples on average; the
//! delay's standard deviation is about `√(b/Δ³)` = 14.5 samples (the first-passage time of a drifted random
//! walk), so [`CusumDesign::delay_bound_samples`] with 6 standard deviations gives 137 samples, about half the
//! guard.
//!
//! # Stuck and saturated channels
//!
//! A channel is *stuck* when it repeats the same raw value for [`HealthConfig::stuck_samples`] samples. With
//! white noise of σ ≥ 16 LSB two consecutive samples agree with probability below 1/(2√π·16) ≈ 0.018, so 100 in
//! a row never happen by chance. The check is armed per channel once the channel has shown noise of at least
//! `min_noise_lsb` in some dwell of the run (so a noise-free simulator, whose channels repeat themselves, is
//! never called stuck, and a channel that sticks from the start of a later dwell still is).
//!
//! A channel is *saturated* when its value is at the output word's full scale (within 1.5 LSB), from the
//! IMU/bridge scaling: one such sample is an alarm, since clipped samples bias the dwell's mean.

use crate::procedure::{AxisDemand, Context};

/// The channels, in the monitor's order.
pub const CHANNEL_NAMES: [&str; 6] = ["gyro_x", "gyro_y", "gyro_z", "accel_x", "accel_y", "accel_z"];

/// Bound of the cross-axis coupling (misalignment, non-orthogonality) assumed for a channel before the
/// calibration: 20 mrad, more than twice thesis Table 6's largest misalignment.
pub const CROSS_COUPLING_BOUND: f64 = 0.02;
/// Bound of a gyroscope's g-sensitivity assumed before the calibration: twice thesis Table 6's 0.05 deg/s/g.
pub const G_SENSITIVITY_BOUND_DPS_PER_G: f64 = 0.1;

/// The CUSUM's drift ν and threshold h, both in units of the channel's noise σ.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CusumDesign {
    pub drift_sigma: f64,
    pub threshold_sigma: f64,
}

impl CusumDesign {
    /// ν = 0.5 σ, h = 25 σ: see the module documentation.
    pub const DEFAULT: CusumDesign = CusumDesign {
        drift_sigma: 0.5,
        threshold_sigma: 25.0,
    };

    fn b(&self) -> f64 {
        self.threshold_sigma + 1.166
    }

    /// Siegmund's approximation of the average run length, in samples, of one side of the test when the
    /// residual's mean is `shift_sigma` (in σ) in that side's direction: the mean detection delay for a step
    /// of that size, or the mean time between false alarms at 0.
    pub fn run_length_samples(&self, shift_sigma: f64) -> f64 {
        let d = shift_sigma - self.drift_sigma;
        let b = self.b();
        if d.abs() < 1e-9 {
            return b * b;
        }
        ((-2.0 * d * b).exp() + 2.0 * d * b - 1.0) / (2.0 * d * d)
    }

    /// Mean samples between false alarms of the two-sided test on one channel of white noise.
    pub fn false_alarm_run_length_samples(&self) -> f64 {
        self.run_length_samples(0.0) / 2.0
    }

    /// Standard deviation of the detection delay for a step of `shift_sigma` (> ν) σ: the first passage of a
    /// random walk with drift Δ = shift − ν and unit variance through b has variance b/Δ³.
    pub fn delay_sd_samples(&self, shift_sigma: f64) -> f64 {
        let d = shift_sigma.abs() - self.drift_sigma;
        (self.b() / (d * d * d)).sqrt()
    }

    /// A bound of the detection delay of a step of `shift_sigma` σ (its size must exceed ν): the mean delay
    /// plus `k_sd` standard deviations.
    pub fn delay_bound_samples(&self, shift_sigma: f64, k_sd: f64) -> f64 {
        self.run_length_samples(shift_sigma.abs()) + k_sd * self.delay_sd_samples(shift_sigma)
    }
}

/// What a [`Cusum`] reports when a side crosses the threshold.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CusumAlarm {
    /// The upper side (the mean rose) or the lower.
    pub up: bool,
    /// The estimated first changed sample: the one after the statistic's last zero.
    pub change_sample: u64,
    /// The estimated change of the mean since then, in σ (negative for a step down).
    pub magnitude_sigma: f64,
}

/// The two-sided CUSUM of one residual.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Cusum {
    design: CusumDesign,
    g_up: f64,
    g_down: f64,
    /// Samples since each statistic was last zero.
    n_up: u64,
    n_down: u64,
}

impl Cusum {
    pub fn new(design: CusumDesign) -> Self {
        Cusum {
            design,
            g_up: 0.0,
            g_down: 0.0,
            n_up: 0,
            n_down: 0,
        }
    }

    pub fn reset(&mut self) {
        *self = Cusum::new(self.design);
    }

    /// The two statistics (g⁺, g⁻).
    pub fn statistics(&self) -> (f64, f64) {
        (self.g_up, self.g_down)
    }

    /// Takes the residual `r_sigma` (in σ) of sample `sample`; on an alarm both sides start again from zero.
    pub fn push(&mut self, sample: u64, r_sigma: f64) -> Option<CusumAlarm> {
        let nu = self.design.drift_sigma;
        let step = |g: &mut f64, n: &mut u64, x: f64| {
            *g += x - nu;
            if *g <= 0.0 {
                *g = 0.0;
                *n = 0;
            } else {
                *n += 1;
            }
        };
        step(&mut self.g_up, &mut self.n_up, r_sigma);
        step(&mut self.g_down, &mut self.n_down, -r_sigma);
        let h = self.design.threshold_sigma;
        let alarm = if self.g_up > h {
            Some(CusumAlarm {
                up: true,
                change_sample: sample + 1 - self.n_up,
                magnitude_sigma: self.g_up / self.n_up as f64 + nu,
            })
        } else if self.g_down > h {
            Some(CusumAlarm {
                up: false,
                change_sample: sample + 1 - self.n_down,
                magnitude_sigma: -(self.g_down / self.n_down as f64 + nu),
            })
        } else {
            None
        };
        if alarm.is_some() {
            self.reset();
        }
        alarm
    }
}

/// A channel's output scaling: the LSB and the full scale, in the channel's unit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ChannelSpec {
    pub lsb: f64,
    /// The largest magnitude the output word can hold.
    pub full_scale: f64,
}

/// Everything the monitor needs; counts are in samples.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HealthConfig {
    pub design: CusumDesign,
    /// Gyro x, y, z (deg/s), then accelerometer x, y, z (g).
    pub channels: [ChannelSpec; 6],
    /// Samples between the newest sample of the reference and the sample under test.
    pub guard_samples: usize,
    /// The CUSUM starts once the reference holds this many samples.
    pub reference_min_samples: usize,
    /// The reference is the mean of at most this many samples.
    pub reference_max_samples: usize,
    /// The same raw value this many times in a row is a stuck channel.
    pub stuck_samples: u64,
    /// A channel whose noise σ is below this many LSB is not watched by the CUSUM, nor armed for stuck values.
    pub min_noise_lsb: f64,
    /// A channel is watched by the CUSUM in a dwell only if its expected output moves less than this many σ.
    pub steady_fraction: f64,
}

impl HealthConfig {
    /// The defaults of the module documentation for channels scaled as `channels`.
    pub fn new(channels: [ChannelSpec; 6]) -> Self {
        HealthConfig {
            design: CusumDesign::DEFAULT,
            channels,
            guard_samples: 250,
            reference_min_samples: 250,
            reference_max_samples: 2000,
            stuck_samples: 100,
            min_noise_lsb: 16.0,
            steady_fraction: 0.1,
        }
    }
}

/// What went wrong on a channel.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AlarmKind {
    BiasStepUp,
    BiasStepDown,
    Stuck,
    Saturated,
}

impl AlarmKind {
    pub fn as_str(&self) -> &'static str {
        match self {
            AlarmKind::BiasStepUp => "bias_step_up",
            AlarmKind::BiasStepDown => "bias_step_down",
            AlarmKind::Stuck => "stuck",
            AlarmKind::Saturated => "saturated",
        }
    }
}

/// One alarm of the monitor.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Alarm {
    /// 0..6: gyro x, y, z, accelerometer x, y, z.
    pub channel: usize,
    pub kind: AlarmKind,
    /// The sample at which it was detected.
    pub sample: u64,
    /// The estimated first faulty sample (a bias step's CUSUM last zero; a stuck run's first sample).
    pub change_sample: u64,
    /// A bias step's estimated size, or the stuck or saturated value, in the channel's unit.
    pub magnitude: f64,
    /// The channel's noise σ in this dwell, in its unit (0 if not estimated yet).
    pub sigma: f64,
}

impl Alarm {
    fn unit(&self) -> &'static str {
        if self.channel < 3 {
            "deg/s"
        } else {
            "g"
        }
    }

    /// A one-line account with every field as `key=value`, for the recording and the run's events, e.g.
    /// `health alarm: channel=gyro_x kind=bias_step_up sample=120345 change_sample=120301 magnitude=0.0512 deg/s sigma=0.0474 deg/s`.
    pub fn message(&self) -> String {
        let u = self.unit();
        format!(
            "health alarm: channel={} kind={} sample={} change_sample={} magnitude={:.6} {u} sigma={:.6} {u}",
            CHANNEL_NAMES[self.channel],
            self.kind.as_str(),
            self.sample,
            self.change_sample,
            self.magnitude,
            self.sigma
        )
    }
}

/// A bound, per channel, of how far the expected output moves during a dwell with `demand`, in the
/// channel's unit (deg/s, then g): 0 for a static step; for a turning axis, the swing over a revolution of
/// the channel's own input plus the coupling bounds of the module documentation.
pub fn dwell_variation(ctx: &Context, demand: &[AxisDemand; 3]) -> [f64; 6] {
    let (inputs, turning) = crate::procedure::inputs_over_revolution(ctx, demand, 72);
    if !turning {
        return [0.0; 6];
    }
    let inputs: Vec<[f64; 6]> = inputs
        .iter()
        .map(|inp| {
            let (w, f) = (inp.angular_rate_dps, inp.specific_force_g);
            [w[0], w[1], w[2], f[0], f[1], f[2]]
        })
        .collect();
    let mut swing = [0.0f64; 6];
    for (c, s) in swing.iter_mut().enumerate() {
        let lo = inputs.iter().map(|x| x[c]).fold(f64::INFINITY, f64::min);
        let hi = inputs.iter().map(|x| x[c]).fold(f64::NEG_INFINITY, f64::max);
        // Peak deviation from the mid-range.
        *s = (hi - lo) / 2.0;
    }
    let mut out = [0.0; 6];
    for c in 0..6 {
        let group = if c < 3 { 0..3 } else { 3..6 };
        let others: f64 = group.filter(|&j| j != c).map(|j| swing[j]).sum();
        out[c] = swing[c] + CROSS_COUPLING_BOUND * others;
        if c < 3 {
            out[c] += G_SENSITIVITY_BOUND_DPS_PER_G * swing[3..6].iter().sum::<f64>();
        }
    }
    out
}

/// A robust white-noise σ of `xs`: 1.4826 · MAD of the first differences / √2. `None` for fewer than 3 samples.
pub fn robust_sigma(xs: &[f64]) -> Option<f64> {
    if xs.len() < 3 {
        return None;
    }
    let mut d: Vec<f64> = xs.windows(2).map(|w| w[1] - w[0]).collect();
    let med = median(&mut d);
    let mut dev: Vec<f64> = d.iter().map(|x| (x - med).abs()).collect();
    Some(1.4826 * median(&mut dev) / std::f64::consts::SQRT_2)
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        (v[n / 2 - 1] + v[n / 2]) / 2.0
    }
}

/// One channel's state within a dwell.
#[derive(Debug, Clone)]
struct Channel {
    spec: ChannelSpec,
    cusum: Cusum,
    /// The samples of the reference window and of the guard after it, relative to `offset`.
    window: std::collections::VecDeque<f64>,
    /// Sum of the reference part of `window` (all but the newest `guard` samples).
    ref_sum: f64,
    /// The dwell's first value, subtracted from the others to keep the sums small.
    offset: Option<f64>,
    /// The first samples of the dwell, for σ.
    first: Vec<f64>,
    sigma: Option<f64>,
    /// The bound of the expected output's movement in this dwell.
    variation: f64,
    /// The CUSUM watches this channel in this dwell (known once σ is).
    watched: bool,
    last: Option<f64>,
    same: u64,
    saturated: bool,
}

impl Channel {
    fn new(spec: ChannelSpec, design: CusumDesign) -> Self {
        Channel {
            spec,
            cusum: Cusum::new(design),
            window: Default::default(),
            ref_sum: 0.0,
            offset: None,
            first: Vec::new(),
            sigma: None,
            variation: 0.0,
            watched: false,
            last: None,
            same: 0,
            saturated: false,
        }
    }

    fn restart_reference(&mut self) {
        self.window.clear();
        self.ref_sum = 0.0;
        self.cusum.reset();
    }
}

/// The health monitor of the six channels; it lives for a run (stuck checks stay armed across dwells).
#[derive(Debug, Clone)]
pub struct HealthMonitor {
    config: HealthConfig,
    channels: Vec<Channel>,
    /// Per channel: it has shown noise of at least `min_noise_lsb` LSB in some dwell.
    stuck_armed: [bool; 6],
    /// Per channel: the σ of its earlier dwells in which it was noisy.
    history: [Vec<f64>; 6],
}

impl HealthMonitor {
    pub fn new(config: HealthConfig) -> Self {
        let channels = config
            .channels
            .iter()
            .map(|s| Channel::new(*s, config.design))
            .collect();
        HealthMonitor {
            config,
            channels,
            stuck_armed: [false; 6],
            history: Default::default(),
        }
    }

    pub fn config(&self) -> &HealthConfig {
        &self.config
    }

    /// Starts a dwell (or starts it again): `variation` is [`dwell_variation`] of its demand.
    pub fn start_dwell(&mut self, variation: [f64; 6]) {
        for (c, ch) in self.channels.iter_mut().enumerate() {
            *ch = Channel::new(ch.spec, self.config.design);
            ch.variation = variation[c];
        }
    }

    /// The channel's σ in this dwell, once estimated.
    pub fn sigma(&self, channel: usize) -> Option<f64> {
        self.channels[channel].sigma
    }

    /// Whether the CUSUM watches `channel` in this dwell (false until σ is known).
    pub fn watched(&self, channel: usize) -> bool {
        self.channels[channel].watched
    }

    /// Takes dwell sample `sample` (gyro x, y, z in deg/s, accelerometer x, y, z in g); returns its alarms.
    pub fn push(&mut self, sample: u64, values: [f64; 6]) -> Vec<Alarm> {
        let cfg = self.config;
        let sigma_samples = cfg.guard_samples + cfg.reference_min_samples;
        let mut out = Vec::new();
        for (c, ch) in self.channels.iter_mut().enumerate() {
            let x = values[c];
            let sigma_now = ch.sigma.unwrap_or(0.0);
            // Saturation: at the word's full scale.
            let sat = x.abs() >= ch.spec.full_scale - 1.5 * ch.spec.lsb;
            if sat && !ch.saturated {
                out.push(Alarm {
                    channel: c,
                    kind: AlarmKind::Saturated,
                    sample,
                    change_sample: sample,
                    magnitude: x,
                    sigma: sigma_now,
                });
            }
            ch.saturated = sat;
            // Stuck: the same raw value again and again (a saturated channel is reported as such).
            ch.same = if !sat && ch.last == Some(x) { ch.same + 1 } else { 1 };
            ch.last = Some(x);
            if self.stuck_armed[c] && ch.same == cfg.stuck_samples {
                out.push(Alarm {
                    channel: c,
                    kind: AlarmKind::Stuck,
                    sample,
                    change_sample: sample + 1 - cfg.stuck_samples,
                    magnitude: x,
                    sigma: sigma_now,
                });
            }
            // σ from the dwell's first samples.
            let offset = *ch.offset.get_or_insert(x);
            let v = x - offset;
            if ch.sigma.is_none() {
                ch.first.push(v);
                if ch.first.len() >= sigma_samples {
                    let s = robust_sigma(&ch.first).unwrap_or(0.0);
                    ch.first = Vec::new();
                    let noisy = s >= cfg.min_noise_lsb * ch.spec.lsb;
                    self.stuck_armed[c] |= noisy;
                    // The larger of this dwell's σ and the median of the earlier dwells': an estimate that came
                    // out low by chance must not make the test trigger-happy.
                    let earlier = if self.history[c].is_empty() {
                        0.0
                    } else {
                        median(&mut self.history[c].clone())
                    };
                    if noisy {
                        self.history[c].push(s);
                    }
                    let s = s.max(earlier);
                    ch.sigma = Some(s);
                    ch.watched = noisy && ch.variation <= cfg.steady_fraction * s;
                }
            }
            // The CUSUM on the residual against the moving reference.
            let n_ref = ch.window.len().saturating_sub(cfg.guard_samples);
            if ch.watched && n_ref >= cfg.reference_min_samples {
                let sigma = ch.sigma.unwrap_or(1.0);
                let r = (v - ch.ref_sum / n_ref as f64) / sigma;
                if let Some(a) = ch.cusum.push(sample, r) {
                    out.push(Alarm {
                        channel: c,
                        kind: if a.up {
                            AlarmKind::BiasStepUp
                        } else {
                            AlarmKind::BiasStepDown
                        },
                        sample,
                        change_sample: a.change_sample,
                        magnitude: a.magnitude_sigma * sigma,
                        sigma,
                    });
                    ch.restart_reference();
                    continue;
                }
            }
            ch.window.push_back(v);
            if ch.window.len() > cfg.guard_samples {
                ch.ref_sum += ch.window[ch.window.len() - 1 - cfg.guard_samples];
            }
            if ch.window.len() > cfg.guard_samples + cfg.reference_max_samples {
                ch.ref_sum -= ch.window.pop_front().unwrap_or(0.0);
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, Normal, StandardNormal};

    /// Page's form of the one-sided CUSUM, written independently of [`Cusum`]: with S_k = Σ_{i≤k}(x_i − ν),
    /// g_k = S_k − min_{j≤k} S_j, and the change time is the last j where the minimum is reached, plus one.
    /// After an alarm everything starts again. Returns (alarm sample, change sample, mean of x since then).
    fn page_one_sided(xs: &[f64], nu: f64, h: f64) -> Vec<(u64, u64, f64)> {
        let mut out = Vec::new();
        let (mut s, mut min_s, mut argmin) = (0.0, 0.0, 0);
        for (k, x) in xs.iter().enumerate() {
            s += x - nu;
            if s <= min_s {
                min_s = s;
                argmin = k + 1;
            }
            if s - min_s > h {
                let seg = &xs[argmin..=k];
                out.push((k as u64, argmin as u64, seg.iter().sum::<f64>() / seg.len() as f64));
                (s, min_s, argmin) = (0.0, 0.0, k + 1);
            }
        }
        out
    }

    #[test]
    fn cusum_matches_pages_formulation_on_random_data() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let design = CusumDesign {
            drift_sigma: 0.5,
            threshold_sigma: 5.0,
        };
        for trial in 0..20 {
            // White noise with a step up and, later, a step down; small h so that there are many alarms.
            let xs: Vec<f64> = (0..5000)
                .map(|k| {
                    let n: f64 = StandardNormal.sample(&mut rng);
                    n + if (1000..3000).contains(&k) { 1.5 } else { 0.0 }
                })
                .collect();
            let mut c = Cusum::new(design);
            let got: Vec<CusumAlarm> = xs
                .iter()
                .enumerate()
                .filter_map(|(k, &x)| c.push(k as u64, x))
                .collect();
            let ups = page_one_sided(&xs, 0.5, 5.0);
            let neg: Vec<f64> = xs.iter().map(|x| -x).collect();
            let downs = page_one_sided(&neg, 0.5, 5.0);
            // The two-sided test resets both sides on either alarm, so compare up to the first alarm of each
            // side exactly, and the first alarm overall.
            let first_up = ups[0];
            let first_down = downs.first().copied();
            let a = got[0];
            if first_down.is_none_or(|d| first_up.0 < d.0) {
                assert!(a.up, "trial {trial}");
                assert_eq!(a.change_sample, first_up.1, "trial {trial}");
                assert!((a.magnitude_sigma - first_up.2).abs() < 1e-9, "trial {trial}");
            } else {
                let d = first_down.unwrap();
                assert!(!a.up, "trial {trial}");
                assert_eq!(a.change_sample, d.1, "trial {trial}");
                assert!((a.magnitude_sigma + d.2).abs() < 1e-9, "trial {trial}");
            }
        }
    }

    #[test]
    fn cusum_one_side_matches_pages_formulation_alarm_by_alarm() {
        // With the residual always positive-biased the lower side never alarms, so every alarm is the upper
        // side's and the two implementations must agree on all of them.
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let n = Normal::new(0.8, 0.3).unwrap();
        let xs: Vec<f64> = (0..20000).map(|_| n.sample(&mut rng)).collect();
        let mut c = Cusum::new(CusumDesign {
            drift_sigma: 0.5,
            threshold_sigma: 8.0,
        });
        let got: Vec<(u64, u64, f64)> = xs
            .iter()
            .enumerate()
            .filter_map(|(k, &x)| {
                c.push(k as u64, x)
                    .map(|a| (k as u64, a.change_sample, a.magnitude_sigma))
            })
            .collect();
        let want = page_one_sided(&xs, 0.5, 8.0);
        assert!(want.len() > 100);
        assert_eq!(got.len(), want.len());
        for (g, w) in got.iter().zip(&want) {
            assert_eq!((g.0, g.1), (w.0, w.1));
            assert!((g.2 - w.2).abs() < 1e-9);
        }
    }

    /// Mean run length of the one-sided CUSUM on N(shift, 1) data, by simulation (independent of Siegmund).
    fn simulated_run_length(design: CusumDesign, shift: f64, runs: usize, seed: u64) -> f64 {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut total = 0u64;
        for _ in 0..runs {
            let mut g = 0.0f64;
            let mut k = 0u64;
            loop {
                k += 1;
                let x: f64 = StandardNormal.sample(&mut rng);
                g = (g + x + shift - design.drift_sigma).max(0.0);
                if g > design.threshold_sigma {
                    break;
                }
            }
            total += k;
        }
        total as f64 / runs as f64
    }

    #[test]
    fn siegmunds_run_length_agrees_with_simulation() {
        // A small h so that the false-alarm run length can be simulated; Siegmund's approximation is good to a
        // few per cent there.
        let d = CusumDesign {
            drift_sigma: 0.5,
            threshold_sigma: 4.0,
        };
        for (shift, tol) in [(0.0, 0.08), (1.0, 0.05), (2.0, 0.05)] {
            let sim = simulated_run_length(d, shift, 4000, 7);
            let theory = d.run_length_samples(shift);
            assert!(
                (sim / theory - 1.0).abs() < tol,
                "shift {shift} σ: simulated {sim:.1}, Siegmund {theory:.1}"
            );
        }
        // The default design's figures quoted in the module documentation.
        let d = CusumDesign::DEFAULT;
        let arl0 = d.run_length_samples(0.0);
        assert!((4.5e11..4.7e11).contains(&arl0), "{arl0}");
        assert!((d.run_length_samples(1.0) - 50.3).abs() < 0.1);
        assert!((d.delay_sd_samples(1.0) - 14.5).abs() < 0.1);
        assert!((d.delay_bound_samples(1.0, 6.0) - 137.1).abs() < 0.5);
    }

    fn bridge_like() -> HealthConfig {
        let g = ChannelSpec {
            lsb: 0.025 / 65536.0,
            full_scale: 0.025 / 65536.0 * 2f64.powi(31),
        };
        let a = ChannelSpec {
            lsb: 0.25e-3 / 65536.0,
            full_scale: 0.25e-3 / 65536.0 * 2f64.powi(31),
        };
        HealthConfig::new([g, g, g, a, a, a])
    }

    /// Thesis Table 7 white noise at 1 kHz, quantised like the bridge.
    fn noisy_sample(rng: &mut ChaCha8Rng, cfg: &HealthConfig, mean: [f64; 6]) -> [f64; 6] {
        let sigma = [0.0474, 0.0474, 0.0474, 0.00854, 0.00854, 0.00854];
        std::array::from_fn(|c| {
            let n: f64 = StandardNormal.sample(rng);
            let lsb = cfg.channels[c].lsb;
            ((mean[c] + sigma[c] * n) / lsb).round() * lsb
        })
    }

    #[test]
    fn a_step_of_one_sigma_is_detected_within_the_theoretical_delay_bound() {
        let cfg = bridge_like();
        let d = cfg.design;
        let mean = [1.2, -0.4, 10.0, 0.02, -0.7, 0.7];
        let mut delays = Vec::new();
        let mut magnitudes = Vec::new();
        for trial in 0..200u64 {
            let mut rng = ChaCha8Rng::seed_from_u64(100 + trial);
            let mut m = HealthMonitor::new(cfg);
            m.start_dwell([0.0; 6]);
            let c = (trial % 6) as usize;
            let sigma = if c < 3 { 0.0474 } else { 0.00854 };
            let up = trial % 2 == 0;
            let step = if up { sigma } else { -sigma };
            let at = 1500u64;
            let mut found = None;
            for k in 0..3000u64 {
                let mut mu = mean;
                if k >= at {
                    mu[c] += step;
                }
                let alarms = m.push(k, noisy_sample(&mut rng, &cfg, mu));
                if k < at {
                    assert!(alarms.is_empty(), "trial {trial}: false alarm {alarms:?}");
                }
                if let Some(a) = alarms.first() {
                    assert_eq!(alarms.len(), 1, "{alarms:?}");
                    found = Some(*a);
                    break;
                }
            }
            let a = found.unwrap_or_else(|| panic!("trial {trial}: step not detected"));
            assert_eq!(a.channel, c);
            assert_eq!(
                a.kind,
                if up {
                    AlarmKind::BiasStepUp
                } else {
                    AlarmKind::BiasStepDown
                }
            );
            let delay = a.sample - at;
            assert!(
                (delay as f64) <= d.delay_bound_samples(1.0, 6.0),
                "trial {trial}: delay {delay}"
            );
            // The change time is near the true one and the magnitude near the step.
            assert!(a.change_sample.abs_diff(at) < 60, "trial {trial}: {a:?}");
            // The magnitude is ν + h/n with n the samples since the change: biased up for a quick detection,
            // but of the right sign and order.
            assert!(
                a.magnitude / step > 0.5 && a.magnitude / step < 3.0,
                "trial {trial}: {a:?}"
            );
            magnitudes.push(a.magnitude / step);
            delays.push(delay as f64);
        }
        let mean_delay = delays.iter().sum::<f64>() / delays.len() as f64;
        // Siegmund's 50 samples with σ estimated from the dwell (a few per cent off) and a reference of its
        // own noise; the mean of 200 delays has a standard error of about 1 sample.
        assert!(
            (mean_delay - d.run_length_samples(1.0)).abs() < 6.0,
            "mean delay {mean_delay} vs {}",
            d.run_length_samples(1.0)
        );
        let mean_magnitude = magnitudes.iter().sum::<f64>() / magnitudes.len() as f64;
        assert!(
            (0.9..1.4).contains(&mean_magnitude),
            "mean magnitude {mean_magnitude} of the step"
        );
    }

    #[test]
    fn white_noise_gives_no_alarm_consistent_with_the_false_alarm_run_length() {
        // 6 channels × 2·10⁶ samples: with ARL₀/2 ≈ 4·10⁹ per channel the expected count is 0.003.
        let cfg = bridge_like();
        let mut rng = ChaCha8Rng::seed_from_u64(42);
        let mut m = HealthMonitor::new(cfg);
        let mut alarms = 0;
        let mut k = 0u64;
        for _dwell in 0..200 {
            m.start_dwell([0.0; 6]);
            for _ in 0..10_000 {
                alarms += m
                    .push(k, noisy_sample(&mut rng, &cfg, [0.5, 0.1, -0.2, 0.0, 0.0, 1.0]))
                    .len();
                k += 1;
            }
            assert!((0..6).all(|c| m.watched(c)));
        }
        assert_eq!(alarms, 0);
        let expected = 6.0 * k as f64 / cfg.design.false_alarm_run_length_samples();
        assert!(expected < 0.01);
        // With a lower threshold the rate is measurable and agrees with the theory: h = 6 gives
        // ARL₀/2 ≈ 1290 samples per channel.
        let mut low = cfg;
        low.design.threshold_sigma = 6.0;
        let mut rng = ChaCha8Rng::seed_from_u64(43);
        let (mut n, mut watched) = (0usize, 0u64);
        for _dwell in 0..40 {
            // A monitor per dwell: σ from the dwell alone (the run's σ, larger of two estimates, would lower
            // the count a little; that rule has its own test).
            let mut m = HealthMonitor::new(low);
            m.start_dwell([0.0; 6]);
            for j in 0..20_000u64 {
                n += m
                    .push(j, noisy_sample(&mut rng, &low, [0.0; 6]))
                    .iter()
                    .filter(|a| matches!(a.kind, AlarmKind::BiasStepUp | AlarmKind::BiasStepDown))
                    .count();
            }
            watched += 6 * (20_000 - (low.guard_samples + low.reference_min_samples) as u64);
        }
        // After each alarm the channel's reference starts again: 500 samples unwatched before the next run
        // of the test, so alarms are a renewal process of period ARL₀/2 + 500.
        let dead = (low.guard_samples + low.reference_min_samples) as f64;
        let want = watched as f64 / (low.design.false_alarm_run_length_samples() + dead);
        assert!((n as f64 / want - 1.0).abs() < 0.1, "{n} alarms, theory {want:.0}");
    }

    #[test]
    fn a_stuck_channel_is_reported_once_with_its_first_stuck_sample() {
        let cfg = bridge_like();
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let mut m = HealthMonitor::new(cfg);
        m.start_dwell([0.0; 6]);
        let mut k = 0;
        // A dwell of noise arms the check.
        for _ in 0..1000 {
            assert!(m.push(k, noisy_sample(&mut rng, &cfg, [0.0; 6])).is_empty());
            k += 1;
        }
        // The next dwell: accelerometer y sticks at its value from its 10th sample on.
        m.start_dwell([0.0; 6]);
        let mut stuck_value = 0.0;
        let mut alarms = Vec::new();
        for j in 0..1000 {
            let mut x = noisy_sample(&mut rng, &cfg, [0.0; 6]);
            if j == 9 {
                stuck_value = x[4];
            }
            if j >= 9 {
                x[4] = stuck_value;
            }
            alarms.extend(m.push(k, x));
            k += 1;
        }
        // Stuck from the start, the channel's σ in this dwell is 0, so its CUSUM does not watch it.
        assert_eq!(alarms.len(), 1, "{alarms:?}");
        let a = alarms[0];
        assert_eq!((a.channel, a.kind), (4, AlarmKind::Stuck));
        assert_eq!(a.change_sample, 1000 + 9);
        assert_eq!(a.sample, 1000 + 9 + cfg.stuck_samples - 1);
        assert_eq!(a.magnitude, stuck_value);
        assert!(!m.watched(4));
    }

    #[test]
    fn sigma_is_the_larger_of_the_dwells_and_the_earlier_dwells_median() {
        let cfg = bridge_like();
        let mut m = HealthMonitor::new(cfg);
        let mut rng = ChaCha8Rng::seed_from_u64(8);
        let mut dwell = |m: &mut HealthMonitor, scale: f64| {
            m.start_dwell([0.0; 6]);
            for k in 0..1000 {
                let x = noisy_sample(&mut rng, &cfg, [0.0; 6]).map(|v| v * scale);
                m.push(k, x);
            }
            m.sigma(3).unwrap()
        };
        // The first dwell has only its own estimate.
        let first = dwell(&mut m, 1.0);
        assert!((first / 0.00854 - 1.0).abs() < 0.15, "{first}");
        for _ in 0..4 {
            dwell(&mut m, 1.0);
        }
        // A quieter dwell (as one whose estimate came out low) keeps the run's σ ...
        let quiet = dwell(&mut m, 0.5);
        assert!((quiet / 0.00854 - 1.0).abs() < 0.1, "{quiet}");
        // ... a noisier one gets its own.
        let loud = dwell(&mut m, 2.0);
        assert!((loud / (2.0 * 0.00854) - 1.0).abs() < 0.15, "{loud}");
    }

    #[test]
    fn a_noise_free_stream_is_neither_stuck_nor_watched() {
        let cfg = bridge_like();
        let mut m = HealthMonitor::new(cfg);
        for dwell in 0..5 {
            m.start_dwell([0.0; 6]);
            for j in 0..3000u64 {
                let x = [1.0, 2.0, 3.0, 0.0, 0.0, 0.9992];
                assert!(m.push(dwell * 3000 + j, x).is_empty());
            }
            assert!((0..6).all(|c| !m.watched(c) && m.sigma(c) == Some(0.0)));
        }
    }

    #[test]
    fn a_saturated_channel_is_reported_at_its_first_sample_at_full_scale() {
        let cfg = bridge_like();
        let mut rng = ChaCha8Rng::seed_from_u64(6);
        let mut m = HealthMonitor::new(cfg);
        m.start_dwell([0.0; 6]);
        let fs = cfg.channels[2].full_scale;
        let top = fs - cfg.channels[2].lsb; // i32::MAX words
        let mut alarms = Vec::new();
        for k in 0..2000u64 {
            let mut x = noisy_sample(&mut rng, &cfg, [0.0, 0.0, 800.0, 0.0, 0.0, 1.0]);
            if (1200..1300).contains(&k) {
                x[2] = top;
            }
            alarms.extend(m.push(k, x).into_iter().filter(|a| a.kind == AlarmKind::Saturated));
        }
        assert_eq!(alarms.len(), 1, "{alarms:?}");
        assert_eq!((alarms[0].channel, alarms[0].sample), (2, 1200));
        // The negative end: i32::MIN words.
        let mut m = HealthMonitor::new(cfg);
        m.start_dwell([0.0; 6]);
        let a = m.push(0, [0.0, 0.0, 0.0, -cfg.channels[3].full_scale, 0.0, 1.0]);
        assert_eq!(a.len(), 1);
        assert_eq!((a[0].channel, a[0].kind), (3, AlarmKind::Saturated));
        // 800 deg/s, near but below the 819 deg/s full scale, is not saturated.
        assert!(m.push(1, [800.0, 0.0, 0.0, 0.0, 0.0, 1.0]).is_empty());
    }

    #[test]
    fn the_reference_follows_slow_wander_but_not_a_step() {
        // A Gauss-Markov bias like thesis Table 7's gyroscope (0.005 deg/s over 15 s), enlarged to 0.3 σ
        // stationary, over a 10-minute dwell: a fixed reference would drift into alarms, the moving one does not.
        let cfg = bridge_like();
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let mut m = HealthMonitor::new(cfg);
        m.start_dwell([0.0; 6]);
        let phi = (-1.0f64 / 15_000.0).exp();
        let sigma_gm = 0.3 * 0.0474;
        let q = sigma_gm * (1.0 - phi * phi).sqrt();
        let mut b = 0.0f64;
        let mut alarms = 0;
        for k in 0..600_000u64 {
            let n: f64 = StandardNormal.sample(&mut rng);
            b = phi * b + q * n;
            alarms += m
                .push(k, noisy_sample(&mut rng, &cfg, [b, 0.0, 0.0, 0.0, 0.0, 1.0]))
                .len();
        }
        assert_eq!(alarms, 0);
    }

    #[test]
    fn rate_steps_watch_only_channels_whose_input_holds_still() {
        let ctx = Context::default();
        // Turning about the vertical (the thesis rate steps): gravity holds, only the Earth rate turns.
        let vertical = [
            AxisDemand::PositionDeg(0.0),
            AxisDemand::PositionDeg(-90.0),
            AxisDemand::RateDps(100.0),
        ];
        let v = dwell_variation(&ctx, &vertical);
        assert!(v.iter().all(|&x| x < 0.005), "{v:?}");
        // Turning about a horizontal axis (the inner axis, with the others at 0°): gravity turns in two
        // accelerometer channels, a g of swing, far beyond their σ, so they are not watched; the gyroscopes
        // get g-sensitivity's share.
        let horizontal = [
            AxisDemand::RateDps(10.0),
            AxisDemand::PositionDeg(0.0),
            AxisDemand::PositionDeg(0.0),
        ];
        let v = dwell_variation(&ctx, &horizontal);
        let big = v[3..].iter().filter(|&&x| x > 0.5).count();
        assert!(big >= 2, "{v:?}");
        assert!(v[..3].iter().all(|&x| x > 0.09), "{v:?}");
        let cfg = bridge_like();
        let mut m = HealthMonitor::new(cfg);
        m.start_dwell(v);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        for k in 0..600 {
            m.push(k, noisy_sample(&mut rng, &cfg, [0.0; 6]));
        }
        for (c, var) in v.iter().enumerate() {
            let sigma = m.sigma(c).unwrap();
            assert_eq!(
                m.watched(c),
                *var <= 0.1 * sigma,
                "channel {c}: variation {var} σ {sigma}"
            );
        }
        // Static steps: nothing moves.
        assert_eq!(dwell_variation(&ctx, &[AxisDemand::PositionDeg(10.0); 3]), [0.0; 6]);
    }

    #[test]
    fn robust_sigma_ignores_a_step_and_spikes() {
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let mut xs: Vec<f64> = (0..2000)
            .map(|_| 0.3 * Distribution::<f64>::sample(&StandardNormal, &mut rng))
            .collect();
        for x in &mut xs[1000..] {
            *x += 5.0;
        }
        xs[300] = 100.0;
        xs[700] = -50.0;
        let s = robust_sigma(&xs).unwrap();
        assert!((s / 0.3 - 1.0).abs() < 0.06, "{s}");
        assert_eq!(robust_sigma(&[1.0, 2.0]), None);
    }
}
