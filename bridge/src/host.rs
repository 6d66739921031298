//! Host A's bridge: a zenoh router on the run's host. It answers joining hosts (`hello`,
//! `join`), sends the run's control, weights and grants down to them, republishes their
//! rows and reports on this host's services, and vouches for their live nodes.

use std::collections::BTreeMap;
use std::ops::Range;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{self, RecvTimeoutError};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use imitate_protocol::messages::{
    ActorReport, BadBatch, BatchHeader, Grant, LabelledLayout, MAX_VOUCHED, RoundCommand,
    TransitionLayout, Vouch, Vouched, WeightsHeader, batch_kind, check_rows, phase, report_kind,
};
use imitate_protocol::{Namespace, Role, Schema, Service, Shutdown, StopCause, WaitOutcome, Wire};
use tracing::{info, warn};
use zenoh::Wait;
use zenoh::qos::CongestionControl;

use crate::frames::{self, Frame, Roster, Sequenced};
use crate::{
    ACK_EVERY, BridgeError, HEARTBEAT, HOST_TIMEOUT, JoinReply, JoinRequest, MAX_HOSTS, RunInfo,
    Tls, Token, USER, base_config, check_listen, join_refusals, zenoh_config, zerr,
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
    /// TLS with mutual authentication (the endpoint is then `tls/HOST:PORT`).
    pub tls: Option<Tls>,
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
    /// Hosts dropped for what no honest host sends (a flood past its credit window, a
    /// frame its build cannot make, labelled rows without labellers).
    pub dropped: u32,
    pub batches_in: u64,
    pub rows_in: u64,
    /// Row batches whose rows were not forwarded (their header was, with none): a
    /// payload that is not its header's rows of the run's layout.
    pub refused_batches: u64,
    /// Frames dropped unread: a host number no joined host has, or a token not its host's.
    pub unknown_frames: u64,
    pub forged_frames: u64,
    /// Rows and reports a host sent for nodes that are not its own (dropped).
    pub foreign_frames: u64,
    /// Why it stopped: `None` when the run ended (`STOP` went down to every host).
    pub stopped: Option<StopCause>,
}

/// Frames and bytes of one joined host that may wait at host A for the republishing
/// thread. An honest host keeps to its credit window ([`crate::WINDOW`] data messages
/// unacknowledged, and the reports between them), far below these: a host past either
/// is flooding the bridge and is dropped, so a host cannot exhaust host A's memory.
const MAX_QUEUED_FRAMES: usize = 4096;
const MAX_QUEUED_BYTES: usize = 128 << 20;
/// Longest host name a join may give (it is printed in the run's messages).
const MAX_HOST_NAME: usize = 64;

struct HostState {
    name: String,
    token: Token,
    last_seen: Instant,
    nodes: Vec<(u64, String)>,
    /// Its actors' indices (`actor-<i>`), and how many labellers it declared.
    actors: Range<u32>,
    labellers: u32,
    consumed: u64,
    acked: u64,
    queued_frames: usize,
    queued_bytes: usize,
    /// The numbers of its frames so far.
    gaps: frames::Gaps,
}

impl HostState {
    /// Whether this host may list a node of this name: its own actors, and its labellers
    /// if it declared any (never the learner, nor another host's actors).
    fn may_list(&self, name: &str) -> bool {
        if let Some(i) = name.strip_prefix("actor-") {
            return i.parse::<u32>().is_ok_and(|i| self.actors.contains(&i));
        }
        match name.strip_prefix("expert") {
            Some("") => self.labellers > 0,
            Some(m) => m
                .strip_prefix('-')
                .and_then(|m| m.parse::<u32>().ok())
                .is_some_and(|m| m < self.labellers),
            None => false,
        }
    }
}

/// What became of a frame a joined host sent, as host A's zenoh callback sees it.
#[derive(Debug, PartialEq, Eq)]
enum Arrival {
    /// Queued for the republishing thread.
    Queued,
    /// No joined host has its number (never joined, left, lost or dropped).
    Unknown,
    /// Its token is not its host's: another client speaking for it.
    Forged,
    /// Its host has too much waiting: a flood; the host is dropped.
    Flood,
    /// A frame of its host's before it never came (its link broke): the host is dropped.
    Gap,
}

#[derive(Default)]
struct Hosts {
    hosts: BTreeMap<u32, HostState>,
    /// Which joined host listed each remote node (by incarnation): no other host may list
    /// it, and a host's rows and reports must be of its own nodes.
    owners: BTreeMap<u64, u32>,
    next_host: u32,
    /// Actor indices no joined host holds: first -> end, ranges that do not touch.
    free: BTreeMap<u32, u32>,
    /// A host joined: send the newest control and weights again.
    resend: bool,
    refused: u32,
    joined: u32,
    /// Hosts dropped for misbehaving and why, to be said by the republishing thread.
    dropped: Vec<(u32, String, String)>,
    unknown_frames: u64,
    forged_frames: u64,
}

