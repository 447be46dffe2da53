//! Progress on the long commands (dataset build, eval, predict --stream, convert): a bar with rate and ETA on a
//! terminal, nothing otherwise, so logs and pipes stay clean. A bar is made when the work starts, after the
//! command's set-up (map, weights, predictor), so set-up time does not count in its rate and ETA; the commands
//! report set-up time apart.

use std::io::IsTerminal;

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

/// A bar over `total` items of `what` (a hidden one with `quiet` or when standard error is not a terminal).
pub fn bar(total: u64, what: &str, quiet: bool) -> ProgressBar {
    if quiet || !std::io::stderr().is_terminal() {
        return ProgressBar::hidden();
    }
    let pb = ProgressBar::with_draw_target(Some(total), ProgressDrawTarget::stderr());
    let style = ProgressStyle::with_template(
        "{msg} [{bar:30}] {pos}/{len} ({per_sec}, {elapsed} elapsed, eta {eta})",
    )
    .map(|s| s.progress_chars("#>."))
    .unwrap_or_else(|_| ProgressStyle::default_bar());
    pb.set_style(style);
    pb.set_message(what.to_string());
    pb
}

/// A spinner with elapsed time for one step of unknown length (compiling an OSM map in memory), on a terminal
/// only; `finish_and_clear` it when the step is done.
pub fn spinner(what: String) -> ProgressBar {
    if !std::io::stderr().is_terminal() {
        return ProgressBar::hidden();
    }
    let pb = ProgressBar::new_spinner();
    if let Ok(style) = ProgressStyle::with_template("{spinner} {msg} ({elapsed})") {
        pb.set_style(style);
    }
    pb.set_message(what);
    pb.enable_steady_tick(std::time::Duration::from_millis(120));
    pb
}
