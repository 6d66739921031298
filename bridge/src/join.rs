//! A joining host's bridge: a zenoh client of host A's bridge. It asks the run for its
//! config ([`Joining::connect`]), asks to join with the schema its own build computes
//! from it ([`Joining::join`]), then republishes the run's control, weights and grants
//! on this host's services and sends its actors' rows and reports up.

use std::collections::BTreeSet;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{self, RecvTimeoutError};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use imitate_protocol::messages::{
    ActorReport, BatchHeader, Grant, RoundCommand, Vouch, Vouched, WeightsHeader, batch_kind,
    monotonic_ns,
};
use imitate_protocol::{
    Namespace, Role, Schema, Sender, Service, Shutdown, WaitOutcome, Wire, WireError,
};
use tracing::{info, warn};
use zenoh::Wait;
use zenoh::qos::CongestionControl;

use crate::frames::{self, Frame, Roster, Sequenced};
use crate::host::own_nodes;
use crate::{
    BridgeError, HEARTBEAT, HOST_TIMEOUT, JoinReply, JoinRequest, RunInfo, Tls, Token, USER,
    WINDOW, base_config, zenoh_config, zerr,
};

/// How long a joining host waits for each answer of host A.
const ANSWER_TIMEOUT: Duration = Duration::from_secs(10);
/// Frames from host A waiting for this host's republishing thread, at most.
const DOWN_QUEUE: usize = 1024;

/// Where to join.
#[derive(Debug, Clone)]
pub struct JoinOptions {
    /// Host A's bridge endpoint, `tcp/HOST:PORT`.
    pub endpoint: String,
    /// The run's shared secret, when it has one.
    pub secret: Option<String>,
    /// TLS with mutual authentication (the endpoint is then `tls/HOST:PORT`, HOST as host
    /// A's certificate names it).
    pub tls: Option<Tls>,
}

/// Connected to host A's bridge, told the run's config; not yet part of the run.
pub struct Joining {
    session: zenoh::Session,
    info: RunInfo,
    endpoint: String,
}

impl Joining {
    /// Connects to host A's bridge and asks which run it serves.
    pub fn connect(opts: &JoinOptions) -> Result<Self, BridgeError> {
        let mut cfg = base_config(&opts.endpoint, opts.tls.as_ref().map(|t| (t, false)));
        cfg["mode"] = "client".into();
        cfg["connect"] = serde_json::json!({ "endpoints": [opts.endpoint] });
        if let Some(secret) = &opts.secret {
            cfg["transport"]["auth"] =
                serde_json::json!({ "usrpwd": { "user": USER, "password": secret } });
        }
        let session = zenoh::open(zenoh_config(cfg)?).wait().map_err(|e| {
            // zenoh's message ends with the source line that raised it.
            let e = e.to_string();
            let e = e
                .split(" at /")
                .next()
                .unwrap_or(&e)
                .trim_end()
                .trim_end_matches('!');
            BridgeError::Refused(format!(
                "cannot join {}: {e}. Is `imitate run --listen {}` running there, and do \
                 both hosts give the same --secret-file (a wrong or missing secret is \
                 refused)?",
                opts.endpoint, opts.endpoint
            ))
        })?;
        // A bridge that has just started listening may not answer yet: ask again.
        let asked = Instant::now();
        let info = loop {
            let replies = session
                .get("imitate/*/hello")
                .timeout(ANSWER_TIMEOUT)
                .wait()
                .map_err(|e| zerr("query", e))?;
            let mut found = None;
            while let Ok(reply) = replies.recv() {
                if let Ok(sample) = reply.result()
                    && let Ok(info) =
                        serde_json::from_slice::<RunInfo>(&sample.payload().to_bytes())
                {
                    found = Some(info);
                    break;
                }
            }
            if let Some(info) = found {
                break info;
            }
            if asked.elapsed() > ANSWER_TIMEOUT {
                let _ = session.close().wait();
                return Err(BridgeError::Refused(format!(
                    "{} accepted the connection but no run answered within {ANSWER_TIMEOUT:?}",
                    opts.endpoint
                )));
            }
            std::thread::sleep(Duration::from_millis(50));
        };
        Ok(Self {
            session,
            info,
            endpoint: opts.endpoint.clone(),
        })
    }

