//! Host A's bridge: a zenoh router on the run's host. It answers joining hosts (`hello`,
//! `join`), sends the run's control, weights and grants down to them, republishes their
//! rows and reports on this host's services, and vouches for their live nodes.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{self, RecvTimeoutError};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use imitate_protocol::messages::{
    ActorReport, BadBatch, BatchHeader, Grant, LabelledLayout, RoundCommand, TransitionLayout,
    Vouch, Vouched, WeightsHeader, batch_kind, check_rows, phase, report_kind,
};
use imitate_protocol::{Namespace, Role, Schema, Service, Shutdown, StopCause, WaitOutcome, Wire};
use tracing::{info, warn};
use zenoh::Wait;
use zenoh::qos::CongestionControl;

use crate::frames::{self, Frame, Roster, put};
use crate::{
    ACK_EVERY, BridgeError, HEARTBEAT, HOST_TIMEOUT, JoinReply, JoinRequest, RunInfo, USER,
    base_config, check_listen, join_refusals, zenoh_config, zerr,
};

/// How host A's bridge listens.
#[derive(Debug, Clone)]
pub struct ServeOptions {
    /// A zenoh endpoint, `tcp/HOST:PORT`.
    pub endpoint: String,
    /// The shared secret joining hosts must present (zenoh user/password).
    pub secret: Option<String>,
    /// Where zenoh's `user:password` file is written (owner-only) when there is a secret.
    pub dictionary: PathBuf,
    /// Floats of one batch (the first allocation of the republishing senders).
    pub batch_floats: usize,
    /// Joined hosts' actors are numbered from here up (below [`imitate_protocol::MAX_ACTORS`]).
    pub first_remote_index: u32,
    /// Told of hosts joining, refused, leaving and lost (the launcher's user reads it).
    pub say: fn(&str),
}

/// What host A's bridge saw, when it ends.
#[derive(Debug, Default)]
pub struct ServeSummary {
    pub joined: u32,
    pub refused: u32,
    pub lost: u32,
    pub batches_in: u64,
    pub rows_in: u64,
    /// Row batches whose rows were not forwarded (their header was, with none): a
    /// payload that is not its header's rows of the run's layout.
    pub refused_batches: u64,
    /// Why it stopped: `None` when the run ended (`STOP` went down to every host).
    pub stopped: Option<StopCause>,
}

struct HostState {
    name: String,
    last_seen: Instant,
    nodes: Vec<(u64, String)>,
    consumed: u64,
    acked: u64,
}

#[derive(Default)]
struct Hosts {
    hosts: BTreeMap<u32, HostState>,
    next_host: u32,
    next_index: u32,
    /// A host joined: send the newest control and weights again.
    resend: bool,
    refused: u32,
    joined: u32,
}

impl Hosts {
    fn roster_hosts(&self) -> Vec<u32> {
        self.hosts.keys().copied().collect()
    }

    /// A message came from `host`: true if it has joined (and is not lost).
    fn seen(&mut self, host: u32) -> bool {
        match self.hosts.get_mut(&host) {
            Some(s) => {
                s.last_seen = Instant::now();
                true
            }
            None => false,
        }
    }

    /// A host's node list or its leaving (`f`); true if the run's vouch changed.
    fn membership(&mut self, f: &Frame, say: fn(&str)) -> bool {
        match f.tag {
            frames::UP_ROSTER => {
                if let (Some(s), Ok(r)) = (
                    self.hosts.get_mut(&f.host),
                    serde_json::from_slice::<Roster>(&f.payload),
                ) {
                    s.nodes = r.nodes;
                }
                true
            }
            frames::UP_LEAVE => {
                if let Some(s) = self.hosts.remove(&f.host) {
                    info!(host = f.host, name = %s.name, "host left");
                    say(&format!("host {} ({}) left", f.host, s.name));
                }
                true
            }
            _ => false,
        }
    }

