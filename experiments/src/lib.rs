//! Experiments over many runs: seed groups and `imitate plot`'s charts of log.csv
//! columns ([`plot`]), and `imitate sweep`'s grid of config values over seeds, its
//! folder and its results ([`sweep`]). Runs are read through the learner's `log::read`
//! and the config crate; nothing here starts a process (the binary runs the grid).

pub mod plot;
pub mod sweep;
