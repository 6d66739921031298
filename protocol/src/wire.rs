//! One role's iceoryx2 node and ports.
//!
//! Every data service is opened through one function per payload shape with the QoS of
//! the table in the crate docs, and with the run's [`Schema`] as required attributes;
//! a mismatch is reported with both sides. Each process has one wake-up listener
//! (`wake/<role>`); every [`Sender`] notifies its consumers' wake-up service after a send,
//! so a role sleeps in exactly one place ([`Wire::wait`]) until something arrives.

use std::cell::RefCell;
use std::fmt::Debug;
use std::time::Duration;

use iceoryx2::port::{BackpressureAction, BackpressureInfo};

use iceoryx2::node::NodeView;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use iceoryx2::service::Service;
use iceoryx2::service::builder::publish_subscribe::{
    PublishSubscribeOpenError, PublishSubscribeOpenOrCreateError,
};
use iceoryx2::service::messaging_pattern::MessagingPattern;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory;

use crate::messages::{ActorReport, BatchHeader, Grant, RoundCommand, Vouch, WeightsHeader};
use crate::{Namespace, Schema, Shutdown, StopCause};

#[derive(Debug, thiserror::Error)]
pub enum WireError {
    #[error("{0}")]
    SchemaMismatch(Box<SchemaMismatch>),
    #[error("{role}: cannot open service `{service}`: {message}")]
    Service {
        role: String,
        service: String,
        message: String,
    },
    #[error("{role}: iceoryx2 {what} failed: {message}")]
    Ipc {
        role: String,
        what: &'static str,
        message: String,
    },
    /// The role must stop ([`Shutdown`]): a send gave up or a wait returned for it.
    #[error("{role}: {cause}")]
    Stopped { role: String, cause: StopCause },
}

impl WireError {
    /// Why the role stops, when this error only says that it must.
    pub fn stop_cause(&self) -> Option<&StopCause> {
        match self {
            WireError::Stopped { cause, .. } => Some(cause),
            _ => None,
        }
    }
}

/// A peer whose service has other schema attributes than this role's (boxed in
/// [`WireError`]: it is rare, and large).
#[derive(Debug, thiserror::Error)]
#[error(
    "{role}: service `{service}` of this run has another schema.\n  \
     the run has:  {theirs}\n  this {role} has: {ours}\n  \
     differing: {diff}. Start every role of a run from the same config."
)]
pub struct SchemaMismatch {
    pub role: String,
    pub service: String,
    pub ours: String,
    pub theirs: String,
    pub diff: String,
}

/// Which role a process plays (used in node names and messages).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    Learner,
    /// Labeller `m` of `expert.processes`: it labels the rows of blocks `b` with
    /// `b % processes == m`.
    Labeller(u32),
    Actor(u32),
    /// A host's bridge (`imitate-bridge`): the node that publishes what arrives from
    /// the other hosts, and vouches for their live nodes on `peers`.
    Bridge,
    /// The bridge's second node: it reads the services that leave this host.
    BridgeOut,
}

impl Role {
    /// The node's name: `learner`, `expert` (labeller 0), `expert-m`, `actor-i`.
    pub fn name(&self) -> String {
        match self {
            Role::Learner => "learner".into(),
            Role::Labeller(0) => "expert".into(),
            Role::Labeller(m) => format!("expert-{m}"),
            Role::Actor(i) => format!("actor-{i}"),
            Role::Bridge => BRIDGE_NODE.into(),
            Role::BridgeOut => "bridge-out".into(),
        }
    }

    fn wake_service(&self) -> &'static str {
        match self {
            Role::Learner => WAKE_LEARNER,
            Role::Labeller(_) => WAKE_LABELLER,
            Role::Actor(_) => WAKE_ACTORS,
            Role::Bridge | Role::BridgeOut => WAKE_BRIDGE,
        }
    }
}