    /// The run host A serves.
    pub fn info(&self) -> &RunInfo {
        &self.info
    }

    /// Asks to join with `req` (host A checks its build and schema and refuses a host
    /// that differs, naming both sides); once accepted, starts this host's bridge on
    /// namespace `ns`, whose roles speak `schema`, and returns when the run's node list
    /// is vouched for here (so local actors see the learner live when they start).
    pub fn join<S: Service>(
        self,
        ns: &Namespace,
        schema: &Schema,
        req: JoinRequest,
    ) -> Result<Joined, BridgeError> {
        let base = format!("imitate/{}", self.info.run_id);
        let shared = Arc::new(Shared::default());
        // Subscribed before asking: what host A sends on accepting must find us.
        let (subscriber, rx) = self.subscribe_down(&base, &shared)?;
        let (reply, t0, t1) = self.ask(&base, &req)?;
        shared.host.store(reply.host, Ordering::SeqCst);
        // Host A's clock minus ours: none on one machine (one monotonic clock), else an
        // estimate good to half the round trip.
        let same_clock = !self.info.boot_id.is_empty() && self.info.boot_id == crate::boot_id();
        let offset = if same_clock {
            0
        } else {
            reply.now_ns as i64 - ((t0 + t1) / 2) as i64
        };
        let rtt_us = (t1 - t0) / 1000;
        let up = Arc::new(Sequenced::new(self.publish_up(&base, reply.host)?));
        info!(
            host = reply.host,
            first_actor = reply.index_base,
            offset_ns = offset,
            rtt_us,
            "joined"
        );
        let stop = Shutdown::manual();
        let down_thread = {
            let (ns, schema, stop, sh) = (ns.clone(), schema.clone(), stop.clone(), shared.clone());
            let (endpoint, epoch, host) = (self.endpoint.clone(), reply.epoch, reply.host);
            spawn("bridge-in", move || {
                republish_down::<S>(
                    &ns,
                    schema,
                    stop,
                    &rx,
                    &sh,
                    &endpoint,
                    (epoch, host),
                    offset,
                    t1,
                )
            })?
        };
        let up_thread = {
            let (ns, schema, stop, sh) = (ns.clone(), schema.clone(), stop.clone(), shared.clone());
            let me = (reply.host, reply.token);
            let labelled = req.labellers > 0;
            spawn("bridge-out", move || {
                send_up::<S>(&ns, schema, stop, &up, &sh, me, labelled)
            })?
        };
        let joined = Joined {
            session: self.session,
            _subscriber: subscriber,
            info: self.info,
            reply,
            offset_ns: offset,
            rtt_us,
            same_clock,
            stop,
            shared,
            threads: vec![down_thread, up_thread],
        };
        joined.wait_vouched()?;
        Ok(joined)
    }

    /// Subscribes to what host A sends down: acknowledgements go straight to the waiting
    /// sender (`shared.acked`), every other frame to the returned channel.
    fn subscribe_down(
        &self,
        base: &str,
        shared: &Arc<Shared>,
    ) -> Result<(zenoh::pubsub::Subscriber<()>, mpsc::Receiver<Frame>), BridgeError> {
        // Bounded: while it is full the callback waits, and zenoh holds host A's sends
        // back (its publisher blocks), as a slow local subscriber would.
        let (tx, rx) = mpsc::sync_channel::<Frame>(DOWN_QUEUE);
        let sh = shared.clone();
        let subscriber = self
            .session
            .declare_subscriber(format!("{base}/down"))
            .callback(move |sample| {
                let Some(att) = sample.attachment() else {
                    return;
                };
                let att = att.to_bytes();
                let Some(mut f) = Frame::parse(&att, Vec::new()) else {
                    return;
                };
                // Every frame of host A's is numbered: one skipped was lost with a link.
                let gap = sh
                    .gaps
                    .lock()
                    .unwrap_or_else(|p| p.into_inner())
                    .check(f.seq);
                if let Some(missing) = gap {
                    sh.set_lost(format!(
                        "frame {missing} of the run's never came (frame {} did): the link to \
                         it broke and took frames with it; join again",
                        f.seq
                    ));
                    return;
                }
                // Acknowledgements go straight to the waiting sender, never through a queue
                // that data could be stuck behind.
                if f.tag == frames::DOWN_ACK {
                    if f.host == sh.host.load(Ordering::SeqCst)
                        && let Ok(b) = <[u8; 8]>::try_from(&f.header[..f.header.len().min(8)])
                    {
                        let mut acked = sh.acked.0.lock().unwrap_or_else(|p| p.into_inner());
                        *acked = (*acked).max(u64::from_le_bytes(b));
                        sh.acked.1.notify_all();
                    }
                    return;
                }
                f.payload = sample.payload().to_bytes().into_owned();
                let _ = tx.send(f);
            })
            .wait()
            .map_err(|e| zerr("subscriber", e))?;
        Ok((subscriber, rx))
    }

