//! `curve.svg`: the learning curve of a run, redrawn after every round.
//!
//! Two panels over the dataset size (labelled rows after each round's aggregation):
//! evaluation success rate (and the loose-radius rate, dashed), and the training loss.
//! SVG is plain text, opens in any browser and needs no image library.

use std::fmt::Write as _;
use std::path::Path;

use crate::log::RoundRecord;

const WIDTH: f64 = 640.0;
const PANEL: f64 = 220.0;
const LEFT: f64 = 70.0;
const RIGHT: f64 = 20.0;
const TOP: f64 = 40.0;
const GAP: f64 = 60.0;

/// Writes the curve of `records` to `path` (through a temporary file and a rename, so a
/// reader never sees half a picture).
pub fn write(path: &Path, title: &str, records: &[RoundRecord]) -> std::io::Result<()> {
    imitate_durable::write_atomically(path, render(title, records).as_bytes())
}

/// The SVG text of the curve.
pub fn render(title: &str, records: &[RoundRecord]) -> String {
    let height = TOP + 2.0 * PANEL + GAP + 50.0;
    let mut s = open_svg(height, title);
    // PPO's rounds are updates on fresh rollouts: its x axis is the env steps so far.
    let ppo = records.iter().any(|r| r.ppo.approx_kl.is_finite());
    let xs: Vec<f64> = records
        .iter()
        .map(|r| {
            if ppo {
                r.env_steps as f64
            } else {
                r.samples as f64
            }
        })
        .collect();
    let x_max = xs.iter().cloned().fold(1.0, f64::max);
    let success: Vec<f64> = records.iter().map(|r| r.eval.success_rate).collect();
    let loose: Vec<f64> = records.iter().map(|r| r.eval.loose_success_rate).collect();
    let loss: Vec<f64> = records.iter().map(|r| r.train_loss as f64).collect();
    let finite = |v: &[f64]| {
        v.iter()
            .cloned()
            .filter(|x| x.is_finite())
            .collect::<Vec<_>>()
    };
    let l = finite(&loss);
    let (lo, hi) = match (
        l.iter().cloned().reduce(f64::min),
        l.iter().cloned().reduce(f64::max),
    ) {
        (Some(a), Some(b)) if b > a => (a, b),
        (Some(a), _) => (a - 1.0, a + 1.0),
        _ => (0.0, 1.0),
    };
    let top = Panel {
        y0: TOP,
        x_max,
        y_min: 0.0,
        y_max: 1.0,
        label: "success rate".into(),
    };
    let bottom = Panel {
        y0: TOP + PANEL + GAP,
        x_max,
        y_min: lo,
        y_max: hi,
        label: "train loss".into(),
    };
    top.axes(&mut s);
    bottom.axes(&mut s);
    top.line(&mut s, &xs, &loose, "#1f77b4", true);
    top.line(&mut s, &xs, &success, "#1f77b4", false);
    bottom.line(&mut s, &xs, &loss, "#d62728", false);
    let _ = writeln!(
        s,
        r#"<text x="{}" y="{}" text-anchor="middle">{}</text>"#,
        LEFT + (WIDTH - LEFT - RIGHT) / 2.0,
        height - 12.0,
        if ppo {
            "env steps (PPO: the bottom panel is the surrogate loss)"
        } else {
            "labelled rows in the dataset"
        }
    );
    let _ = writeln!(
        s,
        r##"<text x="{}" y="{}" fill="#1f77b4">solid: success radius, dashed: loose radius</text>"##,
        LEFT + 8.0,
        TOP + 14.0
    );
    s.push_str("</svg>\n");
    s
}

/// One line of [`compare`]: `(x, mean, std)` points; a std above 0 draws an error bar
/// (the spread over the seeds a line averages).
#[derive(Debug, Clone, PartialEq)]
pub struct Series {
    pub name: String,
    pub points: Vec<(f64, f64, f64)>,
}