const WAKE_LEARNER: &str = "wake/learner";
const WAKE_LABELLER: &str = "wake/labeller";
const WAKE_ACTORS: &str = "wake/actors";
const WAKE_BRIDGE: &str = "wake/bridge";
/// The node name whose life makes the vouches on `peers` count.
const BRIDGE_NODE: &str = "bridge";

/// Most actors one run may have.
pub const MAX_ACTORS: usize = 64;
const MAX_NODES: usize = MAX_ACTORS + 16;

/// QoS of one pub/sub service.
struct ChannelSpec {
    name: &'static str,
    safe_overflow: bool,
    buffer: usize,
    history: usize,
    publishers: usize,
    subscribers: usize,
}

const TRANSITIONS: ChannelSpec = ChannelSpec {
    name: "transitions",
    safe_overflow: false,
    buffer: 64,
    history: 0,
    publishers: MAX_ACTORS + 2,
    subscribers: 12,
};
const LABELLED: ChannelSpec = ChannelSpec {
    name: "labelled",
    safe_overflow: false,
    buffer: 64,
    history: 0,
    publishers: 12,
    subscribers: 4,
};
const WEIGHTS: ChannelSpec = ChannelSpec {
    name: "weights",
    safe_overflow: true,
    buffer: 1,
    history: 1,
    publishers: 1,
    subscribers: MAX_ACTORS + 2,
};
const CONTROL: ChannelSpec = ChannelSpec {
    name: "control",
    safe_overflow: true,
    buffer: 4,
    history: 1,
    publishers: 1,
    subscribers: MAX_ACTORS + 8,
};
const REPORTS: ChannelSpec = ChannelSpec {
    name: "reports",
    safe_overflow: false,
    buffer: 1024,
    history: 0,
    publishers: MAX_ACTORS + 2,
    subscribers: 4,
};

/// The remote nodes a bridge vouches for (history 1: the newest list is the truth).
const PEERS: ChannelSpec = ChannelSpec {
    name: "peers",
    safe_overflow: true,
    buffer: 2,
    history: 1,
    publishers: 1,
    subscribers: MAX_NODES,
};

const GRANTS: ChannelSpec = ChannelSpec {
    name: "grants",
    // Every actor reads every grant (each takes those addressed to it): a stopped actor
    // must not hold the learner up, so the oldest grants make way; a lost grant is only
    // a claim that stays unanswered, which the learner's backups cover.
    safe_overflow: true,
    buffer: 1024,
    history: 0,
    publishers: 1,
    subscribers: MAX_ACTORS + 2,
};

/// What [`Wire::wait`] saw.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WaitOutcome {
    /// Something was sent to this role (check the receivers).
    Woken,
    /// The timeout passed with nothing sent.
    TimedOut,
    /// The role must stop (see [`Wire::shutdown`] for why).
    Stop,
}

/// A publisher and the notifiers of the roles that consume it.
pub struct Sender<
    S: Service,
    P: Debug + IceoryxSend + ?Sized + 'static,
    H: Debug + ZeroCopySend + 'static,
> {
    publisher: Publisher<S, P, H>,
    notifiers: Vec<Notifier<S>>,
    role: String,
    service: &'static str,
    shutdown: Shutdown,
}

/// A subscriber; its role's wake-up listener lives in the [`Wire`].
pub struct Receiver<
    S: Service,
    P: Debug + IceoryxSend + ?Sized + 'static,
    H: Debug + ZeroCopySend + 'static,
> {
    subscriber: Subscriber<S, P, H>,
    role: String,
    service: &'static str,
}

/// A role's connection to its run, over iceoryx2 service type `S`: `ipc::Service` between
/// processes, `local::Service` between threads of one process. The role loops are generic
/// over it, so the same loop runs as a process and in an in-process test.
pub struct Wire<S: Service> {
    node: Node<S>,
    schema: Schema,
    role: Role,
    listener: Listener<S>,
    shutdown: Shutdown,
    /// Peers whose departure stops this role (checked when a wait times out).
    watched: RefCell<Vec<String>>,
    /// `peers`, opened at the first liveness question, and the newest vouch read there.
    vouches: RefCell<Option<Receiver<S, Vouch, ()>>>,
    vouched: RefCell<Box<Vouch>>,
    /// Whether a vouch has arrived since this role subscribed.
    vouch_seen: std::cell::Cell<bool>,
}

