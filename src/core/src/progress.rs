//! The one progress-bar look of every long-running command (training steps, scene tiles).

use indicatif::{ProgressBar, ProgressStyle};

/// A bar over `total` items of `unit` ("steps", "tiles"), started at `done`, labelled `label`;
/// hidden when `show` is false (tests, `--json`, non-interactive runs).
pub fn bar(label: &str, unit: &str, total: usize, done: usize, show: bool) -> ProgressBar {
    if !show {
        return ProgressBar::hidden();
    }
    let b = ProgressBar::new(total as u64);
    let template = format!(
        "{{spinner}} {label} [{{bar:30}}] {{pos}}/{{len}} {unit} {{per_sec}} ETA {{eta}} {{msg}}"
    );
    b.set_style(
        ProgressStyle::with_template(&template)
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    b.set_position(done as u64);
    b
}
