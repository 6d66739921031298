//! One supervisor for every host of child processes: the launcher's roles, a joined
//! host's roles and a sweep's runs. It owns what they share: starting and reaping the
//! children, restarts with back-off within a budget, the grace period between SIGTERM and
//! SIGKILL, Ctrl-C (a second one kills) and SIGTERM, and the one path by which a run
//! stops with the first reason why. A [`Host`] configures it with [`Rules`] and judges
//! what each exit means; it knows what its children are.
//!
//! Every wait is an event: a child's exit (its reaper task), a signal, the grace
//! deadline, a restart's back-off, or the host's tick.

use std::collections::BTreeMap;
use std::fmt::Debug;
use std::process::ExitStatus;
use std::time::Duration;

use anyhow::Context;
use tokio::signal::unix::{SignalKind, signal};
use tokio::sync::mpsc;
use tokio::time::{Instant, sleep_until};

/// How long children get to exit after SIGTERM (or after the learner's `STOP`).
pub(crate) const GRACE: Duration = Duration::from_secs(10);

/// How long a child waits before its `k`-th restart (k from 0): 0.5 s, doubling, at most
/// 8 s.
pub(crate) fn backoff(k: u32) -> Duration {
    Duration::from_millis(500u64.saturating_mul(1 << k.min(4)))
}

/// How a host wants its children supervised.
pub(crate) struct Rules {
    /// Restarts each child may have (by name).
    pub restarts: u32,
    /// Between SIGTERM and SIGKILL.
    pub grace: Duration,
    /// How often the host's [`Host::tick`] runs.
    pub tick: Duration,
    /// What a stop stops, for its messages ("every role", "this host's roles").
    pub children: &'static str,
}

/// Why the supervisor stops everything.
#[derive(Debug)]
pub(crate) enum Stop {
    /// The work is done: the children exit by themselves (the learner sent `STOP`).
    Finished,
    /// A signal, to this process or to a child first (the terminal signals the group), or
    /// the host's own reason to stop its children; the note (why) is printed once.
    Interrupted(String),
    /// Something failed: nothing can go on.
    Failed(String),
}

/// What one child's exit means, as its host judges it.
pub(crate) enum Exit {
    /// Nothing to do.
    Expected,
    /// Everything stops.
    Stop(Stop),
    /// The child failed and is not started again.
    Fail,
    /// The child is started again after its back-off while its budget lasts.
    Replace,
    /// Every child is stopped, then [`Host::relaunch`] starts them again after the
    /// back-off while the budget lasts; the text says what that does ("resuming the run
    /// from its last finished round").
    Relaunch(&'static str),
}

/// What the supervisor is doing when a child exits.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Phase {
    pub stopping: bool,
    pub relaunching: bool,
    /// This child was asked to leave ([`Action::Leave`]).
    pub leaving: bool,
}

/// What a host's tick asks for.
pub(crate) enum Action<K> {
    Start(K),
    /// SIGTERM to the live child of this kind, whose exit is then expected (an actor
    /// scaled away gives its blocks back); a pending restart of it is cancelled.
    Leave(K),
    /// (Only the joined host stops from a tick: its run is lost.)
    #[cfg_attr(not(feature = "hosts"), allow(dead_code))]
    Stop(Stop),
}

/// What the children are, to the supervisor.
pub(crate) trait Host {
    type Kind: Copy + Eq + Debug;

    /// The child's name, in messages and restart counts.
    fn name(&self, kind: Self::Kind) -> String;

    /// Starts `kind` (a restart starts it as it was first started; a relaunch's children
    /// are what [`Host::relaunch`] gives).
    fn spawn(&mut self, kind: Self::Kind) -> anyhow::Result<tokio::process::Child>;

    /// What `kind` exiting with `status` means.
    fn judge(&mut self, kind: Self::Kind, status: ExitStatus, phase: Phase) -> Exit;

