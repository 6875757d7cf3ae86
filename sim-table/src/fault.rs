//! Fault injection: what can go wrong with a rate table and its IMU, on demand, so the controller's fault
//! handling can be tested end to end (`sim-table --fault SPEC`, `--fault-script FILE.toml`).
//!
//! Times are IMU sample indices (the simulator's sample counter, the unwrapped frame counter), so a fault
//! lands on the same point of a run whatever the time scale. Grammar of a SPEC:
//!
//! ```text
//! SPEC  = KIND [":" PARAM {"," PARAM}]      PARAM = KEY "=" VALUE
//! at=N        first sample the fault acts on (default 0); at=close+N: N samples after the first
//!             `:Interlock:Close` (the controller taking the table), to place a fault inside a run
//! samples=M   how many samples it lasts (default: for ever)
//! prob=P      probability per IMU frame or per ACL line, 0 < P <= 1 (default 1)
//! dir=D       ACL direction: reply (table to host), command (host to table) or both (default)
//! count=K     ACL corruption: K lines at most (each direction counts)
//! axis=A      table axis 1..3 (interlock also takes all, the default)
//! ```
//!
//! | KIND | keys | what happens |
//! | --- | --- | --- |
//! | `acl-drop` | at, samples | the ACL TCP connection is closed and new ones are closed at once (on the pty: no more replies) until the window ends |
//! | `acl-stall` | at, samples (required) | the table stops reading commands; what was sent meanwhile is answered after |
//! | `acl-garbage` | at, samples, prob, dir, count | one random byte 0x80..=0xFF is inserted into the line |
//! | `acl-flip` | at, samples, prob, dir, count | bit 7 of one random byte of the line is flipped |
//! | `imu-drop` | at, samples, prob | frames are not sent (a gap in the frame counter) |
//! | `imu-crc` | at, samples, prob | frames are sent with a wrong CRC |
//! | `imu-garbage` | at, samples, prob | 1 to 40 random bytes are sent before the frame |
//! | `imu-flip` | at, samples, prob | one random bit of the frame is flipped |
//! | `axis-stuck` | axis, at | the axis seizes: it holds its position, ignores demands, reports no fault |
//! | `axis-trip` | axis, at | tracking-error trip: the axis faults (interlock `Fault`), latches, brakes to rest |
//! | `interlock` | axis, at | the interlocks open by themselves: the axes brake to rest and go Off |
//! | `bias-step` | at, gx_dps, gy_dps, gz_dps, ax_mg, ay_mg, az_mg | from sample `at` on, for ever, the channels read these offsets more |
//!
//! ACL corruption is confined to bytes with bit 7 set, which is what a parity or framing error looks like
//! on a serial line: ACL has no checksum, so a flip that turned one ASCII digit into another could not be
//! detected by anybody, and would not be a test of the controller.

use crate::imu::BiasStep;
use crate::{Error, Result};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Deserialize;
use std::path::Path;

/// When a fault starts: a sample index, or samples after the first interlock close.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum At {
    Sample(u64),
    AfterClose(u64),
}

impl At {
    /// The sample index, once known (`close`: the sample of the first interlock close, if there was one).
    pub fn resolve(self, close: Option<u64>) -> Option<u64> {
        match self {
            At::Sample(n) => Some(n),
            At::AfterClose(n) => close.map(|c| c + n),
        }
    }
}

/// A window of samples: from `at`, for `samples` samples (`None`: for ever).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Window {
    pub at: At,
    pub samples: Option<u64>,
}

impl Window {
    pub fn covers(&self, index: u64, close: Option<u64>) -> bool {
        self.at
            .resolve(close)
            .is_some_and(|at| index >= at && self.samples.is_none_or(|n| index - at < n))
    }
}

/// Which way an ACL corruption goes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dir {
    /// Replies, table to host.
    Reply,
    /// Commands, host to table.
    Command,
    Both,
}

impl Dir {
    fn has(self, other: Dir) -> bool {
        self == Dir::Both || self == other
    }
}

