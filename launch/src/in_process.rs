//! Every role of a run as a thread of one process (`imitate run --in-process`), over
//! iceoryx2 `local` services: the same loops as the role processes, the same data, one
//! process to debug or profile. The protocol's tests run here too.
//!
//! Each role has its own [`Shutdown`] handle ([`Handles`]), so a role can be stopped
//! alone (as a test makes an actor vanish); a role that fails or panics stops all the
//! others, and is reported.

use std::thread;

use imitate_actor::{ActorError, ActorSummary};
use imitate_expert::labeller::{LabellerError, LabellerSummary};
use imitate_learner::{LearnerError, Progress, RunSummary};
use imitate_protocol::{Shutdown, Wire, local};

use crate::role_host::{Ended, RoleSpec};
use crate::rundir::{RunDir, schema};

/// The stop handles of a run's roles.
#[derive(Debug, Clone)]
pub struct Handles {
    pub learner: Shutdown,
    pub expert: Shutdown,
    pub actors: Vec<Shutdown>,
}

impl Handles {
    /// One handle for every role: they stop together (on the process's signals, with
    /// [`Shutdown::on_signals`]).
    pub fn shared(shutdown: Shutdown, actors: usize) -> Self {
        Self {
            learner: shutdown.clone(),
            expert: shutdown.clone(),
            actors: vec![shutdown; actors],
        }
    }

    fn trigger_all(&self) {
        self.learner.trigger();
        self.expert.trigger();
        self.actors.iter().for_each(Shutdown::trigger);
    }
}

/// How each role's loop ended.
#[derive(Debug)]
pub struct Outcome {
    pub learner: Result<RunSummary, LearnerError>,
    /// The labellers' summaries added up, or the first labeller's failure.
    pub expert: Result<LabellerSummary, RoleFailure>,
    pub actors: Vec<Result<ActorSummary, RoleFailure>>,
}

