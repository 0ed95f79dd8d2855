//! A progress bar on stderr, as an observer; hidden when stderr is not a terminal or with --quiet.

use std::io::IsTerminal;

use indicatif::{ProgressBar, ProgressStyle};
use rrl::solve::{IterRecord, Observer};

pub struct Bar {
    bar: Option<ProgressBar>,
}

impl Bar {
    pub fn new(quiet: bool) -> Self {
        let show = !quiet && std::io::stderr().is_terminal();
        Bar {
            bar: show.then(ProgressBar::hidden),
        }
    }

    /// Whether the bar is drawn (a hidden bar need not observe: records nobody reads are not
    /// computed).
    pub fn is_shown(&self) -> bool {
        self.bar.is_some()
    }
}

impl Observer for Bar {
    fn start(&mut self, total: usize) {
        if let Some(b) = &mut self.bar {
            // Solvers that stop on convergence plan far more records than they use: a counter.
            let template = if total > 10_000 {
                "{elapsed_precise} {spinner} iteration {pos} {msg}"
            } else {
                "{elapsed_precise} [{bar:40}] {pos}/{len} {msg}"
            };
            *b = ProgressBar::new(total as u64);
            b.set_style(
                ProgressStyle::with_template(template)
                    .expect("valid template")
                    .progress_chars("=> "),
            );
        }
    }
    fn observe(&mut self, r: &IterRecord) {
        if let Some(b) = &self.bar {
            b.inc(1);
            b.set_message(match r.residual {
                Some(res) => format!("objective={:.6} residual={res:.3e}", r.objective),
                None => format!(
                    "phase {} F={:.5} |G|={:.3e}",
                    r.phase,
                    r.objective,
                    r.grad_map_theta.hypot(r.grad_map_xi)
                ),
            });
        }
    }
    fn finish(&mut self) {
        if let Some(b) = &self.bar {
            b.finish_and_clear();
        }
    }
}
