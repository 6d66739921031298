//! `imitate sweep`'s grid: the swept values (`--set FIELD=V1,V2,...` over seeds), each
//! point's checked config and run name, the sweep folder's definition (`sweep.toml`),
//! which runs finished, and the results (`sweep.csv`, `sweep.png`). The command that runs
//! the grid's points as processes is the binary's.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{Context, bail};
use imitate_config::Config;
use imitate_viz::{Chart, Panel, Series};

use crate::plot::mean_std;

/// What `imitate sweep` was asked.
pub struct SweepArgs<'a> {
    pub config: &'a Path,
    /// `field=v1,v2,...` (a dotted config path; values in TOML syntax, bare words are
    /// strings, commas inside brackets belong to the value).
    pub sets: &'a [String],
    pub seeds: Option<&'a [u64]>,
    pub out: Option<&'a Path>,
    pub parallel: usize,
    pub actors: Option<usize>,
    /// The log.csv column `sweep.png` draws.
    pub metric: &'a str,
}

/// One swept field and its values.
#[derive(Debug, Clone, PartialEq)]
pub struct Axis {
    pub field: String,
    /// As given (for names and the CSV) and as TOML.
    pub values: Vec<(String, toml::Value)>,
}

/// One run of the grid.
#[derive(Debug, Clone, PartialEq)]
pub struct Point {
    /// Index of each axis' value.
    pub at: Vec<usize>,
    pub seed: u64,
    /// The run's name (its folder under `runs/`).
    pub name: String,
}

/// Columns of a run's last log.csv line that `sweep.csv` keeps (the metric is added when
/// it is not among them).
pub const FIGURES: [&str; 10] = [
    "round",
    "samples",
    "env_steps",
    "success_rate",
    "success_rate_loose",
    "test_return_mean",
    "test_return_std",
    "final_distance_mean",
    "wall_seconds",
    "rows_stored",
];

/// Splits `field=v1,v2,...` and parses each value as TOML (a bare word is a string).
pub fn parse_set(arg: &str) -> anyhow::Result<Axis> {
    let Some((field, values)) = arg.split_once('=') else {
        bail!("--set {arg}: expected FIELD=VALUE[,VALUE...], e.g. train.lr=3e-4,1e-3");
    };
    let field = field.trim();
    if field.is_empty() || field.split('.').any(str::is_empty) {
        bail!("--set {arg}: `{field}` is not a dotted config field such as train.lr");
    }
    if matches!(field, "run.seed" | "run.name") {
        bail!("--set {field}: a sweep names its runs itself; give seeds with --seeds");
    }
    let mut parts = Vec::new();
    let (mut depth, mut start, mut quote) = (0i32, 0, None::<char>);
    for (i, c) in values.char_indices() {
        match c {
            '"' | '\'' if quote.is_none() => quote = Some(c),
            q if quote == Some(q) => quote = None,
            _ if quote.is_some() => {}
            '[' | '{' => depth += 1,
            ']' | '}' => depth -= 1,
            ',' if depth == 0 => {
                parts.push(&values[start..i]);
                start = i + 1;
            }
            _ => {}
        }
    }
    parts.push(&values[start..]);
    let mut out = Vec::new();
    for raw in parts {
        let raw = raw.trim();
        if raw.is_empty() {
            bail!("--set {arg}: an empty value");
        }
        let value = imitate_config::parse_value(raw);
        if let Some((r, _)) = out
            .iter()
            .find(|(_, v): &&(String, toml::Value)| *v == value)
        {
            bail!("--set {field}: {raw} is the value {r} again");
        }
        out.push((raw.to_owned(), value));
    }
    Ok(Axis {
        field: field.to_owned(),
        values: out,
    })
}

/// The base config with `values` set (`(field, as given, value)`), checked as `imitate
/// run` checks a config; an error names the fields and values as given.
pub fn configure(
    base: &Config,
    path: &Path,
    values: &[(&str, &str, &toml::Value)],
) -> anyhow::Result<Config> {
    let fields: Vec<(&str, toml::Value)> =
        values.iter().map(|(f, _, v)| (*f, (*v).clone())).collect();
    base.with_fields(&fields, path).map_err(|e| {
        let given: Vec<String> = values
            .iter()
            .map(|(f, raw, _)| format!("{f}={raw}"))
            .collect();
        anyhow::anyhow!("--set {}: {}", given.join(" "), e.reason())
    })
}

/// A value as a file name: letters, digits, `.`, `-`; anything else `_`.
pub fn slug(s: &str) -> String {
    s.chars()
        .map(|c| {
            // What run.name allows.
            if c.is_ascii_alphanumeric() || matches!(c, '.' | '-') {
                c
            } else {
                '_'
            }
        })
        .collect()
}

