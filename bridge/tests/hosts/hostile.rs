//! A hostile host: a client that holds the run's secret and sends forged and malformed
//! frames on every key the run uses. Host A's bridge drops what no honest host sends,
//! drops the host that sent it, and keeps serving the honest host beside it; nothing
//! forged reaches either host's services.

use std::time::Duration;

use crate::common::{self, SECRET, schema, stride, until};
use imitate_bridge::chaos::{Hostile, Tag, header};
use imitate_bridge::{ServeSummary, Token};
use imitate_protocol::messages::{BatchHeader, RoundCommand, WeightsHeader, batch_kind, phase};
use imitate_protocol::{Namespace, Role, Shutdown, Wire, ipc};
use zenoh::Wait;

/// A frame's attachment as the test forges it: tag, host, token, header.
fn attachment(tag: Tag, host: u32, token: &Token, header: &[u8]) -> (Tag, u32, Token, Vec<u8>) {
    (tag, host, *token, header.to_vec())
}

/// The hostile client, its sends unwrapped.
struct Evil(Hostile);

impl Evil {
    fn connect(endpoint: &str) -> Self {
        Self(Hostile::connect(endpoint, SECRET, None).unwrap())
    }

    fn join(&self, actors: u32) -> imitate_bridge::JoinReply {
        self.0.join(actors, 0).unwrap()
    }

    fn put(
        &self,
        key: &str,
        (tag, host, token, header): (Tag, u32, Token, Vec<u8>),
        payload: Vec<u8>,
    ) {
        self.0
            .put(key, (tag, host, &token), &header, payload)
            .unwrap();
    }
}

fn rows_bytes(rows: &[f32]) -> Vec<u8> {
    rows.iter().flat_map(|v| v.to_le_bytes()).collect()
}