/// How long a role waits for its first vouch once it sees a bridge (it is republished
/// every 100 ms).
const VOUCH_WAIT: Duration = Duration::from_millis(500);

/// How long a publisher waits for a consumer whose buffer stays full before it fails.
const STALL_LIMIT: Duration = Duration::from_secs(60);

/// Data publishers block while a consumer is full (rows are never dropped on the wire),
/// but not forever: a stop of the role, or a consumer stalled past [`STALL_LIMIT`], makes
/// the send fail instead, so every role can still shut down.
fn backpressure(
    shutdown: Shutdown,
) -> impl Fn(&BackpressureInfo) -> BackpressureAction + Send + 'static {
    move |info| {
        if shutdown.requested() || info.elapsed_time > STALL_LIMIT {
            BackpressureAction::DiscardDataAndFail
        } else {
            BackpressureAction::Retry
        }
    }
}

fn ipc_err(role: &Role, what: &'static str, e: impl std::fmt::Display) -> WireError {
    WireError::Ipc {
        role: role.name(),
        what,
        message: e.to_string(),
    }
}

impl<S: Service> Wire<S> {
    /// Joins the run of namespace `ns` as `role`, speaking `schema`; the role stops when
    /// `shutdown` says so.
    pub fn connect(
        ns: &Namespace,
        schema: Schema,
        role: Role,
        shutdown: Shutdown,
    ) -> Result<Self, WireError> {
        let cfg = ns.config().map_err(|m| ipc_err(&role, "config", m))?;
        Namespace::check_shared_folders().map_err(|m| ipc_err(&role, "setup", m))?;
        let node_name: NodeName = role
            .name()
            .as_str()
            .try_into()
            .map_err(|e| ipc_err(&role, "node name", format!("{e:?}")))?;
        // Signals belong to the Shutdown (`crate::signals`), never to iceoryx2's node.
        let node = NodeBuilder::new()
            .name(&node_name)
            .config(&cfg)
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<S>()
            .map_err(|e| ipc_err(&role, "node creation", e))?;
        let listener = open_event(&node, &role, role.wake_service())?
            .listener_builder()
            .create()
            .map_err(|e| ipc_err(&role, "listener creation", e))?;
        let wire = Self {
            node,
            schema,
            role,
            listener,
            shutdown,
            watched: RefCell::new(Vec::new()),
            vouches: RefCell::new(None),
            vouched: RefCell::new(Box::default()),
            vouch_seen: std::cell::Cell::new(false),
        };
        if !matches!(role, Role::Bridge | Role::BridgeOut) {
            wire.open_vouches();
        }
        // The node has created the namespace's management segment (world-writable as
        // iceoryx2 makes it) if no node had yet: every node, the bridge's too, fixes it.
        ns.make_owner_only();
        Ok(wire)
    }

    pub fn role(&self) -> Role {
        self.role
    }

    pub fn schema(&self) -> &Schema {
        &self.schema
    }

    /// The handle that decides when this role stops.
    pub fn shutdown(&self) -> &Shutdown {
        &self.shutdown
    }

    /// True once the role must stop (the cause stays).
    pub fn stop_requested(&self) -> bool {
        self.shutdown.requested()
    }

    /// The error that says this role stops, with the recorded cause.
    pub fn stopped(&self) -> WireError {
        WireError::Stopped {
            role: self.role.name(),
            cause: self.shutdown.cause().unwrap_or(StopCause::Requested),
        }
    }