/// Every point of the grid (the first axis outermost), each over every seed.
pub fn grid(axes: &[Axis], seeds: &[u64]) -> Vec<Point> {
    let mut points = vec![Vec::new()];
    for a in axes {
        points = points
            .into_iter()
            .flat_map(|p: Vec<usize>| {
                (0..a.values.len()).map(move |i| {
                    let mut q = p.clone();
                    q.push(i);
                    q
                })
            })
            .collect();
    }
    points
        .into_iter()
        .flat_map(|at| {
            seeds.iter().map(move |&seed| {
                let name = axes
                    .iter()
                    .zip(&at)
                    .map(|(a, &i)| format!("{}_{}", a.field, slug(&a.values[i].0)))
                    .collect::<Vec<_>>()
                    .join("__");
                Point {
                    at: at.clone(),
                    seed,
                    name: format!("{name}-s{seed}"),
                }
            })
        })
        .collect()
}

/// What a run's folder says about it.
pub enum State {
    Finished,
    /// Rounds finished, more to do: `imitate resume`.
    Partial,
    /// Nothing usable: start (after removing what is there).
    Fresh,
}

pub fn state(dir: &Path, config: &Config) -> State {
    if !dir.join("log.csv").exists() {
        return State::Fresh;
    }
    let Ok(spec) = imitate_envs::spec(&config.env.id) else {
        return State::Fresh;
    };
    match imitate_learner::ResumePoint::load(dir, config, &spec) {
        Err(imitate_learner::LearnerError::AlreadyFinished { .. }) => State::Finished,
        Ok(Some(_)) => State::Partial,
        _ => State::Fresh,
    }
}

/// The last round of a run's log.csv (read by `log::read`) as column -> text.
pub fn last_row(dir: &Path) -> anyhow::Result<BTreeMap<String, String>> {
    let log = dir.join("log.csv");
    let records = imitate_learner::log::read(&log)
        .with_context(|| format!("cannot read {}", log.display()))?;
    let last = records
        .last()
        .with_context(|| format!("{} has no round", log.display()))?;
    Ok(last
        .fields()
        .into_iter()
        .map(|(h, v)| (h.to_owned(), v))
        .collect())
}

/// Every point's run name is its own and fits a folder name.
fn check_names(axes: &[Axis], points: &[Point]) -> anyhow::Result<()> {
    // Values that differ may still make the same folder name (`a/b` and `a:b`).
    for (i, p) in points.iter().enumerate() {
        if let Some(q) = points[..i].iter().find(|q| q.name == p.name) {
            bail!(
                "--set: {} and {} would both be run {}; give values that differ in letters, \
                 digits, '.' or '-'",
                label(axes, q),
                label(axes, p),
                p.name
            );
        }
        if p.name.len() > 200 {
            bail!(
                "--set: the run name {} is too long for a folder ({} bytes, at most 200); sweep \
                 fewer fields or shorter values",
                p.name,
                p.name.len()
            );
        }
    }
    Ok(())
}

/// A sweep's grid, checked: its axes, seeds, runs and each run's config.
pub struct Grid {
    pub axes: Vec<Axis>,
    pub seeds: Vec<u64>,
    pub points: Vec<Point>,
    pub configs: Vec<Config>,
}

/// The grid `args` asks for over `base_config`; anything that could not run is refused.
pub fn grid_of(args: &SweepArgs, base_config: &Config) -> anyhow::Result<Grid> {
    if args.sets.is_empty() {
        bail!("give at least one --set FIELD=V1,V2,... (e.g. --set train.lr=3e-4,1e-3)");
    }
    let axes = args
        .sets
        .iter()
        .map(|s| parse_set(s))
        .collect::<anyhow::Result<Vec<_>>>()?;
    for (i, a) in axes.iter().enumerate() {
        if axes[..i].iter().any(|b| b.field == a.field) {
            bail!("--set {}: the field is swept twice", a.field);
        }
        for (raw, v) in &a.values {
            configure(base_config, args.config, &[(&a.field, raw, v)])?;
        }
    }
    let columns: Vec<&str> = imitate_learner::log::HEADER.split(',').collect();
    if !columns.contains(&args.metric) {
        bail!(
            "--metric {}: not a log.csv column; the columns are: {}",
            args.metric,
            columns.join(", ")
        );
    }
    let seeds = args
        .seeds
        .map(<[u64]>::to_vec)
        .unwrap_or_else(|| vec![base_config.run.seed]);
    if seeds.is_empty() {
        bail!("--seeds: give at least one seed");
    }
    if let Some(s) = seeds
        .iter()
        .enumerate()
        .find_map(|(i, s)| seeds[..i].contains(s).then_some(s))
    {
        bail!("--seeds: seed {s} is given twice");
    }
    if let Some(n) = args.actors
        && !(1..=64).contains(&n)
    {
        bail!("--actors {n}: 1 to 64");
    }
    let points = grid(&axes, &seeds);
    check_names(&axes, &points)?;
    let mut configs = Vec::with_capacity(points.len());
    for p in &points {
        let values: Vec<(&str, &str, &toml::Value)> = axes
            .iter()
            .zip(&p.at)
            .map(|(a, &i)| (a.field.as_str(), a.values[i].0.as_str(), &a.values[i].1))
            .collect();
        let mut c = configure(base_config, args.config, &values)?;
        c.run.seed = p.seed;
        c.run.name = p.name.clone();
        if let Some(n) = args.actors {
            c.run.actors = n;
        }
        c.check(args.config)?;
        configs.push(c);
    }
    Ok(Grid {
        axes,
        seeds,
        points,
        configs,
    })
}