    /// Sends the join request; host A's reply and the monotonic times before and after.
    fn ask(&self, base: &str, req: &JoinRequest) -> Result<(JoinReply, u64, u64), BridgeError> {
        let body = serde_json::to_vec(req).map_err(|e| BridgeError::Setup(e.to_string()))?;
        let t0 = monotonic_ns();
        let replies = self
            .session
            .get(format!("{base}/join"))
            .payload(body)
            .timeout(ANSWER_TIMEOUT)
            .wait()
            .map_err(|e| zerr("query", e))?;
        let reply = replies.recv().map_err(|_| {
            BridgeError::Refused(format!(
                "{} did not answer the join request within {ANSWER_TIMEOUT:?}",
                self.endpoint
            ))
        })?;
        let t1 = monotonic_ns();
        let reply: JoinReply = match reply.result() {
            Ok(sample) => serde_json::from_slice(&sample.payload().to_bytes())
                .map_err(|e| BridgeError::Refused(format!("unreadable join reply: {e}")))?,
            Err(e) => {
                let why = String::from_utf8_lossy(&e.payload().to_bytes()).into_owned();
                let _ = self.session.close().wait();
                return Err(BridgeError::Refused(why));
            }
        };
        Ok((reply, t0, t1))
    }

    /// The publisher of this host's messages to host A, once A's bridge subscribes.
    fn publish_up(
        &self,
        base: &str,
        host: u32,
    ) -> Result<zenoh::pubsub::Publisher<'static>, BridgeError> {
        let up = self
            .session
            .declare_publisher(format!("{base}/up/{host}"))
            .congestion_control(CongestionControl::Block)
            .wait()
            .map_err(|e| zerr("publisher", e))?;
        let matched = Instant::now();
        while !up.matching_status().wait().is_ok_and(|m| m.matching()) {
            if matched.elapsed() > ANSWER_TIMEOUT {
                return Err(BridgeError::Zenoh(format!(
                    "host A's bridge did not subscribe to this host's messages within \
                     {ANSWER_TIMEOUT:?}"
                )));
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        Ok(up)
    }
}

/// Starts a bridge thread.
fn spawn(
    name: &str,
    f: impl FnOnce() -> Result<(), BridgeError> + Send + 'static,
) -> Result<std::thread::JoinHandle<Result<(), BridgeError>>, BridgeError> {
    std::thread::Builder::new()
        .name(name.into())
        .spawn(f)
        .map_err(|e| BridgeError::Setup(format!("cannot start a thread: {e}")))
}

#[derive(Default)]
struct Shared {
    host: std::sync::atomic::AtomicU32,
    /// Data messages host A has republished (its acknowledgements).
    acked: (Mutex<u64>, Condvar),
    /// Host A's node list has been vouched for on this host.
    vouched: AtomicBool,
    /// The numbers of host A's frames so far.
    gaps: Mutex<frames::Gaps>,
    lost: Mutex<Option<String>>,
    rows_up: AtomicU64,
    batches_up: AtomicU64,
    first_rows: Mutex<Option<Instant>>,
    /// Microseconds from host A publishing each weights version to this host
    /// republishing it (clock offset corrected).
    weights_us: Mutex<Vec<u32>>,
}

impl Shared {
    /// The credit window: waits while host A has republished fewer than `sent - WINDOW`
    /// of this host's data messages; false if the bridge stops or the run is lost first.
    fn wait_for_credit(&self, sent: u64, stop: &Shutdown) -> bool {
        let mut acked = self.acked.0.lock().unwrap_or_else(|p| p.into_inner());
        while sent.saturating_sub(*acked) >= WINDOW {
            if stop.requested() || self.lost.lock().map(|l| l.is_some()).unwrap_or(true) {
                return false;
            }
            acked = self
                .acked
                .1
                .wait_timeout(acked, HEARTBEAT)
                .unwrap_or_else(|p| p.into_inner())
                .0;
        }
        true
    }