    /// One more data message of `host` republished: the acknowledgement to send, every
    /// [`ACK_EVERY`].
    fn consumed(&mut self, host: u32) -> Option<Vec<u8>> {
        let s = self.hosts.get_mut(&host)?;
        s.consumed += 1;
        if s.consumed - s.acked < ACK_EVERY {
            return None;
        }
        s.acked = s.consumed;
        Some(frames::bare(
            frames::DOWN_ACK,
            host,
            &s.consumed.to_le_bytes(),
        ))
    }

    /// Every host with data republished but not yet acknowledged, and its count (now
    /// counted as acknowledged).
    fn unacknowledged(&mut self) -> Vec<(u32, u64)> {
        self.hosts
            .iter_mut()
            .filter(|(_, s)| s.acked != s.consumed)
            .map(|(&n, s)| {
                s.acked = s.consumed;
                (n, s.consumed)
            })
            .collect()
    }

    /// Removes the hosts heard nothing from for [`HOST_TIMEOUT`]: their numbers and names.
    fn remove_lost(&mut self) -> Vec<(u32, String)> {
        let gone: Vec<u32> = self
            .hosts
            .iter()
            .filter(|(_, s)| s.last_seen.elapsed() > HOST_TIMEOUT)
            .map(|(&n, _)| n)
            .collect();
        gone.into_iter()
            .filter_map(|n| self.hosts.remove(&n).map(|s| (n, s.name)))
            .collect()
    }

    fn vouch(&self) -> Vouch {
        Vouch::of(
            self.hosts
                .values()
                .flat_map(|h| h.nodes.iter().map(|(i, n)| Vouched::new(*i, n))),
        )
    }
}

fn lock(hosts: &Mutex<Hosts>) -> std::sync::MutexGuard<'_, Hosts> {
    hosts.lock().unwrap_or_else(|p| p.into_inner())
}

/// The live nodes of this host a bridge tells the other side of (its own nodes aside).
pub(crate) fn own_nodes<S: Service>(wire: &Wire<S>) -> Vec<(u64, String)> {
    let skip = [Role::Bridge.name(), Role::BridgeOut.name()];
    wire.local_nodes()
        .into_iter()
        .filter(|(_, n)| !skip.contains(n))
        .collect()
}

/// Runs host A's bridge for the run of namespace `ns` until the run ends (its `STOP` has
/// gone down) or `shutdown` says so.
pub fn serve<S: Service>(
    ns: &Namespace,
    schema: Schema,
    info: RunInfo,
    opts: ServeOptions,
    shutdown: Shutdown,
) -> Result<ServeSummary, BridgeError> {
    let session = open_router(&opts)?;
    info!(endpoint = %opts.endpoint, run = %info.run_id, secret = opts.secret.is_some(), "bridge listening");
    let base = format!("imitate/{}", info.run_id);
    let hosts = Arc::new(Mutex::new(Hosts {
        next_host: 1,
        next_index: opts.first_remote_index,
        ..Default::default()
    }));

    let (tx, rx) = mpsc::channel::<Frame>();
    let _up = session
        .declare_subscriber(format!("{base}/up/*"))
        .callback(move |sample| {
            let Some(att) = sample.attachment() else {
                return;
            };
            let payload = sample.payload().to_bytes().into_owned();
            if let Some(f) = Frame::parse(&att.to_bytes(), payload) {
                let _ = tx.send(f);
            }
        })
        .wait()
        .map_err(|e| zerr("subscriber", e))?;
    let down = Arc::new(
        session
            .declare_publisher(format!("{base}/down"))
            .congestion_control(CongestionControl::Block)
            .wait()
            .map_err(|e| zerr("publisher", e))?,
    );

    let _answers = answer(&session, &base, &info, &hosts, opts.say)?;

    let done = Arc::new(AtomicBool::new(false));
    let out = {
        let (ns, schema, shutdown) = (ns.clone(), schema.clone(), shutdown.clone());
        let (down, hosts, done, epoch) = (down.clone(), hosts.clone(), done.clone(), info.epoch);
        std::thread::Builder::new()
            .name("bridge-out".into())
            .spawn(move || {
                let r = send_down::<S>(&ns, schema, shutdown, &down, &hosts, epoch);
                done.store(true, Ordering::SeqCst);
                r
            })
            .map_err(|e| BridgeError::Setup(format!("cannot start a thread: {e}")))?
    };

    let result = republish_up::<S>(
        ns, schema, &info, &opts, &shutdown, &rx, &down, &hosts, &done,
    );
    done.store(true, Ordering::SeqCst);
    shutdown.trigger();
    let out = out.join().unwrap_or_else(|_| {
        Err(BridgeError::Setup(
            "the bridge's sending thread panicked".into(),
        ))
    });
    let _ = session.close().wait();
    let mut summary = result?;
    let stop = out?;
    let h = lock(&hosts);
    summary.joined = h.joined;
    summary.refused = h.refused;
    summary.stopped = if stop { None } else { summary.stopped };
    Ok(summary)
}

