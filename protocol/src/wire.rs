//! One role's iceoryx2 node and ports.
//!
//! Every data service is opened through one function per payload shape with the QoS of
//! the table in the crate docs, and with the run's [`Schema`] as required attributes;
//! a mismatch is reported with both sides. Each process has one wake-up listener
//! (`wake/<role>`); every [`Sender`] notifies its consumers' wake-up service after a send,
//! so a role sleeps in exactly one place ([`Wire::wait`]) until something arrives.

use std::fmt::Debug;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use iceoryx2::port::{BackpressureAction, BackpressureInfo};
use iceoryx2_bb_posix::signal::SignalHandler;

use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use iceoryx2::service::builder::publish_subscribe::{
    PublishSubscribeOpenError, PublishSubscribeOpenOrCreateError,
};
use iceoryx2::service::messaging_pattern::MessagingPattern;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory;

use crate::messages::{ActorReport, BatchHeader, RoundCommand, WeightsHeader};
use crate::{Namespace, Schema};

type S = ipc::Service;

#[derive(Debug, thiserror::Error)]
pub enum WireError {
    #[error(
        "{role}: service `{service}` of this run has another schema.\n  \
         the run has:  {theirs}\n  this {role} has: {ours}\n  \
         differing: {diff}. Start every role of a run from the same config."
    )]
    SchemaMismatch {
        role: String,
        service: String,
        ours: String,
        theirs: String,
        diff: String,
    },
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
    #[error("{role}: termination requested")]
    Terminated { role: String },
}

/// Which role a process plays (used in node names and messages).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    Learner,
    Labeller,
    Actor(u32),
}

impl Role {
    pub fn name(&self) -> String {
        match self {
            Role::Learner => "learner".into(),
            Role::Labeller => "expert".into(),
            Role::Actor(i) => format!("actor-{i}"),
        }
    }

    fn wake_service(&self) -> &'static str {
        match self {
            Role::Learner => WAKE_LEARNER,
            Role::Labeller => WAKE_LABELLER,
            Role::Actor(_) => WAKE_ACTORS,
        }
    }
}

const WAKE_LEARNER: &str = "wake/learner";
const WAKE_LABELLER: &str = "wake/labeller";
const WAKE_ACTORS: &str = "wake/actors";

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
    publishers: MAX_ACTORS,
    subscribers: 4,
};
const LABELLED: ChannelSpec = ChannelSpec {
    name: "labelled",
    safe_overflow: false,
    buffer: 64,
    history: 0,
    publishers: 4,
    subscribers: 2,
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
    publishers: MAX_ACTORS,
    subscribers: 2,
};

/// What [`Wire::wait`] saw.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WaitOutcome {
    /// Something was sent to this role (check the receivers).
    Woken,
    /// The timeout passed with nothing sent.
    TimedOut,
    /// SIGINT or SIGTERM: shut down.
    Stop,
}

/// A publisher and the notifiers of the roles that consume it.
pub struct Sender<P: Debug + IceoryxSend + ?Sized + 'static, H: Debug + ZeroCopySend + 'static> {
    publisher: Publisher<S, P, H>,
    notifiers: Vec<Notifier<S>>,
    role: String,
    service: &'static str,
}

/// A subscriber; its role's wake-up listener lives in the [`Wire`].
pub struct Receiver<P: Debug + IceoryxSend + ?Sized + 'static, H: Debug + ZeroCopySend + 'static> {
    subscriber: Subscriber<S, P, H>,
    role: String,
    service: &'static str,
}

/// A role's connection to its run.
pub struct Wire {
    node: Node<S>,
    schema: Schema,
    role: Role,
    listener: Listener<S>,
}

/// Set once SIGINT or SIGTERM arrived in this process. iceoryx2's handlers only record the
/// signal, and reading it consumes it, so whoever reads it first records it here.
static STOP: AtomicBool = AtomicBool::new(false);

/// How long a publisher waits for a consumer whose buffer stays full before it fails.
const STALL_LIMIT: Duration = Duration::from_secs(60);

