//! The live view's server: a Foxglove WebSocket server fed by the recorder's [`Tap`].
//!
//! **Why the run never waits for it.** The tap runs on the recorder thread, after each message is in the file.
//! It only copies the message into each subscribed viewer's bounded queue with `try_send`: a full queue
//! (a viewer that does not keep up, or has stopped reading) loses that live message, counted, and the
//! viewer is told how many once its queue has room. The recording never waits for a viewer, and a viewer's
//! memory is bounded by [`QUEUE_MESSAGES`].
//!
//! **Why it cannot move anything.** It advertises no capability: no client publishing, parameters or services.
//! A client's requests other than subscribe and unsubscribe are answered with an error status and dropped,
//! and nothing a viewer sends reaches anything but its own subscription list.

use super::protocol::{self, Level, Request};
use futures_util::{SinkExt, StreamExt};
use ratectl_recordings::{ChannelInfo, Tap};
use std::collections::HashMap;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;
use tokio::sync::mpsc::{self, error::TrySendError};
use tokio_tungstenite::tungstenite::handshake::server::{ErrorResponse, Request as HttpRequest, Response};
use tokio_tungstenite::tungstenite::http::{HeaderValue, StatusCode};
use tokio_tungstenite::tungstenite::Message;

/// Messages that may wait for one viewer: about 4 s of a 1 kHz IMU with its table states.
pub const QUEUE_MESSAGES: usize = 4096;
/// Viewers served at once; more are turned away.
pub const MAX_VIEWERS: usize = 16;
/// A connection that has not finished its WebSocket handshake by then is closed.
const HANDSHAKE_TIMEOUT: Duration = Duration::from_secs(10);

/// What the live view did, over all its viewers.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct LiveStats {
    /// Viewers that connected.
    pub viewers: u64,
    /// Connections turned away: beyond [`MAX_VIEWERS`], or without the Foxglove subprotocol. (Bound to
    /// loopback, the default, no other host can connect at all: the kernel refuses it.)
    pub refused: u64,
    /// Messages queued to viewers.
    pub sent: u64,
    /// Messages a viewer lost because its queue was full.
    pub dropped: u64,
}

#[derive(Default)]
struct Counters {
    viewers: AtomicU64,
    refused: AtomicU64,
    sent: AtomicU64,
    dropped: AtomicU64,
}

/// One viewer's figures.
#[derive(Default)]
struct ViewerCounts {
    sent: AtomicU64,
    dropped: AtomicU64,
    /// Messages queued and not yet handed to the socket.
    pending: AtomicU64,
}

struct Viewer {
    tx: mpsc::Sender<Message>,
    counts: Arc<ViewerCounts>,
    /// Channel id → the viewer's subscription id.
    subscriptions: HashMap<u16, u32>,
    /// Messages it lost that it has not been told of yet.
    untold: u64,
}

#[derive(Default)]
struct State {
    channels: Vec<ChannelInfo>,
    viewers: HashMap<u64, Viewer>,
    next_viewer: u64,
}

struct Shared {
    state: Mutex<State>,
    counters: Counters,
    /// Every viewer that connected, with its figures, for the summary.
    seen: Mutex<Vec<(SocketAddr, Arc<ViewerCounts>)>>,
    session_id: String,
}

impl Shared {
    fn state(&self) -> MutexGuard<'_, State> {
        // A panic while holding the lock cannot leave the state half-updated in a way that matters here.
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }
}

/// The running server; dropping it closes every connection.
pub struct LiveView {
    addr: SocketAddr,
    shared: Arc<Shared>,
    accept: tokio::task::JoinHandle<()>,
}

