//! Edge-aware weighted-median post-filter of a disparity map, guided by the reference view.
//!
//! The network's depth edges lie a few pixels off the image edges (its finest stage works at
//! 1/2 resolution and its photometric losses compare windows). A weighted median over a window,
//! with weights falling off with the intensity difference to the centre pixel, moves each edge
//! onto the intensity edge without blurring it: the classic refinement of local stereo pipelines
//! (Ma et al., "Constant time weighted median filtering for stereo matching", ICCV 2013). Its
//! effect is measured in the default model's card.

use crate::error::{Error, Param, ParamProblem, Result};
use cbem_core::contract::INVALID_DISP;
use cbem_core::plane::Plane;

/// Parameters of the weighted-median post-filter.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct WeightedMedian {
    /// Window radius in pixels (the window is 2r + 1 square); 0 disables the filter.
    pub radius: usize,
    /// Intensity scale of the weights exp(-(dI / sigma)^2 / 2), as a multiple of the guide's
    /// standard deviation, so that the filter behaves alike on 8-bit, 16-bit and dim scenes.
    pub sigma_rel: f32,
    /// Let only left-right consistent pixels (within 1 px) vote, so that occluded ones are
    /// filled from their look-alike neighbours; costs a second pass of the model per tile.
    pub lr_support: bool,
    /// Weight each pixel's vote by 1 - its CBEM score (the predicted probability that its
    /// disparity is off by more than 1 px), so that trusted neighbours outvote doubtful ones.
    /// Applies only with a CBEM score; the core's sigma is not a probability.
    pub score_votes: bool,
}

impl WeightedMedian {
    /// The default: radius 7, sigma 0.25 std, votes weighted by the CBEM score where there is
    /// one (chosen on held-out synthetic pairs; see the model card).
    pub const DEFAULT: WeightedMedian = WeightedMedian {
        radius: 7,
        sigma_rel: 0.25,
        lr_support: false,
        score_votes: true,
    };

    /// The largest supported radius: the window's votes are gathered per pixel, so the cost
    /// grows with the radius squared.
    pub const MAX_RADIUS: usize = 64;

    /// The parameters, checked: a positive finite sigma, a radius up to [`Self::MAX_RADIUS`],
    /// and left-right support only with the filter on.
    pub fn validate(self) -> Result<Self> {
        let bad = |param, problem| Err(Error::Param { param, problem });
        if !(self.sigma_rel.is_finite() && self.sigma_rel > 0.0) {
            return bad(
                Param::FilterSigma,
                ParamProblem::NotPositive(self.sigma_rel),
            );
        }
        if self.radius > Self::MAX_RADIUS {
            let problem = ParamProblem::AboveMax {
                got: self.radius,
                max: Self::MAX_RADIUS,
            };
            return bad(Param::FilterRadius, problem);
        }
        if self.lr_support && self.radius == 0 {
            return bad(Param::LrSupport, ParamProblem::NeedsFilter);
        }
        Ok(self)
    }

    /// Context a tile needs around its interior for the filter to give whole-image results.
    pub fn halo(&self) -> usize {
        self.radius
    }

    /// The filter when it does anything (for reports), else None.
    pub fn active(self) -> Option<Self> {
        (self.radius > 0).then_some(self)
    }

    /// One-line description for text reports.
    pub fn describe(post: Option<Self>) -> String {
        match post {
            Some(p) => format!(
                "weighted-median post-filter r {} px, sigma {} std{}",
                p.radius,
                p.sigma_rel,
                match (p.lr_support, p.score_votes) {
                    (false, false) => "",
                    (true, false) => ", left-right consistent support",
                    (false, true) => ", votes weighted by 1 - CBEM score",
                    (true, true) => ", left-right consistent support weighted by 1 - CBEM score",
                }
            ),
            None => "no post-filter".into(),
        }
    }
}

/// The vote factors of [`WeightedMedian::score_votes`] for a CBEM score map: 1 - score, clamped
/// to [0, 1]; a non-finite score (an invalid pixel) says nothing and keeps a full vote.
pub fn score_votes(score: &[f32]) -> Vec<f32> {
    score
        .iter()
        .map(|&q| {
            if q.is_finite() {
                1.0 - q.clamp(0.0, 1.0)
            } else {
                1.0
            }
        })
        .collect()
}

const LUT: usize = 1024;