    /// From now on, `peer` leaving the run (its node gone, found when a wait times out)
    /// stops this role with [`StopCause::PeerGone`].
    pub fn watch(&self, peer: Role) {
        let name = peer.name();
        let mut w = self.watched.borrow_mut();
        if !w.contains(&name) {
            w.push(name);
        }
    }

    /// This role's node as a number: the iceoryx2 node id folded to 64 bits. A role that
    /// is restarted has another, so peers tell its two lives apart.
    pub fn incarnation(&self) -> u64 {
        fold_node_id(self.node.id().value())
    }

    /// The live nodes of this host's namespace: (incarnation, node name).
    pub fn local_nodes(&self) -> Vec<(u64, String)> {
        let mut nodes = Vec::new();
        let _ = Node::<S>::list(self.node.config(), |state| {
            if let NodeState::Alive(view) = &state {
                let name = view
                    .details()
                    .as_ref()
                    .map(|d| d.name().as_str().to_owned())
                    .unwrap_or_default();
                nodes.push((fold_node_id(view.id().value()), name));
            }
            CallbackProgression::Continue
        });
        nodes
    }

    /// The live nodes of the run: this host's, and, while this host's bridge lives, the
    /// other hosts' nodes it vouches for on `peers` (a run on one host has none).
    fn run_nodes(&self) -> Vec<(u64, String)> {
        let mut nodes = self.local_nodes();
        if nodes.iter().any(|(_, n)| n == BRIDGE_NODE) {
            self.open_vouches();
            if let Some(r) = self.vouches.borrow().as_ref() {
                let mut latest = self.vouched.borrow_mut();
                let mut seen = self.vouch_seen.get();
                // A subscriber gets the newest vouch at the bridge's next send (every
                // heartbeat): until it has one, this role cannot tell who lives elsewhere.
                let deadline = std::time::Instant::now() + VOUCH_WAIT;
                loop {
                    let _ = r.drain(|v| {
                        **latest = v;
                        seen = true;
                    });
                    if seen || std::time::Instant::now() > deadline {
                        break;
                    }
                    std::thread::sleep(Duration::from_millis(5));
                }
                self.vouch_seen.set(seen);
                nodes.extend(
                    latest
                        .nodes()
                        .iter()
                        .map(|v| (v.incarnation, v.name().to_owned())),
                );
            }
        }
        nodes
    }

    /// Subscribes to `peers` (once): at connect, so the bridge's vouches reach this role
    /// before it first asks who is alive.
    fn open_vouches(&self) {
        if self.vouches.borrow().is_none()
            && let Ok(r) = self.fixed_receiver::<Vouch>(&PEERS)
        {
            *self.vouches.borrow_mut() = Some(r);
        }
    }

    /// The incarnations ([`Wire::incarnation`]) of the live nodes of this run, on this
    /// host and (through its bridge) on the others.
    pub fn live_incarnations(&self) -> Vec<u64> {
        self.run_nodes().into_iter().map(|(i, _)| i).collect()
    }

    /// Names of the live nodes of this run (every role's node is named after its role).
    pub fn live_peers(&self) -> Vec<String> {
        self.run_nodes()
            .into_iter()
            .map(|(_, n)| n)
            .filter(|n| !n.is_empty())
            .collect()
    }

    /// Sleeps until something is sent to this role, `timeout` passes, or the role must
    /// stop. A timeout is when watched peers are checked: one that is gone stops the role.
    pub fn wait(&self, timeout: Duration) -> WaitOutcome {
        if self.stop_requested() {
            return WaitOutcome::Stop;
        }
        let woken = self.listener.timed_wait(|_| {}, timeout);
        if self.stop_requested() {
            return WaitOutcome::Stop;
        }
        match woken {
            Ok(0) => {
                if !self.watched.borrow().is_empty() {
                    let live = self.live_peers();
                    let gone = self
                        .watched
                        .borrow()
                        .iter()
                        .find(|w| !live.contains(w))
                        .cloned();
                    if let Some(peer) = gone {
                        self.shutdown.stop(StopCause::PeerGone(peer));
                        return WaitOutcome::Stop;
                    }
                }
                WaitOutcome::TimedOut
            }
            Ok(_) => WaitOutcome::Woken,
            // An interrupted wait (a signal) is followed by the stop check on the next call.
            Err(_) => WaitOutcome::TimedOut,
        }
    }

