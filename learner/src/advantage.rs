//! Generalised advantage estimation (GAE, Schulman et al. 2016) over one env's rollout.
//!
//! Time limits are truncations, not terminations: a truncated step bootstraps from the
//! value of its final observation (CleanRL's `ppo_continuous_action.py` treats them as
//! terminal, which biases the returns of every task whose episodes end on a clock, and
//! all of ours do). A terminated step does not bootstrap. Either ends the recursion, so no
//! advantage leaks across an episode boundary.

/// One step of a rollout, as GAE needs it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Step {
    pub reward: f32,
    /// V(s_t).
    pub value: f32,
    /// The value of the state after the step: V(s_{t+1}) of the next step in the same
    /// episode, V(final observation) at a truncation or at the rollout's last step.
    /// Ignored when `terminated`.
    pub next_value: f32,
    pub terminated: bool,
    pub truncated: bool,
}

/// Advantages and returns (advantage + value) of `steps`, one env's rollout in time order.
pub fn gae(steps: &[Step], gamma: f32, lambda: f32) -> (Vec<f32>, Vec<f32>) {
    let mut advantages = vec![0.0f32; steps.len()];
    let mut next = 0.0f32;
    for (t, s) in steps.iter().enumerate().rev() {
        let bootstrap = if s.terminated { 0.0 } else { s.next_value };
        let delta = s.reward + gamma * bootstrap - s.value;
        let carry = if s.terminated || s.truncated {
            0.0
        } else {
            next
        };
        next = delta + gamma * lambda * carry;
        advantages[t] = next;
    }
    let returns = advantages
        .iter()
        .zip(steps)
        .map(|(a, s)| a + s.value)
        .collect();
    (advantages, returns)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn step(reward: f32, value: f32, next_value: f32, terminated: bool, truncated: bool) -> Step {
        Step {
            reward,
            value,
            next_value,
            terminated,
            truncated,
        }
    }

    /// A hand-computed rollout of 5 steps: an episode that terminates at step 1, one
    /// truncated at step 3 (bootstrapping from its final observation's value 2.0), and a
    /// last step cut by the rollout's end (bootstrapping from the next observation's 0.5).
    #[test]
    fn gae_matches_a_hand_computed_rollout_with_terminations_and_truncations() {
        let (g, l) = (0.9f32, 0.8f32);
        let steps = [
            step(1.0, 0.5, 0.4, false, false),
            step(2.0, 0.4, 9.9, true, false),
            step(0.0, 1.0, 1.5, false, false),
            step(1.0, 1.5, 2.0, false, true),
            step(0.5, 0.2, 0.5, false, false),
        ];
        // deltas: r + g * V' - V (no V' when terminated)
        let d = [
            1.0 + 0.9 * 0.4 - 0.5, // 0.86
            2.0 - 0.4,             // 1.6
            0.0 + 0.9 * 1.5 - 1.0, // 0.35
            1.0 + 0.9 * 2.0 - 1.5, // 1.3
            0.5 + 0.9 * 0.5 - 0.2, // 0.75
        ];
        let want = [
            d[0] + g * l * d[1], // the recursion stops at the termination
            d[1],
            d[2] + g * l * d[3], // and at the truncation
            d[3],
            d[4],
        ];
        let (adv, ret) = gae(&steps, g, l);
        for t in 0..5 {
            assert!(
                (adv[t] - want[t]).abs() < 1e-6,
                "step {t}: {} vs {}",
                adv[t],
                want[t]
            );
            assert!((ret[t] - (want[t] + steps[t].value)).abs() < 1e-6);
        }
        // lambda = 1, gamma = 1 without boundaries: the Monte-Carlo return minus V.
        let flat: Vec<Step> = (0..4).map(|i| step(1.0, 0.0, 0.0, false, i == 3)).collect();
        let (adv, _) = gae(&flat, 1.0, 1.0);
        assert_eq!(adv, vec![4.0, 3.0, 2.0, 1.0]);
    }
}
