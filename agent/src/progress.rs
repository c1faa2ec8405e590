//! Progress bars shared by the commands (hidden when not asked for or not on a terminal).

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

/// A bar of `len` units named `what`; `{msg}` carries live figures.
pub fn bar(len: u64, what: &str, show: bool) -> ProgressBar {
    let bar = ProgressBar::new(len);
    if show {
        let template = format!("{what:>10} {{bar:30}} {{pos}}/{{len}} {{per_sec}}  {{msg}}  eta {{eta}}");
        bar.set_style(ProgressStyle::with_template(&template).expect("template"));
    } else {
        bar.set_draw_target(ProgressDrawTarget::hidden());
    }
    bar
}