    fn notifiers(&self, consumers: &[&'static str]) -> Result<Vec<Notifier<S>>, WireError> {
        consumers
            .iter()
            .map(|c| {
                open_event(&self.node, &self.role, c)?
                    .notifier_builder()
                    .create()
                    .map_err(|e| ipc_err(&self.role, "notifier creation", e))
            })
            .collect()
    }

    fn open_slice<T: Debug + ZeroCopySend + Copy + 'static, H: Debug + ZeroCopySend + 'static>(
        &self,
        spec: &ChannelSpec,
    ) -> Result<PortFactory<S, [T], H>, WireError> {
        let name = service_name(&self.role, spec.name)?;
        let verifier = self.verifier()?;
        let result = self
            .node
            .service_builder(&name)
            .publish_subscribe::<[T]>()
            .user_header::<H>()
            .enable_safe_overflow(spec.safe_overflow)
            .subscriber_max_buffer_size(spec.buffer)
            .history_size(spec.history)
            .max_publishers(spec.publishers)
            .max_subscribers(spec.subscribers)
            .max_nodes(MAX_NODES)
            .open_or_create_with_attributes(&verifier);
        result.map_err(|e| self.open_error(spec.name, &name, e))
    }

    fn open_fixed<T: Debug + ZeroCopySend + Copy + 'static>(
        &self,
        spec: &ChannelSpec,
    ) -> Result<PortFactory<S, T, ()>, WireError> {
        let name = service_name(&self.role, spec.name)?;
        let verifier = self.verifier()?;
        let result = self
            .node
            .service_builder(&name)
            .publish_subscribe::<T>()
            .enable_safe_overflow(spec.safe_overflow)
            .subscriber_max_buffer_size(spec.buffer)
            .history_size(spec.history)
            .max_publishers(spec.publishers)
            .max_subscribers(spec.subscribers)
            .max_nodes(MAX_NODES)
            .open_or_create_with_attributes(&verifier);
        result.map_err(|e| self.open_error(spec.name, &name, e))
    }

    fn verifier(&self) -> Result<AttributeVerifier, WireError> {
        self.schema
            .verifier()
            .map_err(|m| ipc_err(&self.role, "attributes", m))
    }

    /// Turns an open failure into a message; for an attribute mismatch, reads the
    /// existing service's attributes so both sides are named.
    fn open_error(
        &self,
        service: &'static str,
        name: &ServiceName,
        e: PublishSubscribeOpenOrCreateError,
    ) -> WireError {
        use PublishSubscribeOpenError as O;
        let role = self.role.name();
        match e {
            PublishSubscribeOpenOrCreateError::PublishSubscribeOpenError(
                O::IncompatibleAttributes,
            ) => {
                let details =
                    S::details(name, self.node.config(), MessagingPattern::PublishSubscribe);
                let theirs: Vec<(String, String)> = details
                    .ok()
                    .flatten()
                    .map(|d| {
                        d.static_details
                            .attributes()
                            .iter()
                            .map(|a| (a.key().to_string(), a.value().to_string()))
                            .collect()
                    })
                    .unwrap_or_default();
                WireError::SchemaMismatch(Box::new(SchemaMismatch {
                    role,
                    service: service.into(),
                    ours: self.schema.describe(),
                    theirs: Schema::describe_pairs(&theirs),
                    diff: self.schema.differences(&theirs).join(", "),
                }))
            }
            PublishSubscribeOpenOrCreateError::PublishSubscribeOpenError(O::IncompatibleTypes) => {
                WireError::Service {
                    role,
                    service: service.into(),
                    message: "the peer uses other message types (another imitate version?)".into(),
                }
            }
            other => WireError::Service {
                role,
                service: service.into(),
                message: other.to_string(),
            },
        }
    }

