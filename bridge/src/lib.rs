//! A run's services between hosts, over zenoh.
//!
//! iceoryx2 is shared memory: it stops at the host. A run that grows past one host keeps
//! iceoryx2 inside each host and bridges the services that cross between hosts with one
//! zenoh session per host's bridge:
//!
//! ```text
//!  host A (the run: learner, labellers, actors)        host B (`imitate join`: actors)
//!   control, weights, grants --> bridge ==zenoh==> bridge --> control, weights, grants
//!   transitions|labelled, reports <-- bridge <==zenoh== bridge <-- transitions|labelled,
//!                                                                  reports
//! ```
//!
//! Host A's bridge ([`serve`]) is a zenoh router listening on the endpoint of
//! `imitate run --listen`; a joining host's bridge ([`Joining`], [`Joined`]) is a client
//! that connects to it. Every message crosses as its own `#[repr(C)]` bytes
//! ([`imitate_protocol::messages::Plain`]): the header in the sample's attachment after a
//! tag byte and the host's number, rows or weights as the payload; nothing is serialised
//! on the hot path. One publisher per direction, with blocking congestion control, so
//! messages arrive in the order they were sent and are never dropped; a credit window
//! (the receiving bridge acknowledges what it has republished) keeps the data a host
//! has in flight bounded, so a slow consumer blocks the far host's actors as it blocks
//! local ones. Zenoh callbacks never block: they hand each sample to the bridge's thread.
//!
//! Liveness: each bridge sends the live nodes of its host every [`HEARTBEAT`]; the other
//! side vouches for them on its host's `peers` service, which every role's
//! `Wire::live_incarnations` and `Wire::live_peers` consult while the vouching bridge's
//! node lives. A host not heard from for [`HOST_TIMEOUT`] is lost: its nodes are no
//! longer vouched for, so the learner hands their blocks out again (remote actors' rows
//! never count twice: blocks are kept from one attempt), and a joined host whose run is
//! lost sees the learner gone, as a local actor would.
//!
//! Zenoh runs its own tokio runtimes: call this crate from plain threads, never from
//! inside a tokio runtime.

pub mod chaos;
mod frames;
mod host;
mod join;
mod tls;

use std::time::Duration;

use serde::{Deserialize, Serialize};

pub use host::{ServeOptions, ServeSummary, serve};
pub use join::{JoinOptions, JoinSummary, Joined, Joining};
pub use tls::{Tls, make_certs};

/// How often a bridge tells the other side which nodes live on its host.
pub const HEARTBEAT: Duration = Duration::from_millis(100);
/// A host not heard from for this long is lost.
pub const HOST_TIMEOUT: Duration = Duration::from_secs(3);
/// The user name of zenoh's user/password authentication (the secret is the password).
pub const USER: &str = "imitate";
/// Data messages a joined host may have sent and not yet had acknowledged.
const WINDOW: u64 = 64;
/// The receiving bridge acknowledges after this many data messages (and whenever it has
/// nothing more waiting).
const ACK_EVERY: u64 = 16;

#[derive(Debug, thiserror::Error)]
pub enum BridgeError {
    #[error("{0}")]
    Refused(String),
    #[error("bridge: {0}")]
    Zenoh(String),
    #[error("{0}")]
    Wire(#[from] imitate_protocol::WireError),
    #[error("bridge: {0}")]
    Setup(String),
}

fn zerr(what: &str, e: impl std::fmt::Display) -> BridgeError {
    BridgeError::Zenoh(format!("{what}: {e}"))
}

/// What a host's build brings to a run: a joining host must bring the same, or its
/// rows would not be the rows the run's own actors make.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Build {
    /// `imitate_protocol::PROTOCOL_VERSION`.
    pub protocol: u32,
    /// The imitate package version.
    pub version: String,
    /// `little` or `big`: messages cross as their bytes.
    pub endian: String,
    /// The policy inference kernel this CPU takes (`imitate_policy::inference_kernel`):
    /// two kernels sum in another order, so a block's rows would depend on its host.
    pub kernel: String,
}

impl Build {
    pub fn here(version: &str, kernel: &str) -> Self {
        Self {
            protocol: imitate_protocol::PROTOCOL_VERSION,
            version: version.to_owned(),
            endian: if cfg!(target_endian = "little") {
                "little".into()
            } else {
                "big".into()
            },
            kernel: kernel.to_owned(),
        }
    }