    /// Where to look when `kind` failed: its log, and the end of what it said.
    fn failure_note(&self, _kind: Self::Kind) -> String {
        String::new()
    }

    /// The host's own work between events, while nothing stops: `kept` are the live
    /// children not asked to leave and those waiting for a restart.
    fn tick(&mut self, _kept: &[Self::Kind]) -> Vec<Action<Self::Kind>> {
        Vec::new()
    }

    /// Whether there is more to start (the supervisor ends once nothing runs and there
    /// is not).
    fn pending(&self) -> bool {
        false
    }

    /// A child could not be started by a tick: the stop it causes, if any.
    fn start_failed(&mut self, kind: Self::Kind, e: anyhow::Error) -> Option<Stop> {
        Some(Stop::Failed(format!(
            "cannot start {}: {e:#}",
            self.name(kind)
        )))
    }

    /// Every child is gone after a [`Exit::Relaunch`]: the children to start again, or
    /// `None` when nothing is left to do (the work is finished).
    fn relaunch(&mut self) -> anyhow::Result<Option<Vec<Self::Kind>>> {
        Ok(None)
    }
}

/// How the supervised work ended.
#[derive(Debug, Default)]
pub(crate) struct Report {
    pub finished: bool,
    pub interrupted: bool,
    /// The first failure.
    pub failure: Option<String>,
    /// Restarts each child had, by name.
    pub restarts: BTreeMap<String, u32>,
}

impl Report {
    /// `restarts: learner 1, actor-0 2`, or nothing.
    pub fn restarts_line(&self) -> Option<String> {
        (!self.restarts.is_empty()).then(|| {
            let list: Vec<String> = self
                .restarts
                .iter()
                .map(|(name, n)| format!("{name} {n}"))
                .collect();
            format!("restarts: {}", list.join(", "))
        })
    }
}

struct Child<K> {
    name: String,
    kind: K,
    pid: Option<u32>,
    exited: bool,
    leaving: bool,
}

/// See the module docs.
pub(crate) struct Supervisor<K> {
    rules: Rules,
    children: Vec<Child<K>>,
    report: Report,
    /// When stragglers get SIGKILL.
    deadline: Option<Instant>,
    killed: bool,
    /// SIGINTs this process received itself (a child exiting on the terminal's SIGINT
    /// first does not count as the first Ctrl-C).
    ctrl_c: u32,
    respawn: Vec<(Instant, K)>,
    /// Every child goes, then they start again at this moment.
    relaunch: Option<Instant>,
    exits: mpsc::UnboundedSender<(usize, std::io::Result<ExitStatus>)>,
    /// What [`Supervisor::run`] waits on: the children's exits, SIGINT, SIGTERM.
    events: Option<Events>,
}

struct Events {
    exits: mpsc::UnboundedReceiver<(usize, std::io::Result<ExitStatus>)>,
    sigint: tokio::signal::unix::Signal,
    sigterm: tokio::signal::unix::Signal,
}

impl<K: Copy + Eq + Debug> Supervisor<K> {
    /// A supervisor with no children yet. It takes this process's SIGINT and SIGTERM at
    /// once, so a Ctrl-C while children start still reaches the stop path (in a tokio
    /// runtime).
    pub fn new(rules: Rules) -> anyhow::Result<Self> {
        imitate_protocol::signals::install();
        let sigint = signal(SignalKind::interrupt()).context("cannot handle SIGINT")?;
        let sigterm = signal(SignalKind::terminate()).context("cannot handle SIGTERM")?;
        let (exits, rx) = mpsc::unbounded_channel();
        Ok(Self {
            rules,
            children: Vec::new(),
            report: Report::default(),
            deadline: None,
            killed: false,
            ctrl_c: 0,
            respawn: Vec::new(),
            relaunch: None,
            exits,
            events: Some(Events {
                exits: rx,
                sigint,
                sigterm,
            }),
        })
    }