/// Data publishers block while a consumer is full (rows are never dropped on the wire),
/// but not forever: a stop signal, or a consumer stalled past [`STALL_LIMIT`], makes the
/// send fail instead, so every role can still shut down.
fn backpressure(info: &BackpressureInfo) -> BackpressureAction {
    if STOP.load(Ordering::Relaxed) || SignalHandler::termination_requested() {
        STOP.store(true, Ordering::Relaxed);
        return BackpressureAction::DiscardDataAndFail;
    }
    if info.elapsed_time > STALL_LIMIT {
        return BackpressureAction::DiscardDataAndFail;
    }
    BackpressureAction::Retry
}

fn ipc_err(role: &Role, what: &'static str, e: impl std::fmt::Display) -> WireError {
    WireError::Ipc {
        role: role.name(),
        what,
        message: e.to_string(),
    }
}

impl Wire {
    /// Joins the run of namespace `ns` as `role`, speaking `schema`.
    pub fn connect(ns: &Namespace, schema: Schema, role: Role) -> Result<Self, WireError> {
        let cfg = ns.config().map_err(|m| ipc_err(&role, "config", m))?;
        let node_name: NodeName = role
            .name()
            .as_str()
            .try_into()
            .map_err(|e| ipc_err(&role, "node name", format!("{e:?}")))?;
        let node = NodeBuilder::new()
            .name(&node_name)
            .config(&cfg)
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
        };
        // The first wait installs iceoryx2's handlers for SIGINT and SIGTERM, which from then
        // on only raise a flag that every loop checks: shutdown is always orderly.
        wire.stop_requested();
        Ok(wire)
    }

    pub fn role(&self) -> Role {
        self.role
    }

    pub fn schema(&self) -> &Schema {
        &self.schema
    }

    /// True once SIGINT or SIGTERM arrived (the flag stays set).
    pub fn stop_requested(&self) -> bool {
        if !STOP.load(Ordering::Relaxed) && self.node.wait(Duration::ZERO).is_err() {
            STOP.store(true, Ordering::Relaxed);
        }
        STOP.load(Ordering::Relaxed)
    }

    /// Sleeps until something is sent to this role, `timeout` passes, or a stop signal.
    pub fn wait(&self, timeout: Duration) -> WaitOutcome {
        if self.stop_requested() {
            return WaitOutcome::Stop;
        }
        let woken = self.listener.timed_wait(|_| {}, timeout);
        if self.stop_requested() {
            return WaitOutcome::Stop;
        }
        match woken {
            Ok(0) => WaitOutcome::TimedOut,
            Ok(_) => WaitOutcome::Woken,
            // An interrupted wait is followed by the stop check on the next call.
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
                WireError::SchemaMismatch {
                    role,
                    service: service.into(),
                    ours: self.schema.describe(),
                    theirs: Schema::describe_pairs(&theirs),
                    diff: self.schema.differences(&theirs).join(", "),
                }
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
    ) -> Result<Sender<P, H>, WireError> {
        Ok(Sender {
            publisher,
            notifiers: self.notifiers(consumers)?,
            role: self.role.name(),
            service,
        })
    }

    fn slice_sender<T: Debug + ZeroCopySend + Copy + Default + 'static, H>(
        &self,
        spec: &ChannelSpec,
        initial_len: usize,
        consumers: &[&'static str],
    ) -> Result<Sender<[T], H>, WireError>
    where
        H: Debug + ZeroCopySend + Default + 'static,
    {
        let publisher = self
            .open_slice::<T, H>(spec)?
            .publisher_builder()
            .initial_max_slice_len(initial_len.max(1))
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .set_backpressure_handler(backpressure)
            .create()
            .map_err(|e| ipc_err(&self.role, "publisher creation", e))?;
        self.sender(publisher, spec.name, consumers)
    }

    fn fixed_sender<T: Debug + ZeroCopySend + Copy + 'static>(
        &self,
        spec: &ChannelSpec,
        consumers: &[&'static str],
    ) -> Result<Sender<T, ()>, WireError> {
        let publisher = self
            .open_fixed::<T>(spec)?
            .publisher_builder()
            .set_backpressure_handler(backpressure)
            .create()
            .map_err(|e| ipc_err(&self.role, "publisher creation", e))?;
        self.sender(publisher, spec.name, consumers)
    }

    fn slice_receiver<T: Debug + ZeroCopySend + Copy + 'static, H>(
        &self,
        spec: &ChannelSpec,
    ) -> Result<Receiver<[T], H>, WireError>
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
    ) -> Result<Receiver<T, ()>, WireError> {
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

    /// Actor side of `transitions`: batches of up to `max_rows * stride` floats.
    pub fn transitions_sender(
        &self,
        max_floats: usize,
    ) -> Result<Sender<[f32], BatchHeader>, WireError> {
        self.slice_sender(&TRANSITIONS, max_floats, &[WAKE_LABELLER])
    }

    pub fn transitions_receiver(&self) -> Result<Receiver<[f32], BatchHeader>, WireError> {
        self.slice_receiver(&TRANSITIONS)
    }

    pub fn labelled_sender(
        &self,
        max_floats: usize,
    ) -> Result<Sender<[f32], BatchHeader>, WireError> {
        self.slice_sender(&LABELLED, max_floats, &[WAKE_LEARNER])
    }

    pub fn labelled_receiver(&self) -> Result<Receiver<[f32], BatchHeader>, WireError> {
        self.slice_receiver(&LABELLED)
    }

    pub fn weights_sender(
        &self,
        initial_bytes: usize,
    ) -> Result<Sender<[u8], WeightsHeader>, WireError> {
        self.slice_sender(&WEIGHTS, initial_bytes, &[WAKE_ACTORS])
    }

    pub fn weights_receiver(&self) -> Result<Receiver<[u8], WeightsHeader>, WireError> {
        self.slice_receiver(&WEIGHTS)
    }

    pub fn control_sender(&self) -> Result<Sender<RoundCommand, ()>, WireError> {
        self.fixed_sender(&CONTROL, &[WAKE_ACTORS, WAKE_LABELLER])
    }

    pub fn control_receiver(&self) -> Result<Receiver<RoundCommand, ()>, WireError> {
        self.fixed_receiver(&CONTROL)
    }

    pub fn reports_sender(&self) -> Result<Sender<ActorReport, ()>, WireError> {
        self.fixed_sender(&REPORTS, &[WAKE_LEARNER])
    }

    pub fn reports_receiver(&self) -> Result<Receiver<ActorReport, ()>, WireError> {
        self.fixed_receiver(&REPORTS)
    }
}