    /// The ways `other` differs from this build, each naming both sides.
    pub fn differences(&self, other: &Build) -> Vec<String> {
        let mut d = Vec::new();
        if self.protocol != other.protocol {
            d.push(format!("protocol {} vs {}", self.protocol, other.protocol));
        }
        if self.version != other.version {
            d.push(format!("imitate {} vs {}", self.version, other.version));
        }
        if self.endian != other.endian {
            d.push(format!("{}-endian vs {}-endian", self.endian, other.endian));
        }
        if self.kernel != other.kernel {
            d.push(format!(
                "inference kernel {} vs {} (their rows would differ in the last bits)",
                self.kernel, other.kernel
            ));
        }
        d
    }
}

/// What host A tells a host that asks to join (the reply to `imitate/<run>/hello`).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RunInfo {
    /// The run's namespace id: every key of the run lies under `imitate/<run_id>/`.
    pub run_id: String,
    /// The run's name (its `run.name`).
    pub name: String,
    pub build: Build,
    /// The run's resolved config.toml.
    pub config_toml: String,
    /// `Schema::describe` of the run's services.
    pub schema: String,
    /// Whether the run's actors send rows to the learner (PPO) rather than a labeller.
    pub on_policy: bool,
    /// Chosen when host A's bridge starts: a host whose bridge restarted is another.
    pub epoch: u64,
    /// Host A's boot id ([`boot_id`]): a joining host with the same one shares its
    /// monotonic clock, so the clock offset is exactly zero, not an estimate.
    #[serde(default)]
    pub boot_id: String,
}

/// This machine's boot id (Linux: `/proc/sys/kernel/random/boot_id`; empty elsewhere):
/// two processes with the same one read the same monotonic clock.
pub fn boot_id() -> String {
    std::fs::read_to_string("/proc/sys/kernel/random/boot_id")
        .map(|s| s.trim().to_owned())
        .unwrap_or_default()
}

/// A joining host's request (the payload of its `imitate/<run>/join` query).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct JoinRequest {
    pub build: Build,
    /// `Schema::describe` of the services this host's roles will open.
    pub schema: String,
    /// The host's name, for messages.
    pub host_name: String,
    pub actors: u32,
    pub labellers: u32,
}

/// A joined host's token: 128 random bits host A issued it at its join, carried by each
/// of its frames.
pub type Token = [u8; 16];

/// Hosts joined to one run at once, at most.
pub const MAX_HOSTS: usize = 64;

/// Host A's answer to an accepted join.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct JoinReply {
    /// This host's number in the run (from 1).
    pub host: u32,
    /// What every frame of this host must carry: frames with another are dropped.
    pub token: Token,
    /// Its actors are `actor-<index_base + i>`, unique in the run.
    pub index_base: u32,
    /// Host A's monotonic clock when it answered (for the clock offset).
    pub now_ns: u64,
    pub epoch: u64,
}

/// The checks host A makes of a join request: the reasons to refuse it, each naming
/// both sides (empty: accepted).
pub fn join_refusals(run: &RunInfo, req: &JoinRequest) -> Vec<String> {
    let mut why = run.build.differences(&req.build);
    if run.schema != req.schema {
        why.push(format!(
            "schema differs:\n  the run has:  {}\n  the host has: {}",
            run.schema, req.schema
        ));
    }
    if run.on_policy && req.labellers > 0 {
        why.push("a PPO run has no labellers: its actors' rows go to the learner".into());
    }
    why
}

/// Refuses an endpoint this build cannot use, and any without a secret: on loopback too,
/// where any other user of the machine could otherwise join. `tls/HOST:PORT` goes with
/// TLS files (`tls`), `tcp/HOST:PORT` without.
pub fn check_listen(endpoint: &str, secret: bool, tls: bool) -> Result<(), BridgeError> {
    let (proto, addr) = endpoint.split_once('/').ok_or_else(|| {
        BridgeError::Refused(format!(
            "--listen {endpoint}: expected PROTOCOL/HOST:PORT, such as tcp/127.0.0.1:7447"
        ))
    })?;
    match (proto, tls) {
        ("tcp", false) | ("tls", true) => {}
        ("tcp", true) => {
            return Err(BridgeError::Refused(format!(
                "--listen {endpoint}: with --tls-* files the endpoint is tls/HOST:PORT"
            )));
        }
        ("tls", false) => {
            return Err(BridgeError::Refused(format!(
                "--listen {endpoint}: tls/ needs --tls-ca, --tls-cert and --tls-key \
                 (`imitate certs` makes them)"
            )));
        }
        _ => {
            return Err(BridgeError::Refused(format!(
                "--listen {endpoint}: this build bridges over tcp/HOST:PORT or tls/HOST:PORT"
            )));
        }
    }
    if addr
        .rsplit_once(':')
        .is_none_or(|(_, port)| port.parse::<u16>().is_err())
    {
        return Err(BridgeError::Refused(format!(
            "--listen {endpoint}: no port"
        )));
    }
    if !secret {
        return Err(BridgeError::Refused(format!(
            "--listen {endpoint} needs a shared secret, on loopback too (any user of this \
             machine can reach it): make one with `imitate secret FILE`, copy FILE to every \
             host (owner-only), and give --secret-file FILE here and to `imitate join`"
        )));
    }
    Ok(())
}

