//! The wire between roles: iceoryx2 services, row layouts, schema attributes and
//! per-run namespaces.
//!
//! - [`Namespace`]: the iceoryx2 file prefix of one run, so two runs never meet, and the
//!   sweep that leaves nothing of a run in `/dev/shm` or `/tmp/iceoryx2`.
//! - [`Schema`]: what both ends of every service must agree on (protocol version, env,
//!   dims, policy); a peer with another schema fails at start with both sides named.
//! - [`messages`]: the `#[repr(C)]` headers and fixed messages, and the row layouts of
//!   the `[f32]` slices that carry transitions and labelled rows.
//! - [`seeds`]: how every process derives the same episode seeds and keys from a command.
//! - [`Wire`]: one role's node and its ports, generic over the iceoryx2 service type
//!   ([`ipc`] between processes, [`local`] between threads of one process);
//!   [`Sender`] / [`Receiver`] pair a pub/sub port with the consumer's wake-up event, so
//!   every wait is event-driven.
//! - [`exe`]: how a process starts another role (this executable, or the Python
//!   interpreter hosting the `imitate` package).
//! - [`Shutdown`]: the one place that decides a role stops, and why ([`StopCause`]);
//!   [`signals`]: SIGINT/SIGTERM recorded so that no later signal (SIGCONT) clears them.
//!
//! The services of a run (all under its prefix):
//!
//! | service | payload | from -> to | QoS |
//! |---|---|---|---|
//! | `transitions` | `[f32]` rows + [`messages::BatchHeader`] | actors -> labellers (PPO: learner) | no overflow, publisher blocks |
//! | `labelled` | `[f32]` rows + [`messages::BatchHeader`] | labeller -> learner | no overflow, publisher blocks |
//! | `weights` | `[u8]` safetensors + [`messages::WeightsHeader`] | learner -> actors | history 1, newest wins |
//! | `control` | [`messages::RoundCommand`] | learner -> actors, labeller | history 1, newest wins |
//! | `reports` | [`messages::ActorReport`] | actors -> learner | no overflow, publisher blocks |
//! | `grants` | [`messages::Grant`] | learner -> actors | oldest make way (a lost grant is a claim the learner's backups cover) |
//! | `peers` | the nodes of other hosts a bridge vouches for | bridge -> every role | history 1, newest wins |
//! | `wake/<role>` | event | any -> role | one listener per process |

pub mod exe;
pub mod messages;
mod namespace;
mod schema;
pub mod seeds;
mod shutdown;
pub mod signals;
mod wire;

pub use iceoryx2::service::Service;
/// iceoryx2's service types: `ipc::Service` (processes), `local::Service` (threads).
pub use iceoryx2::service::{ipc, local};
pub use namespace::{Namespace, ScratchNamespace};
pub use schema::Schema;
pub use shutdown::{Shutdown, StopCause};
pub use wire::{MAX_ACTORS, Receiver, Role, SchemaMismatch, Sender, WaitOutcome, Wire, WireError};

/// Version of the wire format; part of every service's schema. 3: labelled rows carry the
/// step's reward and flags, and COLLECT sends every episode's final observation.
pub const PROTOCOL_VERSION: u32 = 3;
