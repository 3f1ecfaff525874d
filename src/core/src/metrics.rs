//! Disparity metrics (EPE, D1, bad1) and error-score quality (AUROC, sparsification), as
//! defined in SPEC section 2: pooled over the valid pixels of a set, plus the per-image mean.

use serde::Serialize;

/// The ground-truth invalid marker (US3D).
const INVALID: f32 = crate::contract::INVALID_DISP;

/// Median of a list (of timings, typically); NaN for an empty one. Candle-free, so the runner's
/// benchmarks share it with training's.
pub fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    if v.is_empty() {
        return f64::NAN;
    }
    v[v.len() / 2]
}

/// True where a ground-truth value counts: finite, not -999, and inside [dmin, dmax).
#[inline]
pub fn gt_valid(gt: f32, dmin: f32, dmax: f32) -> bool {
    gt.is_finite() && gt != INVALID && gt >= dmin && gt < dmax
}

/// Absolute error of one prediction. A non-finite prediction is a failure of the model, not
/// missing data, so it is counted, with its error capped at the width of the evaluated range
/// (an infinite value would make EPE meaningless for the whole set).
#[inline]
fn pixel_error(pred: f32, gt: f32, cap: f64) -> f64 {
    if pred.is_finite() {
        (pred as f64 - gt as f64).abs()
    } else {
        cap
    }
}

fn cap(dmin: f32, dmax: f32) -> f64 {
    (dmax as f64 - dmin as f64).abs()
}

/// Running sums for EPE, D1 and bad1 over valid pixels.
#[derive(Default, Clone, Copy, Debug, Serialize, PartialEq)]
pub struct DispStats {
    /// Valid ground-truth pixels seen.
    pub count: u64,
    /// Sum of |pred - gt| over them.
    pub abs_err_sum: f64,
    /// Pixels with |pred - gt| > 1.
    pub over1: u64,
    /// Pixels with |pred - gt| > 3.
    pub over3: u64,
}

impl DispStats {
    /// Adds the pixels of one prediction / ground-truth pair (same length; panics otherwise).
    ///
    /// Pixels whose ground truth is not valid (see [`gt_valid`]) are skipped. A non-finite
    /// prediction at a valid pixel counts as wrong in bad1 and D1 and contributes an error of
    /// `dmax - dmin` to EPE, so a model cannot improve its score by emitting NaN.
    pub fn accumulate(&mut self, pred: &[f32], gt: &[f32], dmin: f32, dmax: f32) {
        assert_eq!(
            pred.len(),
            gt.len(),
            "prediction and ground truth differ in length"
        );
        let cap = cap(dmin, dmax);
        for (&p, &g) in pred.iter().zip(gt) {
            if !gt_valid(g, dmin, dmax) {
                continue;
            }
            let e = pixel_error(p, g, cap);
            self.count += 1;
            self.abs_err_sum += e;
            if !p.is_finite() || e > 1.0 {
                self.over1 += 1;
            }
            if !p.is_finite() || e > 3.0 {
                self.over3 += 1;
            }
        }
    }

    /// Adds another set of sums (pooling over images).
    pub fn merge(&mut self, other: &DispStats) {
        self.count += other.count;
        self.abs_err_sum += other.abs_err_sum;
        self.over1 += other.over1;
        self.over3 += other.over3;
    }

    fn ratio(&self, n: f64) -> f64 {
        if self.count == 0 {
            f64::NAN
        } else {
            n / self.count as f64
        }
    }

    /// Mean absolute error in pixels; NaN when no pixel was valid.
    pub fn epe(&self) -> f64 {
        self.ratio(self.abs_err_sum)
    }

    /// Fraction of pixels with |error| > 3 px (no KITTI 5 % term); NaN when empty.
    pub fn d1(&self) -> f64 {
        self.ratio(self.over3 as f64)
    }