/// How a window's weighted median is found; both give the same value (up to the summation order
/// of the weights where a cumulative sum lands exactly on half the total).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Select {
    /// Weighted quickselect with a three-way partition: a few branchy passes over the votes.
    Quick,
    /// A weight histogram of the window's value range in [`HIST_BINS`] bins, then the exact
    /// median among the votes of the one bin where the cumulative weight crosses half: two
    /// branch-free passes and a select over a few votes (the default).
    Histogram,
}

/// Bins of [`Select::Histogram`]: a 15x15 window's 225 votes spread over 64 bins leave a handful
/// per bin for the exact select.
pub const HIST_BINS: usize = 64;

// The histogram select stores each vote's bin in a byte.
const _: () = assert!(HIST_BINS <= 256, "bin indices must fit a u8");

/// Whether a disparity value is usable: finite and not the invalid marker.
pub fn usable(v: f32) -> bool {
    v.is_finite() && v != INVALID_DISP
}

/// Filters `disp` (invalid values: non-finite or the -999 marker, which are neither used nor
/// changed) with weights from `guide` (same size), on `threads` threads. `guide_std` is the
/// guide's standard deviation over the scene (its intensity scale).
pub fn weighted_median(
    disp: &Plane,
    guide: &Plane,
    p: WeightedMedian,
    guide_std: f32,
    threads: usize,
) -> Plane {
    let all = (0, disp.width, 0, disp.height);
    weighted_median_in(disp, guide, p, guide_std, threads, all, None)
}

/// [`weighted_median`] of the pixels in `region` = (x0, x1, y0, y1) only (their windows still
/// reach outside it); the rest of the plane is returned unchanged. A tile filters its interior
/// this way, with its context margin as the windows' support.
///
/// With `votes` (a factor per pixel, 0 = does not vote), each pixel's vote is scaled by it:
/// pixels without a vote (left-right inconsistent, typically occluded) are filled from the
/// neighbours that look like them, so an occluded strip of background takes the background's
/// disparity whichever side of the occluder it lies on, with no rule about the sign of the
/// disparity; a fractional factor (1 - CBEM score) lets trusted pixels outvote doubtful ones.
pub fn weighted_median_in(
    disp: &Plane,
    guide: &Plane,
    p: WeightedMedian,
    guide_std: f32,
    threads: usize,
    region: (usize, usize, usize, usize),
    votes: Option<&[f32]>,
) -> Plane {
    weighted_median_fused(&[(disp, votes)], guide, p, guide_std, threads, region)
}

/// [`weighted_median_in`] over several candidate maps of the same pixels at once: each pixel's
/// window takes the votes of every candidate (each with its own vote factors), so the median picks
/// among all their answers. The first candidate decides which pixels are valid and is the
/// fallback where no vote is left.
pub fn weighted_median_fused(
    cands: &[(&Plane, Option<&[f32]>)],
    guide: &Plane,
    p: WeightedMedian,
    guide_std: f32,
    threads: usize,
    region: (usize, usize, usize, usize),
) -> Plane {
    weighted_median_select(
        cands,
        guide,
        p,
        guide_std,
        threads,
        region,
        Select::Histogram,
    )
}