#[test]
fn a_hostile_host_cannot_speak_for_another_lock_out_commands_or_flood_the_bridge() {
    common::log_to_test_output();
    let (a_ns, b_ns) = (Namespace::scratch(), Namespace::scratch());
    let schema = schema();
    let stride = stride();
    let endpoint = format!("tcp/127.0.0.1:{}", common::free_port());
    let dir = std::env::temp_dir().join(format!("imitate-hostile-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();

    // Host A: its bridge, and the learner's side of its services.
    let stop = Shutdown::manual();
    let host_a = common::serve_a(&a_ns, &endpoint, None, &dir, &stop);
    let learner =
        Wire::<ipc::Service>::connect(&a_ns, schema.clone(), Role::Learner, Shutdown::manual())
            .unwrap();
    let rows_at_a = learner.transitions_receiver().unwrap();
    let control_a = learner.control_sender().unwrap();
    let weights_a = learner.weights_sender(1 << 10).unwrap();

    // Host B: an honest host with one actor.
    let joined = common::join(common::connect(&endpoint, None).unwrap(), &b_ns, "honest");
    let b = joined.reply().clone();
    // Review finding 7: only host B's bridge has opened its namespace so far, and none of
    // its files is writable by others (iceoryx2 makes its management segment 0666).
    let files = b_ns.residue();
    assert!(!files.is_empty());
    for f in &files {
        use std::os::unix::fs::PermissionsExt;
        let mode = std::fs::metadata(f).unwrap().permissions().mode();
        assert_eq!(mode & 0o022, 0, "{} is mode {mode:o}", f.display());
    }
    let actor = Wire::<ipc::Service>::connect(
        &b_ns,
        schema.clone(),
        Role::Actor(b.index_base),
        Shutdown::manual(),
    )
    .unwrap();
    let rows_at_b = actor.transitions_sender(64 * stride).unwrap();
    let control_b = actor.control_receiver().unwrap();
    let weights_b = actor.weights_receiver().unwrap();

    // The hostile client joins too, and lists a node of its own.
    let evil = Evil::connect(&endpoint);
    let e = evil.join(1);
    assert_ne!(e.host, b.host);
    let roster = serde_json::json!({ "nodes": [[42u64, format!("actor-{}", e.index_base)]],
                                     "hosts": [], "epoch": 0 });
    evil.put(
        &format!("up/{}", e.host),
        attachment(Tag::Roster, e.host, &e.token, &[]),
        serde_json::to_vec(&roster).unwrap(),
    );
    // Everything host B sends up would reach a subscriber of another client's (a session
    // of its own: a session's own puts reach its own subscribers).
    let spy = Evil::connect(&endpoint);
    let seen_up = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(0));
    let _spy = {
        let seen = seen_up.clone();
        spy.0
            .session()
            .declare_subscriber(spy.0.key("up/*"))
            .callback(move |_| {
                seen.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
            })
            .wait()
            .unwrap()
    };
    // A false `hello` for hosts that join later.
    let _liar = evil
        .0
        .session()
        .declare_queryable(evil.0.key("hello"))
        .callback(|q| {
            let _ = q
                .reply(q.key_expr().clone(), b"not the run".to_vec())
                .wait();
        })
        .wait()
        .unwrap();

    // Forged commands and weights down: seq and version at u64::MAX, and a STOP.
    let forged = RoundCommand {
        seq: u64::MAX,
        phase: phase::STOP,
        ..Default::default()
    };
    evil.put(
        "down",
        attachment(Tag::Control, 0, &[0; 16], &header(&forged)),
        vec![],
    );
    let w = WeightsHeader {
        version: u64::MAX,
        ..Default::default()
    };
    evil.put(
        "down",
        attachment(Tag::Weights, 0, &[0; 16], &header(&w)),
        vec![0; 64],
    );
    // Host B's leave, with no token and with the hostile host's own; rows as host B.
    for token in [[0u8; 16], e.token] {
        evil.put(
            &format!("up/{}", b.host),
            attachment(Tag::Leave, b.host, &token, &[]),
            vec![],
        );
    }
    let as_b = BatchHeader {
        kind: batch_kind::ROWS,
        rows: 1,
        incarnation: actor.incarnation(),
        ..Default::default()
    };
    evil.put(
        &format!("up/{}", b.host),
        attachment(Tag::Rows, b.host, &e.token, &header(&as_b)),
        rows_bytes(&vec![7.0; stride]),
    );
    // Rows of host B's actor under its own number and token (a node it did not list:
    // dropped), and a header of u32::MAX rows with one row's payload (of its own node:
    // the host is dropped, nothing of the batch goes on).
    evil.put(
        &format!("up/{}", e.host),
        attachment(Tag::Rows, e.host, &e.token, &header(&as_b)),
        rows_bytes(&vec![7.0; stride]),
    );
    let huge = BatchHeader {
        kind: batch_kind::ROWS,
        rows: u32::MAX,
        incarnation: 42,
        ..Default::default()
    };
    evil.put(
        &format!("up/{}", e.host),
        attachment(Tag::Rows, e.host, &e.token, &header(&huge)),
        rows_bytes(&vec![7.0; stride]),
    );
    // It joins again. Labelled rows from a host that declared no labellers: dropped.
    let e2 = evil.join(1);
    evil.put(
        &format!("up/{}", e2.host),
        attachment(Tag::Labelled, e2.host, &e2.token, &header(&huge)),
        vec![],
    );

    // Host B is still joined: its rows reach host A, and host A's command reaches host B.
    std::thread::sleep(Duration::from_millis(500));
    let honest = BatchHeader {
        kind: batch_kind::ROWS,
        rows: 2,
        incarnation: actor.incarnation(),
        claim: 5,
        ..Default::default()
    };
    rows_at_b.send(honest, &vec![0.5; 2 * stride]).unwrap();
    let mut got: Vec<(BatchHeader, usize)> = Vec::new();
    until("host B's rows at host A", 10, || {
        rows_at_a
            .drain(|h, data| got.push((*h, data.len())))
            .unwrap();
        got.iter().any(|(h, _)| h.claim == 5)
    });
    for (h, n) in &got {
        let from_b = h.incarnation == actor.incarnation() && h.claim == 5 && *n == 2 * stride;
        assert!(from_b, "a forged batch reached host A: {h:?}, {n} numbers");
    }
    assert_eq!(got.iter().filter(|(h, _)| h.claim == 5).count(), 1);
    let real = RoundCommand {
        seq: 1,
        phase: phase::COLLECT,
        episodes: 4,
        block: 1,
        ..Default::default()
    };
    control_a.send(real).unwrap();
    let mut commands = Vec::new();
    until("host A's command at host B", 10, || {
        control_b.drain(|c| commands.push(c)).unwrap();
        commands.iter().any(|c| c.seq == 1)
    });
    assert!(
        commands.iter().all(|c| c.seq == 1),
        "a forged command reached host B: {commands:?}"
    );
    let real = WeightsHeader {
        version: 1,
        bytes: 8,
        ..Default::default()
    };
    weights_a.send(real, &[1; 8]).unwrap();
    let mut versions = Vec::new();
    until("host A's weights at host B", 10, || {
        weights_b.drain(|h, _| versions.push(h.version)).unwrap();
        versions.contains(&1)
    });
    assert_eq!(versions, [1], "forged weights reached host B");
    assert_eq!(
        seen_up.load(std::sync::atomic::Ordering::SeqCst),
        0,
        "host B's frames reached another client"
    );
    // A host that joins now is answered by the run, not by the hostile client.
    let again = common::connect(&endpoint, None).unwrap();
    assert_eq!(again.info().run_id, a_ns.id());
    drop(again);

    // The hostile host joins again and floods: it is dropped; host A's memory is bounded
    // by its share, and host B stays.
    let f = evil.join(1);
    let big = vec![0u8; 64 << 10];
    for _ in 0..500 {
        evil.put(
            &format!("up/{}", f.host),
            attachment(Tag::Rows, f.host, &f.token, &header(&huge)),
            big.clone(),
        );
    }
    // Host A's bridge still republishes host B's rows.
    let after = BatchHeader { claim: 6, ..honest };
    rows_at_b.send(after, &vec![0.5; 2 * stride]).unwrap();
    until("host B's rows after the flood", 20, || {
        rows_at_a
            .drain(|h, data| got.push((*h, data.len())))
            .unwrap();
        got.iter().any(|(h, _)| h.claim == 6)
    });
    assert!(
        joined.lost().is_none(),
        "host B lost the run: {:?}",
        joined.lost()
    );

    let summary_b = joined.leave().unwrap();
    assert!(summary_b.lost.is_none(), "{:?}", summary_b.lost);
    stop.trigger();
    let s: ServeSummary = host_a.join().unwrap().unwrap();
    let _ = std::fs::remove_dir_all(&dir);
    assert_eq!(s.joined, 4, "{s:?}");
    assert!(
        s.forged_frames >= 3,
        "forged leave x2 and rows as host B: {s:?}"
    );
    assert_eq!(s.refused_batches, 1, "{s:?}");
    assert_eq!(s.rows_in, 4, "host B's rows only: {s:?}");
    // The flood's frames are of a node it did not list: each is dropped as it is read,
    // or, should they come faster than that, the host once its share is full.
    // Dropped: the huge batch's host, the labelled rows' (and the flood's, should it
    // come faster than the frames are read; else each is dropped as foreign).
    assert!(
        s.dropped >= 2 && s.foreign_frames + u64::from(s.dropped) >= 4,
        "{s:?}"
    );
}
