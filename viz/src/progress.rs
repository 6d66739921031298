//! Progress bars for long work (a round's collection, training and evaluation, a sweep's
//! runs, benchmarks), drawn by indicatif only when stdout is a terminal: piped into a file
//! or read by CI, a run's output stays one line per round.

use std::io::IsTerminal as _;
use std::time::Duration;

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

/// One bar at a time, restarted for each phase of work; a no-op off a terminal.
pub struct Progress {
    bar: Option<ProgressBar>,
    terminal: bool,
    phase: String,
}

impl Default for Progress {
    fn default() -> Self {
        Self::on_terminal()
    }
}

impl Progress {
    /// Bars on stdout when stdout is a terminal; otherwise nothing is drawn.
    pub fn on_terminal() -> Self {
        Self {
            bar: None,
            terminal: std::io::stdout().is_terminal(),
            phase: String::new(),
        }
    }

    /// Never draws (tests, or output meant for a file).
    pub fn hidden() -> Self {
        Self {
            bar: None,
            terminal: false,
            phase: String::new(),
        }
    }

    /// Whether bars are drawn.
    pub fn is_drawn(&self) -> bool {
        self.terminal
    }

    /// `done` of `total` units of `phase` (e.g. "round 3 collecting", blocks). A new
    /// phase starts a new bar; the same phase moves the current one.
    pub fn update(&mut self, phase: &str, done: u64, total: u64, unit: &str) {
        if !self.terminal {
            return;
        }
        if self.bar.is_none() || self.phase != phase {
            self.clear();
            let bar = ProgressBar::with_draw_target(Some(total), ProgressDrawTarget::stdout());
            let style = ProgressStyle::with_template(
                "{prefix} [{wide_bar:.cyan/blue}] {pos}/{len} {msg} ({elapsed}, eta {eta})",
            )
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> ");
            bar.set_style(style);
            bar.set_prefix(phase.to_owned());
            bar.set_message(unit.to_owned());
            bar.enable_steady_tick(Duration::from_millis(200));
            self.phase = phase.to_owned();
            self.bar = Some(bar);
        }
        if let Some(bar) = &self.bar {
            bar.set_message(unit.to_owned());
            bar.set_length(total);
            bar.set_position(done.min(total));
        }
    }

    /// Prints `line` above the bar (or plainly, when none is drawn).
    pub fn println(&self, line: &str) {
        match &self.bar {
            Some(bar) => bar.suspend(|| print_line(line)),
            None => print_line(line),
        }
    }

    /// Prints `line` on stderr above the bar (or plainly, when none is drawn).
    pub fn eprintln(&self, line: &str) {
        match &self.bar {
            Some(bar) => bar.suspend(|| eprintln!("{line}")),
            None => eprintln!("{line}"),
        }
    }

    /// Removes the bar, if one is drawn.
    pub fn clear(&mut self) {
        if let Some(bar) = self.bar.take() {
            bar.finish_and_clear();
        }
        self.phase.clear();
    }
}

impl Drop for Progress {
    fn drop(&mut self) {
        self.clear();
    }
}

/// A closed stdout (`imitate run ... | head -3`) must not stop anything: the write's
/// failure is dropped.
fn print_line(line: &str) {
    use std::io::Write as _;
    let _ = writeln!(std::io::stdout(), "{line}");
}

#[cfg(test)]
mod tests {
    #[test]
    fn a_hidden_bar_draws_nothing_and_takes_any_update() {
        let mut p = super::Progress::hidden();
        assert!(!p.is_drawn());
        p.update("round 0 collecting", 3, 10, "blocks");
        p.update("round 0 training", 20, 10, "steps");
        assert!(p.bar.is_none());
        p.clear();
    }
}