/// [`weighted_median_fused`] with a chosen [`Select`] strategy (the benchmark compares them).
pub fn weighted_median_select(
    cands: &[(&Plane, Option<&[f32]>)],
    guide: &Plane,
    p: WeightedMedian,
    guide_std: f32,
    threads: usize,
    (rx0, rx1, ry0, ry1): (usize, usize, usize, usize),
    select: Select,
) -> Plane {
    let disp = cands.first().expect("at least one candidate").0;
    assert_eq!((disp.width, disp.height), (guide.width, guide.height));
    for (d, v) in cands {
        assert_eq!((d.width, d.height), (disp.width, disp.height));
        if let Some(s) = v {
            assert_eq!(s.len(), disp.data.len());
        }
    }
    assert!(rx0 <= rx1 && rx1 <= disp.width && ry0 <= ry1 && ry1 <= disp.height);
    if p.radius == 0 || rx0 == rx1 || ry0 == ry1 {
        return disp.clone();
    }
    let (w, h) = (disp.width, disp.height);
    let sigma = (p.sigma_rel * guide_std).max(1e-6);
    // Weights by |dI| on a table over [0, 6 sigma]; beyond it they are below 1e-7 of the centre.
    let span = 6.0 * sigma;
    // one more entry, 0, for every difference beyond the table: the lookup needs no branch
    let lut: Vec<f32> = (0..=LUT)
        .map(|i| {
            let t = i as f32 / (LUT - 1) as f32 * 6.0;
            if i < LUT {
                (-0.5 * t * t).exp()
            } else {
                0.0
            }
        })
        .collect();
    let to_index = (LUT - 1) as f32 / span;
    let weight = |di: f32| -> f32 {
        // `as usize` saturates (and sends NaN to 0), so a huge difference lands on the last entry
        lut[((di.abs() * to_index) as usize).min(LUT)]
    };
    let ok = usable;
    let r = p.radius as isize;
    let mut out = disp.data.clone();
    let rh = ry1 - ry0;
    let threads = threads.clamp(1, rh);
    let rows_per = rh.div_ceil(threads);
    std::thread::scope(|scope| {
        let rows = &mut out[ry0 * w..ry1 * w];
        for (t, chunk) in rows.chunks_mut(rows_per * w).enumerate() {
            let (weight, ok) = (&weight, &ok);
            scope.spawn(move || {
                let cap = (2 * p.radius + 1).pow(2) * cands.len();
                let mut scratch = Scratch::new(cap);
                for (k, o) in chunk.iter_mut().enumerate() {
                    let xu = k % w;
                    if xu < rx0 || xu >= rx1 {
                        continue;
                    }
                    let (x, y) = (xu as isize, (ry0 + t * rows_per + k / w) as isize);
                    let c = disp.data[y as usize * w + x as usize];
                    if !ok(c) {
                        *o = c;
                        continue;
                    }
                    let g0 = guide.data[y as usize * w + x as usize];
                    let (buf, mut n) = (&mut scratch.votes, 0usize);
                    let mut total = 0f32;
                    let (xa, xb) = (
                        (x - r).max(0) as usize,
                        (x + r).min(w as isize - 1) as usize,
                    );
                    for yy in (y - r).max(0)..=(y + r).min(h as isize - 1) {
                        let row = yy as usize * w;
                        let grow = &guide.data[row + xa..=row + xb];
                        let window = (row, xa, xb, g0);
                        gather_row(cands, grow, window, weight, (buf, &mut n), &mut total);
                    }
                    let m = match select {
                        Select::Quick => select_weighted(&mut buf[..n], 0.5 * total),
                        Select::Histogram => scratch.select_histogram(n, 0.5 * total),
                    };
                    *o = m.unwrap_or(c);
                }
            });
        }
    });
    Plane::new(w, h, out)
}

/// Writes every candidate's usable (value, weight) over one window row into `buf` from `*n` on,
/// advancing `*n`, and adds the weights to `total` (one running sum, in the same order as ever,
/// so results stay bit-identical). `window` = (row start, first and last column, the centre's
/// guide value). The guide weights of the row are looked up once and shared by the candidates.
/// Each vote is written unconditionally and kept by advancing the count: whether a neighbour
/// votes follows the image's edges, which a branch would mispredict.
fn gather_row(
    cands: &[(&Plane, Option<&[f32]>)],
    grow: &[f32],
    (row, xa, xb, g0): (usize, usize, usize, f32),
    weight: &impl Fn(f32) -> f32,
    (buf, n): (&mut [(f32, f32)], &mut usize),
    total: &mut f32,
) {
    let mut wts = [0f32; 2 * WeightedMedian::MAX_RADIUS + 1];
    let wts = &mut wts[..grow.len()];
    for (w, &g) in wts.iter_mut().zip(grow) {
        *w = weight(g - g0);
    }
    let mut keep = |v: f32, wt: f32| {
        buf[*n] = (v, wt);
        let kept = wt > 0.0 && usable(v);
        *n += usize::from(kept);
        // adding +0.0 leaves the (non-negative) running sum bit for bit as it was
        *total += if kept { wt } else { 0.0 };
    };
    for (cand, votes) in cands {
        let drow = &cand.data[row + xa..=row + xb];
        match votes {
            None => {
                for (&v, &wt) in drow.iter().zip(wts.iter()) {
                    keep(v, wt);
                }
            }
            Some(sup) => {
                let srow = &sup[row + xa..=row + xb];
                for ((&v, &wg), &m) in drow.iter().zip(wts.iter()).zip(srow) {
                    keep(v, wg * m);
                }
            }
        }
    }
}

