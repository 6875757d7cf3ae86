//! The table task: the only code of the TUI that talks to the table.
//!
//! It owns the (safety-supervised) table, carries out [`TableCmd`]s from a channel one at a time, polls the
//! state between them, and reports everything as [`TableEvent`]s. The E-stop has its own path: a `watch`
//! channel that the task checks before every queued command and races against every command in flight, so
//! an E-stop cancels the pending command (and drops the queued ones) instead of waiting behind them, then
//! opens every interlock, which brings every axis to rest within its limits and servos it off.
//!
//! **Lending the table to a procedure.** The sequencer needs `&mut dyn Table` for the whole run, and it is
//! the one sequencer `ratectl run` uses, so the task does not drive procedures itself: on
//! [`TableHandle::lend`] it hands the table out as a [`Lease`], with the run's [`CancellationToken`], and
//! waits for it to come back. While it is lent:
//! - the E-stop path still works: an E-stop cancels the token, the sequencer stops at its next await and
//!   `run_safely` opens the interlocks and waits for rest, and the lease returns the table; the task then
//!   opens every interlock once more itself and reports the E-stop as usual;
//! - manual commands are refused with the reason (the UI refuses them first; this is the second line);
//! - the leased table is wrapped so that the state the sequencer reads is reported to the UI (at most
//!   every [`POLL`]), so the axes panel stays live.
//!
//! A [`Lease`] gives the table back when dropped, also on a panic of the procedure task.

use super::app::{TableCmd, TableEvent};
use async_trait::async_trait;
use ratectl_drivers::table::{AxisSel, AxisState, LimitMode, Mode, Table};
use ratectl_drivers::Result as DResult;
use std::future::Future;
use std::time::{Duration, Instant};
use tokio::sync::{mpsc, oneshot, watch};
use tokio_util::sync::CancellationToken;

/// How often the state is read (it also feeds the table's host watchdog).
pub const POLL: Duration = Duration::from_millis(50);
/// The table's error queue is read every this many polls.
const ERROR_POLL_EVERY: u32 = 10;
/// How often the E-stop retries opening the interlocks when the link fails.
const ESTOP_TRIES: u32 = 3;

/// The UI's side of the table task.
#[derive(Clone)]
pub struct TableHandle {
    cmds: mpsc::UnboundedSender<TableCmd>,
    estop: watch::Sender<Option<Instant>>,
    lend: mpsc::UnboundedSender<LendRequest>,
}

struct LendRequest {
    cancel: CancellationToken,
    reply: oneshot::Sender<Lease>,
}

/// The table, lent to a procedure; dropping the lease gives it back to the table task.
pub struct Lease {
    table: Option<Observed>,
    back: Option<oneshot::Sender<Box<dyn Table>>>,
}

impl Lease {
    pub fn table(&mut self) -> &mut dyn Table {
        match self.table.as_mut() {
            Some(t) => t,
            // The table leaves the lease only in `drop`.
            None => unreachable!("a lease always holds its table until dropped"),
        }
    }
}

impl Drop for Lease {
    fn drop(&mut self) {
        if let (Some(t), Some(back)) = (self.table.take(), self.back.take()) {
            let _ = back.send(t.inner);
        }
    }
}

/// The leased table: every call goes through; the state read is also reported to the UI (throttled).
struct Observed {
    inner: Box<dyn Table>,
    events: mpsc::UnboundedSender<TableEvent>,
    last_sent: Option<Instant>,
    /// The E-stop: when the run was cancelled by it, the sequencer's opening of every interlock is the
    /// E-stop reaching the driver, and is reported as such.
    cancel: CancellationToken,
    estop: watch::Receiver<Option<Instant>>,
    lent_at: Instant,
    reported: std::sync::Arc<std::sync::atomic::AtomicBool>,
}