/// `train.lr=3e-4 seed 0`.
pub fn label(axes: &[Axis], p: &Point) -> String {
    let v: Vec<String> = axes
        .iter()
        .zip(&p.at)
        .map(|(a, &i)| format!("{}={}", a.field, a.values[i].0))
        .collect();
    format!("{} seed {}", v.join(" "), p.seed)
}

/// What the sweep is, as `sweep.toml` records it: the same folder only goes on with the
/// same sweep.
pub fn definition(config: &Path, text: &str, axes: &[Axis], seeds: &[u64]) -> String {
    let mut t = toml::Table::new();
    // The config by its bytes (its path may be spelt another way next time).
    t.insert(
        "config_name".into(),
        toml::Value::String(
            config
                .file_name()
                .map_or(String::new(), |f| f.to_string_lossy().into_owned()),
        ),
    );
    t.insert(
        "config_crc32".into(),
        toml::Value::Integer(i64::from(crc32(text.as_bytes()))),
    );
    let mut sets = toml::Table::new();
    for a in axes {
        sets.insert(
            a.field.clone(),
            toml::Value::Array(a.values.iter().map(|v| v.1.clone()).collect()),
        );
    }
    t.insert("set".into(), toml::Value::Table(sets));
    t.insert(
        "seeds".into(),
        toml::Value::Array(
            seeds
                .iter()
                .map(|&s| toml::Value::Integer(s as i64))
                .collect(),
        ),
    );
    t.to_string()
}

fn crc32(bytes: &[u8]) -> u32 {
    let mut h = crc32fast::Hasher::new();
    h.update(bytes);
    h.finalize()
}

/// Makes the sweep's folder, or checks that the one there holds this same sweep.
pub fn prepare_folder(out: &Path, definition: &str) -> anyhow::Result<()> {
    let file = out.join("sweep.toml");
    match std::fs::read_to_string(&file) {
        Ok(old) if old == definition => {}
        Ok(_) => bail!(
            "{} holds another sweep (its sweep.toml differs: another config, --set or \
             --seeds); give another --out, or remove it",
            out.display()
        ),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            for sub in ["configs", "runs", "logs"] {
                let d = out.join(sub);
                std::fs::create_dir_all(&d)
                    .with_context(|| format!("cannot create {}", d.display()))?;
            }
            imitate_durable::write_atomically(&file, definition.as_bytes())
                .with_context(|| format!("cannot write {}", file.display()))?;
        }
        Err(e) => return Err(e).with_context(|| format!("cannot read {}", file.display())),
    }
    Ok(())
}

/// Writes `sweep.csv` (a row per finished run, in grid order) and `sweep.png`; returns
/// the rows written.
pub fn write_results(
    out: &Path,
    axes: &[Axis],
    points: &[Point],
    metric: &str,
) -> anyhow::Result<usize> {
    let mut figures: Vec<&str> = FIGURES.to_vec();
    if !figures.contains(&metric) {
        figures.push(metric);
    }
    let mut csv = String::new();
    for a in axes {
        csv.push_str(&a.field);
        csv.push(',');
    }
    csv.push_str("seed,run,");
    csv.push_str(&figures.join(","));
    csv.push('\n');
    // The metric of each finished run, by point.
    let mut results: Vec<(&Point, f64)> = Vec::new();
    for p in points {
        let dir = out.join("runs").join(&p.name);
        let Ok(row) = last_row(&dir) else { continue };
        let Ok(config) = Config::load(&dir.join("config.toml")) else {
            continue;
        };
        if !matches!(state(&dir, &config), State::Finished) {
            continue;
        }
        for (a, &i) in axes.iter().zip(&p.at) {
            csv.push_str(&csv_field(&a.values[i].0));
            csv.push(',');
        }
        csv.push_str(&format!("{},{}", p.seed, p.name));
        for f in &figures {
            csv.push(',');
            csv.push_str(row.get(*f).map_or("", String::as_str));
        }
        csv.push('\n');
        let y = row
            .get(metric)
            .and_then(|v| v.parse::<f64>().ok())
            .unwrap_or(f64::NAN);
        results.push((p, y));
    }
    let path = out.join("sweep.csv");
    imitate_durable::write_atomically(&path, csv.as_bytes())
        .with_context(|| format!("cannot write {}", path.display()))?;
    let png = out.join("sweep.png");
    if results.is_empty() {
        // A picture of an earlier attempt would tell of runs that are not in the CSV.
        let _ = std::fs::remove_file(&png);
    } else {
        chart(axes, &results, metric).write(&png)?;
    }
    Ok(results.len())
}

