//! Disparity accuracy (EPE, D1, bad1): running sums per image and the report over a set,
//! pooled over the valid pixels plus the per-image mean (docs/DESIGN.md §2).

use super::pixel::{cap, gt_valid, pixel_error};
use serde::Serialize;

/// The share of each image's pixels, highest ground truth first, that the "highest" figures of
/// `cbem-run eval` and `cbem baseline` cover.
pub const HIGHEST_FRACTION: f64 = 0.05;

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

    /// [`DispStats::accumulate`] over the pixels whose valid ground truth is at or above its
    /// `1 - fraction` quantile in this image: the highest objects of a scene (tree crowns,
    /// towers) when disparity grows with height, the case a coarse-to-fine cascade flattens.
    pub fn accumulate_highest(
        &mut self,
        pred: &[f32],
        gt: &[f32],
        dmin: f32,
        dmax: f32,
        fraction: f64,
    ) {
        let mut valid: Vec<f32> = gt
            .iter()
            .copied()
            .filter(|&g| gt_valid(g, dmin, dmax))
            .collect();
        if valid.is_empty() {
            return;
        }
        valid.sort_by(f32::total_cmp);
        let k =
            ((valid.len() as f64 * (1.0 - fraction.clamp(0.0, 1.0))) as usize).min(valid.len() - 1);
        let cut = valid[k];
        let (p, g): (Vec<f32>, Vec<f32>) = pred
            .iter()
            .zip(gt)
            .filter(|&(_, &g)| gt_valid(g, dmin, dmax) && g >= cut)
            .map(|(&p, &g)| (p, g))
            .unzip();
        self.accumulate(&p, &g, dmin, dmax);
    }

    /// [`DispStats::accumulate`] over the pixels of a `w` x `h` image whose ground truth stands
    /// more than `above` px over its local ground ([`super::raised::height_above_ground`]):
    /// the small tall objects (crowns, masts) whatever the sign of the pair's parallax.
    #[allow(clippy::too_many_arguments)] // the image, its size, the range and the threshold
    pub fn accumulate_raised(
        &mut self,
        pred: &[f32],
        gt: &[f32],
        w: usize,
        h: usize,
        dmin: f32,
        dmax: f32,
        above: f32,
    ) {
        let lift = super::raised::height_above_ground(gt, w, h, dmin, dmax);
        let (p, g): (Vec<f32>, Vec<f32>) = pred
            .iter()
            .zip(gt)
            .zip(&lift)
            .filter(|&(_, &l)| l > above)
            .map(|((&p, &g), _)| (p, g))
            .unzip();
        self.accumulate(&p, &g, dmin, dmax);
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

#[cfg(test)]
mod tests {
    use super::*;

    const NAN: f32 = f32::NAN;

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
}