#[async_trait]
impl Table for Observed {
    async fn identify(&mut self) -> DResult<String> {
        self.inner.identify().await
    }
    async fn reset_faults(&mut self) -> DResult<()> {
        self.inner.reset_faults().await
    }
    async fn set_interlock(&mut self, axis: AxisSel, closed: bool) -> DResult<()> {
        let r = self.inner.set_interlock(axis, closed).await;
        let pressed = *self.estop.borrow();
        if let (Ok(()), false, AxisSel::All, true, Some(t)) = (&r, closed, axis, self.cancel.is_cancelled(), pressed) {
            if t >= self.lent_at && !self.reported.swap(true, std::sync::atomic::Ordering::SeqCst) {
                let _ = self.events.send(TableEvent::EStopSent {
                    latency_ms: t.elapsed().as_secs_f64() * 1e3,
                });
            }
        }
        r
    }
    async fn set_mode(&mut self, axis: AxisSel, mode: Mode) -> DResult<()> {
        self.inner.set_mode(axis, mode).await
    }
    async fn demand_position(&mut self, axis: u8, p: f64) -> DResult<()> {
        self.inner.demand_position(axis, p).await
    }
    async fn demand_rate(&mut self, axis: u8, r: f64) -> DResult<()> {
        self.inner.demand_rate(axis, r).await
    }
    async fn set_rate_limit(&mut self, m: LimitMode, axis: AxisSel, v: f64) -> DResult<()> {
        self.inner.set_rate_limit(m, axis, v).await
    }
    async fn set_accel_limit(&mut self, m: LimitMode, axis: AxisSel, v: f64) -> DResult<()> {
        self.inner.set_accel_limit(m, axis, v).await
    }
    async fn set_watchdog_ms(&mut self, ms: u32) -> DResult<()> {
        self.inner.set_watchdog_ms(ms).await
    }
    async fn read_state(&mut self) -> DResult<[AxisState; 3]> {
        let r = self.inner.read_state().await;
        let due = self.last_sent.is_none_or(|t| t.elapsed() >= POLL);
        match &r {
            Ok(st) if due => {
                self.last_sent = Some(Instant::now());
                let _ = self.events.send(TableEvent::State(*st));
            }
            Err(e) => {
                let _ = self.events.send(TableEvent::LinkError(ratectl_drivers::chain(e)));
            }
            _ => {}
        }
        r
    }
    async fn pop_error(&mut self) -> DResult<Option<(u32, String)>> {
        self.inner.pop_error().await
    }
    async fn factory_limits(&mut self) -> DResult<Option<[ratectl_drivers::table::FactoryLimits; 3]>> {
        self.inner.factory_limits().await
    }
    async fn set_lockout(&mut self, on: bool) -> DResult<()> {
        self.inner.set_lockout(on).await
    }
    async fn axis_count(&mut self) -> DResult<u8> {
        self.inner.axis_count().await
    }
}

impl TableHandle {
    /// Queues commands; they run in order unless an E-stop comes first.
    pub fn send(&self, cmd: TableCmd) -> bool {
        self.cmds.send(cmd).is_ok()
    }

    /// The priority path: never waits, never queues behind a command.
    pub fn estop(&self) {
        self.estop.send_replace(Some(Instant::now()));
    }

    /// Asks for the table for a procedure run; `cancel` is cancelled by an E-stop while it is lent. The
    /// receiver fails if the table task has stopped.
    pub fn lend(&self, cancel: CancellationToken) -> oneshot::Receiver<Lease> {
        let (reply, rx) = oneshot::channel();
        let _ = self.lend.send(LendRequest { cancel, reply });
        rx
    }
}

/// Starts the table task on the current tokio runtime.
pub fn spawn(
    table: Box<dyn Table>,
    events: mpsc::UnboundedSender<TableEvent>,
) -> (TableHandle, tokio::task::JoinHandle<Box<dyn Table>>) {
    let (cmd_tx, cmd_rx) = mpsc::unbounded_channel();
    let (estop_tx, estop_rx) = watch::channel(None);
    let (lend_tx, lend_rx) = mpsc::unbounded_channel();
    let task = tokio::spawn(run(table, cmd_rx, estop_rx, lend_rx, events));
    (
        TableHandle {
            cmds: cmd_tx,
            estop: estop_tx,
            lend: lend_tx,
        },
        task,
    )
}

/// Runs `fut` unless the E-stop fires first; `None` when it did (the future is dropped, cancelling it).
async fn unless_estop<F: Future>(estop: &mut watch::Receiver<Option<Instant>>, fut: F) -> Option<F::Output> {
    tokio::select! {
        biased;
        _ = estop.changed() => None,
        r = fut => Some(r),
    }
}