    /// Counts a batch sent up (and its rows, and the first rows' time).
    fn count_up(&self, h: &BatchHeader) {
        if h.kind == batch_kind::ROWS {
            self.rows_up.fetch_add(u64::from(h.rows), Ordering::Relaxed);
            self.first_rows
                .lock()
                .unwrap_or_else(|p| p.into_inner())
                .get_or_insert_with(Instant::now);
        }
        self.batches_up.fetch_add(1, Ordering::Relaxed);
    }

    fn set_lost(&self, why: String) {
        let mut l = self.lost.lock().unwrap_or_else(|p| p.into_inner());
        if l.is_none() {
            warn!("{why}");
            *l = Some(why);
        }
    }
}

/// This host's bridge, part of a run.
pub struct Joined {
    session: zenoh::Session,
    _subscriber: zenoh::pubsub::Subscriber<()>,
    info: RunInfo,
    reply: JoinReply,
    offset_ns: i64,
    rtt_us: u64,
    same_clock: bool,
    stop: Shutdown,
    shared: Arc<Shared>,
    threads: Vec<std::thread::JoinHandle<Result<(), BridgeError>>>,
}

/// What a joined host's bridge did.
#[derive(Debug, Clone)]
pub struct JoinSummary {
    pub host: u32,
    pub rows_up: u64,
    pub batches_up: u64,
    pub first_rows: Option<Instant>,
    /// Weights broadcast latency, host A's publication to this host's republication.
    pub weights_us: Vec<u32>,
    pub offset_ns: i64,
    pub rtt_us: u64,
    pub same_clock: bool,
    pub lost: Option<String>,
}

impl Joined {
    pub fn info(&self) -> &RunInfo {
        &self.info
    }