/// Why a role thread ended without a summary.
#[derive(Debug, thiserror::Error)]
pub enum RoleFailure {
    #[error(transparent)]
    Wire(#[from] imitate_protocol::WireError),
    #[error(transparent)]
    Labeller(#[from] LabellerError),
    #[error(transparent)]
    Actor(#[from] ActorError),
    #[error(transparent)]
    Expert(#[from] imitate_expert::ExpertError),
    #[error("{role} panicked: {message}")]
    Panicked { role: String, message: String },
}

/// Runs one role; if it fails (cannot start, or its loop ends in an error) or panics,
/// every other role is stopped too, so nothing is left waiting on it (the failure itself
/// is returned, or the panic goes on).
fn stops_all_on_failure(
    handles: &Handles,
    role: impl FnOnce() -> Result<Ended, RoleFailure>,
) -> Result<Ended, RoleFailure> {
    struct Guard<'a>(&'a Handles, bool);
    impl Drop for Guard<'_> {
        fn drop(&mut self) {
            if self.1 {
                self.0.trigger_all();
            }
        }
    }
    let mut guard = Guard(handles, true);
    let result = role();
    guard.1 = match &result {
        Err(_) => true,
        Ok(Ended::Learner(r)) => r.is_err(),
        Ok(Ended::Labeller(r)) => r.is_err(),
        Ok(Ended::Actor(r)) => r.is_err(),
    };
    result
}

/// Runs the roles of `run` (its config, directory and namespace) on threads until the
/// learner ends; `progress` gets the learner's reports.
pub fn run(
    run: &RunDir,
    resume: bool,
    handles: &Handles,
    progress: &mut (dyn FnMut(Progress) + Send),
) -> anyhow::Result<Outcome> {
    let config = &run.config;
    let spec = imitate_envs::spec(&config.env.id)?;
    let schema = schema(config)?;
    // Checked here once; each role builds its own (an expert is not shared between threads,
    // as it is not between processes).
    crate::role_host::actor_expert(config)?;
    anyhow::ensure!(
        handles.actors.len() == config.run.actors,
        "{} actor handles for {} actors",
        handles.actors.len(),
        config.run.actors
    );
    let ns = &run.namespace;
    // The handle that stops a role alone.
    let handle = |role: RoleSpec| match role {
        RoleSpec::Learner { .. } => &handles.learner,
        RoleSpec::Labeller(_) => &handles.expert,
        RoleSpec::Actor(i) => &handles.actors[i as usize],
    };
    let roles = RoleSpec::all(config, resume);
    let mut learner_progress = Some(progress);
    Ok(thread::scope(|scope| {
        let threads: Vec<_> = roles
            .iter()
            .map(|&role| {
                let shutdown = handle(role);
                let schema = schema.clone();
                let spec = &spec;
                let progress = match role {
                    RoleSpec::Learner { .. } => learner_progress.take(),
                    _ => None,
                };
                scope.spawn(move || {
                    stops_all_on_failure(handles, || {
                        let loaded = role.load(config)?;
                        let wire = Wire::<local::Service>::connect(
                            ns,
                            schema,
                            role.role(),
                            shutdown.clone(),
                        )?;
                        let mut quiet = |_: Progress| {};
                        let progress: &mut dyn FnMut(Progress) = match progress {
                            Some(p) => p,
                            None => &mut quiet,
                        };
                        Ok(loaded.run(&wire, config, spec, &run.path, progress))
                    })
                })
            })
            .collect();
        let ended = roles.iter().zip(threads).map(|(role, thread)| {
            let ended = thread.join().unwrap_or_else(|p| {
                Err(RoleFailure::Panicked {
                    role: role.role().name(),
                    message: panic_message(&p),
                })
            });
            (*role, ended)
        });
        outcome(ended.collect())
    }))
}

/// How each role's loop ended, from what each role thread returned.
fn outcome(ended: Vec<(RoleSpec, Result<Ended, RoleFailure>)>) -> Outcome {
    let mut learner = Err(LearnerError::Input {
        message: "the learner did not run".into(),
    });
    // The labellers' summaries added up; the first that failed, if one did.
    let mut expert = Ok(LabellerSummary::default());
    let mut actors = Vec::new();
    for (role, ended) in ended {
        match (role, ended) {
            (_, Ok(Ended::Learner(r))) => learner = r,
            (_, Ok(Ended::Labeller(r))) => {
                expert = add_labeller(expert, r.map_err(RoleFailure::from))
            }
            (_, Ok(Ended::Actor(r))) => actors.push(r.map_err(RoleFailure::from)),
            (RoleSpec::Learner { .. }, Err(e)) => {
                learner = Err(LearnerError::Input {
                    message: format!("the {e}"),
                })
            }
            (RoleSpec::Labeller(_), Err(e)) => expert = add_labeller(expert, Err(e)),
            (RoleSpec::Actor(_), Err(e)) => actors.push(Err(e)),
        }
    }
    Outcome {
        learner,
        expert,
        actors,
    }
}

/// The labellers' summaries so far and one more: added up, or the first failure.
fn add_labeller(
    sum: Result<LabellerSummary, RoleFailure>,
    one: Result<LabellerSummary, RoleFailure>,
) -> Result<LabellerSummary, RoleFailure> {
    match (sum, one) {
        (Ok(sum), Ok(one)) => Ok(LabellerSummary {
            received: sum.received + one.received,
            labelled: sum.labelled + one.labelled,
            dropped_non_finite_obs: sum.dropped_non_finite_obs + one.dropped_non_finite_obs,
            dropped_non_finite_label: sum.dropped_non_finite_label + one.dropped_non_finite_label,
            stopped: sum.stopped.or(one.stopped),
        }),
        (Err(e), _) | (_, Err(e)) => Err(e),
    }
}

fn panic_message(p: &Box<dyn std::any::Any + Send>) -> String {
    p.downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| p.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "(no message)".into())
}

#[cfg(test)]
mod tests {
    //! The round protocol between real role loops on threads (local services): fast, and
    //! with fakes where a test needs a peer that misbehaves.

    use std::path::Path;
    use std::sync::mpsc;
    use std::time::Duration;

    use imitate_config::Config;
    use imitate_protocol::messages::{
        ActorReport, BatchHeader, RoundCommand, TransitionLayout, batch_kind, phase, report_kind,
    };
    use imitate_protocol::{Role, Schema, Sender, StopCause, WaitOutcome, WireError};

    use super::*;

    impl Handles {
        /// A separate manual handle per role, each stopped alone by [`Shutdown::trigger`].
        fn separate(actors: usize) -> Self {
            Self {
                learner: Shutdown::manual(),
                expert: Shutdown::manual(),
                actors: (0..actors).map(|_| Shutdown::manual()).collect(),
            }
        }
    }

    /// A reacher DAgger run small enough to take well under a second per round.
    fn config(name: &str, actors: usize, rounds: u32) -> Config {
        let text = format!(
            "[run]\nname = \"{name}\"\nactors = {actors}\n[env]\nid = \"reacher\"\n\
             [algorithm]\nkind = \"dagger\"\nrounds = {rounds}\nexpert_episodes = 6\n\
             episodes_per_round = 6\n[train]\nsteps_per_round = 50\n[eval]\nepisodes = 4\n\
             [actor]\nenvs_per_actor = 4\nbatch_rows = 64\n"
        );
        Config::parse(&text, Path::new("test.toml")).unwrap()
    }

