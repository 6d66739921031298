//! The aggregated dataset: every labelled row of every round, in memory.

/// Rows counted at every stage, so nothing is lost silently.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RowAccounting {
    /// Rows the actors said they published.
    pub produced: u64,
    /// Rows that arrived labelled from the expert.
    pub labelled: u64,
    /// Rows added to the dataset.
    pub stored: u64,
    /// Rows the expert dropped (non-finite observation or label).
    pub dropped_by_expert: u64,
    /// Rows that arrived for a round other than the current one.
    pub dropped_stale: u64,
    /// Rows read from a saved dataset (`--dataset`) instead of collected.
    pub loaded: u64,
}

impl RowAccounting {
    pub fn dropped(&self) -> u64 {
        self.dropped_by_expert + self.dropped_stale
    }

    /// Rows produced or loaded but neither stored nor accounted as dropped (should be 0).
    pub fn unaccounted(&self) -> i64 {
        self.produced as i64 + self.loaded as i64
            - self.stored as i64
            - self.dropped_by_expert as i64
    }
}

/// One round's rows as they arrive: flat buffers plus `(episode, step)` per row.
#[derive(Debug, Clone, Default)]
pub struct RoundRows {
    pub obs: Vec<f32>,
    pub actions: Vec<f32>,
    pub keys: Vec<(u32, u32)>,
}

impl RoundRows {
    pub fn push(&mut self, episode: u32, step: u32, obs: &[f32], action: &[f32]) {
        self.obs.extend_from_slice(obs);
        self.actions.extend_from_slice(action);
        self.keys.push((episode, step));
    }

    pub fn len(&self) -> usize {
        self.keys.len()
    }

    pub fn is_empty(&self) -> bool {
        self.keys.is_empty()
    }

    /// Orders the rows by (episode, step), so what follows does not depend on the order
    /// in which actors delivered them. Done once per round, when its collection ends.
    pub fn sort(&mut self) {
        if self.is_sorted() {
            return;
        }
        let mut order: Vec<usize> = (0..self.keys.len()).collect();
        order.sort_by_key(|&i| self.keys[i]);
        let od = self.obs.len() / self.keys.len();
        let ad = self.actions.len() / self.keys.len();
        let mut sorted = RoundRows {
            obs: Vec::with_capacity(self.obs.len()),
            actions: Vec::with_capacity(self.actions.len()),
            keys: Vec::with_capacity(self.keys.len()),
        };
        for i in order {
            sorted.push(
                self.keys[i].0,
                self.keys[i].1,
                &self.obs[i * od..(i + 1) * od],
                &self.actions[i * ad..(i + 1) * ad],
            );
        }
        *self = sorted;
    }

    /// Whether the rows are in (episode, step) order.
    pub fn is_sorted(&self) -> bool {
        self.keys.is_sorted()
    }
}

/// Observations and expert actions, row-major, with their episode keys.
#[derive(Debug, Clone, Default)]
pub struct Dataset {
    pub obs_dim: usize,
    pub act_dim: usize,
    pub obs: Vec<f32>,
    pub actions: Vec<f32>,
    /// `(round, episode)` of each row, for held-out splits.
    pub keys: Vec<(u32, u32)>,
}

impl Dataset {
    pub fn new(obs_dim: usize, act_dim: usize) -> Self {
        Self {
            obs_dim,
            act_dim,
            ..Default::default()
        }
    }

    pub fn len(&self) -> usize {
        self.keys.len()
    }

    pub fn is_empty(&self) -> bool {
        self.keys.is_empty()
    }

    /// Appends one round's rows, which must be sorted by (episode, step)
    /// ([`RoundRows::sort`]), so the dataset does not depend on the order in which actors
    /// delivered them.
    pub fn append_round(&mut self, round: u32, rows: &RoundRows) {
        assert!(
            rows.is_sorted(),
            "a round's rows are sorted before they are aggregated"
        );
        self.obs.extend_from_slice(&rows.obs);
        self.actions.extend_from_slice(&rows.actions);
        self.keys
            .extend(rows.keys.iter().map(|&(episode, _)| (round, episode)));
    }

    /// Splits rows by episode: every `1/fraction`-th episode (by a hash) is held out.
    pub fn split(&self, fraction: f32) -> (Dataset, Dataset) {
        let mut train = Dataset::new(self.obs_dim, self.act_dim);
        let mut val = Dataset::new(self.obs_dim, self.act_dim);
        for (i, &(r, e)) in self.keys.iter().enumerate() {
            let h = ((r as u64) << 32 | e as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15) >> 40;
            let target = if fraction > 0.0 && (h as f32 / (1u64 << 24) as f32) < fraction {
                &mut val
            } else {
                &mut train
            };
            target
                .obs
                .extend_from_slice(&self.obs[i * self.obs_dim..(i + 1) * self.obs_dim]);
            target
                .actions
                .extend_from_slice(&self.actions[i * self.act_dim..(i + 1) * self.act_dim]);
            target.keys.push((r, e));
        }
        (train, val)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_are_ordered_by_episode_and_step() {
        let mut d = Dataset::new(1, 1);
        let mut rows = RoundRows::default();
        rows.push(1, 0, &[10.0], &[0.0]);
        rows.push(0, 1, &[1.0], &[0.0]);
        rows.push(0, 0, &[0.0], &[0.0]);
        assert!(!rows.is_sorted());
        rows.sort();
        assert!(rows.is_sorted());
        d.append_round(0, &rows);
        assert_eq!(d.obs, vec![0.0, 1.0, 10.0]);
        assert_eq!(d.keys, vec![(0, 0), (0, 0), (0, 1)]);
    }

    #[test]
    fn split_keeps_episodes_whole() {
        let mut d = Dataset::new(1, 1);
        let mut rows = RoundRows::default();
        for e in 0..200u32 {
            for s in 0..5u32 {
                rows.push(e, s, &[e as f32], &[0.0]);
            }
        }
        rows.sort();
        d.append_round(0, &rows);
        let (train, val) = d.split(0.2);
        assert_eq!(train.len() + val.len(), 1000);
        assert!(val.len() > 100 && val.len() < 320, "{}", val.len());
        for (_, e) in &val.keys {
            assert!(!train.keys.contains(&(0, *e)));
        }
    }
}