/// The smallest value whose cumulative weight (values ascending) reaches `target`: a weighted
/// quickselect with a three-way partition, linear on average where sorting the window was the
/// filter's main cost. None for an empty slice.
fn select_weighted(buf: &mut [(f32, f32)], mut target: f32) -> Option<f32> {
    let (mut lo, mut hi) = (0usize, buf.len());
    while hi - lo > 16 {
        let s = &mut buf[lo..hi];
        let n = s.len();
        let (a, b, c) = (s[0].0, s[n / 2].0, s[n - 1].0);
        let pivot = a.max(b.min(c)).min(b.max(c)); // median of three
                                                   // Dutch-flag partition: [less | equal | greater]
        let (mut lt, mut i, mut gt) = (0usize, 0usize, n);
        while i < gt {
            let v = s[i].0;
            if v < pivot {
                s.swap(lt, i);
                lt += 1;
                i += 1;
            } else if v > pivot {
                gt -= 1;
                s.swap(i, gt);
            } else {
                i += 1;
            }
        }
        let w_less: f32 = s[..lt].iter().map(|p| p.1).sum();
        let w_eq: f32 = s[lt..gt].iter().map(|p| p.1).sum();
        if target <= w_less && lt > 0 {
            hi = lo + lt;
        } else if target <= w_less + w_eq || gt == n {
            return Some(pivot);
        } else {
            target -= w_less + w_eq;
            lo += gt;
        }
    }
    let s = &mut buf[lo..hi];
    s.sort_unstable_by(|a, b| a.0.total_cmp(&b.0));
    let mut acc = 0f32;
    for &(v, w) in s.iter() {
        acc += w;
        if acc >= target {
            return Some(v);
        }
    }
    s.last().map(|p| p.0)
}

/// One thread's buffers for the windows it filters, allocated once.
struct Scratch {
    /// The window's votes in gathering order (room for every pixel of every candidate).
    votes: Vec<(f32, f32)>,
    /// Each vote's histogram bin.
    bins: Vec<u8>,
    /// The votes of the bin that holds the median, in gathering order.
    pick: Vec<(f32, f32)>,
}

impl Scratch {
    fn new(cap: usize) -> Scratch {
        Scratch {
            votes: vec![(0.0, 0.0); cap],
            bins: vec![0; cap],
            pick: vec![(0.0, 0.0); cap],
        }
    }

    /// [`Select::Histogram`] over the first `n` votes: the same answer as [`select_weighted`].
    /// The votes are binned over their own [min, max], the bin where the cumulative weight
    /// reaches `target` is found, and only its votes (copied out in gathering order) go through
    /// the exact select, with the weight below the bin taken off the target. Bins are ordered by
    /// value, so every vote below that bin is smaller than every vote in it.
    fn select_histogram(&mut self, n: usize, target: f32) -> Option<f32> {
        let buf = &mut self.votes[..n];
        if n <= 2 * HIST_BINS {
            // the bins would hold about one vote each: the quickselect is as cheap
            return select_weighted(buf, target);
        }
        let (lo, hi) = value_range(buf);
        if lo >= hi {
            return Some(lo);
        }
        // (HIST_BINS - 0.5) / span keeps the maximum inside the last bin despite rounding
        let scale = (HIST_BINS as f32 - 0.5) / (hi - lo);
        let mut hist = [0f32; HIST_BINS];
        for (&(v, w), b) in buf.iter().zip(self.bins.iter_mut()) {
            let i = (((v - lo) * scale) as usize).min(HIST_BINS - 1);
            *b = i as u8;
            hist[i] += w;
        }
        let mut below = 0f32;
        let mut k = HIST_BINS - 1;
        for (i, &h) in hist.iter().enumerate() {
            if below + h >= target {
                k = i;
                break;
            }
            below += h;
        }
        if k == HIST_BINS - 1 && below + hist[k] < target {
            // rounding left the total short of the target: the sorted scan's answer is the maximum
            return Some(hi);
        }
        let mut m = 0;
        for (&vote, &b) in buf.iter().zip(&self.bins[..n]) {
            self.pick[m] = vote;
            m += usize::from(usize::from(b) == k);
        }
        select_weighted(&mut self.pick[..m], target - below).or(Some(hi))
    }
}

