//! Hosts as network namespaces of their own on this machine (`ip netns`, veth pairs; made
//! and removed here, their addresses only inside them), and a TCP proxy that delays what
//! it forwards (this kernel has no netem): what `imitate bench bridge` and the tests of
//! runs across hosts use. Needs root and `ip`.

use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::process::Command;
use std::time::{Duration, Instant};

fn ip(args: &[&str]) -> Result<(), String> {
    let o = Command::new("ip")
        .args(args)
        .output()
        .map_err(|e| format!("ip: {e}"))?;
    if o.status.success() {
        Ok(())
    } else {
        Err(format!(
            "ip {}: {}",
            args.join(" "),
            String::from_utf8_lossy(&o.stderr).trim()
        ))
    }
}

/// Network namespaces: host A (index 0) with a veth pair to each other host; host `i`
/// reaches A at [`Net::a_addr`]`(i)`. Removed when dropped.
pub struct Net {
    names: Vec<String>,
    /// Host `i`'s end of its pair with A (for taking its link down).
    links: Vec<String>,
    subnet: (u32, u32),
}

impl Net {
    /// `hosts` namespaces (A and `hosts - 1` others) for user `tag` (0 to 15, one per
    /// concurrent user in this process), or why they cannot be made.
    pub fn new(tag: u32, hosts: usize) -> Result<Self, String> {
        let id = std::process::id() & 0xffff;
        let mut net = Self {
            names: (0..hosts).map(|i| format!("imx{id:x}t{tag}h{i}")).collect(),
            links: Vec::new(),
            subnet: (20 + (id % 200), tag),
        };
        for n in &net.names {
            ip(&["netns", "add", n])?;
            ip(&["-n", n, "link", "set", "lo", "up"])?;
        }
        for i in 1..hosts {
            let (a_end, b_end) = (format!("ix{id:x}t{tag}a{i}"), format!("ix{id:x}t{tag}b{i}"));
            ip(&[
                "link", "add", &a_end, "type", "veth", "peer", "name", &b_end,
            ])?;
            ip(&["link", "set", &a_end, "netns", &net.names[0]])?;
            ip(&["link", "set", &b_end, "netns", &net.names[i]])?;
            let (a, b) = (net.addr(i, 1), net.addr(i, 2));
            ip(&[
                "-n",
                &net.names[0],
                "addr",
                "add",
                &format!("{a}/24"),
                "dev",
                &a_end,
            ])?;
            ip(&[
                "-n",
                &net.names[i],
                "addr",
                "add",
                &format!("{b}/24"),
                "dev",
                &b_end,
            ])?;
            ip(&["-n", &net.names[0], "link", "set", &a_end, "up"])?;
            ip(&["-n", &net.names[i], "link", "set", &b_end, "up"])?;
            net.links.push(b_end);
        }
        Ok(net)
    }

    /// Address `end` (1: A's side, 2: the host's) of host `i`'s pair with A.
    pub fn addr(&self, i: usize, end: u32) -> String {
        format!(
            "10.{}.{}.{end}",
            self.subnet.0,
            self.subnet.1 * 16 + i as u32
        )
    }

    /// Host A's address as host `i` reaches it.
    pub fn a_addr(&self, i: usize) -> String {
        self.addr(i, 1)
    }

    /// `program` run inside host `i`'s namespace.
    pub fn command(&self, i: usize, program: &std::path::Path) -> Command {
        let mut cmd = Command::new("ip");
        cmd.args(["netns", "exec", &self.names[i]]).arg(program);
        cmd
    }

    /// Takes host `i`'s link to A down, or up again.
    pub fn link(&self, i: usize, up: bool) -> Result<(), String> {
        let state = if up { "up" } else { "down" };
        ip(&[
            "-n",
            &self.names[i],
            "link",
            "set",
            &self.links[i - 1],
            state,
        ])
    }
}

impl Drop for Net {
    fn drop(&mut self) {
        // Deleting a namespace deletes the veth ends inside it.
        for n in &self.names {
            let _ = ip(&["netns", "del", n]);
        }
    }
}

/// `imitate bench-proxy`: forwards every connection to `listen` on to `to`, each chunk
/// `delay` after it arrived, in both directions (a round trip gains twice `delay`), in
/// order. Runs until killed.
pub fn proxy(listen: &str, to: &str, delay: Duration) -> anyhow::Result<()> {
    let listener = TcpListener::bind(listen)?;
    eprintln!("bench-proxy: {listen} -> {to}, {delay:?} each way");
    for conn in listener.incoming() {
        let near = conn?;
        let far = TcpStream::connect(to)?;
        for s in [&near, &far] {
            s.set_nodelay(true)?;
        }
        let (n2, f2) = (near.try_clone()?, far.try_clone()?);
        std::thread::spawn(move || pipe(near, far, delay));
        std::thread::spawn(move || pipe(f2, n2, delay));
    }
    Ok(())
}

/// Copies `from` to `to`, each chunk `delay` after it was read.
fn pipe(mut from: TcpStream, mut to: TcpStream, delay: Duration) {
    let (tx, rx) = std::sync::mpsc::channel::<(Instant, Vec<u8>)>();
    let writer = std::thread::spawn(move || {
        for (read_at, chunk) in rx {
            std::thread::sleep((read_at + delay).saturating_duration_since(Instant::now()));
            if to.write_all(&chunk).is_err() {
                break;
            }
        }
        let _ = to.shutdown(std::net::Shutdown::Write);
    });
    let mut buf = vec![0u8; 1 << 16];
    while let Ok(n) = from.read(&mut buf) {
        if n == 0 || tx.send((Instant::now(), buf[..n].to_vec())).is_err() {
            break;
        }
    }
    drop(tx);
    let _ = writer.join();
}
