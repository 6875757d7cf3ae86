//! The sequencer against an in-memory table and IMU: a table that follows the demands after a known number
//! of samples, and an IMU whose every sample is the exact reference input of the table's state, tagged with
//! its counter, so that which samples a dwell took can be read back from the dwell itself.

use super::*;
use crate::engine::recorder::RecorderThread;
use async_trait::async_trait;
use ratectl_drivers::bridge::BridgeStats;
use ratectl_drivers::table::{Interlock, LimitMode};
use ratectl_drivers::{Error as DriverError, ImuSource, Result as DriverResult};
use ratectl_procedures::estimate::dwell::DwellStats;
use ratectl_procedures::geometry::frames::Mount;
use ratectl_procedures::procedure::Context;
use ratectl_recordings::RunMeta;
use std::sync::{Arc, Mutex};

/// Samples a position move takes, from its demand to the table's arrival.
const MOVE_SAMPLES: u64 = 300;
/// The rate an axis turns at while it moves, deg/s: what makes the move show in the data.
const MOVE_RATE_DPS: f64 = 20.0;
/// Gyro z carries `TAG_DPS` times (counter mod `TAG_PERIOD`) on top of the reference: a slope far below
/// anything the settle detector or the health monitor looks at.
const TAG_DPS: f64 = 1e-8;
const TAG_PERIOD: u64 = 100_000;
/// Samples per IMU batch (one batch a millisecond).
const BATCH: usize = 100;

const PROCEDURE: &str = r#"
name = "mem"
sample_rate_hz = 1000
dwell_samples = 400
settle_samples = 500
analysis = "calibration"

[[step]]
position_deg = [0, 0, 0]

[[step]]
position_deg = [90, 0, 0]

[[step]]
position_deg = [90, 90, 0]
"#;

/// The table and the time of the in-memory station: `now` is the counter of the latest sample the lead IMU
/// made, and the table's moves end by it.
struct World {
    ctx: Context,
    now: u64,
    state: [AxisState; 3],
    target_deg: [f64; 3],
    /// Per axis, the sample at which its move under way ends.
    arrive_at: [Option<u64>; 3],
    /// The sample of every arrival, in order.
    arrivals: Vec<u64>,
    /// The table takes its demands and never moves.
    stuck: bool,
    /// Every interlock command, in order: `true` closed.
    interlocks: Vec<bool>,
}

impl World {
    fn new() -> Arc<Mutex<World>> {
        let ctx = Config::default().context();
        Arc::new(Mutex::new(World {
            ctx,
            now: 0,
            state: [AxisState::AT_REST_OPEN; 3],
            target_deg: [0.0; 3],
            arrive_at: [None; 3],
            arrivals: Vec::new(),
            stuck: false,
            interlocks: Vec::new(),
        }))
    }

    fn advance(&mut self, n: u64) {
        self.now = self.now.max(n);
        for i in 0..3 {
            if self.arrive_at[i].is_some_and(|t| t <= self.now) {
                self.arrive_at[i] = None;
                self.state[i].position_deg = self.target_deg[i];
                self.state[i].rate_dps = 0.0;
                self.arrivals.push(self.now);
            }
        }
    }

    /// The reference inputs where the table stands, as channels.
    fn reference(&self) -> Channels {
        let demand = self.state.map(|a| AxisDemand::PositionDeg(a.position_deg));
        let (f, w) = ratectl_procedures::procedure::reference_inputs(&self.ctx, &demand);
        [w[0], w[1], w[2], f[0], f[1], f[2]]
    }

    fn sample(&self, n: u64) -> ImuSample {
        let mut c = self.reference();
        for (i, a) in self.state.iter().enumerate() {
            c[i] += a.rate_dps;
        }
        c[2] += (n % TAG_PERIOD) as f64 * TAG_DPS;
        ImuSample {
            counter: n,
            gyro_dps: [c[0], c[1], c[2]],
            accel_g: [c[3], c[4], c[5]],
            temp_c: 25.0,
            ..Default::default()
        }
    }
}