/// One injected fault (see the module docs for what each does).
#[derive(Debug, Clone, PartialEq)]
pub enum Fault {
    AclDrop(Window),
    AclStall(Window),
    /// `count`: corrupt this many lines at most.
    AclGarbage {
        window: Window,
        prob: f64,
        dir: Dir,
        count: Option<u64>,
    },
    AclFlip {
        window: Window,
        prob: f64,
        dir: Dir,
        count: Option<u64>,
    },
    ImuDrop {
        window: Window,
        prob: f64,
    },
    ImuCrc {
        window: Window,
        prob: f64,
    },
    ImuGarbage {
        window: Window,
        prob: f64,
    },
    ImuFlip {
        window: Window,
        prob: f64,
    },
    AxisStuck {
        axis: u8,
        at: At,
    },
    AxisTrip {
        axis: u8,
        at: At,
    },
    /// `axis` `None`: every axis.
    Interlock {
        axis: Option<u8>,
        at: At,
    },
    /// Offsets: gyroscopes deg/s, accelerometers mg.
    BiasStep {
        at: At,
        gyro_dps: [f64; 3],
        accel_mg: [f64; 3],
    },
}

/// The kinds and the keys each takes.
const KINDS: &[(&str, &[&str])] = &[
    ("acl-drop", &["at", "samples"]),
    ("acl-stall", &["at", "samples"]),
    ("acl-garbage", &["at", "samples", "prob", "dir", "count"]),
    ("acl-flip", &["at", "samples", "prob", "dir", "count"]),
    ("imu-drop", &["at", "samples", "prob"]),
    ("imu-crc", &["at", "samples", "prob"]),
    ("imu-garbage", &["at", "samples", "prob"]),
    ("imu-flip", &["at", "samples", "prob"]),
    ("axis-stuck", &["axis", "at"]),
    ("axis-trip", &["axis", "at"]),
    ("interlock", &["axis", "at"]),
    (
        "bias-step",
        &["at", "gx_dps", "gy_dps", "gz_dps", "ax_mg", "ay_mg", "az_mg"],
    ),
];

impl std::str::FromStr for Fault {
    type Err = Error;