/// A CSV field, quoted where it holds a comma or a quote.
pub fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_owned()
    }
}

/// One panel per swept field: the metric (mean ± std over seeds) at each of its values,
/// one line per combination of the other fields' values.
pub fn chart(axes: &[Axis], results: &[(&Point, f64)], metric: &str) -> Chart {
    let height = (340 * axes.len() as u32 + 60).min(4000);
    let mut chart = Chart::new(
        format!("{metric} at the end of each run (mean ± std over seeds)"),
        "",
        (800, height),
    );
    for (k, a) in axes.iter().enumerate() {
        // Lines: the other axes' value indices.
        let mut lines: BTreeMap<Vec<usize>, Vec<Vec<f64>>> = BTreeMap::new();
        for (p, y) in results {
            let others: Vec<usize> =
                p.at.iter()
                    .enumerate()
                    .filter(|(j, _)| *j != k)
                    .map(|(_, &i)| i)
                    .collect();
            let ys = lines
                .entry(others)
                .or_insert_with(|| vec![Vec::new(); a.values.len()]);
            ys[p.at[k]].push(*y);
        }
        let series = lines
            .into_iter()
            .enumerate()
            .map(|(c, (others, ys))| {
                let name: Vec<String> = axes
                    .iter()
                    .enumerate()
                    .filter(|(j, _)| *j != k)
                    .zip(&others)
                    .map(|((_, b), &i)| format!("{}={}", b.field, b.values[i].0))
                    .collect();
                Series {
                    name: if name.is_empty() {
                        metric.to_owned()
                    } else {
                        name.join(" ")
                    },
                    points: ys
                        .iter()
                        .enumerate()
                        .map(|(i, v)| {
                            let (m, s) = mean_std(v);
                            (i as f64, m, s)
                        })
                        .collect(),
                    colour: c,
                    dashed: false,
                    markers: true,
                }
            })
            .collect();
        chart.panels.push(Panel {
            y_label: metric.to_owned(),
            series,
            levels: Vec::new(),
            y_range: None,
            x_axis: Some((
                a.field.clone(),
                a.values.iter().map(|v| v.0.clone()).collect(),
            )),
        });
    }
    chart
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn values_are_toml_and_commas_in_brackets_stay_together() {
        let a = parse_set("train.lr=3e-4,1e-3").unwrap();
        assert_eq!(a.field, "train.lr");
        assert_eq!(a.values[0].1, toml::Value::Float(3e-4));
        let a = parse_set("policy.hidden=[64,64],[256, 256]").unwrap();
        assert_eq!(a.values.len(), 2);
        assert_eq!(a.values[1].0, "[256, 256]");
        let a = parse_set("policy.kind=gaussian,deterministic").unwrap();
        assert_eq!(a.values[0].1, toml::Value::String("gaussian".into()));
        let a = parse_set(r#"env.id="a,b",'c,d'"#).unwrap();
        assert_eq!(a.values.len(), 2, "commas inside quotes stay in the value");
        assert_eq!(a.values[0].1, toml::Value::String("a,b".into()));
        assert_eq!(slug("1e+3"), "1e_3", "run.name allows no '+'");
        for bad in [
            "train.lr",
            "=1",
            "train..lr=1",
            "run.seed=1,2",
            "a.b=1,,2",
            "a.b=1,1",
            "a.b=1e-3,0.001",
        ] {
            assert!(parse_set(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn the_grid_is_every_combination_over_every_seed() {
        let axes = vec![
            parse_set("train.lr=1e-3,3e-3").unwrap(),
            parse_set("train.batch_size=64,128,256").unwrap(),
        ];
        let g = grid(&axes, &[0, 1]);
        assert_eq!(g.len(), 12);
        assert_eq!(g[0].name, "train.lr_1e-3__train.batch_size_64-s0");
        assert_eq!(g[11].at, vec![1, 2]);
        assert_eq!(g[11].seed, 1);
    }
}