    fn live(&self) -> impl Iterator<Item = &Child<K>> {
        self.children.iter().filter(|c| !c.exited)
    }

    fn stopping(&self) -> bool {
        let r = &self.report;
        r.finished || r.interrupted || r.failure.is_some()
    }

    /// Sends `sig` to every live child.
    pub fn signal_all(&self, sig: libc::c_int) {
        for c in self.live() {
            signal_child(c.pid, sig);
        }
    }

    /// Starts `kind` and a task that reports its exit.
    pub fn start<H: Host<Kind = K>>(&mut self, host: &mut H, kind: K) -> anyhow::Result<()> {
        let mut child = host.spawn(kind)?;
        let i = self.children.len();
        self.children.push(Child {
            name: host.name(kind),
            kind,
            pid: child.id(),
            exited: false,
            leaving: false,
        });
        let tx = self.exits.clone();
        tokio::spawn(async move {
            let status = child.wait().await;
            let _ = tx.send((i, status));
        });
        Ok(())
    }

    /// Starts every one of `kinds`; on a failure kills those started and says why.
    pub fn start_all<H: Host<Kind = K>>(
        &mut self,
        host: &mut H,
        kinds: &[K],
    ) -> anyhow::Result<()> {
        for &kind in kinds {
            if let Err(e) = self.start(host, kind) {
                self.signal_all(libc::SIGKILL);
                return Err(e);
            }
        }
        Ok(())
    }

    /// The one stop path: records why (the first failure is the one reported), sends
    /// SIGTERM to every live child unless the work finished (they exit by themselves),
    /// and gives them the grace period before SIGKILL. Restarts due are cancelled.
    pub fn begin_stop(&mut self, stop: Stop) {
        match stop {
            Stop::Finished => self.report.finished = true,
            Stop::Interrupted(note) => {
                if !self.report.interrupted {
                    eprintln!("{note}");
                }
                self.report.interrupted = true;
                self.signal_all(libc::SIGTERM);
            }
            Stop::Failed(why) => {
                self.report.failure.get_or_insert(why);
                self.signal_all(libc::SIGTERM);
            }
        }
        self.respawn.clear();
        self.relaunch = None;
        self.deadline
            .get_or_insert(Instant::now() + self.rules.grace);
    }

    /// Counts a restart of `name` if its budget allows one; the back-off before it.
    fn take_restart(&mut self, name: &str) -> Option<(u32, Duration)> {
        let used = self.report.restarts.entry(name.to_owned()).or_default();
        if *used >= self.rules.restarts {
            return None;
        }
        *used += 1;
        Some((*used, backoff(*used - 1)))
    }

    /// Child `i` exited with `status`.
    fn exited<H: Host<Kind = K>>(
        &mut self,
        host: &mut H,
        i: usize,
        status: std::io::Result<ExitStatus>,
    ) {
        let c = &mut self.children[i];
        (c.pid, c.exited) = (None, true);
        let (name, kind, leaving) = (c.name.clone(), c.kind, c.leaving);
        let status = match status {
            Ok(s) => s,
            // Cannot happen for a child we spawned; count it as failed.
            Err(e) => return self.begin_stop(Stop::Failed(format!("cannot wait for {name}: {e}"))),
        };
        let phase = Phase {
            stopping: self.stopping(),
            relaunching: self.relaunch.is_some(),
            leaving,
        };
        let (all, what) = match host.judge(kind, status, phase) {
            Exit::Expected => return,
            Exit::Stop(stop) => return self.begin_stop(stop),
            Exit::Fail => {
                let why = format!("{name} failed ({status}); {}", host.failure_note(kind));
                return self.begin_stop(Stop::Failed(why));
            }
            Exit::Replace => (false, "replacing it"),
            Exit::Relaunch(what) => (true, what),
        };
        let Some((k, wait)) = self.take_restart(&name) else {
            let budget = self.rules.restarts;
            let spent = if budget > 0 {
                format!(" (its {budget} restart(s) are spent)")
            } else {
                String::new()
            };
            let why = format!(
                "{name} failed ({status}){spent}; {}",
                host.failure_note(kind)
            );
            return self.begin_stop(Stop::Failed(why));
        };
        let (budget, at) = (self.rules.restarts, Instant::now() + wait);
        if all {
            let note = host.failure_note(kind);
            let log = note.lines().next().unwrap_or_default();
            say!("{name} failed ({status}); {what} in {wait:.1?} (restart {k} of {budget}); {log}");
            // Every child goes, then they start again.
            self.signal_all(libc::SIGTERM);
            self.deadline = Some(Instant::now() + self.rules.grace);
            self.relaunch = Some(at);
        } else {
            say!("{name} died ({status}); {what} in {wait:.1?} (restart {k} of {budget})");
            self.respawn.push((at, kind));
        }
    }

