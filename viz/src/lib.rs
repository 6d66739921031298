//! Pictures and progress: what people look at while and after a run.
//!
//! - [`chart`]: line charts (one or more panels over a shared x axis, mean lines with
//!   a ±std band, dashed reference levels, a legend) drawn by plotters, as PNG for people
//!   or SVG where the text should stay text; the text is set in the font shipped with the
//!   crate ([`font`]), so no system font is needed.
//! - [`gif`]: episodes as animated GIFs: every frame an env's [`Scene`] rasterised by
//!   tiny-skia, with the effector's trail and a caption, encoded by the `gif` crate.
//! - [`progress`]: progress bars (indicatif) that draw only on a terminal.
//!
//! This crate knows nothing of runs, logs or policies: callers hand it numbers and scenes.
//!
//! [`Scene`]: imitate_envs::Scene

pub mod chart;
pub mod font;
pub mod gif;
pub mod progress;

pub use chart::{Chart, ChartError, Panel, Series};
pub use gif::{GifError, GifOptions, GifRecorder, Painter};
pub use progress::Progress;