/// Opens host A's zenoh router on `opts.endpoint` (with the secret's dictionary, if any).
fn open_router(opts: &ServeOptions) -> Result<zenoh::Session, BridgeError> {
    check_listen(&opts.endpoint, opts.secret.is_some())?;
    let mut cfg = base_config();
    cfg["mode"] = "router".into();
    cfg["listen"] = serde_json::json!({ "endpoints": [opts.endpoint] });
    if let Some(secret) = &opts.secret {
        write_dictionary(&opts.dictionary, secret)?;
        cfg["transport"]["auth"] = serde_json::json!({ "usrpwd": {
            "user": USER, "password": secret,
            "dictionary_file": opts.dictionary.display().to_string(),
        }});
    }
    zenoh::open(zenoh_config(cfg)?)
        .wait()
        .map_err(|e| zerr(&format!("cannot listen on {}", opts.endpoint), e))
}

/// Answers joining hosts while the returned queryables live: `hello` (which run this
/// is) and `join` ([`admit`]).
fn answer(
    session: &zenoh::Session,
    base: &str,
    info: &RunInfo,
    hosts: &Arc<Mutex<Hosts>>,
    say: fn(&str),
) -> Result<[zenoh::query::Queryable<()>; 2], BridgeError> {
    let hello = serde_json::to_vec(info).map_err(|e| BridgeError::Setup(e.to_string()))?;
    let hello = session
        .declare_queryable(format!("{base}/hello"))
        .callback(move |q| {
            let _ = q.reply(q.key_expr().clone(), hello.clone()).wait();
        })
        .wait()
        .map_err(|e| zerr("queryable", e))?;
    let (h2, info2) = (hosts.clone(), info.clone());
    let join = session
        .declare_queryable(format!("{base}/join"))
        .callback(move |q| {
            let req: Option<JoinRequest> = q
                .payload()
                .and_then(|p| serde_json::from_slice(&p.to_bytes()).ok());
            match admit(&h2, &info2, req, say) {
                Ok(reply) => {
                    let bytes = serde_json::to_vec(&reply).unwrap_or_default();
                    let _ = q.reply(q.key_expr().clone(), bytes).wait();
                }
                Err(why) => {
                    let _ = q.reply_err(why.into_bytes()).wait();
                }
            }
        })
        .wait()
        .map_err(|e| zerr("queryable", e))?;
    Ok([hello, join])
}

