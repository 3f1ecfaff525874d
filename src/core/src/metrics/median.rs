//! The one median of the workspace's benchmarks and reports.

/// Median of a list (of timings, typically); NaN for an empty one. Candle-free, so the runner's
/// benchmarks share it with training's.
pub fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    if v.is_empty() {
        return f64::NAN;
    }
    v[v.len() / 2]
}