    fn sender<P: Debug + IceoryxSend + ?Sized + 'static, H: Debug + ZeroCopySend + 'static>(
        &self,
        publisher: Publisher<S, P, H>,
        service: &'static str,
        consumers: &[&'static str],
    ) -> Result<Sender<S, P, H>, WireError> {
        Ok(Sender {
            publisher,
            notifiers: self.notifiers(consumers)?,
            role: self.role.name(),
            service,
            shutdown: self.shutdown.clone(),
        })
    }

    fn slice_sender<T: Debug + ZeroCopySend + Copy + Default + 'static, H>(
        &self,
        spec: &ChannelSpec,
        initial_len: usize,
        consumers: &[&'static str],
    ) -> Result<Sender<S, [T], H>, WireError>
    where
        H: Debug + ZeroCopySend + Default + 'static,
    {
        let publisher = self
            .open_slice::<T, H>(spec)?
            .publisher_builder()
            .initial_max_slice_len(initial_len.max(1))
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .set_backpressure_handler(backpressure(self.shutdown.clone()))
            .create()
            .map_err(|e| ipc_err(&self.role, "publisher creation", e))?;
        self.sender(publisher, spec.name, consumers)
    }

    fn fixed_sender<T: Debug + ZeroCopySend + Copy + 'static>(
        &self,
        spec: &ChannelSpec,
        consumers: &[&'static str],
    ) -> Result<Sender<S, T, ()>, WireError> {
        let publisher = self
            .open_fixed::<T>(spec)?
            .publisher_builder()
            .set_backpressure_handler(backpressure(self.shutdown.clone()))
            .create()
            .map_err(|e| ipc_err(&self.role, "publisher creation", e))?;
        self.sender(publisher, spec.name, consumers)
    }

    fn slice_receiver<T: Debug + ZeroCopySend + Copy + 'static, H>(
        &self,
        spec: &ChannelSpec,
    ) -> Result<Receiver<S, [T], H>, WireError>
    where
        H: Debug + ZeroCopySend + 'static,
    {
        let subscriber = self
            .open_slice::<T, H>(spec)?
            .subscriber_builder()
            .create()
            .map_err(|e| ipc_err(&self.role, "subscriber creation", e))?;
        Ok(Receiver {
            subscriber,
            role: self.role.name(),
            service: spec.name,
        })
    }