/// Decides a join request: a host number and its actors' first index, or why not.
fn admit(
    hosts: &Mutex<Hosts>,
    info: &RunInfo,
    req: Option<JoinRequest>,
    say: fn(&str),
) -> Result<JoinReply, String> {
    let mut h = lock(hosts);
    let Some(req) = req else {
        h.refused += 1;
        warn!("refused a join request it cannot read (another imitate version?)");
        say("refused a join request it cannot read (another imitate version?)");
        return Err("host A cannot read this join request (another imitate version?)".into());
    };
    let mut why = join_refusals(info, &req);
    let max = imitate_protocol::MAX_ACTORS as u32;
    if h.next_index + req.actors > max {
        why.push(format!(
            "the run has room for {} more actor(s), not {} (at most {max} in all)",
            max.saturating_sub(h.next_index),
            req.actors
        ));
    }
    if !why.is_empty() {
        h.refused += 1;
        let why = format!(
            "run {} refused host {}: {}",
            info.name,
            req.host_name,
            why.join("; ")
        );
        warn!("{why}");
        (say)(&why);
        return Err(why);
    }
    let host = h.next_host;
    h.next_host += 1;
    let index_base = h.next_index;
    h.next_index += req.actors;
    h.joined += 1;
    h.resend = true;
    h.hosts.insert(
        host,
        HostState {
            name: req.host_name.clone(),
            last_seen: Instant::now(),
            nodes: Vec::new(),
            consumed: 0,
            acked: 0,
        },
    );
    info!(
        host,
        name = %req.host_name,
        actors = req.actors,
        labellers = req.labellers,
        first_actor = index_base,
        "host joined"
    );
    say(&format!(
        "host {host} ({}) joined with {} actor(s) (actor-{index_base}..){}",
        req.host_name,
        req.actors,
        if req.labellers > 0 {
            format!(" and {} labeller(s)", req.labellers)
        } else {
            String::new()
        }
    ));
    Ok(JoinReply {
        host,
        index_base,
        now_ns: imitate_protocol::messages::monotonic_ns(),
        epoch: info.epoch,
    })
}

fn write_dictionary(path: &std::path::Path, secret: &str) -> Result<(), BridgeError> {
    use std::io::Write;
    use std::os::unix::fs::OpenOptionsExt;
    let _ = std::fs::remove_file(path);
    let mut f = std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .mode(0o600)
        .open(path)
        .map_err(|e| BridgeError::Setup(format!("cannot write {}: {e}", path.display())))?;
    writeln!(f, "{USER}:{secret}")
        .map_err(|e| BridgeError::Setup(format!("cannot write {}: {e}", path.display())))
}

/// The sending thread: the run's control, weights and grants, and this host's node
/// list every heartbeat, down to every joined host. True when the run ended.
fn send_down<S: Service>(
    ns: &Namespace,
    schema: Schema,
    shutdown: Shutdown,
    down: &zenoh::pubsub::Publisher<'static>,
    hosts: &Mutex<Hosts>,
    epoch: u64,
) -> Result<bool, BridgeError> {
    let wire = Wire::<S>::connect(ns, schema, Role::BridgeOut, shutdown)?;
    let control = wire.control_receiver()?;
    let weights = wire.weights_receiver()?;
    let grants = wire.grants_receiver()?;
    let mut latest_control: Option<RoundCommand> = None;
    let mut latest_weights: Option<(WeightsHeader, Vec<u8>)> = None;
    let mut last_roster: Option<Instant> = None;
    let mut stop_at: Option<Instant> = None;
    loop {
        if wire.wait(HEARTBEAT) == WaitOutcome::Stop {
            return Ok(false);
        }
        let mut cmds = Vec::new();
        control.drain(|c| cmds.push(c))?;
        for c in cmds {
            put(
                down,
                frames::attachment(frames::DOWN_CONTROL, 0, &c),
                Vec::new(),
            )?;
            if c.phase == phase::STOP {
                stop_at.get_or_insert_with(Instant::now);
            }
            latest_control = Some(c);
        }
        let mut ws = Vec::new();
        weights.drain(|h, bytes| ws.push((*h, bytes.to_vec())))?;
        for (h, bytes) in ws {
            put(
                down,
                frames::attachment(frames::DOWN_WEIGHTS, 0, &h),
                bytes.clone(),
            )?;
            latest_weights = Some((h, bytes));
        }
        let mut gs: Vec<Grant> = Vec::new();
        grants.drain(|g| gs.push(g))?;
        for g in gs {
            put(
                down,
                frames::attachment(frames::DOWN_GRANT, 0, &g),
                Vec::new(),
            )?;
        }
        let (resend, known) = {
            let mut h = lock(hosts);
            (std::mem::take(&mut h.resend), h.roster_hosts())
        };
        if resend {
            // A joined host's roles need the command in force and the newest weights.
            send_again(down, latest_control.as_ref(), latest_weights.as_ref())?;
        }
        if resend || last_roster.is_none_or(|t| t.elapsed() >= HEARTBEAT) {
            last_roster = Some(Instant::now());
            let roster = Roster {
                nodes: own_nodes(&wire),
                hosts: known,
                epoch,
            };
            let json = serde_json::to_vec(&roster).unwrap_or_default();
            put(down, frames::bare(frames::DOWN_ROSTER, 0, &[]), json)?;
        }
        // After STOP, a moment for it to reach every host, then the bridge's work is done.
        if stop_at.is_some_and(|t| t.elapsed() >= 5 * HEARTBEAT) {
            return Ok(true);
        }
    }
}