    /// Runs `test` in a fresh folder (removed afterwards), failing if it takes longer than
    /// `limit`.
    fn in_scratch(name: &str, limit: Duration, test: impl FnOnce(&Path) + Send + 'static) {
        let dir =
            std::env::temp_dir().join(format!("imitate-threads-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let out = dir.clone();
        within(limit, move || test(&out));
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// Runs `f` on a thread and fails the test if it takes longer than `limit` (a hang
    /// is a failure, not a stuck test run).
    fn within<T: Send + 'static>(limit: Duration, f: impl FnOnce() -> T + Send + 'static) -> T {
        let (tx, rx) = mpsc::channel();
        let test = std::thread::spawn(move || {
            let r = f();
            let _ = tx.send(());
            r
        });
        if let Err(mpsc::RecvTimeoutError::Timeout) = rx.recv_timeout(limit) {
            panic!("did not finish within {limit:?}");
        }
        test.join().unwrap_or_else(|p| std::panic::resume_unwind(p))
    }

    /// Every role of `run` on threads; `on_progress` sees the learner's reports.
    fn run_threads(
        run: &RunDir,
        handles: &Handles,
        mut on_progress: impl FnMut(Progress) + Send,
    ) -> Outcome {
        super::run(run, false, handles, &mut on_progress).unwrap()
    }

    #[test]
    fn a_dagger_run_stores_every_row_once_whatever_the_actor_count() {
        in_scratch("dagger", Duration::from_secs(120), |out| {
            let mut shards = Vec::new();
            for actors in [2, 1] {
                let run = RunDir::create(out, config(&format!("n{actors}"), actors, 1)).unwrap();
                let handles = Handles::separate(actors);
                let o = run_threads(&run, &handles, |_| {});
                let s = o.learner.expect("the learner finishes");
                // 6 demonstrations + 6 rollouts, 50 steps each, every row once.
                let r = s.rows;
                assert_eq!((r.produced, r.labelled, r.stored), (600, 600, 600), "{r:?}");
                assert_eq!(
                    (r.dropped_by_expert, r.dropped_stale, r.unaccounted()),
                    (0, 0, 0)
                );
                assert_eq!(s.rounds.len(), 2);
                assert_eq!(s.rounds[1].weights_version, 2);
                assert_eq!(s.final_eval.episodes, 4);
                // Every peer left on the learner's STOP, and between them sent every row.
                assert_eq!(o.expert.unwrap().stopped, None);
                let actors: Vec<ActorSummary> = o.actors.into_iter().map(Result::unwrap).collect();
                assert!(actors.iter().all(|a| a.stopped.is_none()), "{actors:?}");
                // The 600 steps and each of the 12 episodes' final observation.
                assert_eq!(actors.iter().map(|a| a.rows).sum::<u64>(), 612);
                let data =
                    imitate_learner::shards::load_rounds(&run.path, "reacher", 10, 2).unwrap();
                for (_, rows) in &data {
                    assert_eq!(rows.final_episodes, (0..6).collect::<Vec<u32>>());
                    assert!(
                        rows.rewards.iter().all(|r| r.is_finite()),
                        "{:?}",
                        rows.rewards
                    );
                    // Reacher's episodes run their 50 steps and are truncated.
                    let ends: Vec<u32> = rows.flags.iter().map(|f| f & 3).collect();
                    assert_eq!(ends.iter().filter(|&&f| f == 2).count(), 6);
                    assert_eq!(ends.iter().filter(|&&f| f != 0).count(), 6);
                }
                let logged = imitate_learner::log::read(&run.path.join("log.csv")).unwrap();
                assert_eq!(logged.len(), 2);
                assert_eq!(logged[1].rows, r);
                shards.push(["round-000", "round-001"].map(|f| {
                    std::fs::read(run.path.join(format!("dataset/{f}.safetensors"))).unwrap()
                }));
            }
            assert!(
                shards[0] == shards[1],
                "the dataset depends on the number of actors"
            );
        });
    }

    /// DAgger with beta strictly between 0 and 1 (linear: 0.5 in round 1): the rows the
    /// expert executed are labelled and stored like the others.
    #[test]
    fn mixed_rounds_store_every_row_the_expert_executed_too() {
        in_scratch("mixed", Duration::from_secs(120), |out| {
            let mut cfg = config("mixed", 2, 2);
            cfg.algorithm.beta = imitate_config::BetaSchedule::Linear;
            let run = RunDir::create(out, cfg).unwrap();
            let s = run_threads(&run, &Handles::separate(2), |_| {})
                .learner
                .unwrap();
            assert_eq!(s.rounds[1].beta, 0.5);
            let r = s.rows;
            assert_eq!((r.produced, r.labelled, r.stored), (900, 900, 900), "{r:?}");
            assert_eq!(r.dropped(), 0);
        });
    }

    /// `warm_start = false` starts every round from fresh weights; `true` goes on from the
    /// last round's. Either way the normaliser is fitted once, after round 0, and stays.
    #[test]
    fn warm_start_and_the_frozen_normaliser() {
        in_scratch("warm", Duration::from_secs(120), |out| {
            let mut moved = Vec::new();
            for warm in [true, false] {
                let mut cfg = config(&format!("warm-{warm}"), 1, 2);
                cfg.algorithm.warm_start = warm;
                // One Adam step per round: warm weights move by about lr, fresh ones by
                // their whole initial scale.
                cfg.train.steps_per_round = 1;
                let run = RunDir::create(out, cfg).unwrap();
                run_threads(&run, &Handles::separate(1), |_| {})
                    .learner
                    .unwrap();
                let ckpt = |round: u32| {
                    imitate_policy::Policy::load(
                        &imitate_learner::RunPaths::new(&run.path).checkpoint(round),
                        Some("reacher"),
                    )
                    .unwrap()
                };
                let rounds: Vec<_> = (0..3).map(ckpt).collect();
                for p in &rounds[1..] {
                    assert_eq!(p.normaliser, rounds[0].normaliser, "the normaliser moved");
                }
                let (a, b) = (rounds[1].parameters(), rounds[2].parameters());
                let step = a
                    .iter()
                    .zip(&b)
                    .map(|(x, y)| (x - y).abs())
                    .fold(0.0, f32::max);
                moved.push(step);
            }
            assert!(moved[0] < 2e-3, "warm start moved a weight by {}", moved[0]);
            assert!(
                moved[1] > 5e-2,
                "a fresh start moved no weight by more than {}",
                moved[1]
            );
        });
    }

    #[test]
    fn a_stop_in_the_middle_of_a_round_stops_every_role() {
        in_scratch("stop", Duration::from_secs(120), |out| {
            let run = RunDir::create(out, config("stop", 2, 50)).unwrap();
            // One handle for all, as a Ctrl-C reaches every role of a process.
            let handles = Handles::shared(Shutdown::manual(), 2);
            let all = handles.learner.clone();
            let o = run_threads(&run, &handles, move |p| {
                // Round 0 is logged; the learner is about to collect round 1.
                if matches!(p, Progress::Round(r) if r.round == 0) {
                    all.trigger();
                }
            });
            match o.learner {
                Err(LearnerError::Stopped {
                    round: 1,
                    stage: "collecting",
                    cause: StopCause::Requested,
                }) => {}
                other => panic!("{other:?}"),
            }
            assert!(o.expert.is_ok(), "{:?}", o.expert);
            assert!(o.actors.iter().all(Result::is_ok), "{:?}", o.actors);
            let logged = imitate_learner::log::read(&run.path.join("log.csv")).unwrap();
            assert_eq!(logged.len(), 1, "only the finished round is logged");
        });
    }

    /// An actor asked to leave after round 0 (its stop handle: SIGTERM for a process)
    /// says BYE; the run goes on with the other and stores every row, as without it.
    #[test]
    fn an_actor_that_leaves_mid_run_leaves_the_data_unchanged() {
        in_scratch("leave", Duration::from_secs(120), |out| {
            let run = RunDir::create(out, config("leave", 2, 3)).unwrap();
            let handles = Handles::separate(2);
            let actor_1 = handles.actors[1].clone();
            let o = run_threads(&run, &handles, move |p| {
                if matches!(p, Progress::Round(r) if r.round == 0) {
                    actor_1.trigger();
                }
            });
            let s = o.learner.expect("the run goes on without actor-1");
            let r = s.rows;
            assert_eq!(
                (r.produced, r.stored, r.unaccounted()),
                (1200, 1200, 0),
                "{r:?}"
            );
            assert_eq!(s.rounds.last().unwrap().peers_left, 1);
            let a1 = o.actors[1].as_ref().unwrap();
            assert_eq!(a1.stopped, Some(StopCause::Requested));
            assert!(o.actors[0].as_ref().unwrap().stopped.is_none());
        });
    }

    /// Two labellers (`expert.processes = 2`) each label their partition of the blocks:
    /// the dataset is byte for byte the one labeller's.
    #[test]
    fn two_labellers_store_the_dataset_of_one() {
        in_scratch("labellers", Duration::from_secs(120), |out| {
            let mut shards = Vec::new();
            for m in [1, 2] {
                let mut cfg = config(&format!("m{m}"), 2, 1);
                cfg.expert.processes = m;
                let run = RunDir::create(out, cfg).unwrap();
                let s = run_threads(&run, &Handles::separate(2), |_| {})
                    .learner
                    .expect("the learner finishes");
                assert_eq!((s.rows.stored, s.rows.unaccounted()), (600, 0));
                shards.push(["round-000", "round-001"].map(|f| {
                    std::fs::read(run.path.join(format!("dataset/{f}.safetensors"))).unwrap()
                }));
            }
            assert!(shards[0] == shards[1], "two labellers changed the dataset");
        });
    }

    fn connect_as(run: &RunDir, role: Role, shutdown: &Shutdown) -> Wire<local::Service> {
        let schema = schema(&run.config).unwrap();
        Wire::connect(&run.namespace, schema, role, shutdown.clone()).unwrap()
    }

    /// Runs the real loop of `role` of `run` on this thread, as the thread host does.
    fn real(run: &RunDir, role: RoleSpec, shutdown: &Shutdown) -> Ended {
        let loaded = role.load(&run.config).unwrap();
        let wire = connect_as(run, role.role(), shutdown);
        let spec = imitate_envs::spec(&run.config.env.id).unwrap();
        loaded.run(&wire, &run.config, &spec, &run.path, &mut |_| {})
    }

    /// The first labeller of `run`.
    fn labeller(run: &RunDir) -> RoleSpec {
        RoleSpec::all(&run.config, false)[1]
    }

    /// What a fake actor does with the one block it claims of a COLLECT command.
    enum Collect {
        /// Sent these rows; report DONE with their count.
        Sent(u64),
        /// Drop the node there and then: no BYE, no DONE.
        Vanish,
    }

    /// A fake actor `index`: says hello, claims one block of each command at a time (the
    /// tests' configs make a command one block), answers an EVALUATE block with a DONE of
    /// no episodes, and hands each COLLECT or ROLLOUT block to `on_collect` (with its
    /// transitions sender and the header its rows must carry).
    fn fake_actor(
        run: &RunDir,
        index: u32,
        mut on_collect: impl FnMut(
            &Sender<local::Service, [f32], BatchHeader>,
            &RoundCommand,
            BatchHeader,
        ) -> Collect,
    ) -> Result<(), WireError> {
        let wire = connect_as(run, Role::Actor(index), &Shutdown::manual());
        let control = wire.control_receiver()?;
        let grants = wire.grants_receiver()?;
        let reports = wire.reports_sender()?;
        let me = wire.incarnation();
        let stride = TransitionLayout {
            obs_dim: 10,
            act_dim: 2,
        }
        .stride();
        let transitions = imitate_actor::role::rows_sender(&wire, &run.config.plan(), 64 * stride)?;
        let report = |c: &RoundCommand, kind: u32, rows: u64, claim: u32| {
            reports.send(ActorReport {
                seq: c.seq,
                rows,
                incarnation: me,
                kind,
                actor: index,
                round: c.round,
                phase: c.phase,
                weights_us: imitate_protocol::messages::UNKNOWN_US,
                claim,
                ..Default::default()
            })
        };
        report(&RoundCommand::default(), report_kind::HELLO, 0, 0)?;
        let (mut last, mut current, mut asked) = (0, None::<RoundCommand>, false);
        // Grants of a command not seen yet: the learner sends a command and then its
        // grants, and this loop may read the grants between the two (as the real actor,
        // it keeps them for the command).
        let mut early = Vec::new();
        loop {
            control.drain(|c| {
                if c.seq > last {
                    last = c.seq;
                    current = Some(c);
                    asked = false;
                }
            })?;
            grants.drain(|g| {
                if g.incarnation == me && g.episodes > 0 && g.seq >= last {
                    early.push(g);
                }
            })?;
            let seq = current.map(|c| c.seq);
            let (granted, later): (Vec<_>, Vec<_>) =
                early.drain(..).partition(|g| Some(g.seq) == seq);
            early = later.into_iter().filter(|g| g.seq > last).collect();
            if let Some(c) = current {
                match c.phase {
                    phase::IDLE => {
                        report(&c, report_kind::HELLO, 0, 0)?;
                        current = None;
                    }
                    phase::COLLECT | phase::ROLLOUT | phase::EVALUATE if !asked => {
                        report(&c, report_kind::CLAIM, 0, 0)?;
                        asked = true;
                    }
                    phase::COLLECT | phase::ROLLOUT | phase::EVALUATE => {}
                    _ => return Ok(()),
                }
            }
            for g in granted {
                let Some(c) = current else { break };
                let header = BatchHeader {
                    kind: batch_kind::ROWS,
                    actor: index,
                    round: c.round,
                    claim: g.claim,
                    block: g.block,
                    incarnation: me,
                    ..Default::default()
                };
                if c.phase == phase::EVALUATE {
                    report(&c, report_kind::DONE, 0, g.claim)?;
                } else {
                    match on_collect(&transitions, &c, header) {
                        Collect::Sent(rows) => {
                            let end = BatchHeader {
                                kind: batch_kind::END_OF_BLOCK,
                                total_rows: rows,
                                ..header
                            };
                            transitions.send(end, &[])?;
                            report(&c, report_kind::DONE, rows, g.claim)?;
                        }
                        Collect::Vanish => return Ok(()),
                    }
                }
                // One block a command: the next is asked for only by a new command.
            }
            if wire.wait(Duration::from_millis(50)) == WaitOutcome::Stop {
                return Err(wire.stopped());
            }
        }
    }

    /// The real learner and labeller of `run` with fake actor 0 collecting by `collect`;
    /// the learner's summary.
    fn with_fake_actor(
        run: &RunDir,
        collect: impl FnMut(
            &Sender<local::Service, [f32], BatchHeader>,
            &RoundCommand,
            BatchHeader,
        ) -> Collect
        + Send,
    ) -> RunSummary {
        let handles = Handles::separate(1);
        let labels = run.config.plan().labelled();
        let learner = std::thread::scope(|s| {
            let fake = s.spawn(|| fake_actor(run, 0, collect));
            let learner =
                s.spawn(|| real(run, RoleSpec::Learner { resume: false }, &handles.learner));
            // PPO runs no expert.
            let expert = labels.then(|| s.spawn(|| real(run, labeller(run), &handles.expert)));
            fake.join().unwrap().unwrap();
            if let Some(e) = expert {
                e.join().unwrap();
            }
            learner.join().unwrap()
        });
        match learner {
            Ended::Learner(Ok(summary)) => summary,
            other => panic!("{other:?}"),
        }
    }

    /// An actor that claims a block and vanishes (its node dropped, no BYE): the learner
    /// notices, gives its block to the other actor, and the run finishes with every row.
    #[test]
    fn an_actor_gone_without_a_word_gives_its_block_to_the_others() {
        in_scratch("gone", Duration::from_secs(120), |out| {
            let mut cfg = config("gone", 2, 1);
            // Training long enough (more than the learner's 250 ms liveness period) that
            // the vanished node is found gone, not only its blocks backed up.
            cfg.train.steps_per_round = 5000;
            let run = RunDir::create(out, cfg).unwrap();
            let handles = Handles::separate(2);
            let (learner, expert, actor) = std::thread::scope(|s| {
                let fake = s.spawn(|| fake_actor(&run, 1, |_, _, _| Collect::Vanish));
                let learner =
                    s.spawn(|| real(&run, RoleSpec::Learner { resume: false }, &handles.learner));
                let expert = s.spawn(|| real(&run, labeller(&run), &handles.expert));
                let actor = s.spawn(|| real(&run, RoleSpec::Actor(0), &handles.actors[0]));
                fake.join().unwrap().unwrap();
                (
                    learner.join().unwrap(),
                    expert.join().unwrap(),
                    actor.join().unwrap(),
                )
            });
            let Ended::Learner(Ok(s)) = learner else {
                panic!("{learner:?}")
            };
            let r = s.rows;
            assert_eq!((r.produced, r.labelled, r.stored), (600, 600, 600), "{r:?}");
            assert_eq!(r.unaccounted(), 0);
            assert_eq!(s.rounds.last().unwrap().peers_left, 1);
            // The others leave on the learner's STOP.
            assert!(
                matches!(expert, Ended::Labeller(Ok(ref s)) if s.stopped.is_none()),
                "{expert:?}"
            );
            assert!(
                matches!(actor, Ended::Actor(Ok(ref s)) if s.stopped.is_none()),
                "{actor:?}"
            );
        });
    }

    /// A one-round BC run on reacher for one fake actor (no demonstrations of its own:
    /// the fake sends the rows), and the layout its rows are written in.
    fn bc_run_with_fake_actor(out: &Path, name: &str) -> (RunDir, TransitionLayout) {
        let mut cfg = config(name, 1, 0);
        cfg.algorithm.kind = imitate_config::AlgorithmKind::Bc;
        // Every command one block: the fake claims once.
        cfg.actor.block_episodes = 64;
        let layout = TransitionLayout {
            obs_dim: 10,
            act_dim: 2,
        };
        (RunDir::create(out, cfg).unwrap(), layout)
    }

    /// Sends, for command `c`, one batch per `(episode, weights version, rows)`: reacher
    /// rows from the episode's reset state, the last one terminated, each with a
    /// log-probability (which only PPO reads).
    fn send_episodes(
        tx: &Sender<local::Service, [f32], BatchHeader>,
        block: BatchHeader,
        layout: TransitionLayout,
        episodes: &[(u32, u64, u32)],
    ) {
        let mut env = imitate_envs::make("reacher").unwrap();
        let mut obs = vec![0.0; layout.obs_dim];
        for &(episode, version, rows) in episodes {
            env.reset(episode as u64, &mut obs);
            let mut data = vec![0.0; rows as usize * layout.stride()];
            for (step, row) in data.chunks_exact_mut(layout.stride()).enumerate() {
                let flags = if step as u32 == rows - 1 {
                    imitate_protocol::messages::row_flags::TERMINATED
                } else {
                    0
                };
                layout.write(row, &obs, &[0.1, -0.1], -1.0, flags, episode, step as u32);
                layout.set_logp(row, -1.5);
            }
            let header = BatchHeader {
                rows,
                weights_version: version,
                ..block
            };
            tx.send(header, &data).unwrap();
        }
    }

    #[test]
    fn rows_stamped_with_another_weights_version_are_counted_stale() {
        in_scratch("stale", Duration::from_secs(120), |out| {
            let (run, layout) = bc_run_with_fake_actor(out, "stale");
            // Round 0 executes the expert, so its rows must say weights version 0: the
            // fake sends 3 rows that do and 2 that claim version 5.
            let collect = |tx: &Sender<local::Service, [f32], BatchHeader>,
                           _: &RoundCommand,
                           block: BatchHeader| {
                send_episodes(tx, block, layout, &[(0, 0, 3), (1, 5, 2)]);
                Collect::Sent(5)
            };
            let r = with_fake_actor(&run, collect).rows;
            assert_eq!((r.produced, r.labelled, r.stored), (5, 3, 3), "{r:?}");
            assert_eq!((r.dropped_stale, r.unaccounted()), (2, 0), "{r:?}");
        });
    }

    /// With `expert.kind = "policy"` the labeller and the actors' beta-mixing use the
    /// checkpoint: every stored label is that policy's deterministic action on its row's
    /// observation, bit for bit (here an untrained policy, so no oracle could agree).
    #[test]
    fn a_policy_expert_labels_every_row() {
        in_scratch("policy-expert", Duration::from_secs(120), |out| {
            let mut cfg = config("policy-expert", 2, 1);
            let spec = imitate_envs::spec("reacher").unwrap();
            let meta = imitate_learner::policy_meta(&cfg, &spec);
            let expert = imitate_policy::Trainer::new(meta, -0.5, 1e-3, 11)
                .unwrap()
                .export(1, 0)
                .unwrap();
            let path = out.join("expert.safetensors");
            expert.save(&path).unwrap();
            cfg.expert.kind = imitate_config::ExpertKind::Policy;
            cfg.expert.checkpoint = Some(path);
            let run = RunDir::create(out, cfg).unwrap();
            let s = run_threads(&run, &Handles::separate(2), |_| {})
                .learner
                .expect("the learner finishes");
            assert_eq!(s.rows.stored, 600, "{:?}", s.rows);
            let rows =
                imitate_learner::shards::load(&run.path.join("dataset"), "reacher", 10, 2).unwrap();
            assert_eq!(rows.len(), 600);
            use imitate_expert::Oracle as _;
            let one = imitate_expert::PolicyExpert::new(expert);
            let mut want = [0.0f32; 2];
            for (o, a) in rows.obs.chunks_exact(10).zip(rows.actions.chunks_exact(2)) {
                one.act(o, 0, &mut want);
                let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                assert_eq!(bits(a), bits(&want));
            }
        });
    }

    /// A PPO rollout's rows stamped with another weights version than the command's (an
    /// actor behind) are dropped and counted stale; the update trains on the rest.
    #[test]
    fn ppo_rows_from_an_older_policy_are_counted_stale() {
        in_scratch("ppo-stale", Duration::from_secs(120), |out| {
            let mut cfg = config("ppo-stale", 1, 1);
            cfg.algorithm.kind = imitate_config::AlgorithmKind::Ppo;
            cfg.algorithm.episodes_per_round = 2;
            cfg.ppo.minibatches = 2;
            cfg.ppo.epochs = 2;
            cfg.actor.block_episodes = 64;
            let run = RunDir::create(out, cfg).unwrap();
            let layout = TransitionLayout {
                obs_dim: 10,
                act_dim: 2,
            };
            let collect = |tx: &Sender<local::Service, [f32], BatchHeader>,
                           c: &RoundCommand,
                           block: BatchHeader| {
                assert_eq!(c.phase, phase::ROLLOUT);
                // Episode 0 with the commanded weights; episode 1 from an older version.
                let (now, behind) = (c.weights_version, c.weights_version - 1);
                send_episodes(tx, block, layout, &[(0, now, 3), (1, behind, 2)]);
                Collect::Sent(5)
            };
            let s = with_fake_actor(&run, collect);
            let r = s.rows;
            assert_eq!((r.produced, r.stored, r.dropped_stale), (5, 3, 2), "{r:?}");
            assert_eq!(r.unaccounted(), 0, "{r:?}");
            // Round 0 evaluates the initial policy; round 1 trained on the 3 fresh rows.
            assert_eq!(s.rounds.len(), 2);
            assert_eq!((s.rounds[1].samples, s.rounds[1].env_steps), (3, 3));
            assert!(s.rounds[1].ppo.value_loss.is_finite(), "{:?}", s.rounds[1]);
        });
    }

    /// Rows whose observation is not finite are dropped by the labeller and counted as
    /// such in the learner's accounting.
    #[test]
    fn rows_the_expert_cannot_label_are_counted_as_dropped_by_it() {
        in_scratch("dropped", Duration::from_secs(120), |out| {
            let (run, layout) = bc_run_with_fake_actor(out, "dropped");
            // 4 rows, the middle two with a NaN observation.
            let collect = |tx: &Sender<local::Service, [f32], BatchHeader>,
                           _: &RoundCommand,
                           block: BatchHeader| {
                let mut env = imitate_envs::make("reacher").unwrap();
                let mut obs = vec![0.0; 10];
                env.reset(3, &mut obs);
                let mut data = vec![0.0; 4 * layout.stride()];
                for (step, row) in data.chunks_exact_mut(layout.stride()).enumerate() {
                    let mut o = obs.clone();
                    if step == 1 || step == 2 {
                        o[0] = f32::NAN;
                    }
                    layout.write(row, &o, &[0.0, 0.0], 0.0, 0, 0, step as u32);
                }
                let header = BatchHeader { rows: 4, ..block };
                tx.send(header, &data).unwrap();
                Collect::Sent(4)
            };
            let r = with_fake_actor(&run, collect).rows;
            assert_eq!((r.produced, r.labelled, r.stored), (4, 2, 2), "{r:?}");
            assert_eq!((r.dropped_by_expert, r.unaccounted()), (2, 0), "{r:?}");
        });
    }

    #[test]
    fn a_peer_with_another_schema_is_refused_naming_both_sides() {
        in_scratch("schema", Duration::from_secs(60), |out| {
            let run = RunDir::create(out, config("schema", 1, 1)).unwrap();
            let handles = Handles::separate(1);
            let (ready_tx, ready_rx) = mpsc::channel();
            let learner = std::thread::scope(|s| {
                let learner = s.spawn(|| {
                    let wire = connect_as(&run, Role::Learner, &handles.learner);
                    let spec = imitate_envs::spec("reacher").unwrap();
                    imitate_learner::run(&wire, &run.config, &spec, &run.path, false, &mut |p| {
                        if let Progress::Status(s) = p
                            && s.contains("waiting for the expert")
                        {
                            let _ = ready_tx.send(());
                        }
                    })
                });
                ready_rx.recv().unwrap();
                // Same run, but a deterministic policy where the run has a Gaussian one.
                let mut other = run.config.clone();
                other.policy.kind = imitate_config::PolicyKind::Deterministic;
                let theirs: Schema = schema(&other).unwrap();
                let wire = Wire::<local::Service>::connect(
                    &run.namespace,
                    theirs,
                    Role::Actor(0),
                    Shutdown::manual(),
                )
                .unwrap();
                let err = wire
                    .control_receiver()
                    .err()
                    .expect("the peer is refused")
                    .to_string();
                assert!(err.contains("another schema"), "{err}");
                assert!(
                    err.contains("gaussian") && err.contains("deterministic"),
                    "{err}"
                );
                assert!(err.contains("differing: policy"), "{err}");
                handles.learner.trigger();
                learner.join().unwrap()
            });
            assert!(
                matches!(
                    learner,
                    Err(LearnerError::Stopped {
                        stage: "connecting",
                        cause: StopCause::Requested,
                        ..
                    })
                ),
                "{learner:?}"
            );
        });
    }
}