/// Characters a secret has at least: 32 hex digits are 128 bits.
pub const MIN_SECRET_CHARS: usize = 32;

/// A fresh secret: 256 random bits as 64 hex digits.
pub fn random_secret() -> String {
    let bits: [u8; 32] = rand::random();
    bits.iter().map(|b| format!("{b:02x}")).collect()
}

/// Writes a fresh secret ([`random_secret`]) to a new file readable by its owner only
/// (`imitate secret FILE`); an existing file is left as it is.
pub fn write_secret(path: &std::path::Path) -> Result<(), BridgeError> {
    write_owner_only(path, &random_secret())
}

/// Refuses a file others may read (`what` names it).
fn owner_only(path: &std::path::Path, what: &str) -> Result<(), BridgeError> {
    use std::os::unix::fs::PermissionsExt;
    let mode = std::fs::metadata(path)
        .map_err(|e| BridgeError::Setup(format!("cannot read {}: {e}", path.display())))?
        .permissions()
        .mode();
    if mode & 0o077 != 0 {
        return Err(BridgeError::Setup(format!(
            "{}: {what} is readable by other users (mode {:o}): `chmod 600 {}`",
            path.display(),
            mode & 0o777,
            path.display()
        )));
    }
    Ok(())
}

/// Writes `line` to a new file at `path` that only its owner can read.
fn write_owner_only(path: &std::path::Path, line: &str) -> Result<(), BridgeError> {
    use std::io::Write;
    use std::os::unix::fs::OpenOptionsExt;
    let mut f = std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .mode(0o600)
        .open(path)
        .map_err(|e| BridgeError::Setup(format!("cannot create {}: {e}", path.display())))?;
    writeln!(f, "{line}")
        .map_err(|e| BridgeError::Setup(format!("cannot write {}: {e}", path.display())))
}

/// Reads a shared secret: the first line of a file only its owner can read, at least
/// [`MIN_SECRET_CHARS`] long.
pub fn read_secret(path: &std::path::Path) -> Result<String, BridgeError> {
    owner_only(path, "the secret file")?;
    let text = std::fs::read_to_string(path)
        .map_err(|e| BridgeError::Setup(format!("cannot read {}: {e}", path.display())))?;
    let secret = text.lines().next().unwrap_or("").trim().to_owned();
    if secret.chars().count() < MIN_SECRET_CHARS {
        return Err(BridgeError::Setup(format!(
            "{}: the secret (its first line) is {} characters, fewer than {MIN_SECRET_CHARS} \
             (128 random bits as hex): make one with `imitate secret FILE`",
            path.display(),
            secret.chars().count()
        )));
    }
    if secret.contains(':') {
        return Err(BridgeError::Setup(format!(
            "{}: the secret must not contain ':' (zenoh's user:password files split on it)",
            path.display()
        )));
    }
    Ok(secret)
}

fn zenoh_config(json: serde_json::Value) -> Result<zenoh::Config, BridgeError> {
    zenoh::Config::from_json5(&json.to_string()).map_err(|e| zerr("config", e))
}

/// The settings every bridge session shares: no scouting (a run's hosts are named on
/// the command line), the one protocol of `endpoint` (tcp, or tls with `tls`'s files).
fn base_config(endpoint: &str, tls: Option<(&Tls, bool)>) -> serde_json::Value {
    let proto = if tls.is_some() { "tls" } else { "tcp" };
    let mut cfg = serde_json::json!({
        "scouting": { "multicast": { "enabled": false }, "gossip": { "enabled": false } },
        "transport": { "link": { "protocols": [proto] } },
    });
    if let Some((tls, listen)) = tls {
        cfg["transport"]["link"]["tls"] = tls.zenoh(listen);
    }
    debug_assert!(endpoint.starts_with(proto));
    cfg
}