/// Removes the hosts heard nothing from for [`HOST_TIMEOUT`] and says so; how many.
fn report_lost(hosts: &Mutex<Hosts>, say: fn(&str)) -> u32 {
    let lost = lock(hosts).remove_lost();
    for (n, name) in &lost {
        let why = format!(
            "host {n} ({name}) lost: nothing heard for {HOST_TIMEOUT:?}; its actors' blocks \
             are handed out again"
        );
        warn!("{why}");
        say(&why);
    }
    lost.len() as u32
}

/// Sends the command in force and the newest weights down again (for a host that joined).
fn send_again(
    down: &zenoh::pubsub::Publisher<'static>,
    control: Option<&RoundCommand>,
    weights: Option<&(WeightsHeader, Vec<u8>)>,
) -> Result<(), BridgeError> {
    if let Some(c) = control {
        put(
            down,
            frames::attachment(frames::DOWN_CONTROL, 0, c),
            Vec::new(),
        )?;
    }
    if let Some((h, bytes)) = weights {
        put(
            down,
            frames::attachment(frames::DOWN_WEIGHTS, 0, h),
            bytes.clone(),
        )?;
    }
    Ok(())
}

/// The receiving loop: what joined hosts send, republished on this host's services.
#[allow(clippy::too_many_arguments)]
fn republish_up<S: Service>(
    ns: &Namespace,
    schema: Schema,
    info: &RunInfo,
    opts: &ServeOptions,
    shutdown: &Shutdown,
    rx: &mpsc::Receiver<Frame>,
    down: &zenoh::pubsub::Publisher<'static>,
    hosts: &Mutex<Hosts>,
    done: &AtomicBool,
) -> Result<ServeSummary, BridgeError> {
    let (obs_dim, act_dim) = (schema.obs_dim, schema.act_dim);
    let wire = Wire::<S>::connect(ns, schema, Role::Bridge, shutdown.clone())?;
    let senders = UpSenders {
        rows: if info.on_policy {
            wire.on_policy_sender(opts.batch_floats)?
        } else {
            wire.transitions_sender(opts.batch_floats)?
        },
        labelled: wire.labelled_sender(opts.batch_floats)?,
        reports: wire.reports_sender()?,
        row_stride: TransitionLayout { obs_dim, act_dim }.stride(),
        labelled_stride: LabelledLayout { obs_dim, act_dim }.stride(),
    };
    let peers = wire.peers_sender()?;
    peers.send(Vouch::default())?;
    let mut summary = ServeSummary::default();
    let mut floats = Vec::new();
    let mut tick = Instant::now();
    let mut vouch_dirty = false;
    let mut unknown: Vec<u32> = Vec::new();
    loop {
        if done.load(Ordering::SeqCst) || shutdown.requested() {
            summary.stopped = shutdown.cause();
            return Ok(summary);
        }
        let mut next = next_frame(rx)?;
        while let Some(f) = next.take() {
            let known = lock(hosts).seen(f.host);
            if !known {
                warn_unknown(&mut unknown, f.host);
            } else {
                let data = republish(&f, &senders, &mut floats, &mut summary);
                let data = match data {
                    Ok(d) => d,
                    Err(_) if shutdown.requested() => {
                        summary.stopped = shutdown.cause();
                        return Ok(summary);
                    }
                    Err(e) => {
                        warn!("{e}");
                        return Err(e);
                    }
                };
                let mut h = lock(hosts);
                vouch_dirty |= h.membership(&f, opts.say);
                if data && let Some(ack) = h.consumed(f.host) {
                    drop(h);
                    put(down, ack, Vec::new())?;
                }
            }
            if vouch_dirty {
                // Before the next message: a host's node list comes ahead of its nodes'
                // first messages, so the learner never sees an actor it cannot vouch for.
                vouch_dirty = false;
                let v = lock(hosts).vouch();
                peers.send(v)?;
            }
            next = rx.try_recv().ok();
        }
        // Nothing waiting: acknowledge what each host has had republished.
        acknowledge(down, hosts)?;
        if tick.elapsed() >= HEARTBEAT {
            tick = Instant::now();
            summary.lost += report_lost(hosts, opts.say);
            // Republished every heartbeat: a role that subscribes later gets it as history.
            let v = lock(hosts).vouch();
            peers.send(v)?;
        }
    }
}

