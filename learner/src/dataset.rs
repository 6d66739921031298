//! The aggregated dataset: every labelled row of every round, prepared for training.

use imitate_policy::{Normaliser, Rows, Trainer};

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
    /// Rows of attempts that were not kept: a block given back by an actor that left or
    /// died, or whose labeller died, and the second attempt of a block done twice. They
    /// are outside the balance: the kept attempt of each block accounts for its rows.
    pub discarded: u64,
}

impl RowAccounting {
    pub fn dropped(&self) -> u64 {
        self.dropped_by_expert + self.dropped_stale
    }

    /// Rows produced or loaded but neither stored nor accounted as dropped (should be 0).
    /// A stale row was produced for the command it arrived in (stamped with another
    /// weights version), so it is accounted by `dropped_stale`.
    pub fn unaccounted(&self) -> i64 {
        self.produced as i64 + self.loaded as i64
            - self.stored as i64
            - self.dropped_by_expert as i64
            - self.dropped_stale as i64
    }
}

/// One round's rows as they arrive: flat buffers plus `(episode, step)`, the step's
/// reward and its [`row_flags`](imitate_protocol::messages::row_flags) per row, and the
/// observation each episode ended in.
#[derive(Debug, Clone, Default)]
pub struct RoundRows {
    pub obs: Vec<f32>,
    pub actions: Vec<f32>,
    pub keys: Vec<(u32, u32)>,
    /// Each row's reward: NaN where it was not recorded (a dataset written before rewards
    /// were kept, or rows saved without them).
    pub rewards: Vec<f32>,
    /// Each row's flags (terminated, truncated, expert acted; 0 where not recorded).
    pub flags: Vec<u32>,
    /// The episodes whose final observation (the one their last step led to) is held,
    /// ascending once sorted, and those observations. An episode an env error stopped has
    /// none, nor have datasets written before they were kept.
    pub final_episodes: Vec<u32>,
    pub final_obs: Vec<f32>,
}

/// Rewards compare by their bits (NaN, "not recorded", equals itself).
impl PartialEq for RoundRows {
    fn eq(&self, other: &Self) -> bool {
        let bits = |r: &[f32]| r.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
        self.obs == other.obs
            && self.actions == other.actions
            && self.keys == other.keys
            && bits(&self.rewards) == bits(&other.rewards)
            && self.flags == other.flags
            && self.final_episodes == other.final_episodes
            && self.final_obs == other.final_obs
    }
}

impl RoundRows {
    /// A row whose reward and flags were not recorded.
    pub fn push(&mut self, episode: u32, step: u32, obs: &[f32], action: &[f32]) {
        self.push_step(episode, step, obs, action, f32::NAN, 0);
    }

    /// A row with its step's reward and flags.
    pub fn push_step(
        &mut self,
        episode: u32,
        step: u32,
        obs: &[f32],
        action: &[f32],
        reward: f32,
        flags: u32,
    ) {
        self.obs.extend_from_slice(obs);
        self.actions.extend_from_slice(action);
        self.keys.push((episode, step));
        self.rewards.push(reward);
        self.flags.push(flags);
    }

    /// The observation `episode` ended in.
    pub fn push_final(&mut self, episode: u32, obs: &[f32]) {
        self.final_episodes.push(episode);
        self.final_obs.extend_from_slice(obs);
    }

    pub fn len(&self) -> usize {
        self.keys.len()
    }

    pub fn is_empty(&self) -> bool {
        self.keys.is_empty()
    }

    /// Orders the rows by (episode, step) and the final observations by episode, so what
    /// follows does not depend on the order in which actors delivered them. Done once per
    /// round, when its collection ends.
    pub fn sort(&mut self) {
        if !self.final_episodes.is_sorted() {
            let m = self.final_episodes.len();
            let od = self.final_obs.len() / m;
            let mut order: Vec<usize> = (0..m).collect();
            order.sort_by_key(|&i| self.final_episodes[i]);
            self.final_episodes = order.iter().map(|&i| self.final_episodes[i]).collect();
            self.final_obs = order
                .iter()
                .flat_map(|&i| self.final_obs[i * od..(i + 1) * od].iter().copied())
                .collect();
        }
        if self.keys.is_sorted() {
            return;
        }
        let order = self.order();
        let n = self.keys.len();
        let od = self.obs.len() / n;
        let ad = self.actions.len() / n;
        let mut sorted = RoundRows {
            obs: Vec::with_capacity(self.obs.len()),
            actions: Vec::with_capacity(self.actions.len()),
            keys: Vec::with_capacity(n),
            rewards: Vec::with_capacity(n),
            flags: Vec::with_capacity(n),
            final_episodes: std::mem::take(&mut self.final_episodes),
            final_obs: std::mem::take(&mut self.final_obs),
        };
        for i in order {
            sorted.push_step(
                self.keys[i].0,
                self.keys[i].1,
                &self.obs[i * od..(i + 1) * od],
                &self.actions[i * ad..(i + 1) * ad],
                self.rewards[i],
                self.flags[i],
            );
        }
        *self = sorted;
    }

