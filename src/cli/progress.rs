//! Progress on long work: a bar (units, loss, last validation metric, ETA) on a terminal, plain
//! log lines (at most one every 10 seconds, and at the end) when stderr is not a terminal.

use std::io::IsTerminal;
use std::time::{Duration, Instant};

/// A progress display for one run.
pub struct Progress {
    bar: Option<indicatif::ProgressBar>,
    label: String,
    start: Instant,
    last_line: Option<Instant>,
}

impl Progress {
    /// A bar on a terminal, log lines elsewhere (`FURROW_PLAIN_PROGRESS=1` forces lines).
    pub fn new(label: &str) -> Progress {
        let tty =
            std::io::stderr().is_terminal() && std::env::var_os("FURROW_PLAIN_PROGRESS").is_none();
        let bar = tty.then(|| {
            let b = indicatif::ProgressBar::new(1000);
            b.set_style(
                indicatif::ProgressStyle::with_template(
                    "{prefix} {bar:30} {percent:>3}% {msg} [{elapsed_precise} < {eta_precise}]",
                )
                .expect("valid template"),
            );
            b.set_prefix(label.to_string());
            b
        });
        Progress {
            bar,
            label: label.to_string(),
            start: Instant::now(),
            last_line: None,
        }
    }

    /// `done` of `total` units, with the latest loss and validation metric.
    pub fn update(&mut self, done: f64, total: usize, loss: f64, last_val: Option<f64>) {
        let val = last_val.map(|v| format!(" val {v:.3}")).unwrap_or_default();
        let loss = if loss.is_nan() {
            String::new()
        } else {
            format!(" loss {loss:.5}")
        };
        let msg = format!("{done:.1}/{total}{loss}{val}");
        match &self.bar {
            Some(b) => {
                b.set_position((1000.0 * done / total.max(1) as f64) as u64);
                b.set_message(msg);
            }
            None => {
                let now = Instant::now();
                let due = self
                    .last_line
                    .is_none_or(|t| now - t >= Duration::from_secs(10));
                if due || done >= total as f64 {
                    self.last_line = Some(now);
                    let el = self.start.elapsed().as_secs_f64();
                    let eta = if done > 0.0 {
                        el * (total as f64 - done) / done
                    } else {
                        0.0
                    };
                    eprintln!("{} {msg} ({el:.0} s elapsed, ~{eta:.0} s left)", self.label);
                }
            }
        }
    }

    /// A line above the bar (or in the log).
    pub fn note(&self, msg: &str) {
        match &self.bar {
            Some(b) => b.println(msg),
            None => eprintln!("{msg}"),
        }
    }

    /// Removes the bar.
    pub fn finish(&self) {
        if let Some(b) = &self.bar {
            b.finish_and_clear();
        }
    }
}