    /// Waits until the run's nodes are vouched for here, or the local actors would find
    /// no learner.
    fn wait_vouched(&self) -> Result<(), BridgeError> {
        let wait = Instant::now();
        while !self.shared.vouched.load(Ordering::SeqCst) {
            if let Some(why) = self.lost() {
                return Err(BridgeError::Zenoh(why));
            }
            if wait.elapsed() > ANSWER_TIMEOUT {
                return Err(BridgeError::Zenoh(format!(
                    "the run sent no node list within {ANSWER_TIMEOUT:?}"
                )));
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        Ok(())
    }

    pub fn reply(&self) -> &JoinReply {
        &self.reply
    }

    /// Host A's monotonic clock minus this host's, as estimated at the join.
    pub fn offset_ns(&self) -> i64 {
        self.offset_ns
    }

    /// The join request's round trip (an estimated offset is good to half of it).
    pub fn rtt_us(&self) -> u64 {
        self.rtt_us
    }

    /// Whether this host reads host A's monotonic clock (one machine): the offset is 0.
    pub fn same_clock(&self) -> bool {
        self.same_clock
    }

    /// Why the run is lost to this host (host A silent, or its bridge restarted), if it is.
    pub fn lost(&self) -> Option<String> {
        self.shared
            .lost
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .clone()
            .or_else(|| {
                self.threads
                    .iter()
                    .any(|t| t.is_finished())
                    .then(|| "this host's bridge stopped (see its log)".to_owned())
            })
    }

    /// When this host first sent rows up.
    pub fn first_rows(&self) -> Option<Instant> {
        *self
            .shared
            .first_rows
            .lock()
            .unwrap_or_else(|p| p.into_inner())
    }

    /// Leaves the run: tells host A (so its vouch for this host's nodes ends now, not
    /// after [`HOST_TIMEOUT`]), stops the bridge and closes the session. Call it after the
    /// local roles have stopped, so their last reports (BYE) have gone up.
    pub fn leave(self) -> Result<JoinSummary, BridgeError> {
        self.stop.trigger();
        let mut first_err = None;
        for t in self.threads {
            match t.join() {
                Ok(Ok(())) => {}
                Ok(Err(e)) => {
                    first_err.get_or_insert(e);
                }
                Err(_) => {
                    first_err.get_or_insert(BridgeError::Setup("a bridge thread panicked".into()));
                }
            }
        }
        let _ = self.session.close().wait();
        let sh = &self.shared;
        let lost = sh.lost.lock().unwrap_or_else(|p| p.into_inner()).clone();
        if let (Some(e), None) = (first_err, &lost) {
            return Err(e);
        }
        Ok(JoinSummary {
            host: self.reply.host,
            rows_up: sh.rows_up.load(Ordering::SeqCst),
            batches_up: sh.batches_up.load(Ordering::SeqCst),
            first_rows: *sh.first_rows.lock().unwrap_or_else(|p| p.into_inner()),
            weights_us: sh
                .weights_us
                .lock()
                .unwrap_or_else(|p| p.into_inner())
                .clone(),
            offset_ns: self.offset_ns,
            rtt_us: self.rtt_us,
            same_clock: self.same_clock,
            lost,
        })
    }
}

/// What a roster from host A says of this host.
#[derive(Debug, PartialEq, Eq)]
enum RosterVerdict {
    /// It lists this host: its nodes are vouched for.
    Current,
    /// It predates this host's admission (host A took the list, then admitted this host,
    /// and this host's subscriber, declared before it asked, got the older list): ignored.
    Stale,
    /// Host A restarted (another epoch) or dropped this host after listing it.
    Forgotten,
}

/// Judges roster `r` for host `host` of run epoch `epoch`; `listed_before`: an earlier
/// roster listed this host. Rosters arrive in the order host A sent them, so only one
/// after a listing can mean this host was dropped.
fn roster_verdict(r: &Roster, (epoch, host): (u64, u32), listed_before: bool) -> RosterVerdict {
    if r.epoch != epoch {
        RosterVerdict::Forgotten
    } else if r.hosts.contains(&host) {
        RosterVerdict::Current
    } else if listed_before {
        RosterVerdict::Forgotten
    } else {
        RosterVerdict::Stale
    }
}

/// The receiving thread: the run's control, weights and grants republished on this host,
/// and host A's nodes vouched for.
#[allow(clippy::too_many_arguments)]
fn republish_down<S: Service>(
    ns: &Namespace,
    schema: Schema,
    stop: Shutdown,
    rx: &mpsc::Receiver<Frame>,
    sh: &Shared,
    endpoint: &str,
    (epoch, host): (u64, u32),
    offset_ns: i64,
    joined_ns: u64,
) -> Result<(), BridgeError> {
    let wire = Wire::<S>::connect(ns, schema, Role::Bridge, stop.clone())?;
    let mut down = Down {
        control: wire.control_sender()?,
        weights: wire.weights_sender(1 << 16)?,
        grants: wire.grants_sender()?,
        peers: wire.peers_sender()?,
        last_seq: None,
        last_version: None,
        vouch: Vouch::default(),
        sh,
        endpoint,
        me: (epoch, host),
        offset_ns,
        joined_ns,
    };
    down.peers.send(Vouch::default())?;
    let mut last_seen = Instant::now();
    let mut tick = Instant::now();
    let mut local = 0;
    loop {
        if stop.requested() {
            return Ok(());
        }
        match rx.recv_timeout(HEARTBEAT / 2) {
            Ok(f) => {
                if sh.lost.lock().unwrap_or_else(|p| p.into_inner()).is_some() {
                    continue;
                }
                last_seen = Instant::now();
                if let Err(e) = down.republish(&f) {
                    if stop.requested() {
                        return Ok(());
                    }
                    return Err(e.into());
                }
            }
            Err(RecvTimeoutError::Timeout) => {}
            Err(RecvTimeoutError::Disconnected) => {
                return Err(BridgeError::Zenoh("the session's subscriber closed".into()));
            }
        }
        if tick.elapsed() >= HEARTBEAT {
            tick = Instant::now();
            if last_seen.elapsed() > HOST_TIMEOUT
                && sh.lost.lock().unwrap_or_else(|p| p.into_inner()).is_none()
            {
                sh.set_lost(format!(
                    "lost the run: nothing heard from {endpoint} for {HOST_TIMEOUT:?}"
                ));
                down.vouch = Vouch::default();
            }
            down.peers.send(down.vouch)?;
            // A role that started since gets the command in force and the newest weights.
            let n = wire.local_nodes().len();
            if n > local {
                down.control.deliver_history();
                down.weights.deliver_history();
            }
            local = n;
        }
    }
}

/// This host's side of what host A sends down: the services it is republished on, and
/// what was republished last (a repeated or older command or weights version is not).
struct Down<'a, S: Service> {
    control: Sender<S, RoundCommand, ()>,
    weights: Sender<S, [u8], WeightsHeader>,
    grants: Sender<S, Grant, ()>,
    peers: Sender<S, Vouch, ()>,
    last_seq: Option<u64>,
    last_version: Option<u64>,
    /// The node list in force here.
    vouch: Vouch,
    sh: &'a Shared,
    endpoint: &'a str,
    /// Host A's epoch and this host's number.
    me: (u64, u32),
    /// Host A's clock minus ours.
    offset_ns: i64,
    /// When this host joined (its clock).
    joined_ns: u64,
}

impl<S: Service> Down<'_, S> {
    /// Republishes one frame from host A on this host's services.
    fn republish(&mut self, f: &Frame) -> Result<(), WireError> {
        match f.tag {
            frames::DOWN_CONTROL => match f.header::<RoundCommand>() {
                Some(c) if self.last_seq.is_none_or(|s| c.seq > s) => {
                    self.last_seq = Some(c.seq);
                    self.control.send(c).map(|_| ())
                }
                _ => Ok(()),
            },
            frames::DOWN_WEIGHTS => match f.header::<WeightsHeader>() {
                Some(h) if self.last_version.is_none_or(|v| h.version > v) => {
                    self.last_version = Some(h.version);
                    let h = self.moved_to_our_clock(h);
                    self.weights.send(h, &f.payload).map(|_| ())
                }
                _ => Ok(()),
            },
            frames::DOWN_GRANT => match f.header::<Grant>() {
                Some(g) => self.grants.send(g).map(|_| ()),
                None => Ok(()),
            },
            frames::DOWN_ROSTER => match serde_json::from_slice::<Roster>(&f.payload) {
                Ok(r) => self.roster(&r),
                Err(_) => Ok(()),
            },
            _ => Ok(()),
        }
    }

