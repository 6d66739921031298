//! The plan of a run, built once from its config: which roles run, who reads the actors'
//! rows and how many rounds there are. The launcher, a
//! joined host, the thread host, the actors and the learner read it instead of each
//! asking the config "is this PPO?"; the one place the algorithm itself is chosen is the
//! learner's `driver::run`.

use crate::{AlgorithmKind, Config};

/// Where the learner's training rows come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Learning {
    /// From the expert: labellers label what the actors visit (BC, DAgger).
    Imitation,
    /// From the policy's own rollouts, read by the learner directly (PPO).
    OnPolicy,
}

/// Who reads the actors' rows, and so which service an actor sends them on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RowsTo {
    /// `transitions`, read by the labellers (its `expert.processes` partitions).
    Labellers,
    /// `transitions` as an on-policy service (no history, blocking), read by the learner.
    Learner,
}

/// See the module docs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RunPlan {
    pub learning: Learning,
    /// Labeller processes the run starts (0 when nothing is labelled).
    pub labellers: u32,
    /// Actor processes the run starts with.
    pub actors: u32,
    /// The last round (round 0 comes first; BC has no other). Every algorithm
    /// checkpoints what its next round needs, so any run resumes after its last finished
    /// round.
    pub last_round: u32,
}

impl RunPlan {
    /// Whether labellers run (the roles' `transitions` readers, the expert's checks).
    pub fn labelled(&self) -> bool {
        self.learning == Learning::Imitation
    }

    /// Whether the learner reads the actors' rows itself.
    pub fn on_policy(&self) -> bool {
        self.learning == Learning::OnPolicy
    }

    /// Who reads the actors' rows.
    pub fn rows_to(&self) -> RowsTo {
        match self.learning {
            Learning::Imitation => RowsTo::Labellers,
            Learning::OnPolicy => RowsTo::Learner,
        }
    }
}

impl Config {
    /// The plan of this run (see [`RunPlan`]).
    pub fn plan(&self) -> RunPlan {
        let a = &self.algorithm;
        let learning = match a.kind {
            AlgorithmKind::Bc | AlgorithmKind::Dagger => Learning::Imitation,
            AlgorithmKind::Ppo => Learning::OnPolicy,
        };
        RunPlan {
            learning,
            labellers: match learning {
                Learning::Imitation => self.expert.processes as u32,
                Learning::OnPolicy => 0,
            },
            actors: self.run.actors as u32,
            last_round: match a.kind {
                AlgorithmKind::Bc => 0,
                AlgorithmKind::Dagger | AlgorithmKind::Ppo => a.rounds,
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plan(kind: &str, processes: usize) -> RunPlan {
        let text = format!(
            "[env]\nid = \"reacher\"\n[algorithm]\nkind = \"{kind}\"\nrounds = 4\n\
             [expert]\nprocesses = {processes}\n[run]\nactors = 3\n"
        );
        Config::parse(&text, std::path::Path::new("t.toml"))
            .unwrap()
            .plan()
    }

    #[test]
    fn each_algorithm_plans_its_roles_and_rounds() {
        let bc = plan("bc", 2);
        assert_eq!((bc.labellers, bc.actors, bc.last_round), (2, 3, 0));
        assert_eq!(bc.rows_to(), RowsTo::Labellers);
        assert!(bc.labelled() && !bc.on_policy());
        let dagger = plan("dagger", 1);
        assert_eq!((dagger.labellers, dagger.last_round), (1, 4));
        let ppo = plan("ppo", 2);
        assert_eq!((ppo.labellers, ppo.last_round), (0, 4));
        assert_eq!(ppo.rows_to(), RowsTo::Learner);
        assert!(ppo.on_policy() && !ppo.labelled());
    }
}