    fn from_str(spec: &str) -> Result<Self> {
        let bad = |why: String| Error::Config(format!("fault `{spec}`: {why}"));
        let (kind, params) = spec.trim().split_once(':').unwrap_or((spec.trim(), ""));
        let Some((kind, keys)) = KINDS.iter().find(|(k, _)| *k == kind) else {
            let names: Vec<&str> = KINDS.iter().map(|k| k.0).collect();
            return Err(bad(format!(
                "unknown kind `{kind}`, expected one of {}",
                names.join(", ")
            )));
        };
        let mut given: Vec<(&str, &str)> = Vec::new();
        for p in params.split(',').map(str::trim).filter(|p| !p.is_empty()) {
            let Some((k, v)) = p.split_once('=') else {
                return Err(bad(format!("`{p}` is not KEY=VALUE")));
            };
            let (k, v) = (k.trim(), v.trim());
            if !keys.contains(&k) {
                return Err(bad(format!("{kind} takes no key `{k}` (it takes {})", keys.join(", "))));
            }
            if given.iter().any(|(g, _)| *g == k) {
                return Err(bad(format!("key `{k}` given twice")));
            }
            given.push((k, v));
        }
        let get = |k: &str| given.iter().find(|(g, _)| *g == k).map(|(_, v)| *v);
        let count = |k: &str| -> Result<Option<u64>> {
            get(k)
                .map(|v| {
                    v.parse::<u64>()
                        .map_err(|_| bad(format!("{k} `{v}` is not a sample count")))
                })
                .transpose()
        };
        let at = match get("at") {
            None => At::Sample(0),
            Some(v) => match v.strip_prefix("close+") {
                Some(n) => At::AfterClose(
                    n.parse()
                        .map_err(|_| bad(format!("at `{v}`: `{n}` is not a sample count")))?,
                ),
                None => At::Sample(
                    v.parse()
                        .map_err(|_| bad(format!("at `{v}` is not a sample count or close+N")))?,
                ),
            },
        };
        let samples = count("samples")?;
        if samples == Some(0) {
            return Err(bad("samples must be at least 1".into()));
        }
        let window = Window { at, samples };
        let prob = match get("prob") {
            None => 1.0,
            Some(v) => match v.parse::<f64>() {
                Ok(p) if p > 0.0 && p <= 1.0 => p,
                _ => return Err(bad(format!("prob `{v}` is not a probability in (0, 1]"))),
            },
        };
        let dir = match get("dir") {
            None | Some("both") => Dir::Both,
            Some("reply") => Dir::Reply,
            Some("command") => Dir::Command,
            Some(v) => return Err(bad(format!("dir `{v}` is not reply, command or both"))),
        };
        let axis = |all: bool| -> Result<Option<u8>> {
            match get("axis") {
                None if all => Ok(None),
                None => Err(bad("axis=1..3 is required".into())),
                Some("all") if all => Ok(None),
                Some(v) => match v.parse::<u8>() {
                    Ok(a @ 1..=3) => Ok(Some(a)),
                    _ => Err(bad(format!(
                        "axis `{v}` is not 1, 2 or 3{}",
                        if all { " or all" } else { "" }
                    ))),
                },
            }
        };
        let one_axis = || axis(false).map(|a| a.unwrap_or(1));
        Ok(match *kind {
            "acl-drop" => Fault::AclDrop(window),
            "acl-stall" => {
                if samples.is_none() {
                    return Err(bad("acl-stall needs samples=M (a stall for ever is acl-drop)".into()));
                }
                Fault::AclStall(window)
            }
            "acl-garbage" => Fault::AclGarbage {
                window,
                prob,
                dir,
                count: count("count")?,
            },
            "acl-flip" => Fault::AclFlip {
                window,
                prob,
                dir,
                count: count("count")?,
            },
            "imu-drop" => Fault::ImuDrop { window, prob },
            "imu-crc" => Fault::ImuCrc { window, prob },
            "imu-garbage" => Fault::ImuGarbage { window, prob },
            "imu-flip" => Fault::ImuFlip { window, prob },
            "axis-stuck" => Fault::AxisStuck { axis: one_axis()?, at },
            "axis-trip" => Fault::AxisTrip { axis: one_axis()?, at },
            "interlock" => Fault::Interlock { axis: axis(true)?, at },
            _ => {
                let mut off = [0.0; 6];
                let names = ["gx_dps", "gy_dps", "gz_dps", "ax_mg", "ay_mg", "az_mg"];
                for (o, k) in off.iter_mut().zip(names) {
                    if let Some(v) = get(k) {
                        *o = match v.parse::<f64>() {
                            Ok(x) if x.is_finite() => x,
                            _ => return Err(bad(format!("{k} `{v}` is not a finite number"))),
                        };
                    }
                }
                if !names.iter().any(|k| get(k).is_some()) {
                    return Err(bad(format!("give at least one offset of {}", names.join(", "))));
                }
                Fault::BiasStep {
                    at,
                    gyro_dps: [off[0], off[1], off[2]],
                    accel_mg: [off[3], off[4], off[5]],
                }
            }
        })
    }
}

/// A fault script: `faults = ["SPEC", ...]`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct Script {
    faults: Vec<String>,
}

/// Reads a fault script (TOML, `faults = ["imu-crc:at=5000,samples=20", ...]`); errors name the file and the
/// entry.
pub fn read_script(path: &Path) -> Result<Vec<Fault>> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::Config(format!("{}: {e}", path.display())))?;
    let s: Script = toml::from_str(&text).map_err(|e| Error::Config(format!("{}: {e}", path.display())))?;
    s.faults
        .iter()
        .enumerate()
        .map(|(i, f)| {
            f.parse::<Fault>().map_err(|e| match e {
                Error::Config(m) => Error::Config(format!("{}: faults[{i}]: {m}", path.display())),
                other => other,
            })
        })
        .collect()
}

/// What the ACL link does at one instant.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AclLink {
    Up,
    /// Not reading: commands wait.
    Stalled,
    /// Connection closed, new ones refused.
    Dropped,
}

