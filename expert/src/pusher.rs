//! The pusher oracle: get behind the puck on the line from the goal, then push along it.
//!
//! Phases, chosen from the state alone: (1) if the pusher is not behind the puck, go to
//! the point behind it, detouring around its side when the pusher is ahead of it; (2) once
//! lined up, drive through the puck towards the goal with a speed that falls with the
//! remaining distance, correcting sideways drift off the line; (3) near the goal, hold
//! back so the puck coasts to a stop on it (the table's friction stops it within v/3 m).

use imitate_envs::pusher::{FORCE, PUCK_RADIUS, PUSHER_DAMPING, PUSHER_RADIUS};

use crate::Oracle;

#[derive(Debug, Clone, Copy)]
pub struct PusherOracle {
    /// Gain on the pusher's velocity error (action units per m/s).
    pub kp: f32,
    /// Gain from position error to desired velocity while repositioning (1/s).
    pub kd: f32,
}

impl Default for PusherOracle {
    fn default() -> Self {
        Self { kp: 0.5, kd: 2.0 }
    }
}

fn sub(a: [f32; 2], b: [f32; 2]) -> [f32; 2] {
    [a[0] - b[0], a[1] - b[1]]
}

fn dot(a: [f32; 2], b: [f32; 2]) -> f32 {
    a[0] * b[0] + a[1] * b[1]
}

fn norm(a: [f32; 2]) -> f32 {
    a[0].hypot(a[1])
}

impl Oracle for PusherOracle {
    fn act(&self, obs: &[f32], _episode: u64, action: &mut [f32]) {
        let p = [obs[0], obs[1]];
        let pv = [obs[2], obs[3]];
        let q = [obs[4], obs[5]];
        let g = [obs[8], obs[9]];
        let to_goal = sub(g, q);
        let d = norm(to_goal).max(1e-6);
        let u = [to_goal[0] / d, to_goal[1] / d];
        let contact = PUSHER_RADIUS + PUCK_RADIUS;
        let rel = sub(p, q);
        let along = dot(rel, u);
        let side = rel[0] * -u[1] + rel[1] * u[0];
        // Slightly inside contact, so servoing onto it pushes.
        let behind = [
            q[0] - u[0] * (contact - 0.005),
            q[1] - u[1] * (contact - 0.005),
        ];
        let lined_up = along < -0.5 * contact && side.abs() < 0.5 * contact;
        let target_vel: [f32; 2] = if lined_up {
            // Push along u; the puck coasts about v / 3 m after contact ends, so aim for a
            // speed that lets it stop on the goal; servo onto the point behind the puck.
            let speed = if d < 0.01 {
                0.0
            } else {
                (2.5 * d).clamp(0.03, 0.8)
            };
            let e = sub(behind, p);
            [u[0] * speed + 4.0 * e[0], u[1] * speed + 4.0 * e[1]]
        } else {
            // Reposition behind the puck; if ahead of it, go around its side first.
            let clear = contact + 0.05;
            let waypoint = if along > -0.5 * contact {
                let s = if side >= 0.0 { 1.0 } else { -1.0 };
                [
                    q[0] - u[1] * s * clear - u[0] * 0.5 * clear,
                    q[1] + u[0] * s * clear - u[1] * 0.5 * clear,
                ]
            } else {
                [q[0] - u[0] * clear, q[1] - u[1] * clear]
            };
            let e = sub(waypoint, p);
            [self.kd * e[0], self.kd * e[1]]
        };
        // Feed-forward for the table's damping, plus feedback on the velocity error.
        let ff = PUSHER_DAMPING / FORCE;
        for i in 0..2 {
            action[i] = (ff * target_vel[i] + self.kp * (target_vel[i] - pv[i])).clamp(-1.0, 1.0);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use imitate_envs::Env;
    use imitate_envs::pusher::Pusher;

    fn expert_final_distances(n: u64) -> Vec<f32> {
        let oracle = PusherOracle::default();
        let mut env = Pusher::new();
        let mut obs = [0.0; 10];
        let mut act = [0.0; 2];
        (0..n)
            .map(|seed| {
                env.reset(500 + seed, &mut obs);
                loop {
                    oracle.act(&obs, seed, &mut act);
                    let out = env.step(&act, &mut obs).unwrap();
                    if out.done() {
                        return out.info.distance;
                    }
                }
            })
            .collect()
    }

    #[test]
    fn expert_brings_the_puck_to_the_goal() {
        let d = expert_final_distances(100);
        let mean = d.iter().sum::<f32>() / d.len() as f32;
        let ok = d.iter().filter(|&&x| x < 0.05).count();
        assert!(
            mean <= 0.05 && ok >= 95,
            "mean final distance {mean}, {ok}/100 within 0.05"
        );
    }
}
