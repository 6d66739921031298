//! `imitate plot`: log.csv columns of several runs on one chart, a line per run or per
//! seed group (their mean with a ±std band); seed groups are runs whose configs differ in
//! nothing but `run.seed`, `run.name` and `run.actors`.

use std::path::{Path, PathBuf};

use anyhow::Context;
use imitate_viz::{Chart, Panel, Series};

/// What `imitate plot` draws.
pub struct PlotArgs<'a> {
    /// `NAME=DIR[,DIR...]` (several dirs: their mean with a band) or `DIR` (runs given as
    /// plain directories that share a config but for the seed are grouped the same way).
    pub runs: &'a [String],
    pub y: &'a str,
    /// The log.csv column along x; `None`: env steps, or the round where there are none.
    pub x: Option<&'a str>,
    /// `NAME=VALUE` horizontal lines.
    pub levels: &'a [String],
    pub out: &'a Path,
    pub title: &'a str,
    pub size: (u32, u32),
}

/// A line of the chart: a name and the runs it averages.
#[derive(Debug, Clone, PartialEq)]
pub struct Group {
    pub name: String,
    pub dirs: Vec<PathBuf>,
}

/// `imitate plot`: one log.csv column of several runs (or seed groups) against another,
/// drawn to `args.out`; the lines drawn.
pub fn plot(args: &PlotArgs) -> anyhow::Result<Vec<Group>> {
    let groups = groups(args.runs)?;
    let levels = parse_levels(args.levels)?;
    // One x column for every run: env steps if any run has them, else rounds.
    let all: Vec<&PathBuf> = groups.iter().flat_map(|g| &g.dirs).collect();
    let x_label = match args.x {
        Some(x) => x.to_owned(),
        None => {
            let mut steps = false;
            for dir in &all {
                steps |= log_column(dir, "env_steps", "round")
                    .is_ok_and(|p| p.iter().any(|&(_, s)| s > 0.0));
            }
            if steps { "env_steps" } else { "round" }.to_owned()
        }
    };
    let mut series = Vec::new();
    for (i, g) in groups.iter().enumerate() {
        let mut runs = Vec::new();
        for dir in &g.dirs {
            let points = log_column(dir, args.y, &x_label)?;
            runs.push(points);
        }
        series.push(Series {
            name: g.name.clone(),
            points: mean_over_runs(&runs),
            colour: i,
            dashed: false,
            markers: false,
        });
    }
    let mut chart = Chart::new(args.title, x_label.replace('_', " "), args.size);
    chart.panels.push(Panel {
        y_label: args.y.replace('_', " "),
        series,
        levels,
        y_range: None,
        x_axis: None,
    });
    chart.write(args.out)?;
    Ok(groups)
}

/// `NAME=VALUE` levels.
fn parse_levels(levels: &[String]) -> anyhow::Result<Vec<(String, f64)>> {
    levels
        .iter()
        .map(|l| {
            l.split_once('=')
                .and_then(|(n, v)| v.trim().parse::<f64>().ok().map(|v| (n.to_owned(), v)))
                .with_context(|| format!("--level {l}: expected NAME=VALUE, e.g. expert=3400"))
        })
        .collect()
}

/// The chart's lines: each `NAME=DIR,...` argument is one; plain directories whose
/// configs differ only in the seed (and the name and actor count, which do not change
/// what a run learns) are grouped into one line, named after the first with its seed
/// suffix (`-s0`) dropped.
pub fn groups(args: &[String]) -> anyhow::Result<Vec<Group>> {
    let mut groups: Vec<(Option<String>, Group)> = Vec::new();
    for arg in args {
        if let Some((name, dirs)) = arg.split_once('=') {
            groups.push((
                None,
                Group {
                    name: name.to_owned(),
                    dirs: dirs.split(',').map(PathBuf::from).collect(),
                },
            ));
            continue;
        }
        let dir = PathBuf::from(arg);
        let key = seedless_config(&dir);
        if let Some(k) = &key
            && let Some((_, g)) = groups.iter_mut().find(|(gk, _)| gk.as_ref() == Some(k))
        {
            g.dirs.push(dir);
            continue;
        }
        let name = dir
            .file_name()
            .map_or(arg.clone(), |f| f.to_string_lossy().into_owned());
        groups.push((
            key,
            Group {
                name,
                dirs: vec![dir],
            },
        ));
    }
    Ok(groups
        .into_iter()
        .map(|(key, mut g)| {
            if key.is_some() && g.dirs.len() > 1 {
                // Runs of one seed twice (a rerun) are runs, not seeds.
                let mut seeds: Vec<Option<u64>> = g.dirs.iter().map(|d| seed_of(d)).collect();
                seeds.sort();
                seeds.dedup();
                let what = if seeds.len() == g.dirs.len() {
                    "seeds"
                } else {
                    "runs"
                };
                g.name = format!("{} ({} {what})", strip_seed(&g.name), g.dirs.len());
            }
            g
        })
        .collect())
}

