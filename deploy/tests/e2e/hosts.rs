//! Runs across hosts that cannot hurt them: hosts that are network namespaces of their
//! own, each with its own address (`ip netns`, veth pairs, made and removed by the test;
//! addresses only inside them; skipped, saying so, where namespaces cannot be made: not
//! root, no `ip`), a partition, and a hostile host.

use super::*;

use imitate_bench::netns::Net;

/// `imitate ARGS` inside host `i`'s namespace of `net`.
fn imitate_in(net: &Net, i: usize) -> Command {
    let mut cmd = net.command(i, &imitate_bin());
    cmd.current_dir(repo());
    cmd
}

/// Three hosts, each a network namespace with its own address: the run with one actor
/// on A, and one actor joined from each of B and C (C with a labeller of its own, so its
/// rows cross labelled) over real veth links. B's link is
/// taken down for 5 s mid-run: A declares it lost and hands its blocks out, B's roles
/// stop, and when the link returns B joins again (`--rejoin`). The dataset is the
/// one-host run's byte for byte, with B gone and back and C there throughout.
#[test]
fn a_run_across_three_network_namespaces_survives_a_partition_with_one_hosts_data() {
    let net = match Net::new(1, 3) {
        Ok(n) => n,
        Err(why) => {
            eprintln!("skipped: cannot make network namespaces here ({why})");
            return;
        }
    };
    let out = scratch("netns");
    let _logs = LogsOnPanic(vec![out.clone()]);
    let config = rounds_config(&out, RUN_ROUNDS);
    let key = secret_file(&out);
    let port = 7447;
    let mut a = imitate_in(&net, 0)
        .args(["run", &config, "--out"])
        .arg(&out)
        .args(["--name", "netns", "--actors", "1"])
        .args([
            "--listen",
            &format!("tcp/0.0.0.0:{port}"),
            "--secret-file",
            &key,
        ])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let rx = lines(&mut a);
    wait_for_line(&rx, "listening for hosts", Duration::from_secs(60));
    let join = |i: usize, name: &str, extra: &[&str]| {
        let b_out = out.join(name);
        let err = std::fs::File::create(out.join(format!("{name}.err"))).unwrap();
        let endpoint = format!("tcp/{}:{port}", net.a_addr(i));
        let mut child = imitate_in(&net, i)
            .args([
                "join", &endpoint, "--actors", "1", "--wait", "60", "--rejoin",
            ])
            .args(["--secret-file", &key, "--out"])
            .arg(&b_out)
            .args(extra)
            .stdout(Stdio::piped())
            .stderr(err)
            .spawn()
            .unwrap();
        let rx = lines(&mut child);
        (child, rx)
    };
    let (mut b, rx_b) = join(1, "b", &[]);
    // C labels its own rows: they cross labelled.
    let (mut c, rx_c) = join(2, "c", &["--labellers", "1"]);
    wait_for_line(&rx_b, "first rows sent to the run", Duration::from_secs(90));
    wait_for_line(&rx_c, "first rows sent to the run", Duration::from_secs(90));
    // The partition: B's link down for 5 s.
    net.link(1, false).unwrap();
    let down = Instant::now();
    wait_for_line(&rx, ") lost: nothing heard", Duration::from_secs(30));
    std::thread::sleep(Duration::from_secs(5).saturating_sub(down.elapsed()));
    net.link(1, true).unwrap();
    let back = wait_for_line(&rx_b, "as host 3", Duration::from_secs(60));
    assert!(back.contains("joined run netns"), "{back}");
    let status = wait_with_deadline(&mut a, Duration::from_secs(240));
    let mut stderr = String::new();
    std::io::Read::read_to_string(a.stderr.as_mut().unwrap(), &mut stderr).unwrap();
    assert!(status.success(), "{status}: {stderr}");
    for (child, rx, name) in [(&mut b, &rx_b, "b"), (&mut c, &rx_c, "c")] {
        let status = wait_with_deadline(child, Duration::from_secs(60));
        let said: Vec<String> = rx.try_iter().collect();
        assert!(status.success(), "host {name}: {status}: {said:?}");
    }
    let dir = out.join("netns");
    let last = has_one_hosts_data(&dir, RUN_ROUNDS);
    assert!(last.peers_left >= 1, "B's loss went unnoticed: {last:?}");
    assert_eq!(residue(&dir), Vec::<PathBuf>::new());
    drop(net);
    let _ = std::fs::remove_dir_all(&out);
}

