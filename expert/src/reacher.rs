//! The reacher oracle: inverse kinematics for the target, then PD control of the joints.
//!
//! The IK always takes the elbow branch with q2 >= 0, so the label is a continuous function
//! of the target (switching branches by the current pose would make the expert
//! discontinuous, which a small network cannot imitate). The PD law saturates at the
//! torque bounds; gains are set for a fast, nearly critically damped approach within the
//! 1 s episode. The shoulder's error is taken the shorter way round; the elbow stops at
//! +-3 rad, so its error is not wrapped (the arm cannot go round: a wrapped error once
//! drove the elbow into its far limit in 4% of episodes) and its goal is capped at the
//! limit.

use imitate_envs::reacher::{LINK1, LINK2, Q2_LIMIT, wrap_angle};

use crate::Oracle;

#[derive(Debug, Clone, Copy)]
pub struct ReacherOracle {
    pub kp: [f32; 2],
    pub kd: [f32; 2],
}

impl Default for ReacherOracle {
    fn default() -> Self {
        Self {
            kp: [1.0, 1.0],
            kd: [0.1, 0.1],
        }
    }
}

/// Joint angles that put the fingertip on `(x, y)` (elbow branch q2 >= 0). Unreachable
/// targets are projected onto the workspace.
pub fn inverse_kinematics(x: f32, y: f32) -> [f32; 2] {
    let r2 = x * x + y * y;
    let c2 = ((r2 - LINK1 * LINK1 - LINK2 * LINK2) / (2.0 * LINK1 * LINK2)).clamp(-1.0, 1.0);
    let q2 = c2.acos();
    let q1 = y.atan2(x) - (LINK2 * q2.sin()).atan2(LINK1 + LINK2 * q2.cos());
    [q1, q2]
}

impl Oracle for ReacherOracle {
    fn act(&self, obs: &[f32], _episode: u64, action: &mut [f32]) {
        let q = [obs[2].atan2(obs[0]), obs[3].atan2(obs[1])];
        let qd = [obs[6], obs[7]];
        let goal = inverse_kinematics(obs[4], obs[5]);
        // The shoulder turns freely: the shorter way round. The elbow stops at +-3 rad, so
        // it cannot go round: straight to the goal, which the limit caps (a target this
        // close to the base is out of reach).
        let err = [wrap_angle(goal[0] - q[0]), goal[1].min(Q2_LIMIT) - q[1]];
        for j in 0..2 {
            action[j] = (self.kp[j] * err[j] - self.kd[j] * qd[j]).clamp(-1.0, 1.0);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use imitate_envs::{Env, reacher::Reacher};

    #[test]
    fn ik_reaches_the_point() {
        for (x, y) in [(0.15, 0.05), (-0.1, -0.12), (0.0, 0.2), (0.03, -0.02)] {
            let [q1, q2] = inverse_kinematics(x, y);
            let fx = LINK1 * q1.cos() + LINK2 * (q1 + q2).cos();
            let fy = LINK1 * q1.sin() + LINK2 * (q1 + q2).sin();
            assert!((fx - x).abs() < 1e-5 && (fy - y).abs() < 1e-5, "({x},{y})");
            assert!(q2 >= 0.0);
        }
    }

    #[test]
    fn oracle_succeeds_in_at_least_99_of_100_episodes() {
        let oracle = ReacherOracle::default();
        let mut env = Reacher::new();
        let mut obs = [0.0; 10];
        let mut act = [0.0; 2];
        let mut successes = 0;
        let mut worst: f32 = 0.0;
        for seed in 0..100 {
            env.reset(10_000 + seed, &mut obs);
            loop {
                oracle.act(&obs, 0, &mut act);
                let out = env.step(&act, &mut obs).unwrap();
                if out.done() {
                    successes += out.info.success as u32;
                    worst = worst.max(out.info.distance);
                    break;
                }
            }
        }
        assert!(
            successes >= 99,
            "{successes}/100 (worst final distance {worst})"
        );
    }
}