/// Several runs' values of one metric against `x_label`, one coloured line each (with
/// error bars where a line averages seeds), and `levels` as dashed horizontal lines (e.g.
/// the expert's and BC's returns).
pub fn compare(
    title: &str,
    metric: &str,
    x_label: &str,
    runs: &[Series],
    levels: &[(String, f64)],
) -> String {
    const COLOURS: [&str; 8] = [
        "#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f",
    ];
    let entries = runs.len() + levels.len();
    let height = TOP + PANEL + 50.0 + 18.0 * entries as f64;
    let spread = |p: &(f64, f64, f64)| if p.2.is_finite() { p.2 } else { 0.0 };
    let finite = || {
        runs.iter()
            .flat_map(|r| r.points.iter())
            .filter(|p| p.1.is_finite())
    };
    let x_max = finite().map(|p| p.0).fold(1.0, f64::max);
    let (lo, hi) = finite()
        .flat_map(|p| [p.1 - spread(p), p.1 + spread(p)])
        .chain(levels.iter().map(|l| l.1).filter(|v| v.is_finite()))
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
            (lo.min(v), hi.max(v))
        });
    let (lo, hi) = match (lo.is_finite(), hi > lo) {
        (true, true) => (lo.min(0.0), hi),
        (true, false) => (lo - 1.0, lo + 1.0),
        _ => (0.0, 1.0),
    };
    let mut s = open_svg(height, title);
    let panel = Panel {
        y0: TOP,
        x_max,
        y_min: lo,
        y_max: hi,
        label: escape(metric),
    };
    panel.axes(&mut s);
    let legend = |s: &mut String, i: usize, colour: &str, name: &str| {
        let y = TOP + PANEL + 40.0 + 18.0 * i as f64;
        let _ = writeln!(
            s,
            r#"<rect x="{}" y="{}" width="14" height="4" fill="{colour}"/><text x="{}" y="{}">{}</text>"#,
            LEFT,
            y - 6.0,
            LEFT + 20.0,
            y,
            escape(name)
        );
    };
    for (i, run) in runs.iter().enumerate() {
        let colour = COLOURS[i % COLOURS.len()];
        let xs: Vec<f64> = run.points.iter().map(|p| p.0).collect();
        let ys: Vec<f64> = run.points.iter().map(|p| p.1).collect();
        panel.line(&mut s, &xs, &ys, colour, false);
        for p in run
            .points
            .iter()
            .filter(|p| p.1.is_finite() && spread(p) > 0.0)
        {
            let (x, a, b) = (panel.px(p.0), panel.py(p.1 - p.2), panel.py(p.1 + p.2));
            let _ = writeln!(
                s,
                r#"<path class="errorbar" d="M{x:.1},{a:.1}V{b:.1}M{:.1},{a:.1}h8M{:.1},{b:.1}h8" stroke="{colour}" fill="none"/>"#,
                x - 4.0,
                x - 4.0
            );
        }
        legend(&mut s, i, colour, &run.name);
    }
    for (j, (name, value)) in levels.iter().enumerate() {
        let colour = COLOURS[(runs.len() + j) % COLOURS.len()];
        if value.is_finite() {
            panel.line(&mut s, &[0.0, x_max], &[*value, *value], colour, true);
        }
        legend(&mut s, runs.len() + j, colour, name);
    }
    let _ = writeln!(
        s,
        r#"<text x="{}" y="{}" text-anchor="middle">{}</text>"#,
        WIDTH - RIGHT - 40.0,
        TOP + PANEL + 30.0,
        escape(x_label)
    );
    s.push_str("</svg>\n");
    s
}

/// An SVG's opening tag, white background and title.
fn open_svg(height: f64, title: &str) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{WIDTH}" height="{height}" font-family="sans-serif" font-size="12">"#
    );
    let _ = writeln!(s, r#"<rect width="100%" height="100%" fill="white"/>"#);
    let _ = writeln!(
        s,
        r#"<text x="{}" y="22" font-size="14" text-anchor="middle">{}</text>"#,
        WIDTH / 2.0,
        escape(title)
    );
    s
}

struct Panel {
    y0: f64,
    x_max: f64,
    y_min: f64,
    y_max: f64,
    label: String,
}

impl Panel {
    fn px(&self, x: f64) -> f64 {
        LEFT + x / self.x_max * (WIDTH - LEFT - RIGHT)
    }

    fn py(&self, y: f64) -> f64 {
        self.y0 + PANEL - (y - self.y_min) / (self.y_max - self.y_min) * PANEL
    }

    fn axes(&self, s: &mut String) {
        let (x1, x2) = (LEFT, WIDTH - RIGHT);
        let _ = writeln!(
            s,
            r##"<rect x="{x1}" y="{}" width="{}" height="{PANEL}" fill="none" stroke="#888"/>"##,
            self.y0,
            x2 - x1
        );
        for i in 0..=4 {
            let f = i as f64 / 4.0;
            let y = self.y_min + f * (self.y_max - self.y_min);
            let py = self.py(y);
            let _ = writeln!(
                s,
                r##"<line x1="{x1}" y1="{py}" x2="{x2}" y2="{py}" stroke="#eee"/><text x="{}" y="{}" text-anchor="end">{}</text>"##,
                x1 - 6.0,
                py + 4.0,
                tick(y)
            );
            let x = f * self.x_max;
            let _ = writeln!(
                s,
                r#"<text x="{}" y="{}" text-anchor="middle">{}</text>"#,
                self.px(x),
                self.y0 + PANEL + 16.0,
                tick(x)
            );
        }
        let _ = writeln!(
            s,
            r#"<text x="16" y="{}" transform="rotate(-90 16 {})" text-anchor="middle">{}</text>"#,
            self.y0 + PANEL / 2.0,
            self.y0 + PANEL / 2.0,
            self.label
        );
    }