/// Percentile `p` (0..=100) of `values` (sorted here); 0 when there are none.
pub fn percentile(values: &mut [u32], p: f64) -> u32 {
    if values.is_empty() {
        return 0;
    }
    values.sort_unstable();
    let i = ((p / 100.0) * (values.len() - 1) as f64).round() as usize;
    values[i.min(values.len() - 1)]
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Review finding 3: a secret is needed on loopback too, must be long, and its file
    /// owner-only; `write_secret` makes one that passes.
    #[test]
    fn listening_needs_a_long_secret_in_an_owner_only_file() {
        use std::os::unix::fs::PermissionsExt;
        assert!(check_listen("tcp/127.0.0.1:7447", true, false).is_ok());
        assert!(check_listen("tcp/0.0.0.0:7447", true, false).is_ok());
        for loopback in ["tcp/127.0.0.1:7447", "tcp/localhost:7447", "tcp/[::1]:7447"] {
            let e = check_listen(loopback, false, false)
                .unwrap_err()
                .to_string();
            assert!(
                e.contains("on loopback too") && e.contains("imitate secret"),
                "{e}"
            );
        }
        assert!(check_listen("tls/0.0.0.0:7447", true, true).is_ok());
        let e = check_listen("tcp/0.0.0.0:7447", true, true)
            .unwrap_err()
            .to_string();
        assert!(e.contains("tls/HOST:PORT"), "{e}");
        let e = check_listen("tls/0.0.0.0:7447", true, false)
            .unwrap_err()
            .to_string();
        assert!(e.contains("--tls-cert"), "{e}");
        assert!(check_listen("udp/127.0.0.1:7447", true, false).is_err());
        assert!(check_listen("127.0.0.1:7447", true, false).is_err());
        assert!(check_listen("tcp/127.0.0.1", true, false).is_err());

        let dir = std::env::temp_dir().join(format!("imitate-secret-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let made = dir.join("made");
        let _ = std::fs::remove_file(&made);
        write_secret(&made).unwrap();
        let secret = read_secret(&made).unwrap();
        assert_eq!(secret.len(), 64);
        assert!(
            write_secret(&made).is_err(),
            "an existing file is not overwritten"
        );
        assert_ne!(random_secret(), random_secret());
        let short = dir.join("short");
        std::fs::write(&short, "a\n").unwrap();
        std::fs::set_permissions(&short, std::fs::Permissions::from_mode(0o600)).unwrap();
        let e = read_secret(&short).unwrap_err().to_string();
        assert!(e.contains("1 characters, fewer than 32"), "{e}");
        std::fs::set_permissions(&made, std::fs::Permissions::from_mode(0o644)).unwrap();
        let e = read_secret(&made).unwrap_err().to_string();
        assert!(e.contains("readable by other users (mode 644)"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_join_with_another_build_or_schema_is_refused_naming_both() {
        let build = Build::here("0.1.0", "portable");
        let run = RunInfo {
            run_id: "r".into(),
            name: "n".into(),
            build: build.clone(),
            config_toml: String::new(),
            schema: "protocol=2 env=reacher obs_dim=10".into(),
            on_policy: false,
            epoch: 1,
            boot_id: String::new(),
        };
        let mut req = JoinRequest {
            build,
            schema: run.schema.clone(),
            host_name: "b".into(),
            actors: 1,
            labellers: 0,
        };
        assert!(join_refusals(&run, &req).is_empty());
        req.schema = "protocol=2 env=pusher obs_dim=10".into();
        req.build.kernel = "avx512f".into();
        let why = join_refusals(&run, &req).join("\n");
        assert!(
            why.contains("env=reacher") && why.contains("env=pusher"),
            "{why}"
        );
        assert!(why.contains("portable vs avx512f"), "{why}");
    }

    #[test]
    fn percentiles() {
        let mut v = vec![5, 1, 3, 2, 4];
        assert_eq!(percentile(&mut v, 50.0), 3);
        assert_eq!(percentile(&mut v, 100.0), 5);
        assert_eq!(percentile(&mut [], 50.0), 0);
    }
}
