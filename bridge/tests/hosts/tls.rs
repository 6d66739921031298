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
