//! The `e2e` group: a real run's wall time, end to end.

use super::*;

/// The default DAgger run, its start timed from outside: `(seconds from starting the
/// command until the learner reported the round whose evaluation first reached success
/// >= 0.9, the learner's own clock at that round, the whole command, the final success)`.
pub(crate) fn e2e_wall(settings: &Settings) -> anyhow::Result<(f64, f64, f64, f64)> {
    let out = settings.out.join("e2e-runs");
    std::fs::create_dir_all(&out)?;
    // The shipped default, embedded so the benchmark runs from any folder.
    let config = out.join("reacher-dagger.toml");
    std::fs::write(&config, include_str!("../../configs/reacher-dagger.toml"))?;
    let (rounds, total, _) = run_and_watch(&config, &out, false)?;
    let first = rounds.iter().find(|r| r.eval.success_rate >= 0.9);
    let outside = first.map_or(f64::NAN, |r| r.arrived);
    let last = rounds.last().map_or(0.0, |r| r.eval.success_rate);
    Ok((
        outside,
        first.map_or(f64::NAN, |r| r.wall_seconds),
        total,
        last,
    ))
}

pub(crate) fn e2e_figures(settings: &Settings, figs: &mut Vec<Figure>) -> anyhow::Result<()> {
    let mut runs = Vec::new();
    for _ in 0..if settings.quick { 1 } else { 3 } {
        runs.push(e2e_wall(settings)?);
    }
    let med = |f: fn(&(f64, f64, f64, f64)) -> f64| median(runs.iter().map(f).collect());
    let (outside, learner, total) = (med(|r| r.0), med(|r| r.1), med(|r| r.2));
    let last = runs.last().map_or(f64::NAN, |r| r.3);
    figs.push(
        Figure::new(
            "e2e",
            format!(
                "reacher-dagger: `imitate run` started -> success >= 0.9 at 0.02 reported (from the command's start; final {last:.2})"
            ),
            "s",
            outside,
        )
        .quoted(
            16.0,
            "Python imitation library DAgger on MuJoCo: 16 s for 0.73",
        )
        .goal("<= 1 s", outside <= 1.0),
    );
    figs.push(Figure::new(
        "e2e",
        "  the same, the learner's own clock",
        "s",
        learner,
    ));
    figs.push(
        Figure::new(
            "e2e",
            "reacher-dagger whole `imitate run` command (launcher, processes, teardown)",
            "s",
            total,
        )
        .goal("<= 1 s", total <= 1.0),
    );
    growth_figures(settings, figs)
}

/// The learner's round overhead as its dataset grows (in a process of its own), and its
/// peak memory against the data's bytes.
fn growth_figures(settings: &Settings, figs: &mut Vec<Figure>) -> anyhow::Result<()> {
    let target = settings.pick(200_000, 1_000_000, 6_000_000);
    let g = dataset_growth_in_process_of_its_own(target)?;
    let at = |rows: usize| -> f64 {
        // The median of the rounds nearest `rows` (within 3 of it), so one slow round
        // does not decide the figure.
        let i = g
            .overhead
            .iter()
            .position(|&(n, _)| n >= rows)
            .unwrap_or(g.overhead.len() - 1);
        let lo = i.saturating_sub(1);
        let hi = (i + 2).min(g.overhead.len());
        median(g.overhead[lo..hi].iter().map(|&(_, s)| s).collect())
    };
    let small = at(100_000);
    for rows in [100_000, 1_000_000, 6_000_000] {
        if rows > target {
            continue;
        }
        let o = at(rows);
        let fig = Figure::new(
            "learner",
            format!(
                "learner round overhead besides gradient steps at {}M rows stored (aggregate 100k new rows + validation; in a process of its own)",
                rows as f64 / 1e6
            ),
            "ms",
            o * 1e3,
        );
        figs.push(if rows == 100_000 {
            fig
        } else {
            fig.against(small * 1e3, "at 0.1M rows", o / small)
                .goal("<= 2x the overhead at 0.1M", o <= 2.0 * small)
        });
    }
    let limit = 1.5 * g.data_bytes as f64 + g.model_bytes as f64 + g.base_rss as f64;
    figs.push(
        Figure::new(
            "learner",
            format!(
                "learner peak RSS with {:.1}M rows ({} MB of prepared rows, {} MB at start)",
                g.overhead.last().map_or(0.0, |o| o.0 as f64 / 1e6),
                g.data_bytes >> 20,
                g.base_rss >> 20
            ),
            "MB",
            g.peak_rss as f64 / 1e6,
        )
        .against(
            (g.data_bytes as f64) / 1e6,
            "the prepared rows' bytes",
            g.peak_rss as f64 / g.data_bytes as f64,
        )
        .goal(
            "<= 1.5x the data + the model (+ the process at start)",
            (g.peak_rss as f64) <= limit,
        ),
    );
    Ok(())
}
