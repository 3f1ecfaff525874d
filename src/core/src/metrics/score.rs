//! Quality of an error score (higher = more likely wrong): AUROC and sparsification curves.

use super::pixel::{cap, gt_valid, pixel_error};

/// (score, error) of the valid pixels; a NaN score is read as +inf (no confidence at all).
fn valid_pixels(score: &[f32], pred: &[f32], gt: &[f32], dmin: f32, dmax: f32) -> Vec<(f32, f64)> {
    assert!(
        score.len() == pred.len() && pred.len() == gt.len(),
        "inputs differ in length"
    );
    let cap = cap(dmin, dmax);
    let mut v = Vec::with_capacity(gt.len());
    for i in 0..gt.len() {
        if gt_valid(gt[i], dmin, dmax) {
            let s = if score[i].is_nan() {
                f32::INFINITY
            } else {
                score[i]
            };
            let e = if pred[i].is_finite() {
                pixel_error(pred[i], gt[i], cap)
            } else {
                f64::INFINITY
            };
            v.push((s, e));
        }
    }
    v
}

/// AUROC of `score` (higher = more likely wrong) for the event |pred - gt| > 1 px over valid
/// pixels (a non-finite prediction is an error). Ties get average ranks (Mann-Whitney U), so a
/// constant score gives exactly 0.5. None when either class is empty.
pub fn auroc(score: &[f32], pred: &[f32], gt: &[f32], dmin: f32, dmax: f32) -> Option<f64> {
    let mut v = valid_pixels(score, pred, gt, dmin, dmax);
    let n_pos = v.iter().filter(|(_, e)| *e > 1.0).count() as f64;
    let n_neg = v.len() as f64 - n_pos;
    if n_pos == 0.0 || n_neg == 0.0 {
        return None;
    }
    v.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut rank_sum_pos = 0.0f64;
    let mut i = 0;
    while i < v.len() {
        let mut j = i;
        while j + 1 < v.len() && v[j + 1].0 == v[i].0 {
            j += 1;
        }
        // Ranks are 1-based: the tie group i..=j shares the mean of ranks i+1..=j+1.
        let avg = (i + j) as f64 / 2.0 + 1.0;
        rank_sum_pos += avg * v[i..=j].iter().filter(|(_, e)| *e > 1.0).count() as f64;
        i = j + 1;
    }
    Some((rank_sum_pos - n_pos * (n_pos + 1.0) / 2.0) / (n_pos * n_neg))
}

fn curve(errors: &[f64], cap: f64) -> Vec<(u32, f64)> {
    let n = errors.len();
    if n == 0 {
        return Vec::new();
    }
    let mut prefix = Vec::with_capacity(n + 1);
    prefix.push(0.0f64);
    for e in errors {
        let e = if e.is_finite() { *e } else { cap };
        prefix.push(prefix.last().copied().unwrap_or(0.0) + e);
    }
    (1..=10u32)
        .map(|k| {
            let m = ((n as u64 * k as u64 * 10).div_ceil(100) as usize).clamp(1, n);
            (k * 10, prefix[m] / m as f64)
        })
        .collect()
}

/// Sparsification curve: EPE of the k % most confident (lowest score) valid pixels for
/// k = 10, 20, ..., 100 (the count is rounded up, at least one pixel). Empty when no pixel is
/// valid. Non-finite predictions count with the capped error, as in [`DispStats`].
pub fn sparsification(
    score: &[f32],
    pred: &[f32],
    gt: &[f32],
    dmin: f32,
    dmax: f32,
) -> Vec<(u32, f64)> {
    let mut v = valid_pixels(score, pred, gt, dmin, dmax);
    v.sort_by(|a, b| a.0.total_cmp(&b.0));
    let errors: Vec<f64> = v.into_iter().map(|(_, e)| e).collect();
    curve(&errors, cap(dmin, dmax))
}

/// The best possible sparsification curve: pixels ordered by their true error.
pub fn oracle_sparsification(pred: &[f32], gt: &[f32], dmin: f32, dmax: f32) -> Vec<(u32, f64)> {
    let zeros = vec![0.0f32; pred.len()];
    let mut errors: Vec<f64> = valid_pixels(&zeros, pred, gt, dmin, dmax)
        .into_iter()
        .map(|(_, e)| e)
        .collect();
    errors.sort_by(|a, b| a.total_cmp(b));
    curve(&errors, cap(dmin, dmax))
}

#[cfg(test)]
mod tests {
    use super::*;

    const NAN: f32 = f32::NAN;

    #[test]
    fn auroc_cases() {
        let gt = [0.0f32; 6];
        let pred = [0.0, 0.5, 2.0, 5.0, 0.2, NAN];
        // errors: no, no, yes, yes, no, yes
        let perfect = [0.1, 0.2, 0.9, 0.8, 0.3, 0.7];
        assert_eq!(auroc(&perfect, &pred, &gt, -10.0, 10.0), Some(1.0));
        let inverted: Vec<f32> = perfect.iter().map(|s| -s).collect();
        assert_eq!(auroc(&inverted, &pred, &gt, -10.0, 10.0), Some(0.0));
        assert_eq!(auroc(&[0.5; 6], &pred, &gt, -10.0, 10.0), Some(0.5));
        // Hand-computed: positives at scores {0.3, 0.7, 0.2}, negatives at {0.1, 0.5, 0.3}.
        // Pairs (pos > neg): 0.3: >0.1 (1) tie 0.3 (0.5) = 1.5; 0.7: 3; 0.2: >0.1 = 1 -> 5.5/9.
        let s = [0.1, 0.5, 0.3, 0.7, 0.3, 0.2];
        let a = auroc(&s, &pred, &gt, -10.0, 10.0).unwrap();
        assert!((a - 5.5 / 9.0).abs() < 1e-12, "{a}");
        // Invalid gt pixels are ignored; one class empty -> None.
        let gt2 = [0.0, 0.0, -999.0, NAN, 0.0, 50.0];
        assert_eq!(auroc(&s, &pred, &gt2, -10.0, 10.0), None);
    }

    #[test]
    fn sparsification_cases() {
        // 10 valid pixels with errors 0..9, one invalid.
        let gt = [0.0f32; 11];
        let mut pred: Vec<f32> = (0..10).map(|i| i as f32).collect();
        pred.push(0.0);
        let mut gt_v = gt.to_vec();
        gt_v[10] = -999.0;
        let score: Vec<f32> = pred.iter().map(|p| -p).collect(); // worst first
        let o = oracle_sparsification(&pred, &gt_v, -20.0, 20.0);
        assert_eq!(o.len(), 10);
        assert_eq!(o[0], (10, 0.0));
        assert_eq!(o[1], (20, 0.5));
        assert_eq!(o[9], (100, 4.5));
        let s = sparsification(&score, &pred, &gt_v, -20.0, 20.0);
        assert_eq!(s[0], (10, 9.0));
        assert_eq!(s[1], (20, 8.5));
        assert_eq!(s[9], (100, 4.5));
        let good: Vec<f32> = pred.clone();
        assert_eq!(sparsification(&good, &pred, &gt_v, -20.0, 20.0), o);
        assert!(sparsification(&score, &pred, &[-999.0; 11], -20.0, 20.0).is_empty());
        // NaN prediction uses the capped error (40) like DispStats.
        let s = sparsification(&[0.0, 1.0], &[NAN, 0.0], &[0.0, 0.0], -20.0, 20.0);
        assert_eq!(s[0], (10, 40.0));
        assert_eq!(s[9], (100, 20.0));
    }
}
