//! `imitate render` and `eval --gif`: the watched episodes of an evaluation drawn into an
//! animated GIF, one frame per state (or per `--frame-skip` states), each captioned with
//! the episode, the step, the return so far and the distance to the goal.

use std::path::Path;

use anyhow::Context;
use imitate_actor::EvalReport;
use imitate_viz::{GifOptions, GifRecorder};

/// Where and how to draw the GIF.
#[derive(Debug, Clone, Copy)]
pub struct GifArgs<'a> {
    pub path: &'a Path,
    /// Episodes drawn (the evaluation's first ones).
    pub episodes: u32,
    pub frame_skip: u32,
    pub width: u32,
}

impl GifArgs<'_> {
    /// Refuses what cannot be drawn: another file type, no episodes, no frames, a size
    /// out of range.
    pub fn check(&self) -> anyhow::Result<()> {
        let ext = self.path.extension().and_then(|e| e.to_str());
        anyhow::ensure!(
            ext.is_some_and(|e| e.eq_ignore_ascii_case("gif")),
            "{}: an animation is written as a .gif file",
            self.path.display()
        );
        anyhow::ensure!(self.episodes >= 1, "draw at least 1 episode");
        anyhow::ensure!(self.frame_skip >= 1, "--frame-skip must be at least 1");
        anyhow::ensure!(
            (64..=2048).contains(&self.width),
            "--width {}: 64 to 2048 pixels",
            self.width
        );
        Ok(())
    }
}

/// Draws `report`'s watched episodes into `gif.path`; returns the frames written.
pub fn write_gif(report: &EvalReport, title: &str, gif: &GifArgs) -> anyhow::Result<u32> {
    let spec = &report.spec;
    let mut rec = GifRecorder::new(GifOptions {
        width: gif.width,
        frame_skip: gif.frame_skip,
        step_dt: spec.step_dt,
    })?;
    let n = report.frames.len();
    for (e, frames) in report.frames.iter().enumerate() {
        rec.start_episode();
        for (k, f) in frames.iter().enumerate() {
            let mut caption = vec![
                title.to_owned(),
                format!(
                    "episode {}/{n}  step {}/{}  return {:.2}",
                    e + 1,
                    f.step,
                    spec.max_episode_steps,
                    f.episode_return
                ),
            ];
            if spec.success.uses_distance() && f.distance.is_finite() {
                caption.push(format!(
                    "distance {:.3}{}",
                    f.distance,
                    if f.success { "  success" } else { "" }
                ));
            } else if f.done && spec.success == imitate_envs::SuccessRule::Survived {
                caption.push(if f.success { "survived" } else { "fell" }.to_owned());
            }
            rec.state(&f.scene, &caption, k + 1 == frames.len())?;
        }
    }
    let frames = rec
        .write(gif.path)
        .with_context(|| format!("cannot draw {}", gif.path.display()))?;
    Ok(frames)
}