    fn fixed_receiver<T: Debug + ZeroCopySend + Copy + 'static>(
        &self,
        spec: &ChannelSpec,
    ) -> Result<Receiver<S, T, ()>, WireError> {
        let subscriber = self
            .open_fixed::<T>(spec)?
            .subscriber_builder()
            .create()
            .map_err(|e| ipc_err(&self.role, "subscriber creation", e))?;
        Ok(Receiver {
            subscriber,
            role: self.role.name(),
            service: spec.name,
        })
    }

    /// Actor side of `transitions`: batches of up to `max_rows * stride` floats, for the
    /// labeller (DAgger, BC).
    pub fn transitions_sender(
        &self,
        max_floats: usize,
    ) -> Result<Sender<S, [f32], BatchHeader>, WireError> {
        self.slice_sender(&TRANSITIONS, max_floats, &[WAKE_LABELLER, WAKE_BRIDGE])
    }

    /// The same for on-policy rows the learner reads itself (PPO: no labeller runs).
    pub fn on_policy_sender(
        &self,
        max_floats: usize,
    ) -> Result<Sender<S, [f32], BatchHeader>, WireError> {
        self.slice_sender(&TRANSITIONS, max_floats, &[WAKE_LEARNER, WAKE_BRIDGE])
    }

    pub fn transitions_receiver(&self) -> Result<Receiver<S, [f32], BatchHeader>, WireError> {
        self.slice_receiver(&TRANSITIONS)
    }

    pub fn labelled_sender(
        &self,
        max_floats: usize,
    ) -> Result<Sender<S, [f32], BatchHeader>, WireError> {
        self.slice_sender(&LABELLED, max_floats, &[WAKE_LEARNER, WAKE_BRIDGE])
    }

    pub fn labelled_receiver(&self) -> Result<Receiver<S, [f32], BatchHeader>, WireError> {
        self.slice_receiver(&LABELLED)
    }

    pub fn weights_sender(
        &self,
        initial_bytes: usize,
    ) -> Result<Sender<S, [u8], WeightsHeader>, WireError> {
        self.slice_sender(&WEIGHTS, initial_bytes, &[WAKE_ACTORS, WAKE_BRIDGE])
    }

    pub fn weights_receiver(&self) -> Result<Receiver<S, [u8], WeightsHeader>, WireError> {
        self.slice_receiver(&WEIGHTS)
    }

    pub fn control_sender(&self) -> Result<Sender<S, RoundCommand, ()>, WireError> {
        self.fixed_sender(&CONTROL, &[WAKE_ACTORS, WAKE_LABELLER, WAKE_BRIDGE])
    }

    pub fn control_receiver(&self) -> Result<Receiver<S, RoundCommand, ()>, WireError> {
        self.fixed_receiver(&CONTROL)
    }

    /// The learner's grants of claimed blocks (and cancellations), read by every actor.
    pub fn grants_sender(&self) -> Result<Sender<S, Grant, ()>, WireError> {
        self.fixed_sender(&GRANTS, &[WAKE_ACTORS, WAKE_BRIDGE])
    }

    pub fn grants_receiver(&self) -> Result<Receiver<S, Grant, ()>, WireError> {
        self.fixed_receiver(&GRANTS)
    }

    pub fn reports_sender(&self) -> Result<Sender<S, ActorReport, ()>, WireError> {
        self.fixed_sender(&REPORTS, &[WAKE_LEARNER, WAKE_BRIDGE])
    }

    pub fn reports_receiver(&self) -> Result<Receiver<S, ActorReport, ()>, WireError> {
        self.fixed_receiver(&REPORTS)
    }

    /// A bridge's vouch for the other hosts' live nodes (read by every role when it asks
    /// who is alive; nobody is woken for it).
    pub fn peers_sender(&self) -> Result<Sender<S, Vouch, ()>, WireError> {
        self.fixed_sender(&PEERS, &[])
    }
}

fn fold_node_id(id: u128) -> u64 {
    (id as u64) ^ ((id >> 64) as u64).rotate_left(32)
}

fn service_name(role: &Role, name: &str) -> Result<ServiceName, WireError> {
    name.try_into()
        .map_err(|e| ipc_err(role, "service name", format!("{e:?}")))
}

fn open_event<S: Service>(
    node: &Node<S>,
    role: &Role,
    name: &'static str,
) -> Result<iceoryx2::service::port_factory::event::PortFactory<S>, WireError> {
    node.service_builder(&service_name(role, name)?)
        .event()
        .max_listeners(MAX_ACTORS + 4)
        .max_notifiers(MAX_NODES)
        .max_nodes(MAX_NODES)
        .open_or_create()
        .map_err(|e| WireError::Service {
            role: role.name(),
            service: name.into(),
            message: e.to_string(),
        })
}