impl Hosts {
    fn new(first_remote_index: u32) -> Self {
        let mut free = BTreeMap::new();
        let max = imitate_protocol::MAX_ACTORS as u32;
        if first_remote_index < max {
            free.insert(first_remote_index, max);
        }
        Self {
            next_host: 1,
            free,
            ..Default::default()
        }
    }

    fn roster_hosts(&self) -> Vec<u32> {
        self.hosts.keys().copied().collect()
    }

    /// Actor indices free for a host in one range, at most.
    fn room(&self) -> u32 {
        self.free.iter().map(|(a, b)| b - a).max().unwrap_or(0)
    }

    /// The first of `n` consecutive free actor indices, now taken (0 for none asked).
    fn take_indices(&mut self, n: u32) -> Option<u32> {
        if n == 0 {
            return Some(0);
        }
        let (&first, &end) = self.free.iter().find(|(a, b)| *b - *a >= n)?;
        self.free.remove(&first);
        if first + n < end {
            self.free.insert(first + n, end);
        }
        Some(first)
    }

    /// Gives actor indices `r` back (merged with the free ranges beside them).
    fn give_back(&mut self, r: Range<u32>) {
        if r.is_empty() {
            return;
        }
        let (mut first, mut end) = (r.start, r.end);
        if let Some((&a, &b)) = self.free.range(..first).next_back()
            && b == first
        {
            self.free.remove(&a);
            first = a;
        }
        if let Some(b) = self.free.remove(&end) {
            end = b;
        }
        self.free.insert(first, end);
    }

    /// Removes joined host `n` (left, lost or dropped): its actor indices are free again,
    /// its nodes no longer vouched for, and what it still has queued is dropped unread.
    fn remove(&mut self, n: u32) -> Option<HostState> {
        let s = self.hosts.remove(&n)?;
        self.give_back(s.actors.clone());
        self.owners.retain(|_, h| *h != n);
        Some(s)
    }

    /// Drops host `n` for misbehaving (said by the republishing thread).
    fn drop_host(&mut self, n: u32, why: String) {
        if let Some(s) = self.remove(n) {
            self.dropped.push((n, s.name, why));
        }
    }

    /// A frame of a joined host has arrived (the zenoh callback): queued if its token is
    /// its host's and its host has room; `bytes` is what it holds.
    fn arrive(&mut self, host: u32, token: &Token, seq: u64, bytes: usize) -> Arrival {
        let Some(s) = self.hosts.get_mut(&host) else {
            self.unknown_frames += 1;
            return Arrival::Unknown;
        };
        if s.token != *token {
            self.forged_frames += 1;
            return Arrival::Forged;
        }
        if let Some(missing) = s.gaps.check(seq) {
            let why = format!(
                "its frame {missing} never came (frame {seq} did): its link broke and took \
                 frames with it"
            );
            self.drop_host(host, why);
            return Arrival::Gap;
        }
        if s.queued_frames >= MAX_QUEUED_FRAMES || s.queued_bytes + bytes > MAX_QUEUED_BYTES {
            let why = format!(
                "it sent past its credit window ({} frames, {} MB waiting)",
                s.queued_frames,
                s.queued_bytes >> 20
            );
            self.drop_host(host, why);
            return Arrival::Flood;
        }
        s.last_seen = Instant::now();
        s.queued_frames += 1;
        s.queued_bytes += bytes;
        Arrival::Queued
    }

    /// The republishing thread took a queued frame: true if its host is still joined.
    fn take(&mut self, f: &Frame) -> bool {
        match self.hosts.get_mut(&f.host) {
            Some(s) => {
                s.queued_frames = s.queued_frames.saturating_sub(1);
                s.queued_bytes = s.queued_bytes.saturating_sub(f.size());
                true
            }
            None => false,
        }
    }

    /// Why a frame of joined host `f.host` shows the host is not an honest build of this
    /// run (it is dropped), if it does.
    fn misbehaviour(&self, f: &Frame, on_policy: bool) -> Option<String> {
        let s = self.hosts.get(&f.host)?;
        match f.tag {
            frames::UP_ROWS if s.labellers > 0 => {
                Some("it sent rows to label, but declared labellers of its own".into())
            }
            frames::UP_LABELLED if s.labellers == 0 || on_policy => {
                Some("it sent labelled rows, but declared no labellers".into())
            }
            frames::UP_ROWS | frames::UP_LABELLED => f
                .header::<BatchHeader>()
                .is_none()
                .then(|| "it sent a batch header of another size".into()),
            frames::UP_REPORT => f
                .header::<ActorReport>()
                .is_none()
                .then(|| "it sent a report of another size".into()),
            frames::UP_ROSTER => serde_json::from_slice::<Roster>(&f.payload)
                .is_err()
                .then(|| "it sent a node list that cannot be read".into()),
            frames::UP_LEAVE => None,
            tag => Some(format!("it sent a frame of unknown kind {tag}")),
        }
    }