fn axes(axis: AxisSel) -> Vec<usize> {
    match axis {
        AxisSel::All => vec![0, 1, 2],
        AxisSel::One(a) => vec![usize::from(a) - 1],
    }
}

struct MemTable(Arc<Mutex<World>>);

#[async_trait]
impl Table for MemTable {
    async fn identify(&mut self) -> DriverResult<String> {
        Ok("in-memory table".into())
    }
    async fn reset_faults(&mut self) -> DriverResult<()> {
        Ok(())
    }
    async fn set_interlock(&mut self, axis: AxisSel, closed: bool) -> DriverResult<()> {
        let mut w = self.0.lock().unwrap();
        w.interlocks.push(closed);
        for i in axes(axis) {
            w.state[i].interlock = if closed { Interlock::Close } else { Interlock::Open };
            if !closed {
                // Opened, an axis brakes to rest where it is.
                w.state[i].rate_dps = 0.0;
                w.arrive_at[i] = None;
            }
        }
        Ok(())
    }
    async fn set_mode(&mut self, axis: AxisSel, mode: Mode) -> DriverResult<()> {
        let mut w = self.0.lock().unwrap();
        for i in axes(axis) {
            w.state[i].mode = mode;
        }
        Ok(())
    }
    async fn demand_position(&mut self, axis: u8, position_deg: f64) -> DriverResult<()> {
        let mut w = self.0.lock().unwrap();
        let i = usize::from(axis) - 1;
        w.target_deg[i] = position_deg;
        if !w.stuck && wrap_deg(position_deg - w.state[i].position_deg) != 0.0 {
            w.state[i].rate_dps = MOVE_RATE_DPS;
            w.arrive_at[i] = Some(w.now + MOVE_SAMPLES);
        }
        Ok(())
    }
    async fn demand_rate(&mut self, _: u8, _: f64) -> DriverResult<()> {
        Err(DriverError::InvalidArgument("the in-memory table turns no rate".into()))
    }
    async fn set_rate_limit(&mut self, _: LimitMode, _: AxisSel, _: f64) -> DriverResult<()> {
        Ok(())
    }
    async fn set_accel_limit(&mut self, _: LimitMode, _: AxisSel, _: f64) -> DriverResult<()> {
        Ok(())
    }
    async fn set_watchdog_ms(&mut self, _: u32) -> DriverResult<()> {
        Ok(())
    }
    async fn read_state(&mut self) -> DriverResult<[AxisState; 3]> {
        Ok(self.0.lock().unwrap().state)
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

/// An IMU on the in-memory table: `BATCH` samples a millisecond. The lead's samples are the world's time;
/// a follower reads the same table.
struct MemImu {
    world: Arc<Mutex<World>>,
    next: u64,
    leads: bool,
    /// From this counter on the link fails.
    fail_at: Option<u64>,
    /// From this counter on no sample comes, and the link does not fail either.
    silent_at: Option<u64>,
}

impl MemImu {
    fn new(world: &Arc<Mutex<World>>, leads: bool) -> Self {
        MemImu {
            world: world.clone(),
            next: 1,
            leads,
            fail_at: None,
            silent_at: None,
        }
    }
}

#[async_trait]
impl ImuSource for MemImu {
    async fn read_samples(&mut self, out: &mut Vec<ImuSample>) -> DriverResult<()> {
        if self.silent_at.is_some_and(|n| self.next >= n) {
            std::future::pending::<()>().await;
        }
        if self.fail_at.is_some_and(|n| self.next >= n) {
            return Err(DriverError::Disconnected);
        }
        tokio::time::sleep(Duration::from_millis(1)).await;
        let mut w = self.world.lock().unwrap();
        for _ in 0..BATCH {
            if self.leads {
                w.advance(self.next);
            }
            out.push(w.sample(self.next));
            self.next += 1;
        }
        Ok(())
    }
    fn stats(&self) -> BridgeStats {
        BridgeStats::default()
    }
}

/// A station: the world, its table, the procedure, a recording in a temporary directory, and a fixture's
/// units (none for a single IMU).
struct Rig {
    world: Arc<Mutex<World>>,
    table: MemTable,
    cfg: Config,
    procedure: Procedure,
    fixture: Vec<(String, Procedure)>,
    dir: tempfile::TempDir,
}

impl Rig {
    fn new() -> Rig {
        let world = World::new();
        let cfg = Config::default();
        let procedure = Procedure::from_toml(PROCEDURE, "test", &cfg.context()).unwrap();
        Rig {
            table: MemTable(world.clone()),
            world,
            cfg,
            procedure,
            fixture: Vec::new(),
            dir: tempfile::tempdir().unwrap(),
        }
    }

    /// Runs the procedure as `run_safely` does, each IMU through the run's own link task; `setup` adds to the
    /// sequencer (a judge, …).
    async fn run<'a>(
        &'a mut self,
        imus: Vec<MemImu>,
        cancel: CancellationToken,
        setup: impl FnOnce(Sequencer<'a>) -> Sequencer<'a>,
    ) -> (Result<RunOutcome, Stop>, anyhow::Result<()>) {
        let meta = RunMeta {
            procedure: self.procedure.name.clone(),
            sample_rate_hz: self.procedure.sample_rate_hz,
            extra: Default::default(),
        };
        let recorder = RecorderThread::start(&self.dir.path().join("run.mcap"), meta, Default::default()).unwrap();
        let rec = recorder.handle();
        let (tx, rx) = mpsc::unbounded_channel();
        let stop = CancellationToken::new();
        let tasks: Vec<_> = imus
            .into_iter()
            .enumerate()
            .map(|(k, imu)| {
                let channel = (!self.fixture.is_empty()).then(|| self.fixture[k].0.clone());
                tokio::spawn(crate::engine::session::imu_task(
                    k,
                    Box::new(imu),
                    rec.clone(),
                    tx.clone(),
                    channel,
                    None,
                    stop.clone(),
                ))
            })
            .collect();
        drop(tx);
        let mut seq = Sequencer::new(&mut self.table, rx, rec, &self.procedure, &self.cfg, cancel);
        if !self.fixture.is_empty() {
            seq = seq.with_units(
                self.fixture
                    .iter()
                    .map(|(name, p)| SeqUnit {
                        name: name.clone(),
                        mount: Mount::default(),
                        procedure: p,
                    })
                    .collect(),
            );
        }
        let mut seq = setup(seq);
        let r = run_safely(&mut seq).await;
        drop(seq);
        stop.cancel();
        for t in tasks {
            t.await.unwrap();
        }
        recorder.finish().unwrap();
        r
    }

    /// The table after the run: every interlock open, nothing turning, and the last interlock command an
    /// opening one.
    fn assert_at_rest(&self) {
        let w = self.world.lock().unwrap();
        assert!(
            w.state
                .iter()
                .all(|a| a.interlock == Interlock::Open && a.rate_dps == 0.0),
            "the table is not at rest: {:?}",
            w.state
        );
        assert_eq!(w.interlocks.last(), Some(&false), "the interlocks were not opened last");
    }
}

/// Exactly the step's dwell, of contiguous counters from its first sample, every sample taken at rest at the
/// step's own position (none of the move): the dwell's statistics are those of exactly the samples the rig
/// sent at rest with those counters. A dwell one sample off moves the tags' mean by `TAG_DPS`; a sample of
/// the move moves gyro x or y by degrees per second.
fn assert_clean_dwell(step: &Step, d: &StepData) {
    assert_eq!(d.index, step.index);
    assert_eq!(d.samples(), step.dwell_samples, "step {}", step.index);
    let (w, f) = (step.angular_rate_dps, step.specific_force_g);
    let counters = d.first_sample..d.first_sample + step.dwell_samples;
    let gyro: Vec<[f64; 3]> = counters
        .map(|c| [w[0], w[1], w[2] + (c % TAG_PERIOD) as f64 * TAG_DPS])
        .collect();
    let accel = vec![f.into(); gyro.len()];
    let want = DwellStats::from_samples(&gyro, &accel);
    let (m, c) = (d.stats.mean(), d.stats.comoment());
    for k in 0..6 {
        assert!(
            (m[k] - want.mean()[k]).abs() < 1e-2 * TAG_DPS,
            "step {}: channel {k}'s mean",
            step.index
        );
        let (got, w) = (c[(k, k)], want.comoment()[(k, k)]);
        assert!(
            (got - w).abs() <= 1e-6 * w + 1e-20,
            "step {}: channel {k}'s spread",
            step.index
        );
    }
}

#[tokio::test]
async fn each_dwell_takes_exactly_its_samples_after_the_settle_count() {
    let mut rig = Rig::new();
    let imu = MemImu::new(&rig.world, true);
    let (r, rest) = rig.run(vec![imu], CancellationToken::new(), |s| s).await;
    let out = r.unwrap();
    rest.unwrap();
    let steps = &rig.procedure.steps;
    assert_eq!(out.steps.len(), steps.len());
    for (s, d) in steps.iter().zip(&out.steps) {
        assert_clean_dwell(s, d);
    }
    assert!(out.remeasured.is_empty());
    // Steps 2 and 3 move one axis each: no sample of their settle count (which starts only once the table is
    // there) is in the dwell.
    let arrivals = rig.world.lock().unwrap().arrivals.clone();
    assert_eq!(arrivals.len(), 2, "{arrivals:?}");
    for (s, (d, at)) in steps[1..].iter().zip(out.steps[1..].iter().zip(&arrivals)) {
        assert!(
            d.first_sample > at + s.settle_samples,
            "step {}: dwell from sample {}, the table arrived at {at} and the settle is {} samples",
            s.index,
            d.first_sample,
            s.settle_samples
        );
    }
    assert!(out.step_temp_c.values().all(|&t| t == 25.0));
    assert!(out.span_samples >= out.steps[2].first_sample + 400 - out.steps[0].first_sample);
    assert_eq!(out.units.len(), 1);
    assert_eq!(out.units[0].steps.len(), 3);
    rig.assert_at_rest();
}

#[tokio::test]
async fn a_table_that_never_reaches_the_target_times_out_and_is_left_at_rest() {
    let mut rig = Rig::new();
    rig.world.lock().unwrap().stuck = true;
    let imu = MemImu::new(&rig.world, true);
    let (r, rest) = rig.run(vec![imu], CancellationToken::new(), |s| s).await;
    let Err(Stop::Failed(e)) = r else {
        panic!("the run did not fail: {:?}", r.map(|o| o.steps.len()));
    };
    let msg = format!("{e:#}");
    assert!(
        msg.contains("step 2") && msg.contains("axis 1 did not reach 90 deg"),
        "{msg}"
    );
    assert!(msg.contains("within the move budget"), "{msg}");
    rest.unwrap();
    rig.assert_at_rest();
}

#[tokio::test]
async fn an_imu_that_falls_silent_stops_the_run_and_the_table_is_left_at_rest() {
    let mut rig = Rig::new();
    let mut imu = MemImu::new(&rig.world, true);
    imu.silent_at = Some(1500);
    // Bounded, so that a run that never notices the silence fails here instead of hanging.
    let run = rig.run(vec![imu], CancellationToken::new(), |s| s);
    let (r, rest) = tokio::time::timeout(Duration::from_secs(60), run)
        .await
        .expect("the run did not notice that the IMU fell silent");
    let Err(Stop::Failed(e)) = r else {
        panic!("the run did not fail: {:?}", r.map(|o| o.steps.len()));
    };
    assert!(format!("{e:#}").contains("IMU stream stalled"), "{e:#}");
    rest.unwrap();
    rig.assert_at_rest();
}

#[tokio::test]
async fn a_flagged_step_is_measured_again_after_the_last_and_its_new_dwell_replaces_the_old() {
    let mut rig = Rig::new();
    let imu = MemImu::new(&rig.world, true);
    let judged = Arc::new(Mutex::new(Vec::new()));
    let seen = judged.clone();
    let judge: Box<Judge> = Box::new(move |steps: Vec<StepData>| {
        *seen.lock().unwrap() = steps.iter().map(|d| d.index).collect();
        vec![(2, "told to".to_string())]
    });
    let (r, rest) = rig
        .run(vec![imu], CancellationToken::new(), |s| s.with_remeasure(judge))
        .await;
    let out = r.unwrap();
    rest.unwrap();
    assert_eq!(
        *judged.lock().unwrap(),
        vec![1, 2, 3],
        "the judge saw every step's dwell"
    );
    assert_eq!(out.remeasured, vec![(2, "told to".to_string())]);
    let steps = &rig.procedure.steps;
    assert_eq!(out.steps.iter().map(|d| d.index).collect::<Vec<_>>(), vec![1, 2, 3]);
    for (s, d) in steps.iter().zip(&out.steps) {
        assert_clean_dwell(s, d);
    }
    // Step 2's dwell is the new one, taken after step 3's (the table went back for it).
    assert!(out.steps[1].first_sample > out.steps[2].first_sample + steps[2].dwell_samples);
    assert_eq!(rig.world.lock().unwrap().arrivals.len(), 3);
    rig.assert_at_rest();
}

#[tokio::test]
async fn a_failing_follower_is_given_up_and_the_others_complete() {
    let mut rig = Rig::new();
    let cfg = rig.cfg.clone();
    rig.fixture = ["a", "b", "c"]
        .iter()
        .map(|n| {
            let p = crate::conclude::production::unit_procedure(&cfg.context(), Mount::default(), &rig.procedure);
            (n.to_string(), p)
        })
        .collect();
    let lead = MemImu::new(&rig.world, true);
    let mut failing = MemImu::new(&rig.world, false);
    failing.fail_at = Some(1500);
    let other = MemImu::new(&rig.world, false);
    let (r, rest) = rig
        .run(vec![lead, failing, other], CancellationToken::new(), |s| s)
        .await;
    let out = r.unwrap();
    rest.unwrap();
    assert_eq!(out.units.len(), 3);
    let names: Vec<&str> = out.units.iter().map(|u| u.name.as_str()).collect();
    assert_eq!(names, ["a", "b", "c"]);
    let b = &out.units[1];
    assert!(
        b.failed.as_deref().is_some_and(|w| w.contains("IMU stream lost")),
        "{:?}",
        b.failed
    );
    assert!(b.steps.len() < 3, "unit b kept {} dwells", b.steps.len());
    let steps = &rig.procedure.steps;
    for u in [&out.units[0], &out.units[2]] {
        assert_eq!(u.failed, None, "unit {}", u.name);
        assert_eq!(u.steps.len(), 3, "unit {}", u.name);
        for (s, d) in steps.iter().zip(&u.steps) {
            assert_eq!(d.samples(), s.dwell_samples, "unit {} step {}", u.name, s.index);
        }
    }
    assert_eq!(out.steps.len(), 3);
    rig.assert_at_rest();
}

#[tokio::test]
async fn a_cancelled_run_is_interrupted_and_the_table_brought_to_rest() {
    let mut rig = Rig::new();
    let imu = MemImu::new(&rig.world, true);
    let cancel = CancellationToken::new();
    // Cancelled in the middle of step 2's move.
    let (world, c) = (rig.world.clone(), cancel.clone());
    tokio::spawn(async move {
        loop {
            if world.lock().unwrap().arrive_at.iter().any(Option::is_some) {
                c.cancel();
                return;
            }
            tokio::time::sleep(Duration::from_millis(1)).await;
        }
    });
    let (r, rest) = rig.run(vec![imu], cancel, |s| s).await;
    assert!(matches!(r, Err(Stop::Interrupted)), "{:?}", r.map(|o| o.steps.len()));
    rest.unwrap();
    let w = rig.world.lock().unwrap();
    assert!(w.arrivals.is_empty(), "the move went on: {:?}", w.arrivals);
    drop(w);
    rig.assert_at_rest();
}

#[tokio::test(start_paused = true)]
async fn a_deadline_needs_its_samples_and_the_wall_floor_both() {
    let d = Deadline::after(100);
    // A burst of samples past the count in no wall time (a stalled simulator catching up) is not the end.
    assert!(!d.passed(10_000));
    tokio::time::advance(DEADLINE_WALL_FLOOR).await;
    assert!(!d.passed(100), "the count is not yet past");
    assert!(d.passed(101));
}