    /// The row indices in (episode, step) order. An episode's rows arrive in step order
    /// (one env slot steps it, and each hop is first in, first out), so a counting sort by
    /// episode, which keeps arrival order within one, is the whole sort: O(rows). Should
    /// that not hold, or the episode numbers be sparse, a comparison sort decides.
    fn order(&self) -> Vec<usize> {
        let n = self.keys.len();
        let episodes = self.keys.iter().map(|k| k.0 as usize).max().unwrap_or(0) + 1;
        if episodes <= 4 * n + 16 {
            let mut start = vec![0usize; episodes + 1];
            for &(e, _) in &self.keys {
                start[e as usize + 1] += 1;
            }
            for e in 0..episodes {
                start[e + 1] += start[e];
            }
            let mut order = vec![0usize; n];
            for (i, &(e, _)) in self.keys.iter().enumerate() {
                order[start[e as usize]] = i;
                start[e as usize] += 1;
            }
            if order.windows(2).all(|w| self.keys[w[0]] <= self.keys[w[1]]) {
                return order;
            }
        }
        let mut order: Vec<usize> = (0..n).collect();
        order.sort_by_key(|&i| self.keys[i]);
        order
    }

    /// Whether the rows are in (episode, step) order and the final observations in
    /// episode order.
    pub fn is_sorted(&self) -> bool {
        self.keys.is_sorted() && self.final_episodes.is_sorted()
    }
}

/// Whether episode `episode` of round `round` is held out for validation: every
/// `1/fraction`-th episode, by a hash, so a split keeps episodes whole and does not depend
/// on what else is stored.
pub fn held_out(round: u32, episode: u32, fraction: f32) -> bool {
    let h = ((round as u64) << 32 | episode as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15) >> 40;
    fraction > 0.0 && (h as f32 / (1u64 << 24) as f32) < fraction
}

/// The aggregated dataset as training reads it: every stored row, prepared once (the
/// normaliser applied, diffusion rows stacked) when its round is aggregated, and split by
/// episode into training and validation rows. Aggregating a round costs that round's rows
/// only, and the raw rows are not kept (they are on disk, in the run's shards).
#[derive(Debug, Clone)]
pub struct Dataset {
    pub train: Rows,
    pub validation: Rows,
    validation_fraction: f32,
    stored: usize,
    /// The normaliser the rows were prepared with (it is fixed once the first rows are).
    prepared_with: Option<Normaliser>,
}

impl Dataset {
    /// An empty dataset prepared for `trainer`'s model.
    pub fn new(trainer: &Trainer, validation_fraction: f32) -> Self {
        let (xw, yw) = trainer.prepared_widths();
        Self {
            train: Rows::new(xw, yw),
            validation: Rows::new(xw, yw),
            validation_fraction,
            stored: 0,
            prepared_with: None,
        }
    }

    /// Rows stored (as collected, before preparation).
    pub fn len(&self) -> usize {
        self.stored
    }

    pub fn is_empty(&self) -> bool {
        self.stored == 0
    }

    /// Bytes of prepared rows held.
    pub fn bytes(&self) -> usize {
        self.train.bytes() + self.validation.bytes()
    }