/// A run's config without what does not change what it learns but its seed:
/// `run.seed`, `run.name`, `run.actors` (`None` without a readable config).
fn seedless_config(dir: &Path) -> Option<String> {
    let mut c = imitate_config::Config::load(&dir.join("config.toml")).ok()?;
    (c.run.seed, c.run.name, c.run.actors) = (0, String::new(), 0);
    Some(c.to_toml())
}

/// A run's `run.seed` from its config.toml.
fn seed_of(dir: &Path) -> Option<u64> {
    imitate_config::Config::load(&dir.join("config.toml"))
        .ok()
        .map(|c| c.run.seed)
}

/// `reacher-dagger-s3` -> `reacher-dagger`.
fn strip_seed(name: &str) -> &str {
    match name.rsplit_once("-s") {
        Some((head, digits))
            if !digits.is_empty() && digits.bytes().all(|b| b.is_ascii_digit()) =>
        {
            head
        }
        _ => name,
    }
}

/// `[(x, y)]` of two columns of a run's log.csv (every round), read by
/// `log::read`; a column it does not have is an error that lists those it has.
pub fn log_column(dir: &Path, y: &str, x: &str) -> anyhow::Result<Vec<(f64, f64)>> {
    let log = dir.join("log.csv");
    anyhow::ensure!(
        log.exists(),
        "{} has no log.csv: is it a run directory?",
        dir.display()
    );
    let header = imitate_learner::log::HEADER;
    for c in [x, y] {
        anyhow::ensure!(
            header.split(',').any(|h| h == c),
            "{} has no column `{c}`; it has: {}",
            log.display(),
            header.replace(',', ", ")
        );
    }
    let records = imitate_learner::log::read(&log)
        .with_context(|| format!("cannot read {}", log.display()))?;
    Ok(records
        .iter()
        .filter_map(|r| Some((r.column(x)?, r.column(y)?)))
        .collect())
}

/// The mean and (population) std over runs at each x any of them has (runs of one
/// group may cover different x: BC runs on growing datasets make one line); a single
/// run's points with no spread.
pub fn mean_over_runs(runs: &[Vec<(f64, f64)>]) -> Vec<(f64, f64, f64)> {
    let mut xs: Vec<f64> = runs.iter().flatten().map(|p| p.0).collect();
    xs.sort_by(f64::total_cmp);
    xs.dedup();
    xs.into_iter()
        .map(|x| {
            let ys: Vec<f64> = runs
                .iter()
                .filter_map(|r| r.iter().find(|p| p.0 == x).map(|p| p.1))
                .collect();
            let (m, s) = mean_std(&ys);
            (x, m, s)
        })
        .collect()
}

/// Mean and population std of the finite values (NaN, 0 when there are none; std 0 for
/// one value).
pub fn mean_std(values: &[f64]) -> (f64, f64) {
    let ys: Vec<f64> = values.iter().copied().filter(|y| y.is_finite()).collect();
    if ys.is_empty() {
        return (f64::NAN, 0.0);
    }
    let m = ys.iter().sum::<f64>() / ys.len() as f64;
    let var = ys.iter().map(|y| (y - m).powi(2)).sum::<f64>() / ys.len() as f64;
    (m, if ys.len() > 1 { var.sqrt() } else { 0.0 })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seed_suffixes_are_dropped_from_group_names() {
        assert_eq!(strip_seed("reacher-dagger-s12"), "reacher-dagger");
        assert_eq!(strip_seed("reacher-dagger"), "reacher-dagger");
        assert_eq!(strip_seed("a-s"), "a-s");
    }

    #[test]
    fn runs_of_one_config_but_the_seed_make_one_group() {
        let base = std::env::temp_dir().join(format!("imitate-plot-groups-{}", std::process::id()));
        let write = |name: &str, seed: u64, lr: f64| {
            let d = base.join(name);
            std::fs::create_dir_all(&d).unwrap();
            std::fs::write(
                d.join("config.toml"),
                format!(
                    "[run]\nname = \"{name}\"\nseed = {seed}\n[env]\nid = \"reacher\"\n\
                     [train]\nlr = {lr}\n"
                ),
            )
            .unwrap();
            d.to_string_lossy().into_owned()
        };
        let args = vec![
            write("a-s0", 0, 1e-3),
            write("b-s0", 0, 3e-3),
            write("a-s1", 1, 1e-3),
            format!("named={}", base.join("b-s0").display()),
        ];
        let g = groups(&args).unwrap();
        assert_eq!(g.len(), 3);
        assert_eq!(g[0].name, "a (2 seeds)");
        assert_eq!(g[0].dirs.len(), 2);
        assert_eq!(g[1].name, "b-s0");
        assert_eq!(g[2].name, "named");
        std::fs::remove_dir_all(&base).unwrap();
    }

    #[test]
    fn the_mean_and_spread_of_runs() {
        let runs = vec![vec![(1.0, 2.0), (2.0, 4.0)], vec![(1.0, 4.0)]];
        assert_eq!(
            mean_over_runs(&runs),
            vec![(1.0, 3.0, 1.0), (2.0, 4.0, 0.0)]
        );
    }
}