async fn run(
    mut table: Box<dyn Table>,
    mut cmds: mpsc::UnboundedReceiver<TableCmd>,
    mut estop: watch::Receiver<Option<Instant>>,
    mut lend: mpsc::UnboundedReceiver<LendRequest>,
    events: mpsc::UnboundedSender<TableEvent>,
) -> Box<dyn Table> {
    let send = |e: TableEvent| {
        let _ = events.send(e);
    };
    let mut tick = tokio::time::interval(POLL);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut polls = 0u32;
    loop {
        // `biased`: the E-stop is looked at before anything queued.
        tokio::select! {
            biased;
            r = estop.changed() => {
                if r.is_err() {
                    break;
                }
                do_estop(table.as_mut(), &mut cmds, &estop, &send).await;
            }
            Some(req) = lend.recv() => {
                let (t, estopped, reported) = lent(table, req, &mut cmds, &mut estop, &events).await;
                table = t;
                if estopped && reported {
                    // The run's own stop opened the interlocks (reported); open them once more, quietly.
                    estop.mark_unchanged();
                    if let Err(e) = table.set_interlock(AxisSel::All, false).await {
                        send(TableEvent::EStopFailed(ratectl_drivers::chain(&e)));
                    }
                }
                // Otherwise an E-stop stays marked changed, and the biased branch above carries it out next.
            }
            cmd = cmds.recv() => {
                let Some(cmd) = cmd else { break };
                let what = cmd.to_string();
                match unless_estop(&mut estop, execute(table.as_mut(), &cmd)).await {
                    Some(Ok(())) => send(TableEvent::Done(what)),
                    Some(Err(e)) => send(TableEvent::Failed { what, error: ratectl_drivers::chain(&e) }),
                    None => {
                        send(TableEvent::Cancelled(what));
                        do_estop(table.as_mut(), &mut cmds, &estop, &send).await;
                    }
                }
            }
            _ = tick.tick() => {
                polls = (polls + 1) % ERROR_POLL_EVERY;
                match unless_estop(&mut estop, table.read_state()).await {
                    Some(Ok(st)) => send(TableEvent::State(st)),
                    Some(Err(e)) => send(TableEvent::LinkError(ratectl_drivers::chain(&e))),
                    None => {
                        do_estop(table.as_mut(), &mut cmds, &estop, &send).await;
                        continue;
                    }
                }
                if polls == 0 {
                    if let Some(Ok(Some((code, text)))) = unless_estop(&mut estop, table.pop_error()).await {
                        send(TableEvent::TableError { code, text });
                    }
                }
            }
        }
    }
    table
}

/// Lends the table for a procedure and waits for it back, refusing manual commands meanwhile; an E-stop
/// cancels the run. Returns the table, whether an E-stop came while it was lent (it is then left marked
/// changed), and whether the run's stop was reported as the E-stop reaching the driver.
async fn lent(
    table: Box<dyn Table>,
    req: LendRequest,
    cmds: &mut mpsc::UnboundedReceiver<TableCmd>,
    estop: &mut watch::Receiver<Option<Instant>>,
    events: &mpsc::UnboundedSender<TableEvent>,
) -> (Box<dyn Table>, bool, bool) {
    let (back_tx, mut back) = oneshot::channel();
    let reported = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let lease = Lease {
        table: Some(Observed {
            inner: table,
            events: events.clone(),
            last_sent: None,
            cancel: req.cancel.clone(),
            estop: estop.clone(),
            lent_at: Instant::now(),
            reported: reported.clone(),
        }),
        back: Some(back_tx),
    };
    let cancel = req.cancel;
    // If nobody takes the lease, it is dropped here and the table comes straight back below.
    let _ = req.reply.send(lease);
    let mut estopped = false;
    let mut cmds_open = true;
    loop {
        tokio::select! {
            biased;
            r = &mut back => {
                // `Lease::drop` always sends the table back, so the channel cannot close empty.
                let Ok(t) = r else { unreachable!("a lease sends its table back when dropped") };
                let rep = reported.load(std::sync::atomic::Ordering::SeqCst);
                return (t, estopped, rep);
            }
            r = estop.changed(), if !estopped => {
                if r.is_ok() {
                    estop.mark_changed();
                }
                estopped = true;
                cancel.cancel();
            }
            cmd = cmds.recv(), if cmds_open => match cmd {
                Some(cmd) => {
                    let _ = events.send(TableEvent::Failed {
                        what: cmd.to_string(),
                        error: "refused: a procedure drives the table".into(),
                    });
                }
                None => cmds_open = false,
            },
        }
    }
}

