//! The point-maze oracle: a waypoint planner over the cell grid with a PD controller.
//!
//! Shortest-path distances between all free cells are computed once (breadth-first
//! search). Each step the ball aims at the centre of the next cell on a shortest path from
//! its cell to the goal's cell, or at the goal itself once in the goal's cell; the force
//! is a saturated PD law. When two next cells are equally short (the fork), the choice is a
//! coin flipped once per episode from the episode key, so one episode keeps one route and
//! the actor and the labeller agree.

use std::collections::VecDeque;

use imitate_envs::maze::Layout;

use crate::Oracle;

pub struct MazeOracle {
    layout: &'static Layout,
    /// `dist[goal][cell]` in steps between 4-connected free cells (`u16::MAX`: unreachable).
    dist: Vec<Vec<u16>>,
    pub kp: f32,
    pub kd: f32,
}

impl MazeOracle {
    pub fn new(layout: &'static Layout) -> Self {
        let (h, w) = (layout.height(), layout.width());
        let index = |r: usize, c: usize| r * w + c;
        let mut dist = vec![vec![u16::MAX; h * w]; h * w];
        for (gr, gc) in layout.free_cells() {
            let d = &mut dist[index(gr, gc)];
            d[index(gr, gc)] = 0;
            let mut queue = VecDeque::from([(gr, gc)]);
            while let Some((r, c)) = queue.pop_front() {
                let here = d[index(r, c)];
                for (nr, nc) in neighbours(layout, r, c) {
                    if d[index(nr, nc)] == u16::MAX {
                        d[index(nr, nc)] = here + 1;
                        queue.push_back((nr, nc));
                    }
                }
            }
        }
        Self {
            layout,
            dist,
            kp: 3.0,
            kd: 1.0,
        }
    }

    /// The point the ball should head for now.
    pub fn waypoint(&self, pos: [f32; 2], goal: [f32; 2], episode: u64) -> [f32; 2] {
        let l = self.layout;
        let w = l.width();
        let here = l.cell_of(pos[0], pos[1]);
        let target = l.cell_of(goal[0], goal[1]);
        if here == target {
            return goal;
        }
        let d = &self.dist[target.0 * w + target.1];
        let best = neighbours(l, here.0, here.1)
            .map(|(r, c)| d[r * w + c])
            .min()
            .unwrap_or(u16::MAX);
        if best == u16::MAX {
            return goal;
        }
        let is_best = |&(r, c): &(usize, usize)| d[r * w + c] == best;
        let count = neighbours(l, here.0, here.1).filter(is_best).count();
        let coin = imitate_protocol::seeds::route_coin(episode) as usize;
        match neighbours(l, here.0, here.1)
            .filter(is_best)
            .nth(coin % count.max(1))
        {
            Some(cell) => l.centre(cell),
            None => goal,
        }
    }
}

fn neighbours(l: &Layout, r: usize, c: usize) -> impl Iterator<Item = (usize, usize)> + '_ {
    [(0i32, -1i32), (0, 1), (-1, 0), (1, 0)]
        .into_iter()
        .filter_map(move |(dr, dc)| {
            let (nr, nc) = (r as i32 + dr, c as i32 + dc);
            (nr >= 0 && nc >= 0 && (nr as usize) < l.height() && (nc as usize) < l.width())
                .then_some((nr as usize, nc as usize))
        })
        .filter(|&(nr, nc)| !l.is_wall(nr, nc))
}

impl Oracle for MazeOracle {
    fn act(&self, obs: &[f32], episode: u64, action: &mut [f32]) {
        let (pos, vel, goal) = ([obs[0], obs[1]], [obs[2], obs[3]], [obs[4], obs[5]]);
        let wp = self.waypoint(pos, goal, episode);
        for i in 0..2 {
            action[i] = (self.kp * (wp[i] - pos[i]) - self.kd * vel[i]).clamp(-1.0, 1.0);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use imitate_envs::Env;
    use imitate_envs::maze::{FORK, MEDIUM, PointMaze, UMAZE};

    /// (successes, left-route episodes) over `n` expert episodes.
    fn run(layout: &'static Layout, n: u64) -> (u32, u32) {
        let oracle = MazeOracle::new(layout);
        let mut env = PointMaze::new(layout, false);
        let mut obs = [0.0; 6];
        let mut act = [0.0; 2];
        let (mut ok, mut left) = (0, 0);
        for seed in 0..n {
            env.reset(1000 + seed, &mut obs);
            let mut went_left = false;
            loop {
                oracle.act(&obs, seed, &mut act);
                let out = env.step(&act, &mut obs).unwrap();
                went_left |= obs[0] < -1.0;
                if out.done() {
                    ok += out.info.success as u32;
                    break;
                }
            }
            left += went_left as u32;
        }
        (ok, left)
    }

    #[test]
    fn expert_succeeds_on_umaze_and_medium() {
        for layout in [&UMAZE, &MEDIUM] {
            let (ok, _) = run(layout, 100);
            assert!(ok >= 98, "{}: {ok}/100", layout.name);
        }
    }

    /// The fork's two routes begin at the same state with opposite full-force pushes, so
    /// their average is no force at all.
    #[test]
    fn fork_routes_start_with_opposite_pushes_from_one_state() {
        let oracle = MazeOracle::new(&FORK);
        let mut env = PointMaze::new(&FORK, false);
        let mut obs = [0.0; 6];
        for seed in 0..10 {
            env.reset(seed, &mut obs);
            let mut seen = [false; 2];
            for episode in 0..20 {
                let mut a = [0.0; 2];
                oracle.act(&obs, episode, &mut a);
                assert_eq!((a[0].abs(), a[1]), (1.0, 0.0), "seed {seed}: {a:?}");
                seen[(a[0] > 0.0) as usize] = true;
            }
            assert_eq!(seen, [true, true]);
        }
    }

    #[test]
    fn fork_expert_uses_both_routes() {
        let (ok, left) = run(&FORK, 100);
        println!("fork expert: {ok}/100 succeed, {left}/100 take the left route");
        assert!(ok >= 98, "{ok}/100");
        assert!(
            (35..=65).contains(&left),
            "left route in {left}/100 episodes"
        );
    }
}