    /// Fraction of pixels with |error| > 1 px; NaN when empty.
    pub fn bad1(&self) -> f64 {
        self.ratio(self.over1 as f64)
    }
}

/// Metrics of a whole evaluation: pooled sums and one entry per image.
#[derive(Default, Clone, Debug)]
pub struct EvalReport {
    /// All valid pixels of the set together.
    pub pooled: DispStats,
    /// Per image, in evaluation order.
    pub per_image: Vec<(String, DispStats)>,
}

fn mean_of(values: impl Iterator<Item = f64>) -> f64 {
    let (mut s, mut n) = (0.0, 0usize);
    for v in values.filter(|v| v.is_finite()) {
        s += v;
        n += 1;
    }
    if n == 0 {
        f64::NAN
    } else {
        s / n as f64
    }
}

impl EvalReport {
    /// Adds one image's statistics to the report (and to the pooled sums).
    pub fn push(&mut self, name: impl Into<String>, stats: DispStats) {
        self.pooled.merge(&stats);
        self.per_image.push((name.into(), stats));
    }

    /// Mean of the per-image EPEs, over images with at least one valid pixel (NaN if none).
    pub fn mean_per_image_epe(&self) -> f64 {
        mean_of(self.per_image.iter().map(|(_, s)| s.epe()))
    }

    /// Mean of the per-image D1 fractions, over images with valid pixels (NaN if none).
    pub fn mean_per_image_d1(&self) -> f64 {
        mean_of(self.per_image.iter().map(|(_, s)| s.d1()))
    }

    /// An aligned text table: one row per image, then the pooled and per-image-mean rows.
    pub fn table(&self) -> String {
        let name_w = self
            .per_image
            .iter()
            .map(|(n, _)| n.len())
            .max()
            .unwrap_or(0)
            .max(10);
        let mut out = format!(
            "{:<name_w$}  {:>10}  {:>8}  {:>8}  {:>8}\n",
            "image", "pixels", "EPE", "D1 %", "bad1 %"
        );
        let row = |name: &str, count: String, epe: f64, d1: f64, bad1: Option<f64>| {
            let bad1 = bad1.map_or("".to_string(), |b| format!("{:.2}", 100.0 * b));
            format!(
                "{name:<name_w$}  {count:>10}  {epe:>8.3}  {:>8.2}  {bad1:>8}\n",
                100.0 * d1
            )
        };
        for (n, s) in &self.per_image {
            out += &row(n, s.count.to_string(), s.epe(), s.d1(), Some(s.bad1()));
        }
        let p = &self.pooled;
        out += &row(
            "pooled",
            p.count.to_string(),
            p.epe(),
            p.d1(),
            Some(p.bad1()),
        );
        out += &row(
            "mean/image",
            self.per_image.len().to_string(),
            self.mean_per_image_epe(),
            self.mean_per_image_d1(),
            None,
        );
        out
    }
}

#[derive(Serialize)]
struct StatsJson<'a> {
    #[serde(skip_serializing_if = "Option::is_none")]
    name: Option<&'a str>,
    count: u64,
    abs_err_sum: f64,
    over1: u64,
    over3: u64,
    epe: f64,
    d1: f64,
    bad1: f64,
}

impl<'a> StatsJson<'a> {
    fn new(name: Option<&'a str>, s: &DispStats) -> Self {
        StatsJson {
            name,
            count: s.count,
            abs_err_sum: s.abs_err_sum,
            over1: s.over1,
            over3: s.over3,
            epe: s.epe(),
            d1: s.d1(),
            bad1: s.bad1(),
        }
    }
}