    /// Prepares and appends one round's rows, which must be sorted by (episode, step)
    /// ([`RoundRows::sort`]), so the dataset does not depend on the order in which actors
    /// delivered them.
    pub fn append_round(&mut self, round: u32, rows: &RoundRows, trainer: &Trainer) {
        assert!(
            rows.is_sorted(),
            "a round's rows are sorted before they are aggregated"
        );
        match &self.prepared_with {
            Some(n) => assert_eq!(
                n,
                trainer.normaliser(),
                "the normaliser is fixed once rows are prepared with it"
            ),
            None => self.prepared_with = Some(trainer.normaliser().clone()),
        }
        let n = rows.len();
        if n == 0 {
            return;
        }
        let (od, ad) = (rows.obs.len() / n, rows.actions.len() / n);
        // Episode by episode, so nothing of the round is copied whole: an episode's rows
        // are prepared (and, for diffusion, stacked) on their own, as they would be among
        // all the others.
        let mut start = 0;
        while start < n {
            let episode = rows.keys[start].0;
            let mut end = start + 1;
            while end < n && rows.keys[end].0 == episode {
                end += 1;
            }
            let keys = vec![(round, episode); end - start];
            let (x, y) = trainer.prepare_dataset(
                &rows.obs[start * od..end * od],
                &rows.actions[start * ad..end * ad],
                &keys,
            );
            let store = if held_out(round, episode, self.validation_fraction) {
                &mut self.validation
            } else {
                &mut self.train
            };
            store.extend(&x, &y);
            start = end;
        }
        self.stored += n;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_are_ordered_by_episode_and_step() {
        let mut rows = RoundRows::default();
        rows.push(1, 0, &[10.0], &[0.0]);
        rows.push(0, 1, &[1.0], &[0.0]);
        rows.push(0, 0, &[0.0], &[0.0]);
        assert!(!rows.is_sorted());
        rows.sort();
        assert!(rows.is_sorted());
        assert_eq!(rows.obs, vec![0.0, 1.0, 10.0]);
        assert_eq!(rows.keys, vec![(0, 0), (0, 1), (1, 0)]);
    }

    /// Rows interleaved as actors deliver them sort by (episode, step), by the counting
    /// path or, when steps of an episode arrive out of order, the comparison one.
    #[test]
    fn interleaved_and_out_of_order_rows_sort_the_same() {
        let mut arrivals = Vec::new();
        for step in 0..5u32 {
            for e in [3u32, 0, 7, 1] {
                arrivals.push((e, step));
            }
        }
        let mut swapped = arrivals.clone();
        swapped.swap(0, 4);
        for keys in [arrivals, swapped] {
            let mut rows = RoundRows::default();
            for &(e, s) in &keys {
                rows.push(e, s, &[(e * 10 + s) as f32], &[s as f32]);
            }
            rows.sort();
            assert!(rows.is_sorted());
            assert_eq!(rows.len(), 20);
            for (i, &(e, s)) in rows.keys.iter().enumerate() {
                assert_eq!(rows.obs[i], (e * 10 + s) as f32);
            }
        }
    }

    #[test]
    fn held_out_episodes_are_about_the_fraction() {
        let held = (0..1000u32).filter(|&e| held_out(3, e, 0.2)).count();
        assert!(held > 140 && held < 260, "{held}");
        assert!((0..1000u32).all(|e| !held_out(3, e, 0.0)));
    }

    /// Aggregating round by round gives exactly the rows that preparing the whole
    /// dataset at once and splitting it would (diffusion, whose rows stack across steps).
    #[test]
    fn rounds_prepared_one_at_a_time_equal_the_whole_set_prepared_at_once() {
        use imitate_config::Config;
        use imitate_policy::{RowSource, Rows};
        let config = Config::parse(
            "[env]\nid = \"reacher\"\n[policy]\nkind = \"diffusion\"\nhidden = [8]\n",
            std::path::Path::new("test.toml"),
        )
        .unwrap();
        let spec = imitate_envs::spec("reacher").unwrap();
        let meta = crate::inputs::policy_meta(&config, &spec);
        let trainer = Trainer::new(meta, -0.5, 1e-3, 1).unwrap();
        let (od, ad) = (spec.obs_dim, spec.act_dim);
        let mut data = Dataset::new(&trainer, 0.3);
        let (mut all_obs, mut all_act, mut all_keys) = (vec![], vec![], vec![]);
        let mut held = vec![];
        for round in 0..3u32 {
            let mut rows = RoundRows::default();
            for e in (0..12u32).rev() {
                for step in 0..(3 + e % 4) {
                    let v = (round * 1000 + e * 10 + step) as f32 * 1e-3;
                    rows.push(e, step, &vec![v; od], &vec![-v; ad]);
                }
            }
            rows.sort();
            for (i, &(e, _)) in rows.keys.iter().enumerate() {
                all_obs.extend_from_slice(&rows.obs[i * od..(i + 1) * od]);
                all_act.extend_from_slice(&rows.actions[i * ad..(i + 1) * ad]);
                all_keys.push((round, e));
                held.push(held_out(round, e, 0.3));
            }
            data.append_round(round, &rows, &trainer);
        }
        assert_eq!(data.len(), all_keys.len());
        for (part, want_held) in [(&data.train, false), (&data.validation, true)] {
            let pick = |v: &[f32], w: usize| -> Vec<f32> {
                (0..held.len())
                    .filter(|&i| held[i] == want_held)
                    .flat_map(|i| v[i * w..(i + 1) * w].to_vec())
                    .collect()
            };
            let keys: Vec<(u32, u32)> = (0..held.len())
                .filter(|&i| held[i] == want_held)
                .map(|i| all_keys[i])
                .collect();
            let (x, y) = trainer.prepare_dataset(&pick(&all_obs, od), &pick(&all_act, ad), &keys);
            let (xw, yw) = trainer.prepared_widths();
            assert!(!keys.is_empty());
            assert_eq!(*part, Rows::from_flat(&x, &y, xw, yw));
            assert_eq!(part.rows(), keys.len());
        }
    }
}