/// The next frame from joined hosts, within half a heartbeat.
fn next_frame(rx: &mpsc::Receiver<Frame>) -> Result<Option<Frame>, BridgeError> {
    match rx.recv_timeout(HEARTBEAT / 2) {
        Ok(f) => Ok(Some(f)),
        Err(RecvTimeoutError::Timeout) => Ok(None),
        Err(RecvTimeoutError::Disconnected) => {
            Err(BridgeError::Zenoh("the session's subscriber closed".into()))
        }
    }
}

/// Whether a joined host's batch payload may be republished here: a row batch's whole
/// floats that are its header's rows of `stride`, or no payload on a marker or hello.
fn check_batch(
    h: &BatchHeader,
    payload_bytes: usize,
    floats: &[f32],
    stride: usize,
) -> Result<(), BadBatch> {
    let length = BadBatch::Length {
        rows: h.rows,
        numbers: floats.len(),
    };
    if !payload_bytes.is_multiple_of(4) {
        Err(length)
    } else if h.kind == batch_kind::ROWS {
        check_rows(h.rows, floats, stride, 0)
    } else if floats.is_empty() {
        Ok(())
    } else {
        Err(length)
    }
}

/// Where joined hosts' messages are republished on this host: their rows (transitions,
/// or on-policy rows in a PPO run), their labelled rows and their reports.
struct UpSenders<S: Service> {
    rows: imitate_protocol::Sender<S, [f32], BatchHeader>,
    labelled: imitate_protocol::Sender<S, [f32], BatchHeader>,
    reports: imitate_protocol::Sender<S, ActorReport, ()>,
    /// The run's row layouts: a batch's payload is forwarded only if it is its header's
    /// rows of them.
    row_stride: usize,
    labelled_stride: usize,
}

/// Warns of the first message of a host that has not joined (or was lost).
fn warn_unknown(unknown: &mut Vec<u32>, host: u32) {
    if !unknown.contains(&host) {
        unknown.push(host);
        warn!(
            host,
            "dropping messages of a host that has not joined (or was lost)"
        );
    }
}

