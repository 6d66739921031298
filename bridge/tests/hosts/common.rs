//! What the bridge's integration tests share: host A's bridge on a namespace of its own,
//! and a joining host B.

use std::path::Path;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use imitate_bridge::{
    BridgeError, Build, JoinOptions, JoinRequest, Joined, Joining, RunInfo, ServeOptions,
    ServeSummary, Tls, serve,
};
use imitate_protocol::{Namespace, Schema, Shutdown, ipc};

pub const SECRET: &str = "0123456789abcdef0123456789abcdef-test";

pub fn schema() -> Schema {
    Schema {
        env_id: "reacher".into(),
        obs_dim: 4,
        act_dim: 2,
        policy: "test".into(),
    }
}

pub fn stride() -> usize {
    let s = schema();
    imitate_protocol::messages::TransitionLayout {
        obs_dim: s.obs_dim,
        act_dim: s.act_dim,
    }
    .stride()
}

pub fn build() -> Build {
    Build::here("test", "portable")
}

/// A free TCP port on loopback.
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

pub fn log_to_test_output() {
    let _ = tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::from_default_env())
        .with_test_writer()
        .try_init();
}

/// Host A's bridge for namespace `ns` on `endpoint` until `stop`, its dictionary in `dir`.
pub fn serve_a(
    ns: &Namespace,
    endpoint: &str,
    tls: Option<Tls>,
    dir: &Path,
    stop: &Shutdown,
) -> JoinHandle<Result<ServeSummary, BridgeError>> {
    let schema = schema();
    let info = RunInfo {
        run_id: ns.id().to_owned(),
        name: "bridge-test".into(),
        build: build(),
        config_toml: String::new(),
        schema: schema.describe(),
        on_policy: false,
        epoch: 1,
        boot_id: imitate_bridge::boot_id(),
    };
    let opts = ServeOptions {
        endpoint: endpoint.to_owned(),
        secret: Some(SECRET.into()),
        dictionary: dir.join("bridge.users"),
        tls,
        batch_floats: 64 * stride(),
        first_remote_index: 32,
        say: |_| {},
    };
    let (ns, stop) = (ns.clone(), stop.clone());
    std::thread::spawn(move || serve::<ipc::Service>(&ns, schema, info, opts, stop))
}

/// Connects to host A at `endpoint`, trying for 10 s while it starts listening.
pub fn connect(endpoint: &str, tls: Option<Tls>) -> Result<Joining, BridgeError> {
    let deadline = Instant::now() + Duration::from_secs(10);
    let opts = JoinOptions {
        endpoint: endpoint.to_owned(),
        secret: Some(SECRET.into()),
        tls,
    };
    loop {
        match Joining::connect(&opts) {
            Ok(j) => return Ok(j),
            Err(e) if Instant::now() > deadline => return Err(e),
            Err(_) => std::thread::sleep(Duration::from_millis(50)),
        }
    }
}

/// Host B joins with one actor as `name`, its roles on namespace `ns`.
pub fn join(joining: Joining, ns: &Namespace, name: &str) -> Joined {
    let schema = schema();
    let req = JoinRequest {
        build: build(),
        schema: schema.describe(),
        host_name: name.into(),
        actors: 1,
        labellers: 0,
    };
    joining.join::<ipc::Service>(ns, &schema, req).unwrap()
}

/// Waits up to `secs` for `f`, failing the test naming `what`.
pub fn until(what: &str, secs: u64, mut f: impl FnMut() -> bool) {
    let deadline = Instant::now() + Duration::from_secs(secs);
    while !f() {
        assert!(Instant::now() < deadline, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(20));
    }
}