/// The faults of a running simulator and the random numbers they draw (seeded, so a run replays).
#[derive(Debug, Clone)]
pub struct Faults {
    faults: Vec<Fault>,
    rng: ChaCha8Rng,
    /// The sample of the first interlock close, the origin of `at=close+N`.
    close: Option<u64>,
    /// How often each fault struck (for `count=K`).
    hits: Vec<u64>,
}

impl Faults {
    pub fn new(faults: Vec<Fault>, seed: u64) -> Self {
        Faults {
            hits: vec![0; faults.len()],
            faults,
            // Apart from the IMU noise's stream, so adding a fault does not change the noise.
            rng: ChaCha8Rng::seed_from_u64(seed ^ 0x6661_756c_7473),
            close: None,
        }
    }

    pub fn is_empty(&self) -> bool {
        self.faults.is_empty()
    }

    /// The bias steps, for the IMU model.
    /// The bias steps at a sample index, for the IMU model from the start.
    pub fn bias_steps(&self) -> Vec<BiasStep> {
        self.bias_steps_at(None)
    }

    /// The bias steps whose start `close` resolves: those at a sample index (`close` `None`), or those at
    /// `close+N` (`close` given).
    fn bias_steps_at(&self, close: Option<u64>) -> Vec<BiasStep> {
        self.faults
            .iter()
            .filter_map(|f| match *f {
                Fault::BiasStep { at, gyro_dps, accel_mg } if matches!(at, At::Sample(_)) == close.is_none() => {
                    Some(BiasStep {
                        start_sample: at.resolve(close)?,
                        gyro_dps,
                        accel_mg,
                    })
                }
                _ => None,
            })
            .collect()
    }

    /// Notes that some interlock is closed at sample `index`; the first such sample is the origin of
    /// `at=close+N`.
    /// Returns the bias steps that start at `close+N`, now that their start is known.
    pub fn interlock_closed(&mut self, index: u64) -> Vec<BiasStep> {
        if self.close.is_some() {
            return Vec::new();
        }
        tracing::info!(sample = index, "first interlock close: origin of at=close+N");
        self.close = Some(index);
        self.bias_steps_at(self.close)
    }

