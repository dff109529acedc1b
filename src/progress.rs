//! Progress and log lines. On a terminal (and without `--quiet`) long stages show a bar with
//! an ETA (indicatif); with `--log FILE` every stage start and end, progress in tenths and
//! every warning are also written as plain timestamped lines to that file (a run under a
//! scheduler, a pipe, or a terminal left unattended keeps its record).

use std::io::{IsTerminal, Write};
use std::sync::{Mutex, OnceLock};
use std::time::{SystemTime, UNIX_EPOCH};

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

static LOG: OnceLock<Mutex<std::fs::File>> = OnceLock::new();

/// Appends this process's log lines to `path` (created if missing).
pub fn init_log(path: &std::path::Path) -> std::io::Result<()> {
    let f = std::fs::OpenOptions::new().create(true).append(true).open(path)?;
    let _ = LOG.set(Mutex::new(f));
    Ok(())
}

/// One plain line in the log (if any): seconds since the Unix epoch, then the message.
pub fn log(msg: &str) {
    if let Some(f) = LOG.get() {
        let t = SystemTime::now().duration_since(UNIX_EPOCH).map_or(0.0, |d| d.as_secs_f64());
        if let Ok(mut f) = f.lock() {
            let _ = writeln!(f, "{t:.3} {msg}");
        }
    }
}

fn hidden(quiet: bool) -> bool {
    quiet || !std::io::stderr().is_terminal()
}

pub fn stage_bar(quiet: bool, len: u64) -> ProgressBar {
    let bar = ProgressBar::new(len);
    if hidden(quiet) {
        bar.set_draw_target(ProgressDrawTarget::hidden());
    } else {
        bar.set_style(
            ProgressStyle::with_template("{spinner} [{pos}/{len}] stage {msg} {elapsed}").expect("static template"),
        );
        bar.enable_steady_tick(std::time::Duration::from_millis(200));
    }
    bar
}

/// Progress over the `len` items of a long stage (frames, pairs): a bar with rate and ETA on
/// a terminal, a log line at every tenth.
pub struct Items {
    bar: ProgressBar,
    what: String,
    len: u64,
    done: std::sync::atomic::AtomicU64,
}

impl Items {
    pub fn new(quiet: bool, len: u64, what: &str) -> Self {
        let bar = ProgressBar::new(len);
        if hidden(quiet) {
            bar.set_draw_target(ProgressDrawTarget::hidden());
        } else {
            bar.set_style(
                ProgressStyle::with_template("  {msg} {bar:30} {pos}/{len} ({per_sec}, ETA {eta})")
                    .expect("static template"),
            );
            bar.set_message(what.to_string());
        }
        log(&format!("{what}: 0/{len}"));
        Self { bar, what: what.to_string(), len, done: std::sync::atomic::AtomicU64::new(0) }
    }

    /// One more item done (callable from rayon workers).
    pub fn inc(&self) {
        self.bar.inc(1);
        let n = self.done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
        let tenth = (self.len / 10).max(1);
        if n % tenth == 0 || n == self.len {
            log(&format!("{}: {n}/{}", self.what, self.len));
        }
    }

    pub fn finish(self) {
        self.bar.finish_and_clear();
    }
}

/// Progress of an iterative adjustment: a bar over the iteration limit of the current round
/// (the solver usually stops well before it, so its ETA is an upper bound) with the round and
/// the cost, and a log line at the first and every tenth iteration.
pub struct Iterations {
    bar: ProgressBar,
    what: String,
    round: std::sync::atomic::AtomicUsize,
}

impl Iterations {
    pub fn new(quiet: bool, max_iterations: u64, what: &str) -> Self {
        let bar = ProgressBar::new(max_iterations);
        if hidden(quiet) {
            bar.set_draw_target(ProgressDrawTarget::hidden());
        } else {
            bar.set_style(
                ProgressStyle::with_template("  {prefix} {bar:30} iteration {pos}/{len} {msg} (at most {eta} more)")
                    .expect("static template"),
            );
            bar.set_prefix(what.to_string());
        }
        log(&format!("{what}: started"));
        Self { bar, what: what.to_string(), round: std::sync::atomic::AtomicUsize::new(0) }
    }

    /// One iteration of `round` done, with the cost `½‖r‖²` after it.
    pub fn iteration(&self, round: usize, iteration: usize, cost: f64) {
        use std::sync::atomic::Ordering;
        if self.round.swap(round, Ordering::Relaxed) != round {
            self.bar.reset();
        }
        self.bar.set_position(iteration as u64);
        self.bar.set_message(format!("round {round}, cost {cost:.6e}"));
        if iteration == 1 || iteration % 10 == 0 {
            log(&format!("{}: round {round}, iteration {iteration}, cost {cost:.6e}", self.what));
        }
    }

    pub fn finish(&self) {
        log(&format!("{}: done", self.what));
        self.bar.finish_and_clear();
    }
}

pub fn warn(quiet: bool, msg: &str) {
    log(&format!("warning: {msg}"));
    if !quiet {
        eprintln!("warning: {msg}");
    }
}