    /// Host A's publication time of weights `h`, moved to our clock, so actors time the
    /// broadcast from its publication as local ones do; records the latency of weights
    /// published after the join.
    fn moved_to_our_clock(&self, mut h: WeightsHeader) -> WeightsHeader {
        if h.published_ns != 0 {
            h.published_ns = (h.published_ns as i64 - self.offset_ns).max(1) as u64;
            // Weights published before the join were sent again for it: their age is no
            // broadcast latency.
            if h.published_ns >= self.joined_ns {
                let us = monotonic_ns().saturating_sub(h.published_ns) / 1000;
                self.sh
                    .weights_us
                    .lock()
                    .unwrap_or_else(|p| p.into_inner())
                    .push(us.min(u64::from(u32::MAX)) as u32);
            }
        }
        h
    }

    /// The run's node list from host A: vouched for here, or, if host A no longer knows
    /// this host, the run lost.
    fn roster(&mut self, r: &Roster) -> Result<(), WireError> {
        match roster_verdict(r, self.me, self.sh.vouched.load(Ordering::SeqCst)) {
            RosterVerdict::Forgotten => {
                self.sh.set_lost(format!(
                    "the run's bridge at {} no longer knows this host (it restarted, or took \
                     this host for lost); join again",
                    self.endpoint
                ));
                self.vouch = Vouch::default();
                self.peers.send(self.vouch).map(|_| ())
            }
            RosterVerdict::Stale => Ok(()),
            RosterVerdict::Current => {
                self.vouch = Vouch::of(r.nodes.iter().map(|(i, n)| Vouched::new(*i, n)));
                let sent = self.peers.send(self.vouch).map(|_| ());
                self.sh.vouched.store(true, Ordering::SeqCst);
                sent
            }
        }
    }
}

/// Sends this host's node list up (the nodes of `wire`'s namespace that are its own);
/// `vouched` becomes their incarnations.
fn send_roster<S: Service>(
    wire: &Wire<S>,
    up: &Sequenced,
    (host, token): (u32, Token),
    vouched: &mut BTreeSet<u64>,
) -> Result<(), BridgeError> {
    let nodes = own_nodes(wire);
    *vouched = nodes.iter().map(|(i, _)| *i).collect();
    let roster = Roster {
        nodes,
        ..Default::default()
    };
    up.put(
        frames::bare(frames::UP_ROSTER, host, &token, &[]),
        serde_json::to_vec(&roster).unwrap_or_default(),
    )
}

/// The sending thread: this host's rows (transitions, or labelled rows when it has its
/// own labellers) and reports up to host A, and its node list every heartbeat.
fn send_up<S: Service>(
    ns: &Namespace,
    schema: Schema,
    stop: Shutdown,
    up: &Sequenced,
    sh: &Shared,
    (host, token): (u32, Token),
    labelled: bool,
) -> Result<(), BridgeError> {
    let wire = Wire::<S>::connect(ns, schema, Role::BridgeOut, stop.clone())?;
    let rows = if labelled {
        wire.labelled_receiver()?
    } else {
        wire.transitions_receiver()?
    };
    let tag = if labelled {
        frames::UP_LABELLED
    } else {
        frames::UP_ROWS
    };
    let reports = wire.reports_receiver()?;
    let mut vouched: BTreeSet<u64> = BTreeSet::new();
    let mut sent: u64 = 0;
    let mut last_roster: Option<Instant> = None;
    let send_roster = |vouched: &mut BTreeSet<u64>| send_roster(&wire, up, (host, token), vouched);
    loop {
        let stopping = wire.wait(HEARTBEAT) == WaitOutcome::Stop;
        // Reports first: an actor's CLAIM and HELLO are how the learner learns of it.
        let mut rs: Vec<ActorReport> = Vec::new();
        reports.drain(|r| rs.push(r))?;
        for r in rs {
            if !vouched.contains(&r.incarnation) {
                send_roster(&mut vouched)?;
                last_roster = Some(Instant::now());
            }
            up.put(
                frames::attachment(frames::UP_REPORT, host, &token, &r),
                Vec::new(),
            )?;
        }
        let mut failed = None;
        rows.drain(|h: &BatchHeader, data: &[f32]| {
            // Our labellers' hellos stay here: the run's labellers are host A's.
            if failed.is_some() || (labelled && h.kind == batch_kind::HELLO) {
                return;
            }
            if !vouched.contains(&h.incarnation)
                && let Err(e) = send_roster(&mut vouched)
            {
                failed = Some(e);
                return;
            }
            if !sh.wait_for_credit(sent, &stop) {
                return;
            }
            if let Err(e) = up.put(
                frames::attachment(tag, host, &token, h),
                frames::float_bytes(data),
            ) {
                failed = Some(e);
                return;
            }
            sent += 1;
            sh.count_up(h);
        })?;
        if let Some(e) = failed {
            return Err(e);
        }
        if stopping {
            let _ = up.put(
                frames::bare(frames::UP_LEAVE, host, &token, &[]),
                Vec::new(),
            );
            return Ok(());
        }
        if last_roster.is_none_or(|t| t.elapsed() >= HEARTBEAT) {
            send_roster(&mut vouched)?;
            last_roster = Some(Instant::now());
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn roster(hosts: &[u32], epoch: u64) -> Roster {
        Roster {
            nodes: Vec::new(),
            hosts: hosts.to_vec(),
            epoch,
        }
    }

    /// The race CI hit: host A takes its roster, admits host 2, and host 2's subscriber
    /// gets that roster (host 1 only). It is stale, not a sign host 2 was dropped; once
    /// a roster listed host 2, one without it is.
    #[test]
    fn a_roster_from_before_the_admission_is_stale_not_a_loss() {
        let me = (7, 2);
        assert_eq!(
            roster_verdict(&roster(&[1], 7), me, false),
            RosterVerdict::Stale
        );
        assert_eq!(
            roster_verdict(&roster(&[1, 2], 7), me, false),
            RosterVerdict::Current
        );
        assert_eq!(
            roster_verdict(&roster(&[1], 7), me, true),
            RosterVerdict::Forgotten
        );
        // Another epoch: host A restarted, whatever it lists.
        assert_eq!(
            roster_verdict(&roster(&[2], 8), me, false),
            RosterVerdict::Forgotten
        );
    }
}