/// The smallest and largest value of the votes, eight lanes at a time (the votes are finite, so
/// the order of the comparisons cannot change the answer).
fn value_range(buf: &[(f32, f32)]) -> (f32, f32) {
    let (mut lo, mut hi) = ([f32::INFINITY; 8], [f32::NEG_INFINITY; 8]);
    let chunks = buf.chunks_exact(8);
    let rest = chunks.remainder();
    for c in chunks {
        for j in 0..8 {
            lo[j] = lo[j].min(c[j].0);
            hi[j] = hi[j].max(c[j].0);
        }
    }
    for (j, &(v, _)) in rest.iter().enumerate() {
        lo[j] = lo[j].min(v);
        hi[j] = hi[j].max(v);
    }
    let lo = lo.iter().fold(f32::INFINITY, |a, &b| a.min(b));
    let hi = hi.iter().fold(f32::NEG_INFINITY, |a, &b| a.max(b));
    (lo, hi)
}

/// [`Scratch::select_histogram`] on a slice of votes (the tests compare it with a sorted scan).
#[cfg(test)]
fn select_histogram(buf: &mut [(f32, f32)], target: f32) -> Option<f32> {
    let mut s = Scratch::new(buf.len());
    s.votes.copy_from_slice(buf);
    s.select_histogram(buf.len(), target)
}

