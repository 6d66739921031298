//! TLS between hosts with mutual authentication: a host with the run's certificates
//! joins and its rows cross; a host whose certificate another authority signed, one
//! without a certificate, and one that takes host A for a name its certificate does not
//! name are refused.

use std::path::Path;

use crate::common::{self, stride, until};
use imitate_bridge::{Tls, make_certs};
use imitate_protocol::messages::{BatchHeader, batch_kind};
use imitate_protocol::{Namespace, Role, Shutdown, Wire, ipc};

fn tls(dir: &Path, host: &str) -> Tls {
    Tls::of_host(dir, host).unwrap()
}

#[test]
fn hosts_with_the_runs_certificates_join_over_tls_and_others_are_refused() {
    use std::os::unix::fs::PermissionsExt;
    common::log_to_test_output();
    let dir = std::env::temp_dir().join(format!("imitate-tls-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let (certs, other) = (dir.join("certs"), dir.join("other"));
    // Host A is reached as 127.0.0.1 (its certificate names that address); B and C join.
    let made = make_certs(&certs, &["127.0.0.1".into(), "host-b".into()]).unwrap();
    assert_eq!(made.len(), 6, "{made:?}");
    // More hosts later: the same authority signs them.
    make_certs(&certs, &["host-c".into()]).unwrap();
    make_certs(&other, &["127.0.0.1".into(), "host-b".into()]).unwrap();
    for key in ["ca.key", "127.0.0.1.key", "host-b.key", "host-c.key"] {
        let mode = std::fs::metadata(certs.join(key))
            .unwrap()
            .permissions()
            .mode();
        assert_eq!(mode & 0o777, 0o600, "{key}");
    }
    let e = make_certs(&certs, &["host-b".into()])
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("host-b.pem"),
        "an existing certificate is not overwritten: {e}"
    );

    let (a_ns, b_ns) = (Namespace::scratch(), Namespace::scratch());
    let endpoint = format!("tls/127.0.0.1:{}", common::free_port());
    let stop = Shutdown::manual();
    let host_a = common::serve_a(
        &a_ns,
        &endpoint,
        Some(tls(&certs, "127.0.0.1")),
        &dir,
        &stop,
    );
    let learner =
        Wire::<ipc::Service>::connect(&a_ns, common::schema(), Role::Learner, Shutdown::manual())
            .unwrap();
    let rows_at_a = learner.transitions_receiver().unwrap();

    let joined = common::join(
        common::connect(&endpoint, Some(tls(&certs, "host-b"))).unwrap(),
        &b_ns,
        "b",
    );
    let actor = Wire::<ipc::Service>::connect(
        &b_ns,
        common::schema(),
        Role::Actor(joined.reply().index_base),
        Shutdown::manual(),
    )
    .unwrap();
    let tx = actor.transitions_sender(64 * stride()).unwrap();
    let h = BatchHeader {
        kind: batch_kind::ROWS,
        rows: 1,
        claim: 9,
        incarnation: actor.incarnation(),
        ..Default::default()
    };
    tx.send(h, &vec![0.25; stride()]).unwrap();
    let mut got = Vec::new();
    until("host B's rows over TLS", 10, || {
        rows_at_a
            .drain(|h, d| got.push((h.claim, d.to_vec())))
            .unwrap();
        !got.is_empty()
    });
    assert_eq!(got, [(9, vec![0.25; stride()])]);

    // Refused: another authority's certificate; B's own certificate for the wrong name
    // (it connects to localhost, which A's certificate does not name); plain TCP.
    let refused = |endpoint: &str, tls: Option<Tls>| {
        let opts = imitate_bridge::JoinOptions {
            endpoint: endpoint.to_owned(),
            secret: Some(common::SECRET.into()),
            tls,
        };
        let e = imitate_bridge::Joining::connect(&opts).err();
        assert!(e.is_some(), "{endpoint} joined");
    };
    // A host that trusts host A but whose own certificate another authority signed: host
    // A refuses it (mutual authentication); one that trusts another authority refuses A.
    let mut stranger = tls(&other, "host-b");
    stranger.ca = certs.join("ca.pem");
    refused(&endpoint, Some(stranger));
    refused(&endpoint, Some(tls(&other, "host-b")));
    refused(
        &endpoint.replace("127.0.0.1", "localhost"),
        Some(tls(&certs, "host-c")),
    );
    refused(&endpoint.replace("tls/", "tcp/"), None);
    // A host of the same authority joins, as host B did.
    let c = common::connect(&endpoint, Some(tls(&certs, "host-c"))).unwrap();
    assert_eq!(c.info().run_id, a_ns.id());
    drop(c);

    assert!(joined.lost().is_none());
    joined.leave().unwrap();
    stop.trigger();
    let s = host_a.join().unwrap().unwrap();
    assert_eq!((s.joined, s.rows_in), (1, 1), "{s:?}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// zenoh 1.10's TLS link read and wrote one rustls connection from two tasks at once
/// (eclipse-zenoh/zenoh#2557): with frames flowing both ways, a write that met a read
/// in progress failed ("handshake not complete") and the link closed, taking frames
/// with it (a joined host lost the run a few times a minute). Both ways at full speed
/// for a few seconds, over TLS: every frame arrives, in order, on the one link.
#[test]
fn frames_flowing_both_ways_over_tls_all_arrive() {
    use std::sync::atomic::{AtomicU64, Ordering};
    use std::sync::{Arc, Mutex};
    use zenoh::Wait;
    use zenoh::qos::CongestionControl;
    let dir = std::env::temp_dir().join(format!("imitate-tls-duplex-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    make_certs(&dir, &["127.0.0.1".into(), "b".into()]).unwrap();
    let endpoint = format!("tls/127.0.0.1:{}", common::free_port());
    let config = |host: &str, listen: bool| {
        let t = tls(&dir, host);
        let p = |p: &Path| p.display().to_string();
        let mut tls = serde_json::json!({ "root_ca_certificate": p(&t.ca), "enable_mtls": true });
        let side = if listen { "listen" } else { "connect" };
        tls[format!("{side}_certificate")] = p(&t.cert).into();
        tls[format!("{side}_private_key")] = p(&t.key).into();
        let mut cfg = serde_json::json!({
            "mode": if listen { "router" } else { "client" },
            "scouting": { "multicast": { "enabled": false }, "gossip": { "enabled": false } },
            "transport": { "link": { "protocols": ["tls"], "tls": tls } },
        });
        cfg[if listen { "listen" } else { "connect" }] =
            serde_json::json!({ "endpoints": [endpoint.clone()] });
        zenoh::Config::from_json5(&cfg.to_string()).unwrap()
    };
    let a = zenoh::open(config("127.0.0.1", true)).wait().unwrap();
    let b = zenoh::open(config("b", false)).wait().unwrap();
    const FRAMES: u64 = 3000;
    // What each side received: the frames in order, and the first out of order.
    let received = |s: &zenoh::Session, key: &str| {
        let (next, wrong) = (Arc::new(AtomicU64::new(0)), Arc::new(Mutex::new(None)));
        let (n, w) = (next.clone(), wrong.clone());
        let sub = s
            .declare_subscriber(key)
            .callback(move |sample| {
                let bytes = sample.payload().to_bytes();
                let seq = u64::from_le_bytes(bytes[..8].try_into().unwrap());
                let expected = n.load(Ordering::SeqCst);
                if seq == expected {
                    n.store(seq + 1, Ordering::SeqCst);
                } else {
                    w.lock().unwrap().get_or_insert((expected, seq));
                }
            })
            .wait()
            .unwrap();
        (sub, next, wrong)
    };
    let (_sub_a, at_a, wrong_a) = received(&a, "duplex/up");
    let (_sub_b, at_b, wrong_b) = received(&b, "duplex/down");
    // Both sides subscribed on the other before anything is sent.
    std::thread::sleep(std::time::Duration::from_millis(500));
    let send = |s: zenoh::Session, key: &'static str| {
        std::thread::spawn(move || {
            let p = s
                .declare_publisher(key)
                .congestion_control(CongestionControl::Block)
                .wait()
                .unwrap();
            let mut frame = vec![7u8; 40_000];
            for seq in 0..FRAMES {
                frame[..8].copy_from_slice(&seq.to_le_bytes());
                p.put(frame.clone()).wait().unwrap();
            }
        })
    };
    let (up, down) = (send(b.clone(), "duplex/up"), send(a.clone(), "duplex/down"));
    up.join().unwrap();
    down.join().unwrap();
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(20);
    let arrived = || {
        let n = |a: &AtomicU64| a.load(Ordering::SeqCst);
        (
            n(&at_a),
            *wrong_a.lock().unwrap(),
            n(&at_b),
            *wrong_b.lock().unwrap(),
        )
    };
    while arrived() != (FRAMES, None, FRAMES, None) && std::time::Instant::now() < deadline {
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    // Frames in order at A, the first out of order (expected, arrived instead); at B.
    assert_eq!(
        arrived(),
        (FRAMES, None, FRAMES, None),
        "the TLS link lost frames"
    );
    b.close().wait().unwrap();
    a.close().wait().unwrap();
    let _ = std::fs::remove_dir_all(&dir);
}