impl LiveView {
    /// Binds `addr` and serves it. Must be called within a Tokio runtime.
    pub fn start(addr: SocketAddr) -> std::io::Result<LiveView> {
        let listener = std::net::TcpListener::bind(addr)?;
        listener.set_nonblocking(true)?;
        let listener = tokio::net::TcpListener::from_std(listener)?;
        let addr = listener.local_addr()?;
        let shared = Arc::new(Shared {
            state: Mutex::new(State::default()),
            counters: Counters::default(),
            seen: Mutex::new(Vec::new()),
            session_id: format!(
                "{}",
                std::time::SystemTime::now()
                    .duration_since(std::time::UNIX_EPOCH)
                    .map_or(0, |d| d.as_millis())
            ),
        });
        let accept = tokio::spawn(accept_loop(listener, shared.clone()));
        Ok(LiveView { addr, shared, accept })
    }

    pub fn local_addr(&self) -> SocketAddr {
        self.addr
    }

    /// A tap for a new recording: the previous recording's channels are withdrawn from every viewer (they
    /// re-subscribe to the new ones as they are advertised).
    pub fn tap(&self) -> LiveTap {
        let mut st = self.shared.state();
        let ids: Vec<u16> = st.channels.drain(..).map(|c| c.id).collect();
        if !ids.is_empty() {
            let text = serde_json::json!({ "op": "unadvertise", "channelIds": ids }).to_string();
            control_all(&mut st, &text);
            for v in st.viewers.values_mut() {
                v.subscriptions.clear();
            }
        }
        LiveTap {
            shared: self.shared.clone(),
        }
    }