/// Acknowledges to each host what it has had republished since the last acknowledgement.
fn acknowledge(
    down: &zenoh::pubsub::Publisher<'static>,
    hosts: &Mutex<Hosts>,
) -> Result<(), BridgeError> {
    let acks = lock(hosts).unacknowledged();
    for (n, c) in acks {
        put(
            down,
            frames::bare(frames::DOWN_ACK, n, &c.to_le_bytes()),
            Vec::new(),
        )?;
    }
    Ok(())
}

/// Republishes one message of a joined host; true for a data message (counted against
/// the host's credit window).
fn republish<S: Service>(
    f: &Frame,
    UpSenders {
        rows,
        labelled,
        reports,
        row_stride,
        labelled_stride,
    }: &UpSenders<S>,
    floats: &mut Vec<f32>,
    summary: &mut ServeSummary,
) -> Result<bool, BridgeError> {
    match f.tag {
        frames::UP_ROWS | frames::UP_LABELLED => {
            let Some(h) = f.header::<BatchHeader>() else {
                return Ok(true);
            };
            f.floats(floats);
            let (to, stride) = if f.tag == frames::UP_ROWS {
                (rows, *row_stride)
            } else {
                (labelled, *labelled_stride)
            };
            if let Err(why) = check_batch(&h, f.payload.len(), floats, stride) {
                // Its header goes on with no rows: the learner (the labeller first, for
                // rows to label) sees a batch short of its rows and has the block done
                // again, where a batch left out would leave a hole in a block it keeps.
                // Whole rows that are not finite go on: the labeller and the learner judge
                // them as they judge a local actor's.
                summary.refused_batches += 1;
                warn!(
                    "refused the rows of a batch of host {} (actor-{}, claim {}): {why}; {} \
                     refused so far",
                    f.host, h.actor, h.claim, summary.refused_batches
                );
                floats.clear();
            }
            to.send(h, floats)?;
            summary.batches_in += 1;
            summary.rows_in += u64::from(h.rows);
            Ok(true)
        }
        frames::UP_REPORT => {
            if let Some(r) = f.header::<ActorReport>() {
                // As an actor sends them: episode reports wait for the DONE behind them.
                if r.kind == report_kind::EPISODE {
                    reports.send_quietly(r)?;
                } else {
                    reports.send(r)?;
                }
            }
            Ok(false)
        }
        _ => Ok(false),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// What a joined host sends is checked before its rows reach this host's services: a
    /// header counting rows its payload does not hold (which panicked the learner), a
    /// torn float, rows on a marker. Non-finite rows pass (the labeller and the learner
    /// judge them), as do batches larger than the batch size (an actor's batch grows).
    #[test]
    fn a_joined_hosts_batches_are_checked_before_they_are_republished() {
        let rows = |n: u32| BatchHeader {
            kind: batch_kind::ROWS,
            rows: n,
            ..Default::default()
        };
        let marker = BatchHeader {
            kind: batch_kind::END_OF_BLOCK,
            ..Default::default()
        };
        let two = [1.0, 2.0, 0.0, 3.0, 4.0, 0.0];
        let length = |rows, numbers| Err(BadBatch::Length { rows, numbers });
        assert_eq!(check_batch(&rows(2), 24, &two, 3), Ok(()));
        assert_eq!(check_batch(&marker, 0, &[], 3), Ok(()));
        assert_eq!(check_batch(&rows(1000), 24, &two, 3), length(1000, 6));
        assert_eq!(
            check_batch(&rows(u32::MAX), 24, &two, 3),
            length(u32::MAX, 6)
        );
        assert_eq!(check_batch(&rows(2), 26, &two, 3), length(2, 6));
        assert_eq!(check_batch(&marker, 24, &two, 3), length(0, 6));
        let nan = [1.0, f32::NAN, 0.0];
        assert_eq!(check_batch(&rows(1), 12, &nan, 3), Ok(()));
    }
}