async fn execute(table: &mut dyn Table, cmd: &TableCmd) -> ratectl_drivers::Result<()> {
    match *cmd {
        TableCmd::Servo { axis, on } => table.set_interlock(AxisSel::one(axis)?, on).await,
        TableCmd::SetMode { axis, mode } => table.set_mode(AxisSel::one(axis)?, mode).await,
        TableCmd::Position { axis, position_deg } => table.demand_position(axis, position_deg).await,
        TableCmd::Rate { axis, rate_dps } => table.demand_rate(axis, rate_dps).await,
        TableCmd::ResetFaults => table.reset_faults().await,
    }
}

/// Drops every queued command, then opens every interlock (retrying a failing link a few times).
async fn do_estop(
    table: &mut dyn Table,
    cmds: &mut mpsc::UnboundedReceiver<TableCmd>,
    estop: &watch::Receiver<Option<Instant>>,
    send: &impl Fn(TableEvent),
) {
    let pressed = (*estop.borrow()).unwrap_or_else(Instant::now);
    while let Ok(cmd) = cmds.try_recv() {
        send(TableEvent::Cancelled(cmd.to_string()));
    }
    let mut last = String::new();
    for _ in 0..ESTOP_TRIES {
        let reached_ms = pressed.elapsed().as_secs_f64() * 1e3;
        match table.set_interlock(AxisSel::All, false).await {
            Ok(()) => {
                send(TableEvent::EStopSent { latency_ms: reached_ms });
                return;
            }
            Err(e) => last = ratectl_drivers::chain(&e),
        }
    }
    send(TableEvent::EStopFailed(last));
}