fn service_name(role: &Role, name: &str) -> Result<ServiceName, WireError> {
    name.try_into()
        .map_err(|e| ipc_err(role, "service name", format!("{e:?}")))
}

fn open_event(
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

impl<P: Debug + IceoryxSend + ?Sized + 'static, H: Debug + ZeroCopySend + 'static> Sender<P, H> {
    fn notify(&self) {
        // A consumer that is not listening yet will find the data when it first looks.
        for n in &self.notifiers {
            let _ = n.notify();
        }
    }

    fn err(&self, what: &'static str, e: impl std::fmt::Display) -> WireError {
        WireError::Ipc {
            role: self.role.clone(),
            what,
            message: format!("{} on `{}`", e, self.service),
        }
    }

    /// Connects subscribers that arrived since the last send (delivers history to them).
    pub fn update_connections(&self) {
        let _ = self.publisher.update_connections();
    }
}

impl<T: Debug + ZeroCopySend + Copy + 'static, H: Debug + ZeroCopySend + Default + 'static>
    Sender<[T], H>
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

impl<T: Debug + ZeroCopySend + Copy + 'static> Sender<T, ()> {
    pub fn send(&self, msg: T) -> Result<usize, WireError> {
        let sample = self
            .publisher
            .loan_uninit()
            .map_err(|e| self.err("loan", e))?;
        let delivered = sample
            .write_payload(msg)
            .send()
            .map_err(|e| self.err("send", e))?;
        self.notify();
        Ok(delivered)
    }
}

impl<T: Debug + ZeroCopySend + Copy + 'static, H: Debug + ZeroCopySend + Copy + 'static>
    Receiver<[T], H>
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

impl<T: Debug + ZeroCopySend + Copy + 'static> Receiver<T, ()> {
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