    /// A polyline with a dot per round; non-finite points are left out.
    fn line(&self, s: &mut String, xs: &[f64], ys: &[f64], colour: &str, dashed: bool) {
        let points: Vec<(f64, f64)> = xs
            .iter()
            .zip(ys)
            .filter(|(x, y)| x.is_finite() && y.is_finite())
            .map(|(&x, &y)| (self.px(x), self.py(y)))
            .collect();
        let path: Vec<String> = points
            .iter()
            .map(|(x, y)| format!("{x:.1},{y:.1}"))
            .collect();
        let dash = if dashed {
            r#" stroke-dasharray="5,4""#
        } else {
            ""
        };
        let _ = writeln!(
            s,
            r#"<polyline points="{}" fill="none" stroke="{colour}" stroke-width="2"{dash}/>"#,
            path.join(" ")
        );
        if !dashed {
            for (x, y) in points {
                let _ = writeln!(
                    s,
                    r#"<circle cx="{x:.1}" cy="{y:.1}" r="3" fill="{colour}"/>"#
                );
            }
        }
    }
}

fn tick(v: f64) -> String {
    if v.abs() >= 10_000.0 {
        format!("{:.0}k", v / 1000.0)
    } else if v.abs() >= 100.0 || v == v.round() {
        format!("{v:.0}")
    } else {
        format!("{v:.2}")
    }
}

fn escape(text: &str) -> String {
    text.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_curve_has_a_point_per_round_and_survives_nan() {
        let mut records: Vec<RoundRecord> = (0..4)
            .map(|i| {
                let mut r = RoundRecord {
                    round: i,
                    samples: 1000 * (i as usize + 1),
                    train_loss: 1.0 / (i as f32 + 1.0),
                    ..Default::default()
                };
                r.eval.success_rate = 0.25 * i as f64;
                r.eval.loose_success_rate = 0.3 * i as f64;
                r
            })
            .collect();
        records[2].train_loss = f32::NAN;
        let svg = render("reacher <dagger>", &records);
        assert!(svg.starts_with("<svg") && svg.ends_with("</svg>\n"));
        assert!(svg.contains("reacher &lt;dagger&gt;"));
        // 4 success dots + 3 finite loss dots.
        assert_eq!(svg.matches("<circle").count(), 7);
        assert!(!svg.contains("NaN") && !svg.contains("inf"));
        // Full success sits on the top edge of the upper panel.
        let top = Panel {
            y0: TOP,
            x_max: 4000.0,
            y_min: 0.0,
            y_max: 1.0,
            label: String::new(),
        };
        assert_eq!(top.py(1.0), TOP);
        assert_eq!(top.px(4000.0), WIDTH - RIGHT);
    }

    #[test]
    fn an_empty_run_still_draws_axes() {
        let svg = render("empty", &[]);
        assert!(svg.contains("success rate") && svg.contains("train loss"));
    }

    /// A comparison draws one line per run, named in the legend, and leaves NaN out;
    /// averaged lines get an error bar per point with a spread, levels a dashed line.
    #[test]
    fn a_comparison_has_a_line_and_a_legend_entry_per_run() {
        let series = |name: &str, points: Vec<(f64, f64, f64)>| Series {
            name: name.to_owned(),
            points,
        };
        let runs = vec![
            series("bc <1>", vec![(0.0, 0.2, 0.0)]),
            series(
                "ppo",
                vec![(0.0, 0.6, 0.1), (1e5, f64::NAN, 0.0), (2e5, 0.1, 0.05)],
            ),
        ];
        let levels = [("expert".to_owned(), 0.9)];
        let svg = compare("t", "final_distance_mean", "env steps", &runs, &levels);
        assert_eq!(svg.matches("<polyline").count(), 3);
        assert_eq!(svg.matches("stroke-dasharray").count(), 1);
        assert_eq!(svg.matches(r#"class="errorbar""#).count(), 2);
        assert!(
            svg.contains("bc &lt;1&gt;") && svg.contains(">ppo<") && svg.contains(">expert<"),
            "{svg}"
        );
        assert!(!svg.contains("NaN"), "{svg}");
    }

    /// A PPO run is drawn against its env steps.
    #[test]
    fn a_ppo_run_is_drawn_against_env_steps() {
        let mut r = RoundRecord {
            env_steps: 4000,
            samples: 2000,
            ..Default::default()
        };
        r.ppo.approx_kl = 0.01;
        assert!(render("ppo", &[r]).contains("env steps"));
    }
}