/// JSON form: the raw sums plus the derived metrics, so a report is readable without code
/// (empty sets give `null` metrics, as serde_json writes NaN).
impl Serialize for EvalReport {
    fn serialize<S: serde::Serializer>(&self, ser: S) -> std::result::Result<S::Ok, S::Error> {
        #[derive(Serialize)]
        struct Mean {
            epe: f64,
            d1: f64,
        }
        #[derive(Serialize)]
        struct Json<'a> {
            pooled: StatsJson<'a>,
            mean_per_image: Mean,
            per_image: Vec<StatsJson<'a>>,
        }
        Json {
            pooled: StatsJson::new(None, &self.pooled),
            mean_per_image: Mean {
                epe: self.mean_per_image_epe(),
                d1: self.mean_per_image_d1(),
            },
            per_image: self
                .per_image
                .iter()
                .map(|(n, s)| StatsJson::new(Some(n), s))
                .collect(),
        }
        .serialize(ser)
    }
}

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
    fn validity() {
        assert!(gt_valid(0.0, -10.0, 10.0));
        assert!(gt_valid(-10.0, -10.0, 10.0));
        assert!(!gt_valid(10.0, -10.0, 10.0));
        assert!(!gt_valid(-999.0, -1000.0, 10.0));
        assert!(!gt_valid(NAN, -10.0, 10.0));
        assert!(!gt_valid(f32::INFINITY, -10.0, f32::INFINITY));
    }

    #[test]
    fn stats_by_hand() {
        // gt: valid 1, 2, -3, 4 ; invalid -999, NaN, out of range 20.
        let gt = [1.0, 2.0, -3.0, 4.0, -999.0, NAN, 20.0];
        let pred = [1.5, 4.5, -3.0, NAN, 0.0, 0.0, 20.0];
        let mut s = DispStats::default();
        s.accumulate(&pred, &gt, -10.0, 10.0);
        assert_eq!(s.count, 4);
        // errors 0.5, 2.5, 0, capped 20
        assert!((s.abs_err_sum - 23.0).abs() < 1e-12);
        assert_eq!(s.over1, 2);
        assert_eq!(s.over3, 1);
        assert!((s.epe() - 5.75).abs() < 1e-12);
        assert!((s.d1() - 0.25).abs() < 1e-12);
        assert!((s.bad1() - 0.5).abs() < 1e-12);
        // Exactly 1 and 3 px are not errors (strict >).
        let mut t = DispStats::default();
        t.accumulate(&[1.0, 3.0], &[0.0, 0.0], -5.0, 5.0);
        assert_eq!((t.over1, t.over3), (1, 0));
        assert!(DispStats::default().epe().is_nan());
    }

    #[test]
    fn report_pooled_vs_mean() {
        let mut r = EvalReport::default();
        let mut a = DispStats::default();
        a.accumulate(&[0.0, 0.0, 0.0], &[1.0, 1.0, 1.0], -5.0, 5.0); // EPE 1, 3 px
        let mut b = DispStats::default();
        b.accumulate(&[5.0], &[0.0], -10.0, 10.0); // EPE 5, D1 1, 1 px
        r.push("a", a);
        r.push("b", b);
        r.push("empty", DispStats::default());
        assert_eq!(r.pooled.count, 4);
        assert!((r.pooled.epe() - 2.0).abs() < 1e-12);
        assert!((r.mean_per_image_epe() - 3.0).abs() < 1e-12);
        assert!((r.mean_per_image_d1() - 0.5).abs() < 1e-12);
        let t = r.table();
        assert!(
            t.contains("pooled") && t.contains("2.000") && t.contains("25.00"),
            "{t}"
        );
        let lines: Vec<&str> = t.lines().collect();
        assert_eq!(lines.len(), 6);
        assert!(
            lines
                .iter()
                .all(|l| l.len() == lines[0].len() || l.starts_with("mean")),
            "{t}"
        );
        let j: serde_json::Value = serde_json::to_value(&r).unwrap();
        assert_eq!(j["pooled"]["count"], 4);
        assert_eq!(j["per_image"][1]["name"], "b");
        assert_eq!(j["mean_per_image"]["epe"], 3.0);
        assert!(j["per_image"][2]["epe"].is_null());
    }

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