impl<S: Service, P: Debug + IceoryxSend + ?Sized + 'static, H: Debug + ZeroCopySend + 'static>
    Sender<S, P, H>
{
    fn notify(&self) {
        // A consumer that is not listening yet will find the data when it first looks.
        for n in &self.notifiers {
            let _ = n.notify();
        }
    }

    /// A failed loan or send: a stop when the role must stop (the backpressure handler gave
    /// up for it), an error otherwise.
    fn err(&self, what: &'static str, e: impl std::fmt::Display) -> WireError {
        match self.shutdown.cause() {
            Some(cause) => WireError::Stopped {
                role: self.role.clone(),
                cause,
            },
            None => WireError::Ipc {
                role: self.role.clone(),
                what,
                message: format!("{} on `{}`", e, self.service),
            },
        }
    }

    /// Connects subscribers that arrived since the last send (delivers history to them).
    pub fn update_connections(&self) {
        let _ = self.publisher.update_connections();
    }

    /// Connects subscribers that arrived since the last send and wakes the consumers, so
    /// one that subscribed after the newest message was sent finds it now (history) rather
    /// than at its next timeout.
    pub fn deliver_history(&self) {
        self.update_connections();
        self.notify();
    }
}

impl<
    S: Service,
    T: Debug + ZeroCopySend + Copy + 'static,
    H: Debug + ZeroCopySend + Default + 'static,
> Sender<S, [T], H>
{
    /// Copies `data` into one loaned shared-memory slice, sends it and wakes the consumers.
    /// Blocks while a consumer's buffer is full (rows are never dropped on the wire).
    pub fn send(&self, header: H, data: &[T]) -> Result<usize, WireError> {
        let mut sample = self
            .publisher
            .loan_slice_uninit(data.len())
            .map_err(|e| self.err("loan", e))?;
        *sample.user_header_mut() = header;
        let sample = sample.write_from_slice(data);
        let delivered = sample.send().map_err(|e| self.err("send", e))?;
        self.notify();
        Ok(delivered)
    }
}

impl<S: Service, T: Debug + ZeroCopySend + Copy + 'static> Sender<S, T, ()> {
    pub fn send(&self, msg: T) -> Result<usize, WireError> {
        let delivered = self.send_quietly(msg)?;
        self.notify();
        Ok(delivered)
    }

    /// Sends without waking the consumers: for a message they may read whenever they next
    /// wake, because a message sent after it (on this sender, so behind it in the queue)
    /// will wake them, or other traffic does. An actor's per-episode reports go this way,
    /// its DONE with [`Sender::send`]: thousands of wake-ups a second fewer for the learner.
    pub fn send_quietly(&self, msg: T) -> Result<usize, WireError> {
        let sample = self
            .publisher
            .loan_uninit()
            .map_err(|e| self.err("loan", e))?;
        sample
            .write_payload(msg)
            .send()
            .map_err(|e| self.err("send", e))
    }
}

impl<S: Service, T: Debug + ZeroCopySend + Copy + 'static, H: Debug + ZeroCopySend + Copy + 'static>
    Receiver<S, [T], H>
{
    /// Calls `f(header, rows)` for every batch waiting now; returns how many there were.
    pub fn drain(&self, mut f: impl FnMut(&H, &[T])) -> Result<usize, WireError> {
        let mut n = 0;
        loop {
            match self.subscriber.receive() {
                Ok(Some(sample)) => {
                    f(sample.user_header(), sample.payload());
                    n += 1;
                }
                Ok(None) => return Ok(n),
                Err(e) => {
                    return Err(WireError::Ipc {
                        role: self.role.clone(),
                        what: "receive",
                        message: format!("{e} on `{}`", self.service),
                    });
                }
            }
        }
    }
}

impl<S: Service, T: Debug + ZeroCopySend + Copy + 'static> Receiver<S, T, ()> {
    /// Every message waiting now, oldest first.
    pub fn drain(&self, mut f: impl FnMut(T)) -> Result<usize, WireError> {
        let mut n = 0;
        loop {
            match self.subscriber.receive() {
                Ok(Some(sample)) => {
                    f(*sample.payload());
                    n += 1;
                }
                Ok(None) => return Ok(n),
                Err(e) => {
                    return Err(WireError::Ipc {
                        role: self.role.clone(),
                        what: "receive",
                        message: format!("{e} on `{}`", self.service),
                    });
                }
            }
        }
    }
}
