//! One description of a role of a run ([`RoleSpec`]: which role, its index or labelling
//! partition, whether the learner resumes) and the one way its loop is set up and run on
//! a wire, for both hosts of roles: a role process (`imitate learner|expert|actor`,
//! [`crate::roles`]) and a role thread (`imitate run --in-process`, [`crate::in_process`]).

use std::path::Path;

use imitate_actor::{ActorError, ActorSummary};
use imitate_config::Config;
use imitate_envs::EnvSpec;
use imitate_expert::labeller::{self, LabellerError, LabellerSummary, Partition};
use imitate_expert::{ExpertError, Oracle};
use imitate_learner::{LearnerError, Progress, RunSummary};
use imitate_protocol::{Role, Service, Wire};

/// See the module docs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RoleSpec {
    Learner { resume: bool },
    Labeller(Partition),
    Actor(u32),
}

/// A role ready to connect: what it needs loaded (an expert's checkpoint included), so a
/// role that cannot start says so before it joins the run.
pub enum Loaded {
    Learner {
        resume: bool,
    },
    Labeller(Partition, Box<dyn Oracle>),
    /// An actor and the expert it executes where beta says so (none on-policy).
    Actor(u32, Option<Box<dyn Oracle>>),
}

/// How a role's loop ended.
#[derive(Debug)]
pub enum Ended {
    Learner(Result<RunSummary, LearnerError>),
    Labeller(Result<LabellerSummary, LabellerError>),
    Actor(Result<ActorSummary, ActorError>),
}

impl RoleSpec {
    /// The roles the launcher starts for `config`'s run (its plan): the learner, every
    /// labeller, every actor.
    pub fn all(config: &Config, resume: bool) -> Vec<Self> {
        let plan = config.plan();
        let labellers = (0..plan.labellers).map(|index| {
            RoleSpec::Labeller(Partition {
                index,
                of: plan.labellers,
            })
        });
        std::iter::once(RoleSpec::Learner { resume })
            .chain(labellers)
            .chain((0..plan.actors).map(RoleSpec::Actor))
            .collect()
    }

    /// Labeller `index` of `config`'s run, checked against its plan.
    pub fn labeller(config: &Config, index: u32, run: &Path) -> anyhow::Result<Self> {
        let plan = config.plan();
        anyhow::ensure!(
            plan.labelled(),
            "{} is a PPO run: its actors' rows go to the learner and no expert labels them",
            run.display()
        );
        let of = plan.labellers;
        anyhow::ensure!(
            index < of,
            "expert index {index} is out of range: the run has expert.processes = {of} \
             labeller(s), 0 .. {}",
            of - 1
        );
        Ok(RoleSpec::Labeller(Partition { index, of }))
    }

    /// The role on the wire (its node name).
    pub fn role(&self) -> Role {
        match *self {
            RoleSpec::Learner { .. } => Role::Learner,
            RoleSpec::Labeller(p) => Role::Labeller(p.index),
            RoleSpec::Actor(i) => Role::Actor(i),
        }
    }

    /// Loads what the role needs before it connects.
    pub fn load(self, config: &Config) -> Result<Loaded, ExpertError> {
        Ok(match self {
            RoleSpec::Learner { resume } => Loaded::Learner { resume },
            RoleSpec::Labeller(p) => Loaded::Labeller(p, imitate_expert::expert_for(config)?),
            RoleSpec::Actor(i) => Loaded::Actor(i, actor_expert(config)?),
        })
    }
}

impl Loaded {
    /// Runs the role's loop on `wire` (connected as its role) until it ends; the learner
    /// reports to `progress`.
    pub fn run<S: Service>(
        &self,
        wire: &Wire<S>,
        config: &Config,
        spec: &EnvSpec,
        run_dir: &Path,
        progress: &mut dyn FnMut(Progress),
    ) -> Ended {
        match self {
            Loaded::Learner { resume } => Ended::Learner(imitate_learner::run(
                wire, config, spec, run_dir, *resume, progress,
            )),
            Loaded::Labeller(p, oracle) => Ended::Labeller(labeller::run(
                wire,
                oracle.as_ref(),
                spec.obs_dim,
                spec.act_dim,
                config.actor.batch_rows,
                *p,
            )),
            Loaded::Actor(i, expert) => Ended::Actor(imitate_actor::role::run(
                wire,
                config,
                *i,
                expert.as_deref(),
            )),
        }
    }
}

/// The expert an actor executes where beta says so: none when nothing is labelled (its
/// actors only act with the policy, so an env without an oracle can still be trained).
pub fn actor_expert(config: &Config) -> Result<Option<Box<dyn Oracle>>, ExpertError> {
    if !config.plan().labelled() {
        return Ok(None);
    }
    imitate_expert::expert_for(config).map(Some)
}