    /// Whether node `incarnation` is one host `host` listed (its rows and reports are
    /// republished only then).
    fn owns(&self, host: u32, incarnation: u64) -> bool {
        self.owners.get(&incarnation) == Some(&host)
    }

    /// A host's node list or its leaving (`f`); true if the run's vouch changed. A host
    /// lists only its own actors and labellers, and no node another host (or this one,
    /// `local`) has: the rest is left out, with a warning.
    fn membership(&mut self, f: &Frame, local: impl Fn() -> Vec<u64>, say: fn(&str)) -> bool {
        match f.tag {
            frames::UP_ROSTER => {
                let Ok(r) = serde_json::from_slice::<Roster>(&f.payload) else {
                    return false;
                };
                let Some(s) = self.hosts.get(&f.host) else {
                    return false;
                };
                let local = local();
                let mut nodes = Vec::with_capacity(r.nodes.len());
                for (inc, name) in r.nodes {
                    let taken =
                        local.contains(&inc) || self.owners.get(&inc).is_some_and(|h| *h != f.host);
                    if taken || !s.may_list(&name) || nodes.len() >= MAX_VOUCHED {
                        warn!(
                            host = f.host,
                            node = %name.escape_debug(),
                            "left a node out of a host's list: not one of its own"
                        );
                        continue;
                    }
                    nodes.push((inc, name));
                }
                for (inc, _) in &nodes {
                    self.owners.insert(*inc, f.host);
                }
                if let Some(s) = self.hosts.get_mut(&f.host) {
                    s.nodes = nodes;
                }
                true
            }
            frames::UP_LEAVE => {
                if let Some(s) = self.remove(f.host) {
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
            &frames::NO_TOKEN,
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
            .filter_map(|n| self.remove(n).map(|s| (n, s.name)))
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
    let hosts = Arc::new(Mutex::new(Hosts::new(opts.first_remote_index)));

    // Unbounded, but every frame in it is charged to a joined host whose token it
    // carries, and a host past its share is dropped (`Hosts::arrive`).
    let (tx, rx) = mpsc::channel::<Frame>();
    let queue = hosts.clone();
    let _up = session
        .declare_subscriber(format!("{base}/up/*"))
        .callback(move |sample| {
            let Some(att) = sample.attachment() else {
                return;
            };
            let Some(mut f) = Frame::parse(&att.to_bytes(), Vec::new()) else {
                return;
            };
            let bytes = f.header.len() + sample.payload().len();
            if lock(&queue).arrive(f.host, &f.token, f.seq, bytes) == Arrival::Queued {
                f.payload = sample.payload().to_bytes().into_owned();
                let _ = tx.send(f);
            }
        })
        .wait()
        .map_err(|e| zerr("subscriber", e))?;
    let down = Arc::new(Sequenced::new(
        session
            .declare_publisher(format!("{base}/down"))
            .congestion_control(CongestionControl::Block)
            .wait()
            .map_err(|e| zerr("publisher", e))?,
    ));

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
    check_listen(&opts.endpoint, opts.secret.is_some(), opts.tls.is_some())?;
    let mut cfg = base_config(&opts.endpoint, opts.tls.as_ref().map(|t| (t, true)));
    cfg["mode"] = "router".into();
    cfg["listen"] = serde_json::json!({ "endpoints": [opts.endpoint] });
    cfg["adminspace"] = serde_json::json!({ "enabled": false });
    cfg["access_control"] = access_control();
    // What a joined host sends is rows, reports and node lists: no message of the run's
    // is near this (zenoh's default is 1 GiB, held while it is reassembled).
    cfg["transport"]["link"]["rx"] =
        serde_json::json!({ "max_message_size": max_message_bytes(opts.batch_floats) });
    if let Some(secret) = &opts.secret {
        write_dictionary(&opts.dictionary, secret)?;
        cfg["transport"]["auth"] = serde_json::json!({ "usrpwd": {
            "user": USER, "password": secret,
            "dictionary_file": opts.dictionary.display().to_string(),
        }});
    }
    let session = zenoh::open(zenoh_config(cfg)?)
        .wait()
        .map_err(|e| zerr(&format!("cannot listen on {}", opts.endpoint), e));
    // zenoh has read the dictionary: it is not left on disk, even if this process is
    // killed later.
    if opts.secret.is_some() {
        let _ = std::fs::remove_file(&opts.dictionary);
    }
    session
}

/// The largest message host A's router takes from a joined host: 64 batches' rows (an
/// actor's batch grows past the batch size by at most its envs' step), 16 MiB at least.
fn max_message_bytes(batch_floats: usize) -> usize {
    (batch_floats.saturating_mul(4 * 64)).max(16 << 20)
}

/// Host A's router's access control: what a remote host (any client, whatever it
/// authenticated as) may do on the run's keys. It may publish its rows and ask `hello`
/// and `join`; it may not publish down (no forged commands, weights or grants), answer
/// queries (no false `hello` or `join` replies to another host), nor receive what other
/// hosts send up (their tokens and rows).
fn access_control() -> serde_json::Value {
    serde_json::json!({
        "enabled": true,
        "default_permission": "allow",
        "rules": [
            {
                "id": "nothing-down-from-hosts",
                "permission": "deny",
                "flows": ["ingress"],
                "messages": ["put", "delete"],
                "key_exprs": ["imitate/*/down", "imitate/*/hello", "imitate/*/join"],
            },
            {
                "id": "no-answers-from-hosts",
                "permission": "deny",
                "flows": ["ingress"],
                "messages": ["declare_queryable", "reply"],
                "key_exprs": ["**"],
            },
            {
                "id": "no-queries-to-hosts",
                "permission": "deny",
                "flows": ["egress"],
                "messages": ["query"],
                "key_exprs": ["**"],
            },
            {
                "id": "no-up-to-hosts",
                "permission": "deny",
                "flows": ["egress"],
                "messages": ["put", "delete"],
                "key_exprs": ["imitate/*/up/*"],
            },
        ],
        "subjects": [{ "id": "every-remote-host" }],
        "policies": [{
            "rules": [
                "nothing-down-from-hosts",
                "no-answers-from-hosts",
                "no-queries-to-hosts",
                "no-up-to-hosts",
            ],
            "subjects": ["every-remote-host"],
        }],
    })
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
    if req.host_name.chars().count() > MAX_HOST_NAME || req.host_name.chars().any(char::is_control)
    {
        why.push(format!(
            "a host name is at most {MAX_HOST_NAME} printable characters"
        ));
    }
    if h.hosts.len() >= MAX_HOSTS {
        why.push(format!("the run has {MAX_HOSTS} hosts joined, its most"));
    }
    let index_base = if why.is_empty() {
        h.take_indices(req.actors)
    } else {
        None
    };
    if why.is_empty() && index_base.is_none() {
        why.push(format!(
            "the run has room for {} more actor(s) together, not {} (at most {max} in all)",
            h.room(),
            req.actors
        ));
    }
    let host = h.next_host;
    let next_host = host.checked_add(1);
    if why.is_empty() && next_host.is_none() {
        why.push("the run has given out every host number".into());
    }
    let (Some(index_base), Some(next_host), true) = (index_base, next_host, why.is_empty()) else {
        if let Some(first) = index_base {
            h.give_back(first..first + req.actors);
        }
        h.refused += 1;
        // The name is the far host's: printed escaped, and cut.
        let name: String = req.host_name.chars().take(MAX_HOST_NAME).collect();
        let why = format!(
            "run {} refused host {}: {}",
            info.name,
            name.escape_debug(),
            why.join("; ")
        );
        warn!("{why}");
        (say)(&why);
        return Err(why);
    };
    h.next_host = next_host;
    h.joined += 1;
    h.resend = true;
    let token: Token = rand::random();
    h.hosts.insert(
        host,
        HostState {
            name: req.host_name.clone(),
            token,
            last_seen: Instant::now(),
            nodes: Vec::new(),
            actors: index_base..index_base + req.actors,
            labellers: req.labellers,
            consumed: 0,
            acked: 0,
            queued_frames: 0,
            queued_bytes: 0,
            gaps: frames::Gaps::default(),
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
        token,
        index_base,
        now_ns: imitate_protocol::messages::monotonic_ns(),
        epoch: info.epoch,
    })
}

fn write_dictionary(path: &std::path::Path, secret: &str) -> Result<(), BridgeError> {
    let _ = std::fs::remove_file(path);
    crate::write_owner_only(path, &format!("{USER}:{secret}"))
}

/// The sending thread: the run's control, weights and grants, and this host's node
/// list every heartbeat, down to every joined host. True when the run ended.
fn send_down<S: Service>(
    ns: &Namespace,
    schema: Schema,
    shutdown: Shutdown,
    down: &Sequenced,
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
            down.put(
                frames::attachment(frames::DOWN_CONTROL, 0, &frames::NO_TOKEN, &c),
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
            down.put(
                frames::attachment(frames::DOWN_WEIGHTS, 0, &frames::NO_TOKEN, &h),
                bytes.clone(),
            )?;
            latest_weights = Some((h, bytes));
        }
        let mut gs: Vec<Grant> = Vec::new();
        grants.drain(|g| gs.push(g))?;
        for g in gs {
            down.put(
                frames::attachment(frames::DOWN_GRANT, 0, &frames::NO_TOKEN, &g),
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
            down.put(
                frames::bare(frames::DOWN_ROSTER, 0, &frames::NO_TOKEN, &[]),
                json,
            )?;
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
    down: &Sequenced,
    control: Option<&RoundCommand>,
    weights: Option<&(WeightsHeader, Vec<u8>)>,
) -> Result<(), BridgeError> {
    if let Some(c) = control {
        down.put(
            frames::attachment(frames::DOWN_CONTROL, 0, &frames::NO_TOKEN, c),
            Vec::new(),
        )?;
    }
    if let Some((h, bytes)) = weights {
        down.put(
            frames::attachment(frames::DOWN_WEIGHTS, 0, &frames::NO_TOKEN, h),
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
    down: &Sequenced,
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
        finite: obs_dim + act_dim,
    };
    let peers = wire.peers_sender()?;
    peers.send(Vouch::default())?;
    let mut summary = ServeSummary::default();
    let mut floats = Vec::new();
    let mut tick = Instant::now();
    let mut vouch_dirty = false;
    // This host's nodes, listed at most once a heartbeat (every joined host's node list
    // asks, each heartbeat: a listing reads iceoryx2's node folder).
    let listed: std::cell::RefCell<(Option<Instant>, Vec<u64>)> = Default::default();
    let local = || {
        let mut l = listed.borrow_mut();
        if l.0.is_none_or(|t| t.elapsed() >= HEARTBEAT) {
            *l = (
                Some(Instant::now()),
                wire.local_nodes().into_iter().map(|(i, _)| i).collect(),
            );
        }
        l.1.clone()
    };
    loop {
        if done.load(Ordering::SeqCst) || shutdown.requested() {
            summary.stopped = shutdown.cause();
            count_frames(&mut summary, hosts);
            return Ok(summary);
        }
        let mut next = next_frame(rx)?;
        while let Some(f) = next.take() {
            // The lock is held only in this block: `say_dropped` below takes it again.
            {
                let mut h = lock(hosts);
                if !h.take(&f) {
                    // Its host left, was lost or dropped since the frame arrived.
                } else if let Some(why) = h.misbehaviour(&f, info.on_policy) {
                    h.drop_host(f.host, why);
                } else if !is_own(&f, &h) {
                    // Rows or reports of a node this host did not list (another host's, or
                    // one it may not run): dropped, but counted against its window.
                    summary.foreign_frames += 1;
                    warn_foreign(&f, summary.foreign_frames);
                    if f.tag != frames::UP_REPORT
                        && let Some(ack) = h.consumed(f.host)
                    {
                        drop(h);
                        down.put(ack, Vec::new())?;
                    }
                } else {
                    drop(h);
                    let data = match republish(&f, &senders, &mut floats, &mut summary) {
                        Ok(Ok(d)) => d,
                        Ok(Err(why)) => {
                            lock(hosts).drop_host(f.host, why);
                            vouch_dirty = true;
                            false
                        }
                        Err(_) if shutdown.requested() => {
                            summary.stopped = shutdown.cause();
                            count_frames(&mut summary, hosts);
                            return Ok(summary);
                        }
                        Err(e) => {
                            // A frame this host's services cannot take: the host goes, the
                            // bridge (and every other host) stays.
                            lock(hosts).drop_host(
                                f.host,
                                format!("its message could not be republished here: {e}"),
                            );
                            vouch_dirty = true;
                            false
                        }
                    };
                    let mut h = lock(hosts);
                    vouch_dirty |= h.membership(&f, local, opts.say);
                    if data && let Some(ack) = h.consumed(f.host) {
                        drop(h);
                        down.put(ack, Vec::new())?;
                    }
                }
            }
            vouch_dirty |= say_dropped(hosts, opts.say, &mut summary);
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
            say_dropped(hosts, opts.say, &mut summary);
            // Republished every heartbeat: a role that subscribes later gets it as history.
            let v = lock(hosts).vouch();
            peers.send(v)?;
        }
    }
}

/// Whether a row batch or report of host `f.host` is of a node that host listed (other
/// frames are no node's).
fn is_own(f: &Frame, h: &Hosts) -> bool {
    let incarnation = match f.tag {
        frames::UP_ROWS | frames::UP_LABELLED => f.header::<BatchHeader>().map(|b| b.incarnation),
        frames::UP_REPORT => f.header::<ActorReport>().map(|r| r.incarnation),
        _ => return true,
    };
    incarnation.is_some_and(|i| h.owns(f.host, i))
}

/// Warns of the first frame of a node that is not its host's, then of every 1000th.
fn warn_foreign(f: &Frame, count: u64) {
    if count == 1 || count.is_multiple_of(1000) {
        warn!(
            host = f.host,
            "dropped rows or a report of a node that host did not list ({count} so far)"
        );
    }
}

/// Says which hosts were dropped for misbehaving since it last looked; true if any were.
fn say_dropped(hosts: &Mutex<Hosts>, say: fn(&str), summary: &mut ServeSummary) -> bool {
    let dropped = std::mem::take(&mut lock(hosts).dropped);
    for (n, name, why) in &dropped {
        let line = format!(
            "dropped host {n} ({name}): {why}; its actors' blocks are handed out again, and \
             it may join again"
        );
        warn!("{line}");
        say(&line);
    }
    summary.dropped += dropped.len() as u32;
    !dropped.is_empty()
}

/// Copies the counts of frames dropped unread into the summary.
fn count_frames(summary: &mut ServeSummary, hosts: &Mutex<Hosts>) {
    let h = lock(hosts);
    summary.unknown_frames = h.unknown_frames;
    summary.forged_frames = h.forged_frames;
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
/// floats that are its header's rows of `stride`, the first `finite` of each finite (an
/// honest actor never sends others), or no payload on a marker or hello.
fn check_batch(
    h: &BatchHeader,
    payload_bytes: usize,
    floats: &[f32],
    stride: usize,
    finite: usize,
) -> Result<(), BadBatch> {
    let length = BadBatch::Length {
        rows: h.rows,
        numbers: floats.len(),
    };
    if !payload_bytes.is_multiple_of(4) {
        Err(length)
    } else if h.kind == batch_kind::ROWS {
        check_rows(h.rows, floats, stride, finite)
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
    /// rows of them, their first `finite` numbers (observation and action) finite.
    row_stride: usize,
    labelled_stride: usize,
    finite: usize,
}

/// Acknowledges to each host what it has had republished since the last acknowledgement.
fn acknowledge(down: &Sequenced, hosts: &Mutex<Hosts>) -> Result<(), BridgeError> {
    let acks = lock(hosts).unacknowledged();
    for (n, c) in acks {
        down.put(
            frames::bare(frames::DOWN_ACK, n, &frames::NO_TOKEN, &c.to_le_bytes()),
            Vec::new(),
        )?;
    }
    Ok(())
}

/// Republishes one message of a joined host: true for a data message (counted against
/// the host's credit window), or why the host is dropped (a batch that is not whole,
/// finite rows of the run's layout: no honest host sends one; nothing of it goes on, and
/// its attempt goes with the host's nodes, so its block is done again without a
/// refusal counted against the block).
fn republish<S: Service>(
    f: &Frame,
    UpSenders {
        rows,
        labelled,
        reports,
        row_stride,
        labelled_stride,
        finite,
    }: &UpSenders<S>,
    floats: &mut Vec<f32>,
    summary: &mut ServeSummary,
) -> Result<Result<bool, String>, BridgeError> {
    match f.tag {
        frames::UP_ROWS | frames::UP_LABELLED => {
            let Some(h) = f.header::<BatchHeader>() else {
                return Ok(Ok(true));
            };
            f.floats(floats);
            let (to, stride) = if f.tag == frames::UP_ROWS {
                (rows, *row_stride)
            } else {
                (labelled, *labelled_stride)
            };
            if let Err(why) = check_batch(&h, f.payload.len(), floats, stride, *finite) {
                summary.refused_batches += 1;
                return Ok(Err(format!(
                    "it sent a batch that is not rows of the run (actor-{}, claim {}): {why}",
                    h.actor, h.claim
                )));
            }
            to.send(h, floats)?;
            summary.batches_in += 1;
            summary.rows_in += (floats.len() / stride) as u64;
            Ok(Ok(true))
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
            Ok(Ok(false))
        }
        _ => Ok(Ok(false)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Build;

    fn run_info() -> RunInfo {
        RunInfo {
            run_id: "r".into(),
            name: "n".into(),
            build: Build::here("0.1.0", "portable"),
            config_toml: String::new(),
            schema: "s".into(),
            on_policy: false,
            epoch: 1,
            boot_id: String::new(),
        }
    }

    fn request(name: &str, actors: u32, labellers: u32) -> Option<JoinRequest> {
        Some(JoinRequest {
            build: Build::here("0.1.0", "portable"),
            schema: "s".into(),
            host_name: name.into(),
            actors,
            labellers,
        })
    }

    fn roster(host: u32, token: &Token, nodes: &[(u64, &str)]) -> Frame {
        let r = Roster {
            nodes: nodes.iter().map(|(i, n)| (*i, n.to_string())).collect(),
            ..Default::default()
        };
        let att = frames::bare(frames::UP_ROSTER, host, token, &[]);
        Frame::parse(&att, serde_json::to_vec(&r).unwrap()).unwrap()
    }

    fn batch(tag: u8, host: u32, token: &Token, incarnation: u64) -> Frame {
        let h = BatchHeader {
            kind: batch_kind::ROWS,
            incarnation,
            ..Default::default()
        };
        Frame::parse(&frames::attachment(tag, host, token, &h), Vec::new()).unwrap()
    }

    /// Frames of a joined host are numbered: one skipped (lost with a broken link) drops
    /// the host, as its rows and credit would never be complete.
    #[test]
    fn a_host_whose_frames_skip_a_number_is_dropped() {
        let hosts = Mutex::new(Hosts::new(32));
        let a = admit(&hosts, &run_info(), request("a", 1, 0), |_| {}).unwrap();
        let mut h = lock(&hosts);
        for seq in 0..3 {
            assert_eq!(h.arrive(a.host, &a.token, seq, 1), Arrival::Queued);
        }
        assert_eq!(h.arrive(a.host, &a.token, 4, 1), Arrival::Gap);
        assert!(
            h.dropped[0].2.contains("frame 3 never came"),
            "{:?}",
            h.dropped
        );
        assert_eq!(h.arrive(a.host, &a.token, 5, 1), Arrival::Unknown);
    }

    /// Review finding 6: admission arithmetic cannot wrap (a request for u32::MAX actors
    /// is refused, not admitted below the cap), joins are capped, and a leaving host's
    /// actor indices are given to the next host that fits.
    #[test]
    fn admission_checks_its_arithmetic_caps_hosts_and_reclaims_indices() {
        let max = imitate_protocol::MAX_ACTORS as u32;
        let hosts = Mutex::new(Hosts::new(max - 8));
        let info = run_info();
        let admit = |name, actors| admit(&hosts, &info, request(name, actors, 0), |_| {});
        let e = admit("wrap", u32::MAX).unwrap_err();
        assert!(e.contains("room for 8 more"), "{e}");
        let a = admit("a", 4).unwrap();
        let b = admit("b", 4).unwrap();
        assert_eq!((a.index_base, b.index_base), (max - 8, max - 4));
        assert_ne!(a.token, b.token);
        assert!(admit("c", 1).unwrap_err().contains("room for 0 more"));
        // Host a leaves: its four indices go to the next host.
        let leave = Frame::parse(
            &frames::bare(frames::UP_LEAVE, a.host, &a.token, &[]),
            vec![],
        );
        assert!(lock(&hosts).membership(&leave.unwrap(), Vec::new, |_| {}));
        let c = admit("c", 3).unwrap();
        assert_eq!(c.index_base, max - 8);
        assert_eq!(lock(&hosts).room(), 1);
        // Hosts, at most MAX_HOSTS; names printable and short.
        let many = Mutex::new(Hosts::new(0));
        for i in 0..MAX_HOSTS {
            admit_ok(&many, &info, &format!("h{i}"));
        }
        let e = self::admit(&many, &info, request("one-more", 0, 0), |_| {}).unwrap_err();
        assert!(e.contains("64 hosts joined"), "{e}");
        let e = admit("\u{1b}[2Jevil", 1).unwrap_err();
        assert!(e.contains("printable") && e.contains("\\u{1b}"), "{e}");
        assert_eq!(lock(&hosts).room(), 1, "a refused join takes no indices");
    }

    fn admit_ok(hosts: &Mutex<Hosts>, info: &RunInfo, name: &str) {
        admit(hosts, info, request(name, 0, 0), |_| {}).unwrap();
    }

    /// Review finding 2: a frame is queued only with its host's token (a forged leave is
    /// dropped unread, and its host stays), a host flooding past its share is dropped,
    /// labelled rows from a host without labellers drop it, and a host's list may name
    /// only its own actors and labellers, never a node another host listed.
    #[test]
    fn frames_must_carry_their_hosts_token_and_be_of_its_own_nodes() {
        let hosts = Mutex::new(Hosts::new(32));
        let info = run_info();
        let a = admit(&hosts, &info, request("a", 2, 0), |_| {}).unwrap();
        let b = admit(&hosts, &info, request("b", 1, 1), |_| {}).unwrap();
        let mut h = lock(&hosts);
        assert_eq!(h.arrive(9, &a.token, 0, 0), Arrival::Unknown);
        assert_eq!(h.arrive(a.host, &b.token, 0, 0), Arrival::Forged);
        assert_eq!(h.arrive(a.host, &frames::NO_TOKEN, 0, 0), Arrival::Forged);
        assert!(
            h.hosts.contains_key(&a.host),
            "a forged frame does not touch its host"
        );
        assert_eq!((h.unknown_frames, h.forged_frames), (1, 2));
        // Host a lists its two actors, and host b's actor and the learner: only its own.
        let ra = roster(
            a.host,
            &a.token,
            &[
                (1, "actor-32"),
                (2, "actor-33"),
                (3, "actor-34"),
                (4, "learner"),
            ],
        );
        assert!(h.membership(&ra, Vec::new, |_| {}));
        assert_eq!(h.hosts[&a.host].nodes.len(), 2);
        // Host b lists its actor, its labeller, and host a's node 1 and a local node 7.
        let rb = roster(
            b.host,
            &b.token,
            &[
                (5, "actor-34"),
                (6, "expert"),
                (1, "actor-34"),
                (7, "actor-34"),
            ],
        );
        assert!(h.membership(&rb, || vec![7], |_| {}));
        let own: Vec<u64> = h.hosts[&b.host].nodes.iter().map(|n| n.0).collect();
        assert_eq!(own, [5, 6]);
        assert!(h.owns(a.host, 1) && !h.owns(b.host, 1) && h.owns(b.host, 5));
        assert!(is_own(&batch(frames::UP_ROWS, a.host, &a.token, 1), &h));
        assert!(!is_own(&batch(frames::UP_ROWS, a.host, &a.token, 5), &h));
        // Rows to label from a host with labellers, labelled rows from one without.
        let why = h.misbehaviour(&batch(frames::UP_LABELLED, a.host, &a.token, 1), false);
        assert!(why.unwrap().contains("declared no labellers"));
        assert!(
            h.misbehaviour(&batch(frames::UP_ROWS, b.host, &b.token, 5), false)
                .is_some()
        );
        assert!(
            h.misbehaviour(&batch(frames::UP_LABELLED, b.host, &b.token, 5), false)
                .is_none()
        );
        assert!(
            h.misbehaviour(&batch(frames::UP_ROWS, a.host, &a.token, 1), false)
                .is_none()
        );
        let odd = Frame::parse(
            &frames::bare(frames::UP_ROWS, a.host, &a.token, &[1, 2]),
            vec![],
        );
        assert!(
            h.misbehaviour(&odd.unwrap(), false)
                .unwrap()
                .contains("header")
        );
        // A flood: host a's share fills, and it is dropped (its nodes no longer vouched for).
        for seq in 0..MAX_QUEUED_FRAMES as u64 {
            assert_eq!(h.arrive(a.host, &a.token, seq, 10), Arrival::Queued);
        }
        let next = MAX_QUEUED_FRAMES as u64;
        assert_eq!(h.arrive(a.host, &a.token, next, 10), Arrival::Flood);
        assert!(!h.hosts.contains_key(&a.host) && !h.owns(a.host, 1));
        assert_eq!(h.dropped.len(), 1);
        assert_eq!(h.arrive(a.host, &a.token, next + 1, 10), Arrival::Unknown);
        assert_eq!(h.vouch().count, 2, "host b's two nodes only");
        // One huge frame is a flood too.
        assert_eq!(
            h.arrive(b.host, &b.token, 0, MAX_QUEUED_BYTES + 1),
            Arrival::Flood
        );
    }

    /// What a joined host sends is checked before its rows reach this host's services: a
    /// header counting rows its payload does not hold (which panicked the learner), a
    /// torn float, rows on a marker, a NaN or infinity in an observation or action (not
    /// in the columns after them). Batches larger than the batch size pass (an actor's
    /// batch grows).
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
        assert_eq!(check_batch(&rows(2), 24, &two, 3, 2), Ok(()));
        assert_eq!(check_batch(&marker, 0, &[], 3, 2), Ok(()));
        assert_eq!(check_batch(&rows(1000), 24, &two, 3, 2), length(1000, 6));
        assert_eq!(
            check_batch(&rows(u32::MAX), 24, &two, 3, 2),
            length(u32::MAX, 6)
        );
        assert_eq!(check_batch(&rows(2), 26, &two, 3, 2), length(2, 6));
        assert_eq!(check_batch(&marker, 24, &two, 3, 2), length(0, 6));
        let nan = [1.0, f32::NAN, 0.0];
        let not_finite = Err(BadBatch::NotFinite { row: 0 });
        assert_eq!(check_batch(&rows(1), 12, &nan, 3, 2), not_finite);
        let inf = [f32::INFINITY, 1.0, 0.0];
        assert_eq!(check_batch(&rows(1), 12, &inf, 3, 2), not_finite);
        let later = [1.0, 2.0, f32::NAN];
        assert_eq!(check_batch(&rows(1), 12, &later, 3, 2), Ok(()));
    }
}