    /// Waits, up to `within`, until every viewer's queue has reached its socket: the last messages of a
    /// recording (the fit) reach the viewers that keep up before the view closes. Blocks the calling thread.
    pub fn drain(&self, within: Duration) {
        let until = std::time::Instant::now() + within;
        while std::time::Instant::now() < until {
            let busy = self
                .shared
                .state()
                .viewers
                .values()
                .any(|v| v.counts.pending.load(Ordering::Relaxed) > 0);
            if !busy {
                return;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    pub fn stats(&self) -> LiveStats {
        let c = &self.shared.counters;
        LiveStats {
            viewers: c.viewers.load(Ordering::Relaxed),
            refused: c.refused.load(Ordering::Relaxed),
            sent: c.sent.load(Ordering::Relaxed),
            dropped: c.dropped.load(Ordering::Relaxed),
        }
    }

    /// One line for the log at the end of a recording.
    pub fn summary(&self) -> String {
        let s = self.stats();
        let mut line = format!(
            "live view on ws://{}: {} viewer(s), {} messages sent, {} dropped",
            self.addr, s.viewers, s.sent, s.dropped
        );
        if s.dropped > 0 {
            line.push_str(" (a viewer did not keep up; the recording has every message)");
        }
        if s.refused > 0 {
            line.push_str(&format!(", {} connection(s) refused", s.refused));
        }
        for (peer, c) in self.shared.seen.lock().unwrap_or_else(|p| p.into_inner()).iter() {
            line.push_str(&format!(
                "\n  viewer {peer}: {} sent, {} dropped",
                c.sent.load(Ordering::Relaxed),
                c.dropped.load(Ordering::Relaxed)
            ));
        }
        line
    }
}

impl Drop for LiveView {
    fn drop(&mut self) {
        self.accept.abort();
    }
}

/// Queues `m` for a viewer without waiting, counting it as pending until its writer has sent it.
fn queue(tx: &mpsc::Sender<Message>, counts: &ViewerCounts, m: Message) -> Result<(), TrySendError<Message>> {
    tx.try_send(m)?;
    counts.pending.fetch_add(1, Ordering::Relaxed);
    Ok(())
}

impl Viewer {
    fn try_send(&self, m: Message) -> Result<(), TrySendError<Message>> {
        queue(&self.tx, &self.counts, m)
    }
}

/// Sends a control message to every viewer; one whose queue is full has stopped reading and is disconnected
/// (a viewer that missed an advertisement could not decode what follows).
fn control_all(st: &mut State, text: &str) {
    st.viewers
        .retain(|_, v| v.try_send(Message::text(text.to_string())).is_ok());
}

/// The recorder's side: never blocks, see the module's doc.
pub struct LiveTap {
    shared: Arc<Shared>,
}

impl Tap for LiveTap {
    fn channel(&mut self, channel: &ChannelInfo) {
        let mut st = self.shared.state();
        st.channels.push(channel.clone());
        control_all(&mut st, &protocol::advertise(std::slice::from_ref(channel)));
    }

    fn message(&mut self, channel: u16, log_time_ns: u64, data: &[u8]) {
        let mut st = self.shared.state();
        let c = &self.shared.counters;
        st.viewers.retain(|_, v| {
            let Some(&sub) = v.subscriptions.get(&channel) else {
                return true;
            };
            if v.untold > 0 {
                let text = protocol::status(
                    Level::Warning,
                    &format!(
                        "{} live messages dropped: this viewer did not keep up (the recording has them)",
                        v.untold
                    ),
                );
                if v.try_send(Message::text(text)).is_ok() {
                    v.untold = 0;
                }
            }
            match v.try_send(Message::binary(protocol::message_data(sub, log_time_ns, data))) {
                Ok(()) => {
                    c.sent.fetch_add(1, Ordering::Relaxed);
                    v.counts.sent.fetch_add(1, Ordering::Relaxed);
                    true
                }
                Err(TrySendError::Full(_)) => {
                    c.dropped.fetch_add(1, Ordering::Relaxed);
                    v.counts.dropped.fetch_add(1, Ordering::Relaxed);
                    v.untold += 1;
                    true
                }
                Err(TrySendError::Closed(_)) => false,
            }
        });
    }
}

async fn accept_loop(listener: tokio::net::TcpListener, shared: Arc<Shared>) {
    // The connections live in this set: aborting the loop (dropping the view) closes them all.
    let mut connections = tokio::task::JoinSet::new();
    loop {
        tokio::select! {
            r = listener.accept() => match r {
                Ok((stream, peer)) => {
                    connections.spawn(serve(stream, peer, shared.clone()));
                }
                Err(e) => {
                    tracing::warn!("live view: cannot accept a connection: {e}");
                    tokio::time::sleep(Duration::from_millis(100)).await;
                }
            },
            Some(_) = connections.join_next() => {}
        }
    }
}

async fn serve(stream: tokio::net::TcpStream, peer: SocketAddr, shared: Arc<Shared>) {
    let refuse = |why: &str| {
        shared.counters.refused.fetch_add(1, Ordering::Relaxed);
        tracing::warn!("live view: refused {peer}: {why}");
    };
    let _ = stream.set_nodelay(true);
    let handshake = tokio_tungstenite::accept_hdr_async(stream, select_subprotocol);
    let ws = match tokio::time::timeout(HANDSHAKE_TIMEOUT, handshake).await {
        Ok(Ok(ws)) => ws,
        Ok(Err(e)) => return refuse(&format!("WebSocket handshake: {e}")),
        Err(_) => return refuse("no WebSocket handshake within 10 s"),
    };
    let (mut sink, mut source) = ws.split();
    let (tx, mut rx) = mpsc::channel::<Message>(QUEUE_MESSAGES);
    let counts = Arc::new(ViewerCounts::default());
    let replies = tx.clone();
    let id = {
        let mut st = shared.state();
        if st.viewers.len() >= MAX_VIEWERS {
            drop(st);
            return refuse(&format!("{MAX_VIEWERS} viewers are connected already"));
        }
        let v = Viewer {
            tx,
            counts: counts.clone(),
            subscriptions: HashMap::new(),
            untold: 0,
        };
        // Queued under the lock, so that no advertisement can come between these and the viewer's entry.
        let _ = v.try_send(Message::text(protocol::server_info("ratectl", &shared.session_id)));
        let _ = v.try_send(Message::text(protocol::status(
            Level::Info,
            "ratectl live view: read-only; the run's recording has every message",
        )));
        if !st.channels.is_empty() {
            let _ = v.try_send(Message::text(protocol::advertise(&st.channels)));
        }
        let id = st.next_viewer;
        st.next_viewer += 1;
        st.viewers.insert(id, v);
        id
    };
    shared
        .seen
        .lock()
        .unwrap_or_else(|p| p.into_inner())
        .push((peer, counts.clone()));
    shared.counters.viewers.fetch_add(1, Ordering::Relaxed);
    tracing::info!("live view: viewer {peer} connected");
    let writer = async {
        while let Some(m) = rx.recv().await {
            let sent = sink.send(m).await;
            counts.pending.fetch_sub(1, Ordering::Relaxed);
            if sent.is_err() {
                break;
            }
        }
    };
    let reader = async {
        while let Some(Ok(m)) = source.next().await {
            let reply = match m {
                Message::Text(t) => handle_request(&shared, id, t.as_str()),
                Message::Binary(_) => Some(protocol::status(
                    Level::Error,
                    "this live view is read-only: it takes no client messages",
                )),
                Message::Close(_) => break,
                _ => None,
            };
            if let Some(text) = reply {
                let _ = queue(&replies, &counts, Message::text(text));
            }
        }
    };
    tokio::select! {
        _ = writer => {}
        _ = reader => {}
    }
    shared.state().viewers.remove(&id);
    tracing::info!("live view: viewer {peer} left");
}

/// Accepts a handshake that offers the Foxglove subprotocol, and selects it.
#[allow(clippy::result_large_err)] // the callback's type is tungstenite's
fn select_subprotocol(req: &HttpRequest, mut resp: Response) -> Result<Response, ErrorResponse> {
    let offered = req
        .headers()
        .get_all("Sec-WebSocket-Protocol")
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(','))
        .any(|p| p.trim() == protocol::SUBPROTOCOL);
    if !offered {
        let mut e = ErrorResponse::new(Some(format!(
            "this is a Foxglove WebSocket server: ask for subprotocol {}",
            protocol::SUBPROTOCOL
        )));
        *e.status_mut() = StatusCode::BAD_REQUEST;
        return Err(e);
    }
    resp.headers_mut().insert(
        "Sec-WebSocket-Protocol",
        HeaderValue::from_static(protocol::SUBPROTOCOL),
    );
    Ok(resp)
}

/// A viewer's text message: its subscriptions change, or it is told why not.
fn handle_request(shared: &Shared, viewer: u64, text: &str) -> Option<String> {
    let err = |m: String| Some(protocol::status(Level::Error, &m));
    let req = match protocol::parse_request(text) {
        Ok(r) => r,
        Err(e) => return err(format!("cannot read the request: {e}")),
    };
    let mut st = shared.state();
    let known: Vec<u16> = st.channels.iter().map(|c| c.id).collect();
    let v = st.viewers.get_mut(&viewer)?;
    match req {
        Request::Subscribe(subs) => {
            let mut refused = Vec::new();
            for s in subs {
                if !known.contains(&s.channel_id) {
                    refused.push(format!("channel {} is not advertised", s.channel_id));
                } else if v.subscriptions.values().any(|&id| id == s.id) {
                    refused.push(format!("subscription id {} is in use", s.id));
                } else if let std::collections::hash_map::Entry::Vacant(e) = v.subscriptions.entry(s.channel_id) {
                    e.insert(s.id);
                } else {
                    refused.push(format!("channel {} is subscribed already", s.channel_id));
                }
            }
            (!refused.is_empty()).then(|| protocol::status(Level::Error, &refused.join("; ")))
        }
        Request::Unsubscribe(ids) => {
            v.subscriptions.retain(|_, id| !ids.contains(id));
            None
        }
        Request::Refused(op) => err(format!(
            "`{op}` is refused: this live view is read-only (subscribe and unsubscribe only)"
        )),
    }
}