    fn sigint(&mut self) {
        self.ctrl_c += 1;
        let children = self.rules.children;
        if self.ctrl_c > 1 {
            eprintln!("interrupted again: killing {children}");
            self.signal_all(libc::SIGKILL);
            self.killed = true;
        } else {
            // The terminal sent SIGINT to the children too; make sure of it.
            self.begin_stop(Stop::Interrupted(format!(
                "interrupted: stopping {children} (Ctrl-C again to kill) ..."
            )));
        }
    }

    fn deadline_passed(&mut self) {
        for c in self.live() {
            let grace = self.rules.grace;
            eprintln!("{} did not exit within {grace:?}: killing it", c.name);
            signal_child(c.pid, libc::SIGKILL);
        }
        self.killed = true;
        self.deadline = None;
    }

    /// The live children not asked to leave, and those about to be started again.
    fn kept(&self) -> Vec<K> {
        let live = self.live().filter(|c| !c.leaving).map(|c| c.kind);
        live.chain(self.respawn.iter().map(|(_, k)| *k)).collect()
    }

    fn act<H: Host<Kind = K>>(&mut self, host: &mut H, actions: Vec<Action<K>>) {
        for a in actions {
            match a {
                Action::Start(kind) => {
                    if let Err(e) = self.start(host, kind)
                        && let Some(stop) = host.start_failed(kind, e)
                    {
                        self.begin_stop(stop);
                    }
                }
                Action::Leave(kind) => {
                    self.respawn.retain(|(_, k)| *k != kind);
                    for c in self.children.iter_mut() {
                        if c.kind == kind && !c.exited && !c.leaving {
                            c.leaving = true;
                            signal_child(c.pid, libc::SIGTERM);
                        }
                    }
                }
                Action::Stop(stop) => self.begin_stop(stop),
            }
        }
    }

    /// After a relaunch's wait, with every child gone: false when supervision ends.
    fn relaunched<H: Host<Kind = K>>(&mut self, host: &mut H) -> anyhow::Result<bool> {
        (self.relaunch, self.deadline, self.killed) = (None, None, false);
        self.respawn.clear();
        match host.relaunch() {
            Ok(Some(kinds)) => {
                self.start_all(host, &kinds)?;
                Ok(true)
            }
            Ok(None) => {
                self.report.finished = true;
                Ok(false)
            }
            Err(e) => {
                self.report.failure = Some(format!("{e:#}"));
                Ok(false)
            }
        }
    }

