//! Progress on standard error when it is a terminal, nothing otherwise: a bar for counted work
//! (`train`, `eval`) and a spinner naming the phase (`preprocess`). Both fit an 80-column terminal:
//! their message takes what is left of the width and is cut rather than wrapped.

use indicatif::{ProgressBar, ProgressStyle};

/// Whether standard error is a terminal (the bars draw only then; indicatif hides them otherwise).
pub fn on_terminal() -> bool {
    std::io::IsTerminal::is_terminal(&std::io::stderr())
}

/// A bar of `len` steps: 20 columns of bar, the count, elapsed and remaining time, then the message.
pub fn bar(len: u64) -> ProgressBar {
    if !on_terminal() {
        return ProgressBar::hidden();
    }
    let bar = ProgressBar::new(len);
    bar.set_style(
        ProgressStyle::with_template("{bar:20} {pos}/{len} {elapsed}<{eta} {wide_msg}")
            .expect("a valid template"),
    );
    bar
}

/// A spinner with a message (the phase) and the elapsed time, ticking on its own.
pub fn spinner() -> ProgressBar {
    if !on_terminal() {
        return ProgressBar::hidden();
    }
    let bar = ProgressBar::new_spinner();
    bar.set_style(
        ProgressStyle::with_template("{spinner} {wide_msg} {elapsed}").expect("a valid template"),
    );
    bar.enable_steady_tick(std::time::Duration::from_millis(120));
    bar
}
