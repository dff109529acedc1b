//! Progress bars and warnings on the terminal (indicatif). Hidden when stderr is not a
//! terminal or with `--quiet`.

use std::io::IsTerminal;

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

pub fn stage_bar(quiet: bool, len: u64) -> ProgressBar {
    let bar = ProgressBar::new(len);
    if quiet || !std::io::stderr().is_terminal() {
        bar.set_draw_target(ProgressDrawTarget::hidden());
    } else {
        bar.set_style(
            ProgressStyle::with_template("{spinner} [{pos}/{len}] stage {msg} {elapsed}").expect("static template"),
        );
        bar.enable_steady_tick(std::time::Duration::from_millis(200));
    }
    bar
}

pub fn warn(quiet: bool, msg: &str) {
    if !quiet {
        eprintln!("warning: {msg}");
    }
}