    /// Supervises until every child is reaped and nothing is left to start. Signals are
    /// this process's own (see [`imitate_protocol::signals`]); an error is a relaunch
    /// that could not start its children (those started are killed).
    pub async fn run<H: Host<Kind = K>>(mut self, host: &mut H) -> anyhow::Result<Report> {
        let Some(mut ev) = self.events.take() else {
            anyhow::bail!("a supervisor runs once");
        };
        let mut tick = tokio::time::interval(self.rules.tick);
        loop {
            if self.live().next().is_none() {
                match self.relaunch {
                    Some(at) if !self.stopping() => {
                        tokio::time::sleep_until(at).await;
                        if self.relaunched(host)? {
                            continue;
                        }
                        break;
                    }
                    _ if self.respawn.is_empty() && (self.stopping() || !host.pending()) => {
                        break;
                    }
                    _ => {}
                }
            }
            let deadline = self.deadline;
            let next_respawn = self.respawn.iter().map(|(at, _)| *at).min();
            let ticking = !self.stopping() && self.relaunch.is_none();
            tokio::select! {
                // Exits first, so a child that has just been reaped is marked before any
                // signal branch could address its pid.
                biased;
                msg = ev.exits.recv() => {
                    let Some((i, status)) = msg else { break };
                    self.exited(host, i, status);
                }
                // A stream may hold a signal from before this call (a library host runs
                // one call after another in one process: a Ctrl-C of an earlier run on
                // threads reached tokio's handler too); the process's own flag, cleared at
                // each call's start and set by every SIGINT and SIGTERM, says whether it
                // is this one's.
                _ = ev.sigint.recv() => if imitate_protocol::signals::received().is_some() {
                    self.sigint()
                },
                _ = ev.sigterm.recv() => if imitate_protocol::signals::received().is_some() {
                    let children = self.rules.children;
                    self.begin_stop(Stop::Interrupted(format!("terminated: stopping {children} ...")))
                },
                _ = async { sleep_until(deadline.unwrap_or_else(Instant::now)).await },
                    if deadline.is_some() && !self.killed => self.deadline_passed(),
                _ = async { sleep_until(next_respawn.unwrap_or_else(Instant::now)).await },
                    if next_respawn.is_some() => {
                    let now = Instant::now();
                    let due: Vec<K> = self.respawn.iter().filter(|(at, _)| *at <= now).map(|(_, k)| *k).collect();
                    self.respawn.retain(|(at, _)| *at > now);
                    for kind in due {
                        if let Err(e) = self.start(host, kind) {
                            let name = host.name(kind);
                            self.begin_stop(Stop::Failed(format!("cannot restart {name}: {e:#}")));
                        }
                    }
                }
                _ = tick.tick(), if ticking => {
                    let actions = host.tick(&self.kept());
                    self.act(host, actions);
                }
            }
        }
        Ok(self.report)
    }
}

/// The role gets SIGTERM when this launcher dies, however it dies (`kill -9` included), and
/// stops cleanly as on Ctrl-C instead of running on alone. Linux's parent-death signal
/// follows the thread that spawned the child: the launcher spawns every role from its
/// one runtime thread, the main thread, which lives until the run is over (and `sweep`
/// its runs from its main thread).
pub(crate) fn exit_with_parent(cmd: &mut std::process::Command) {
    #[cfg(target_os = "linux")]
    {
        // SAFETY: getpid(2) here; prctl(2), getppid(2) and raise(3) between fork and exec
        // are async-signal-safe and touch no memory of the parent.
        use std::os::unix::process::CommandExt as _;
        let parent = unsafe { libc::getpid() };
        unsafe {
            cmd.pre_exec(move || {
                if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM) != 0 {
                    return Err(std::io::Error::last_os_error());
                }
                // The launcher died before prctl: the signal would never come.
                if libc::getppid() != parent {
                    libc::raise(libc::SIGTERM);
                }
                Ok(())
            });
        }
    }
    #[cfg(not(target_os = "linux"))]
    let _ = cmd;
}

fn signal_child(pid: Option<u32>, sig: libc::c_int) {
    if let Some(pid) = pid {
        // SAFETY: kill(2) only. The pid is one we spawned whose exit the loop has not yet
        // seen; exits are handled before signals (`biased`), so the only window for reuse
        // is between the reaper task's wait and its message, which a new process would have
        // to fill with the same pid.
        unsafe {
            libc::kill(pid as libc::pid_t, sig);
        }
    }
}