/// Standard deviation of a plane's finite values (the guide scale of one whole image).
pub fn plane_std(p: &Plane) -> f32 {
    let (mut n, mut s, mut s2) = (0f64, 0f64, 0f64);
    for &v in p.data.iter().filter(|v| v.is_finite()) {
        n += 1.0;
        s += v as f64;
        s2 += (v as f64) * (v as f64);
    }
    if n == 0.0 {
        return 0.0;
    }
    let m = s / n;
    ((s2 / n - m * m).max(0.0)).sqrt() as f32
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A w x h plane whose value depends on the column only.
    fn columns(w: usize, h: usize, f: impl Fn(usize) -> f32) -> Plane {
        Plane::new(w, h, (0..w * h).map(|i| f(i % w)).collect())
    }

    /// A vertical intensity edge at x = 10 and a disparity edge two columns to its right (a
    /// fattened foreground): the filter must move the disparity edge onto the intensity edge.
    #[test]
    fn moves_a_fattened_depth_edge_onto_the_image_edge() {
        let (w, h) = (24, 16);
        let guide = columns(w, h, |x| if x < 10 { 0.2 } else { 0.8 });
        let disp = columns(w, h, |x| if x < 12 { 5.0 } else { -3.0 });
        let p = WeightedMedian {
            radius: 3,
            ..WeightedMedian::DEFAULT
        };
        let out = weighted_median(&disp, &guide, p, plane_std(&guide), 2);
        for y in 0..h {
            for x in 0..w {
                let want = if x < 10 { 5.0 } else { -3.0 };
                assert_eq!(out.data[y * w + x], want, "at ({x}, {y})");
            }
        }
    }

    #[test]
    fn keeps_constant_maps_and_invalid_pixels_and_radius_zero_is_identity() {
        let (w, h) = (9, 7);
        let guide = Plane::new(w, h, (0..w * h).map(|i| (i % 5) as f32 * 0.1).collect());
        let mut d = vec![2.5f32; w * h];
        d[10] = INVALID_DISP;
        d[20] = f32::NAN;
        let disp = Plane::new(w, h, d);
        let out = weighted_median(&disp, &guide, WeightedMedian::DEFAULT, 0.1, 3);
        for (i, v) in out.data.iter().enumerate() {
            match i {
                10 => assert_eq!(*v, INVALID_DISP),
                20 => assert!(v.is_nan()),
                _ => assert_eq!(*v, 2.5),
            }
        }
        let off = WeightedMedian {
            radius: 0,
            ..WeightedMedian::DEFAULT
        };
        let same = weighted_median(&disp, &guide, off, 0.1, 1);
        assert_eq!(same.data[..10], disp.data[..10]);
    }

    /// The quickselect gives the sorted-scan answer on random windows with ties and long runs.
    #[test]
    fn weighted_select_matches_a_sorted_scan() {
        let mut state = 12345u32;
        let mut next = || {
            state = state.wrapping_mul(1664525).wrapping_add(1013904223);
            state >> 8
        };
        for case in 0..400 {
            let n = 1 + (next() % 480) as usize;
            let buf: Vec<(f32, f32)> = (0..n)
                .map(|_| {
                    // few distinct values in some cases, to exercise the equal band
                    let v = if case % 3 == 0 {
                        (next() % 5) as f32
                    } else {
                        (next() % 10_000) as f32 / 100.0
                    };
                    // weights in eighths: their partial sums are exact in f32, so the two
                    // methods' different summation orders cannot disagree at the boundary
                    (v, 1.0 + (next() % 8) as f32 / 8.0)
                })
                .collect();
            let total: f32 = buf.iter().map(|p| p.1).sum();
            let mut sorted = buf.clone();
            sorted.sort_by(|a, b| a.0.total_cmp(&b.0));
            let mut acc = 0f32;
            let want = sorted
                .iter()
                .find(|p| {
                    acc += p.1;
                    acc >= 0.5 * total
                })
                .map(|p| p.0);
            let got = select_weighted(&mut buf.clone(), 0.5 * total);
            assert_eq!(got, want, "case {case}, n {n}");
            let hist = select_histogram(&mut buf.clone(), 0.5 * total);
            assert_eq!(hist, want, "histogram, case {case}, n {n}");
        }
        assert_eq!(select_weighted(&mut [], 1.0), None);
        assert_eq!(select_histogram(&mut [], 1.0), None);
    }

    /// Filtering a region equals filtering everything and keeping the region.
    #[test]
    fn region_filter_matches_the_whole_filter_inside_and_keeps_the_rest() {
        let (w, h) = (29, 21);
        let guide = Plane::new(
            w,
            h,
            (0..w * h).map(|i| ((i * 53) % 97) as f32 / 96.0).collect(),
        );
        let disp = Plane::new(
            w,
            h,
            (0..w * h).map(|i| ((i * 7) % 31) as f32 * 0.5).collect(),
        );
        let p = WeightedMedian::DEFAULT;
        let whole = weighted_median(&disp, &guide, p, 0.3, 2);
        let part = weighted_median_in(&disp, &guide, p, 0.3, 3, (5, 20, 4, 13), None);
        for y in 0..h {
            for x in 0..w {
                let i = y * w + x;
                let inside = (5..20).contains(&x) && (4..13).contains(&y);
                let want = if inside { whole.data[i] } else { disp.data[i] };
                assert_eq!(part.data[i], want, "at ({x}, {y})");
            }
        }
    }

    /// An occluded strip whose estimate copies the occluder is filled from the unoccluded
    /// pixels of its own intensity: on either side of the occluder, i.e. for either sign.
    #[test]
    fn unsupported_strip_takes_the_disparity_of_look_alike_neighbours() {
        let (w, h) = (30, 12);
        for occluder_right in [true, false] {
            // background intensity 0.2 / disparity 1; occluder 0.8 / 6; strip of background
            // intensity next to the occluder with the occluder's (wrong) disparity, unsupported
            let occ = |x: usize| if occluder_right { x >= 15 } else { x < 15 };
            let strip = |x: usize| {
                if occluder_right {
                    (12..15).contains(&x)
                } else {
                    (15..18).contains(&x)
                }
            };
            let guide = columns(w, h, |x| if occ(x) { 0.8 } else { 0.2 });
            let disp = columns(w, h, |x| if occ(x) || strip(x) { 6.0 } else { 1.0 });
            let sup = columns(w, h, |x| if strip(x) { 0.0 } else { 1.0 }).data;
            let p = WeightedMedian {
                radius: 4,
                ..WeightedMedian::DEFAULT
            };
            let all = (0, w, 0, h);
            let out = weighted_median_in(&disp, &guide, p, plane_std(&guide), 2, all, Some(&sup));
            for i in 0..w * h {
                let want = if occ(i % w) { 6.0 } else { 1.0 };
                assert_eq!(
                    out.data[i],
                    want,
                    "occluder right {occluder_right}, x {}",
                    i % w
                );
            }
        }
    }

    /// A band of doubtful pixels (score 0.9) that look like their neighbours but carry a wrong
    /// value wins the unweighted 3x3 median at its edge column (6 of 9 votes) yet loses there
    /// once the votes are weighted by 1 - score.
    #[test]
    fn doubtful_votes_are_outvoted_by_trusted_ones() {
        let (w, h) = (9, 5);
        let guide = Plane::new(w, h, vec![0.5; w * h]);
        // columns 3..=5 hold 7 (doubtful), the rest 1 (trusted)
        let bad = |x: usize| (3..=5).contains(&x);
        let disp = columns(w, h, |x| if bad(x) { 7.0 } else { 1.0 });
        let score = columns(w, h, |x| if bad(x) { 0.9 } else { 0.05 }).data;
        let p = WeightedMedian {
            radius: 1,
            ..WeightedMedian::DEFAULT
        };
        let all = (0, w, 0, h);
        let plain = weighted_median_in(&disp, &guide, p, 0.1, 1, all, None);
        let votes = score_votes(&score);
        let voted = weighted_median_in(&disp, &guide, p, 0.1, 1, all, Some(&votes));
        let at = 2 * w + 4; // centre of the doubtful band
        assert_eq!(plain.data[at], 7.0);
        // the band's edge columns see 3 trusted votes of 0.95 against 6 of 0.1
        assert_eq!(voted.data[2 * w + 3], 1.0);
        assert_eq!(voted.data[2 * w + 5], 1.0);
        // its centre sees no trusted pixel: a window of doubtful votes keeps its value
        assert_eq!(voted.data[at], 7.0);
        assert_eq!(plain.data[2 * w + 3], 7.0);
    }

    #[test]
    fn fused_median_takes_every_candidates_votes() {
        let (w, h) = (9, 5);
        let guide = Plane::new(w, h, vec![0.5; w * h]);
        let p = WeightedMedian {
            radius: 1,
            ..WeightedMedian::DEFAULT
        };
        let all = (0, w, 0, h);
        let base = columns(w, h, |x| if x < 4 { 1.0 } else { 3.0 });
        let fine = columns(w, h, |x| if x < 5 { 1.0 } else { 3.0 });
        // one candidate is the plain filter
        let one = weighted_median_fused(&[(&base, None)], &guide, p, 0.1, 1, all);
        assert_eq!(one, weighted_median_in(&base, &guide, p, 0.1, 1, all, None));
        // a candidate without votes changes nothing, whatever its values
        let mute = vec![0.0; w * h];
        let f = weighted_median_fused(
            &[(&base, None), (&fine, Some(&mute))],
            &guide,
            p,
            0.1,
            1,
            all,
        );
        assert_eq!(f, one);
        // at column 4 the base says 3 and the fine candidate 1; in the 3x3 window the fine
        // candidate's 6 votes for 1 weigh 0.9 each, against 3 x 0.9 + 6 x 0.1 for 3
        let trust_fine = vec![0.9; w * h];
        let doubt_base = vec![0.1; w * h];
        let f = weighted_median_fused(
            &[(&base, Some(&doubt_base)), (&fine, Some(&trust_fine))],
            &guide,
            p,
            0.1,
            1,
            all,
        );
        assert_eq!(one.data[2 * w + 4], 3.0);
        assert_eq!(f.data[2 * w + 4], 1.0);
        // the base decides validity: an invalid base pixel stays invalid
        let mut holed = base.clone();
        holed.data[2 * w + 4] = INVALID_DISP;
        let f = weighted_median_fused(&[(&holed, None), (&fine, None)], &guide, p, 0.1, 1, all);
        assert_eq!(f.data[2 * w + 4], INVALID_DISP);
    }

    #[test]
    fn score_votes_clamp_and_keep_a_full_vote_without_a_score() {
        let v = score_votes(&[0.0, 0.25, 1.0, 1.5, -0.5, f32::NAN, f32::INFINITY]);
        assert_eq!(v, vec![1.0, 0.75, 0.0, 0.0, 1.0, 1.0, 1.0]);
    }

    /// The result does not depend on the number of threads.
    #[test]
    fn threads_do_not_change_the_result() {
        let (w, h) = (31, 17);
        let guide = Plane::new(
            w,
            h,
            (0..w * h)
                .map(|i| ((i * 37) % 101) as f32 / 100.0)
                .collect(),
        );
        let disp = Plane::new(
            w,
            h,
            (0..w * h).map(|i| ((i * 13) % 29) as f32 - 14.0).collect(),
        );
        let a = weighted_median(&disp, &guide, WeightedMedian::DEFAULT, 0.3, 1);
        let b = weighted_median(&disp, &guide, WeightedMedian::DEFAULT, 0.3, 4);
        assert_eq!(a.data, b.data);
    }
}