/// Opens every interlock and waits for rest, for the way out (quit, SIGTERM); the error says what is left.
pub async fn stop_on_exit(table: &mut dyn Table) -> anyhow::Result<()> {
    crate::engine::safety::bring_to_rest(table, Duration::from_secs(30)).await?;
    Ok(())
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use async_trait::async_trait;
    use ratectl_drivers::table::{AxisState, Interlock, LimitMode, Mode};
    use ratectl_drivers::Result as DResult;
    use std::sync::{Arc, Mutex};

    /// A table that records every call with its time, and takes `slow` to carry out a rate demand.
    pub struct MockTable {
        pub calls: Arc<Mutex<Vec<(Instant, String)>>>,
        pub slow: Duration,
        pub state: [AxisState; 3],
    }

    impl MockTable {
        fn log(&self, s: String) {
            self.calls.lock().unwrap().push((Instant::now(), s));
        }
    }

    #[async_trait]
    impl Table for MockTable {
        async fn identify(&mut self) -> DResult<String> {
            Ok("mock".into())
        }
        async fn reset_faults(&mut self) -> DResult<()> {
            self.log("reset".into());
            Ok(())
        }
        async fn set_interlock(&mut self, axis: AxisSel, closed: bool) -> DResult<()> {
            self.log(format!("interlock {axis} {closed}"));
            for (i, a) in self.state.iter_mut().enumerate() {
                if axis == AxisSel::All || axis == AxisSel::One(i as u8 + 1) {
                    a.interlock = if closed { Interlock::Close } else { Interlock::Open };
                    if !closed {
                        a.rate_dps = 0.0;
                    }
                }
            }
            Ok(())
        }
        async fn set_mode(&mut self, axis: AxisSel, mode: Mode) -> DResult<()> {
            self.log(format!("mode {axis} {mode}"));
            Ok(())
        }
        async fn demand_position(&mut self, axis: u8, p: f64) -> DResult<()> {
            self.log(format!("position {axis} {p}"));
            Ok(())
        }
        async fn demand_rate(&mut self, axis: u8, r: f64) -> DResult<()> {
            self.log(format!("rate {axis} {r} start"));
            tokio::time::sleep(self.slow).await;
            self.state[usize::from(axis) - 1].rate_dps = r;
            self.log(format!("rate {axis} {r} done"));
            Ok(())
        }
        async fn set_rate_limit(&mut self, _: LimitMode, _: AxisSel, _: f64) -> DResult<()> {
            Ok(())
        }
        async fn set_accel_limit(&mut self, _: LimitMode, _: AxisSel, _: f64) -> DResult<()> {
            Ok(())
        }
        async fn set_watchdog_ms(&mut self, _: u32) -> DResult<()> {
            Ok(())
        }
        async fn read_state(&mut self) -> DResult<[AxisState; 3]> {
            Ok(self.state)
        }
        async fn pop_error(&mut self) -> DResult<Option<(u32, String)>> {
            Ok(None)
        }
        async fn factory_limits(&mut self) -> DResult<Option<[ratectl_drivers::table::FactoryLimits; 3]>> {
            Ok(None)
        }
        async fn set_lockout(&mut self, _: bool) -> DResult<()> {
            Ok(())
        }
    }

    fn rest() -> [AxisState; 3] {
        [AxisState {
            position_deg: 0.0,
            rate_dps: 0.0,
            accel_dps2: 0.0,
            mode: Mode::Off,
            interlock: Interlock::Open,
        }; 3]
    }

    #[tokio::test]
    async fn estop_cancels_a_pending_command_and_reaches_the_driver_within_50_ms() {
        let calls = Arc::new(Mutex::new(Vec::new()));
        let table = MockTable {
            calls: calls.clone(),
            slow: Duration::from_secs(5),
            state: rest(),
        };
        let (tx, mut rx) = mpsc::unbounded_channel();
        let (h, task) = spawn(Box::new(table), tx);
        h.send(TableCmd::Servo { axis: 1, on: true });
        h.send(TableCmd::Rate {
            axis: 1,
            rate_dps: 10.0,
        });
        h.send(TableCmd::Rate {
            axis: 1,
            rate_dps: 20.0,
        });
        // Wait until the slow rate demand is in flight.
        let t0 = Instant::now();
        while !calls.lock().unwrap().iter().any(|(_, c)| c == "rate 1 10 start") {
            assert!(t0.elapsed() < Duration::from_secs(5), "the demand never started");
            tokio::time::sleep(Duration::from_millis(1)).await;
        }
        let pressed = Instant::now();
        h.estop();
        let mut cancelled = Vec::new();
        let latency_ms = loop {
            match tokio::time::timeout(Duration::from_secs(2), rx.recv()).await {
                Ok(Some(TableEvent::EStopSent { latency_ms })) => break latency_ms,
                Ok(Some(TableEvent::Cancelled(w))) => cancelled.push(w),
                Ok(Some(_)) => {}
                other => panic!("no E-stop acknowledgement: {other:?}"),
            }
        };
        let at_driver = calls
            .lock()
            .unwrap()
            .iter()
            .find(|(_, c)| c == "interlock ALL false")
            .map(|(t, _)| t.duration_since(pressed))
            .expect("the E-stop never reached the driver");
        eprintln!(
            "E-stop: {:.2} ms from the key press to the driver (measured in the task: {latency_ms:.2} ms)",
            at_driver.as_secs_f64() * 1e3
        );
        assert!(at_driver < Duration::from_millis(50), "{at_driver:?}");
        assert!(latency_ms < 50.0, "{latency_ms}");
        drop(h);
        let _ = task.await.unwrap();
        let log: Vec<String> = calls.lock().unwrap().iter().map(|(_, c)| c.clone()).collect();
        assert!(
            !log.contains(&"rate 1 10 done".to_string()),
            "the pending demand ran on: {log:?}"
        );
        assert!(
            !log.iter().any(|c| c.starts_with("rate 1 20")),
            "a queued demand ran: {log:?}"
        );
        while let Ok(e) = rx.try_recv() {
            if let TableEvent::Cancelled(w) = e {
                cancelled.push(w);
            }
        }
        assert_eq!(cancelled, vec!["rate 10 deg/s on axis 1", "rate 20 deg/s on axis 1"]);
    }

    #[tokio::test]
    async fn commands_run_in_order_and_the_state_is_polled() {
        let calls = Arc::new(Mutex::new(Vec::new()));
        let table = MockTable {
            calls: calls.clone(),
            slow: Duration::ZERO,
            state: rest(),
        };
        let (tx, mut rx) = mpsc::unbounded_channel();
        let (h, task) = spawn(Box::new(table), tx);
        h.send(TableCmd::Servo { axis: 3, on: true });
        h.send(TableCmd::SetMode {
            axis: 3,
            mode: Mode::Rate,
        });
        h.send(TableCmd::Rate { axis: 3, rate_dps: 5.0 });
        let mut done = 0;
        let mut state = None;
        while done < 3 || state.is_none_or(|s: [AxisState; 3]| s[2].rate_dps != 5.0) {
            match tokio::time::timeout(Duration::from_secs(2), rx.recv())
                .await
                .unwrap()
                .unwrap()
            {
                TableEvent::Done(_) => done += 1,
                TableEvent::State(s) => state = Some(s),
                e => panic!("{e:?}"),
            }
        }
        drop(h);
        let _ = task.await.unwrap();
        let log: Vec<String> = calls.lock().unwrap().iter().map(|(_, c)| c.clone()).collect();
        assert_eq!(
            log,
            ["interlock 3 true", "mode 3 Rate", "rate 3 5 start", "rate 3 5 done"]
        );
    }

    #[tokio::test]
    async fn a_lent_table_refuses_manual_commands_the_estop_cancels_the_run_and_the_table_comes_back() {
        let calls = Arc::new(Mutex::new(Vec::new()));
        let table = MockTable {
            calls: calls.clone(),
            slow: Duration::ZERO,
            state: rest(),
        };
        let (tx, mut rx) = mpsc::unbounded_channel();
        let (h, task) = spawn(Box::new(table), tx);
        let cancel = CancellationToken::new();
        let mut lease = tokio::time::timeout(Duration::from_secs(2), h.lend(cancel.clone()))
            .await
            .unwrap()
            .unwrap();
        let next = |rx: &mut mpsc::UnboundedReceiver<TableEvent>| {
            let mut out = Vec::new();
            while let Ok(e) = rx.try_recv() {
                out.push(e);
            }
            out
        };
        tokio::time::sleep(Duration::from_millis(120)).await;
        next(&mut rx);
        // Manual commands are refused while lent, with the reason, and never reach the table.
        h.send(TableCmd::Servo { axis: 1, on: true });
        let e = tokio::time::timeout(Duration::from_secs(2), rx.recv())
            .await
            .unwrap()
            .unwrap();
        assert_eq!(
            e,
            TableEvent::Failed {
                what: "servo on axis 1".into(),
                error: "refused: a procedure drives the table".into()
            }
        );
        // The state the run reads is reported to the UI.
        lease.table().read_state().await.unwrap();
        assert!(matches!(rx.recv().await, Some(TableEvent::State(_))));
        // The E-stop cancels the run at once; the run's stop (run_safely) is the E-stop reaching the driver.
        let pressed = Instant::now();
        h.estop();
        tokio::time::timeout(Duration::from_millis(50), cancel.cancelled())
            .await
            .expect("the E-stop did not cancel the run within 50 ms");
        crate::engine::safety::bring_to_rest(lease.table(), Duration::from_secs(1))
            .await
            .unwrap();
        let latency = match tokio::time::timeout(Duration::from_secs(2), rx.recv()).await.unwrap() {
            Some(TableEvent::EStopSent { latency_ms }) => latency_ms,
            e => panic!("{e:?}"),
        };
        assert!(
            latency < 50.0 && latency <= pressed.elapsed().as_secs_f64() * 1e3 + 1.0,
            "{latency}"
        );
        drop(lease);
        // Back with the task: commands run again.
        h.send(TableCmd::Servo { axis: 2, on: true });
        let done = loop {
            match tokio::time::timeout(Duration::from_secs(2), rx.recv())
                .await
                .unwrap()
                .unwrap()
            {
                TableEvent::Done(w) => break w,
                TableEvent::State(_) => {}
                e => panic!("{e:?}"),
            }
        };
        assert_eq!(done, "servo on axis 2");
        drop(h);
        let _ = task.await.unwrap();
        let log: Vec<String> = calls.lock().unwrap().iter().map(|(_, c)| c.clone()).collect();
        assert!(!log.contains(&"interlock 1 true".to_string()), "{log:?}");
        assert_eq!(
            log.iter().filter(|c| *c == "interlock ALL false").count(),
            2,
            "the run's stop, then the task's own: {log:?}"
        );
        assert_eq!(log.last().map(String::as_str), Some("interlock 2 true"));
    }
}