/// A hostile host (it holds the run's secret) attacks a run across two hosts on loopback
/// for 8 s with forged commands, weights, leaves and rows for other hosts, malformed and
/// NaN rows, labelled rows without labellers and floods (`imitate_bridge::chaos`),
/// joining again each time it is dropped. The learner never fails, the honest host stays,
/// host A names and drops the hostile one, its bridge's memory peaks under 256 MiB, and
/// the dataset is the one-host run's.
#[test]
fn a_hostile_host_changes_nothing_a_run_computes() {
    let out = scratch("hostile");
    let _logs = LogsOnPanic(vec![out.clone()]);
    let config = rounds_config(&out, RUN_ROUNDS);
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let key = secret_file(&out);
    let args = ["--name", "attacked", "--actors", "1", "--listen", &endpoint];
    let mut a = run(
        &config,
        &out,
        &[&args[..], &["--secret-file", &key]].concat(),
    );
    let rx = lines(&mut a);
    let b_out = out.join("b");
    let mut b = join(&endpoint, &key, &b_out, &[]);
    let rx_b = lines(&mut b);
    wait_for_line(&rx_b, "first rows sent to the run", Duration::from_secs(90));
    let secret = std::fs::read_to_string(&key).unwrap().trim().to_owned();
    let attacker = {
        let endpoint = endpoint.clone();
        std::thread::spawn(move || {
            let spec = imitate_envs::spec("reacher").unwrap();
            let stride = imitate_protocol::messages::TransitionLayout {
                obs_dim: spec.obs_dim,
                act_dim: spec.act_dim,
            }
            .stride();
            let evil = imitate_bridge::chaos::Hostile::connect(&endpoint, &secret, None)?;
            evil.attack(Duration::from_secs(8), stride)
        })
    };
    // Host A's bridge holds a few frames per host, never the flood: its peak memory
    // (what the attack could have grown) stays small while the attack goes on.
    let bridge = role_pid("bridge --listen", &out.join("attacked"));
    let mut peak_kb = 0u64;
    while !attacker.is_finished() {
        let status = std::fs::read_to_string(format!("/proc/{bridge}/status"));
        let hwm = status.unwrap_or_default().lines().find_map(|l| {
            let v = l.strip_prefix("VmHWM:")?;
            v.trim().trim_end_matches("kB").trim().parse::<u64>().ok()
        });
        peak_kb = peak_kb.max(hwm.unwrap_or(0));
        std::thread::sleep(Duration::from_millis(200));
    }
    let sent = attacker.join().unwrap();
    eprintln!("host A's bridge peaked at {peak_kb} kB under the attack");
    assert!(
        peak_kb > 0 && peak_kb < 256 * 1024,
        "host A's bridge peaked at {peak_kb} kB under the attack"
    );
    // The run may have finished under the attack: a join refused then ends it.
    let sent = match sent {
        Ok(n) => n,
        Err(e) => {
            let said: Vec<String> = rx.try_iter().collect();
            assert!(said.iter().any(|l| l.contains("round ")), "{e}: {said:?}");
            0
        }
    };
    let status = wait_with_deadline(&mut a, Duration::from_secs(240));
    let mut stderr = String::new();
    std::io::Read::read_to_string(a.stderr.as_mut().unwrap(), &mut stderr).unwrap();
    assert!(status.success(), "{status}: {stderr}");
    let status_b = wait_with_deadline(&mut b, Duration::from_secs(60));
    assert!(status_b.success(), "the honest host: {status_b}");
    let said: Vec<String> = rx.try_iter().collect();
    assert!(
        said.iter()
            .any(|l| l.contains("dropped host") && l.contains("(hostile)")),
        "host A did not name the hostile host ({sent} frames sent): {said:?}"
    );
    has_one_hosts_data(&out.join("attacked"), RUN_ROUNDS);
    let _ = std::fs::remove_dir_all(&out);
}
