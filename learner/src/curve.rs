//! `curve.png` and `curve.svg`: the learning curve of a run, redrawn as rounds finish.
//!
//! Three panels over the dataset size (labelled rows after each round's aggregation; PPO:
//! env steps so far): evaluation success (the success radius solid, the loose radius
//! dashed), evaluation return with its ±std band over the evaluation episodes and, where
//! the run knows it, the expert's level (the mean return of round 0's demonstrations, all
//! the expert's), and the training loss (validation loss dashed).

use std::path::Path;

use imitate_config::Learning;
use imitate_viz::{Chart, ChartError, Panel, Series};

use crate::log::RoundRecord;

/// The picture's size in pixels.
pub const SIZE: (u32, u32) = (800, 900);

/// Writes `curve.png` and `curve.svg` of `records` into `dir` (each through a temporary
/// file and a rename, so a reader never sees half a picture).
pub fn write(
    dir: &Path,
    title: &str,
    records: &[RoundRecord],
    learning: Learning,
) -> Result<(), ChartError> {
    let chart = chart(title, records, learning);
    chart.write(&dir.join("curve.png"))?;
    chart.write(&dir.join("curve.svg"))
}

/// The chart of a run's rounds: against the samples learned from when they are labelled
/// and aggregated, against env steps when each round learns from fresh rollouts.
pub fn chart(title: &str, records: &[RoundRecord], learning: Learning) -> Chart {
    let ppo = learning == Learning::OnPolicy;
    let x = |r: &RoundRecord| {
        if ppo {
            r.env_steps as f64
        } else {
            r.samples as f64
        }
    };
    let points = |f: &dyn Fn(&RoundRecord) -> f64| -> Vec<(f64, f64)> {
        records.iter().map(|r| (x(r), f(r))).collect()
    };
    let x_label = if ppo {
        "env steps"
    } else {
        "labelled rows in the dataset"
    };
    let mut chart = Chart::new(title, x_label, SIZE);
    // An env without a success figure (SuccessRule::None) logs NaN rates: returns only.
    if records.iter().any(|r| !r.eval.success_rate.is_nan()) || records.is_empty() {
        chart.panels.push(Panel {
            y_label: "success rate".into(),
            series: vec![
                Series::line("success radius", 0, points(&|r| r.eval.success_rate)).with_markers(),
                Series::line("loose radius", 0, points(&|r| r.eval.loose_success_rate)).dashed(),
            ],
            levels: Vec::new(),
            y_range: Some((0.0, 1.02)),
            x_axis: None,
        });
    }
    let mut ret = Series::line("evaluation return (± std)", 1, Vec::new()).with_markers();
    ret.points = records
        .iter()
        .map(|r| (x(r), r.eval.return_mean, r.eval.return_std))
        .collect();
    let mut levels = Vec::new();
    if let Some(r0) = records.first().filter(|r| r.round == 0 && r.beta >= 1.0)
        && r0.rollout_return.is_finite()
    {
        levels.push(("expert (demonstrations)".to_owned(), r0.rollout_return));
    }
    chart.panels.push(Panel {
        y_label: "return".into(),
        series: vec![ret],
        levels,
        y_range: None,
        x_axis: None,
    });
    let loss = if ppo { "surrogate loss" } else { "train loss" };
    let mut losses = vec![Series::line(loss, 2, points(&|r| r.train_loss as f64))];
    if records.iter().any(|r| r.validation_loss.is_finite()) {
        losses.push(
            Series::line("validation loss", 2, points(&|r| r.validation_loss as f64)).dashed(),
        );
    }
    chart.panels.push(Panel {
        y_label: "loss".into(),
        series: losses,
        levels: Vec::new(),
        y_range: None,
        x_axis: None,
    });
    chart
}

#[cfg(test)]
mod tests {
    use super::*;

    fn record(round: u32) -> RoundRecord {
        let mut r = RoundRecord {
            round,
            beta: if round == 0 { 1.0 } else { 0.0 },
            samples: 1000 * (round as usize + 1),
            train_loss: 1.0 / (round as f32 + 1.0),
            validation_loss: f32::NAN,
            rollout_return: -3.0,
            ..Default::default()
        };
        r.eval.success_rate = 0.1 * round as f64;
        r.eval.loose_success_rate = 0.2 * round as f64;
        r.eval.return_mean = -10.0 + round as f64;
        r.eval.return_std = 1.0;
        r
    }

    #[test]
    fn the_curve_draws_a_point_per_round_with_the_experts_level() {
        let records: Vec<_> = (0..5).map(record).collect();
        let c = chart("t", &records, Learning::Imitation);
        assert_eq!(c.panels.len(), 3);
        assert_eq!(c.panels[0].series[0].points.len(), 5);
        assert_eq!(
            c.panels[1].levels,
            vec![("expert (demonstrations)".into(), -3.0)]
        );
        assert_eq!(c.panels[2].series.len(), 1, "no validation split: no line");
        let (w, h, _, _) = imitate_viz::chart::decode_png(&c.png().unwrap()).unwrap();
        assert_eq!((w, h), SIZE);
    }

    #[test]
    fn a_ppo_run_is_drawn_against_env_steps() {
        let mut records: Vec<_> = (0..3).map(record).collect();
        for (i, r) in records.iter_mut().enumerate() {
            r.env_steps = 5000 * (i as u64 + 1);
        }
        let c = chart("t", &records, Learning::OnPolicy);
        assert_eq!(c.x_label, "env steps");
        assert_eq!(c.panels[0].series[0].points[2].0, 15000.0);
    }

    #[test]
    fn a_round_with_nan_still_draws() {
        let mut records: Vec<_> = (0..3).map(record).collect();
        records[1].train_loss = f32::NAN;
        records[1].eval.return_mean = f64::NAN;
        assert!(chart("t", &records, Learning::Imitation).svg().is_ok());
    }
}