    /// The table faults that act at sample `index`.
    pub fn table_events(&self, index: u64) -> impl Iterator<Item = &Fault> + '_ {
        self.faults.iter().filter(move |f| match f {
            Fault::AxisStuck { at, .. } | Fault::AxisTrip { at, .. } | Fault::Interlock { at, .. } => {
                at.resolve(self.close) == Some(index)
            }
            _ => false,
        })
    }

    /// The ACL link's state at sample `index` (a drop wins over a stall).
    pub fn acl_link(&self, index: u64) -> AclLink {
        let mut link = AclLink::Up;
        for f in &self.faults {
            match f {
                Fault::AclDrop(w) if w.covers(index, self.close) => return AclLink::Dropped,
                Fault::AclStall(w) if w.covers(index, self.close) => link = AclLink::Stalled,
                _ => {}
            }
        }
        link
    }

    /// Corrupts one ACL line (without its line end) going `dir` at sample `index`, as the faults say.
    pub fn corrupt_acl(&mut self, index: u64, dir: Dir, line: &mut Vec<u8>) {
        for i in 0..self.faults.len() {
            let (window, prob, d, count, flip) = match self.faults[i] {
                Fault::AclGarbage {
                    window,
                    prob,
                    dir,
                    count,
                } => (window, prob, dir, count, false),
                Fault::AclFlip {
                    window,
                    prob,
                    dir,
                    count,
                } => (window, prob, dir, count, true),
                _ => continue,
            };
            if count.is_some_and(|n| self.hits[i] >= n)
                || line.is_empty()
                || !(d.has(dir) && window.covers(index, self.close) && self.rng.random_bool(prob))
            {
                continue;
            }
            self.hits[i] += 1;
            let at = self.rng.random_range(0..line.len());
            if flip {
                line[at] ^= 0x80;
            } else {
                line.insert(at, self.rng.random_range(0x80..=0xFF));
            }
            tracing::debug!(index, ?dir, flip, "ACL line corrupted");
        }
    }

    /// Appends frame `frame` of sample `index` to `out` as the IMU link faults say: maybe not at all, with a
    /// bad CRC, a flipped bit, or garbage before it.
    pub fn imu_frame(&mut self, index: u64, frame: &[u8], out: &mut Vec<u8>) {
        let mut f = frame.to_vec();
        let mut garbage = 0usize;
        for i in 0..self.faults.len() {
            let (window, prob) = match self.faults[i] {
                Fault::ImuDrop { window, prob }
                | Fault::ImuCrc { window, prob }
                | Fault::ImuGarbage { window, prob }
                | Fault::ImuFlip { window, prob } => (window, prob),
                _ => continue,
            };
            if !(window.covers(index, self.close) && self.rng.random_bool(prob)) {
                continue;
            }
            match self.faults[i] {
                Fault::ImuDrop { .. } => return,
                Fault::ImuCrc { .. } => {
                    let n = f.len();
                    f[n - 1] ^= 0x5a;
                }
                Fault::ImuGarbage { .. } => garbage += self.rng.random_range(1..=40),
                _ => {
                    let bit = self.rng.random_range(0..f.len() * 8);
                    f[bit / 8] ^= 1 << (bit % 8);
                }
            }
        }
        for _ in 0..garbage {
            out.push(self.rng.random());
        }
        out.extend_from_slice(&f);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ratectl_drivers::bridge::{Burst, Decoder};

    fn err(spec: &str) -> String {
        spec.parse::<Fault>().unwrap_err().to_string()
    }

    #[test]
    fn specs_parse() {
        assert_eq!(
            "bias-step:at=20000,gz_dps=0.05,ax_mg=-2".parse::<Fault>().unwrap(),
            Fault::BiasStep {
                at: At::Sample(20000),
                gyro_dps: [0.0, 0.0, 0.05],
                accel_mg: [-2.0, 0.0, 0.0]
            }
        );
        let mut f = Faults::new(
            vec![
                "bias-step:at=close+5,gx_dps=1".parse().unwrap(),
                "bias-step:at=7,ay_mg=1".parse().unwrap(),
            ],
            0,
        );
        let step = |at, g: f64, a: f64| BiasStep {
            start_sample: at,
            gyro_dps: [g, 0.0, 0.0],
            accel_mg: [0.0, a, 0.0],
        };
        assert_eq!(f.bias_steps(), [step(7, 0.0, 1.0)]);
        assert_eq!(f.interlock_closed(100), [step(105, 1.0, 0.0)]);
        assert_eq!(f.interlock_closed(200), []);
        assert_eq!(
            "imu-crc:at=5,samples=10,prob=0.5".parse::<Fault>().unwrap(),
            Fault::ImuCrc {
                window: Window {
                    at: At::Sample(5),
                    samples: Some(10)
                },
                prob: 0.5
            }
        );
        assert_eq!(
            "acl-drop:at=7".parse::<Fault>().unwrap(),
            Fault::AclDrop(Window {
                at: At::Sample(7),
                samples: None
            })
        );
        assert_eq!(
            "interlock:at=3".parse::<Fault>().unwrap(),
            Fault::Interlock {
                axis: None,
                at: At::Sample(3)
            }
        );
        assert_eq!(
            "axis-trip:axis=2,at=close+3".parse::<Fault>().unwrap(),
            Fault::AxisTrip {
                axis: 2,
                at: At::AfterClose(3)
            }
        );
        assert!(matches!(
            "acl-flip:dir=reply".parse::<Fault>().unwrap(),
            Fault::AclFlip { dir: Dir::Reply, .. }
        ));
    }

    #[test]
    fn bad_specs_name_the_spec_and_the_problem() {
        for (spec, want) in [
            ("imu-lost:at=1", "unknown kind `imu-lost`"),
            ("imu-crc:at=x", "at `x` is not a sample count or close+N"),
            ("imu-crc:at=close+y", "`y` is not a sample count"),
            ("imu-crc:at=1,samples=0", "samples must be at least 1"),
            ("imu-crc:prob=2", "prob `2` is not a probability"),
            ("imu-crc:axis=1", "imu-crc takes no key `axis`"),
            ("imu-crc:at", "`at` is not KEY=VALUE"),
            ("imu-crc:at=1,at=2", "key `at` given twice"),
            ("acl-stall:at=1", "needs samples=M"),
            ("acl-garbage:dir=up", "dir `up`"),
            ("axis-trip:at=1", "axis=1..3 is required"),
            ("axis-stuck:axis=4", "axis `4` is not 1, 2 or 3"),
            ("bias-step:at=1", "give at least one offset"),
            ("bias-step:gx_dps=inf", "gx_dps `inf` is not a finite number"),
        ] {
            let e = err(spec);
            assert!(e.contains(&format!("`{spec}`")) && e.contains(want), "{spec}: {e}");
        }
    }

    #[test]
    fn windows_and_link_states() {
        let f = Faults::new(
            vec![
                "acl-stall:at=10,samples=5".parse().unwrap(),
                "acl-drop:at=12,samples=2".parse().unwrap(),
            ],
            0,
        );
        let states: Vec<AclLink> = (9..16).map(|i| f.acl_link(i)).collect();
        use AclLink::*;
        assert_eq!(states, [Up, Stalled, Stalled, Dropped, Dropped, Stalled, Up]);
        let mut f = Faults::new(vec!["axis-trip:axis=1,at=close+5".parse().unwrap()], 0);
        assert_eq!(f.table_events(5).count(), 0, "no close yet");
        f.interlock_closed(100);
        f.interlock_closed(200);
        assert_eq!((f.table_events(104).count(), f.table_events(105).count()), (0, 1));
    }

    /// What the controller's own decoder makes of the faulted frames: the truth for the IMU link faults.
    #[test]
    fn imu_faults_as_the_decoder_sees_them() {
        let run = |spec: &str| {
            let mut f = Faults::new(vec![spec.parse().unwrap()], 1);
            let mut bytes = Vec::new();
            for i in 0..200u64 {
                let frame = Burst::from_si([0.1; 3], [0.0, 0.0, 1.0], 25.0, i as u16, 0).encode();
                f.imu_frame(i, &frame, &mut bytes);
            }
            let mut d = Decoder::new();
            let mut out = Vec::new();
            d.push(&bytes, &mut out);
            (out.len(), d.stats())
        };
        let (n, s) = run("imu-drop:at=50,samples=10");
        assert_eq!((n, s.gaps, s.crc_errors), (190, 1, 0));
        let (n, s) = run("imu-crc:at=50,samples=10");
        assert_eq!((n, s.crc_errors), (190, 10));
        let (n, s) = run("imu-flip:at=50,samples=10");
        assert!((170..=190).contains(&n) && s.gaps >= 1, "{n} {s:?}");
        let (n, s) = run("imu-garbage:at=50,samples=10");
        // Garbage between frames is skipped; a fake sync in it may cost a frame at most per burst.
        assert!(n >= 190 && s.bytes_dropped >= 10, "{n} {s:?}");
        let (n, _) = run("imu-drop:prob=0.5");
        assert!((60..140).contains(&n), "{n}");
    }

    #[test]
    fn acl_corruption_only_sets_bit_7() {
        let mut f = Faults::new(
            vec![
                "acl-flip:dir=reply".parse().unwrap(),
                "acl-garbage:dir=command,at=5,count=1".parse().unwrap(),
            ],
            2,
        );
        let mut line = b"12.5".to_vec();
        f.corrupt_acl(0, Dir::Reply, &mut line);
        assert_eq!(line.iter().filter(|b| !b.is_ascii()).count(), 1);
        let mut cmd = b":D:R 1,10".to_vec();
        f.corrupt_acl(0, Dir::Command, &mut cmd);
        assert_eq!(cmd, b":D:R 1,10", "the garbage window starts at sample 5");
        f.corrupt_acl(5, Dir::Command, &mut cmd);
        assert_eq!(cmd.len(), 10);
        assert_eq!(cmd.iter().filter(|b| !b.is_ascii()).count(), 1);
        let mut again = b":D:R 1,10".to_vec();
        f.corrupt_acl(6, Dir::Command, &mut again);
        assert_eq!(again, b":D:R 1,10", "count=1: one line only");
    }
}
