//! Tile geometry and tiled inference over one band of rows.
//!
//! A left tile [x0, x1) x [y0, y1) is run with a context margin `m` on every side, and the right
//! view over the same rows and the same columns widened by the disparity search: the left pixel x
//! can match right pixels x - d for d in [dmin, dmax), so the right crop must reach dmax columns
//! further left and -dmin columns further right. The graph wants left and right of the same size,
//! so both views are fed over the union window
//! [x0 - m - max(dmax, 0), x1 + m + max(-dmin, 0)) x [y0 - m, y1 + m), clipped to the image, and
//! only the interior [x0, x1) x [y0, y1) of the output is kept (cropping, no blending). Where a
//! window is clipped, the whole-image run sees the same image border, so clipping keeps the
//! result equal to whole-image inference up to the effects of the graph's per-input
//! standardisation (see `cbem-run infer --help` and the crate README for measured agreement).

use crate::error::Result;
use cbem::data::raster::Plane;

/// How a scene is cut into tiles.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Plan {
    /// Scene columns.
    pub width: usize,
    /// Scene rows.
    pub height: usize,
    /// Interior tile side in pixels.
    pub tile: usize,
    /// Context margin on every side, in pixels.
    pub margin: usize,
    /// Extra columns on the left of the window (the search's max(dmax, 0), rounded up).
    pub reach_left: usize,
    /// Extra columns on the right (max(-dmin, 0), rounded up).
    pub reach_right: usize,
}

impl Plan {
    /// A plan for a `width` x `height` scene searched over [dmin, dmax) in the coordinates of the
    /// (shifted) right view the model sees. `tile` 0 means one tile covering the whole scene.
    pub fn new(width: usize, height: usize, tile: usize, margin: usize, dmin: f32, dmax: f32) -> Plan {
        let tile = if tile == 0 { width.max(height) } else { tile };
        Plan {
            width,
            height,
            tile: tile.max(1),
            margin,
            reach_left: dmax.max(0.0).ceil() as usize,
            reach_right: (-dmin).max(0.0).ceil() as usize,
        }
    }

    /// Interior row ranges, top to bottom.
    pub fn rows(&self) -> Vec<(usize, usize)> {
        spans(self.height, self.tile)
    }

    /// Interior column ranges, left to right.
    pub fn cols(&self) -> Vec<(usize, usize)> {
        spans(self.width, self.tile)
    }

    /// Number of tiles.
    pub fn tiles(&self) -> usize {
        self.rows().len() * self.cols().len()
    }

    /// Rows that must be read for the interior rows [y0, y1).
    pub fn context_rows(&self, y0: usize, y1: usize) -> (usize, usize) {
        (y0.saturating_sub(self.margin), (y1 + self.margin).min(self.height))
    }

    /// Columns fed to the model for the interior columns [x0, x1).
    pub fn window_cols(&self, x0: usize, x1: usize) -> (usize, usize) {
        (
            x0.saturating_sub(self.margin + self.reach_left),
            (x1 + self.margin + self.reach_right).min(self.width),
        )
    }
}

fn spans(n: usize, step: usize) -> Vec<(usize, usize)> {
    (0..n.div_ceil(step))
        .map(|i| (i * step, ((i + 1) * step).min(n)))
        .collect()
}

/// Columns [u0, u1) of `band`, every row.
fn crop_cols(band: &Plane, u0: usize, u1: usize) -> Plane {
    let w = u1 - u0;
    let mut data = Vec::with_capacity(w * band.height);
    for row in band.data.chunks_exact(band.width) {
        data.extend_from_slice(&row[u0..u1]);
    }
    Plane {
        width: w,
        height: band.height,
        data,
    }
}

/// Columns [u0, u1) of `band` shifted by `shift`: column x holds the band's column x - shift,
/// clamped to the edge (edge replication is the least surprising fill for a few pixels).
fn crop_cols_shifted(band: &Plane, u0: usize, u1: usize, shift: i64) -> Plane {
    if shift == 0 {
        return crop_cols(band, u0, u1);
    }
    let w = u1 - u0;
    let last = band.width as i64 - 1;
    let mut data = Vec::with_capacity(w * band.height);
    for row in band.data.chunks_exact(band.width) {
        data.extend((u0..u1).map(|x| row[(x as i64 - shift).clamp(0, last) as usize]));
    }
    Plane {
        width: w,
        height: band.height,
        data,
    }
}

/// Runs `model` tile by tile over one band and returns (disparity, sigma) for the interior rows
/// [y0, y1), full width.
///
/// `left` and `right` hold the context rows [ya, ya + left.height) from [`Plan::context_rows`].
/// The right view is shifted by `shift` pixels before the model sees it (the runtime disparity
/// range, see [`crate::scene`]) and `shift` is added to the returned disparity. `on_tile` is
/// called after every tile, for the progress bar.
#[allow(clippy::too_many_arguments)] // the band, its placement and the two callbacks
pub fn run_band<F, P>(
    plan: &Plan,
    left: &Plane,
    right: &Plane,
    ya: usize,
    (y0, y1): (usize, usize),
    shift: i64,
    mut model: F,
    mut on_tile: P,
) -> Result<(Plane, Plane)>
where
    F: FnMut(&Plane, &Plane) -> Result<(Plane, Plane)>,
    P: FnMut(),
{
    let w = plan.width;
    let rows = y1 - y0;
    let mut disp = vec![0.0f32; w * rows];
    let mut sigma = vec![0.0f32; w * rows];
    for (x0, x1) in plan.cols() {
        let (u0, u1) = plan.window_cols(x0, x1);
        let l = crop_cols(left, u0, u1);
        let r = crop_cols_shifted(right, u0, u1, shift);
        let (d, s) = model(&l, &r)?;
        for y in y0..y1 {
            let src = (y - ya) * d.width + (x0 - u0);
            let dst = (y - y0) * w + x0;
            for k in 0..x1 - x0 {
                disp[dst + k] = d.data[src + k] + shift as f32;
                sigma[dst + k] = s.data[src + k];
            }
        }
        on_tile();
    }
    Ok((
        Plane {
            width: w,
            height: rows,
            data: disp,
        },
        Plane {
            width: w,
            height: rows,
            data: sigma,
        },
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A stand-in model with a known, finite receptive field: the disparity at x is a box mean of
    /// the left view over radius `r` minus the right view at x - 20 and x + 5 (inside a [-5, 21)
    /// search), sigma the right view at x - 20. Out-of-window reads clamp, like a padded network.
    fn mock(r: i64) -> impl FnMut(&Plane, &Plane) -> Result<(Plane, Plane)> {
        move |l: &Plane, rt: &Plane| {
            let (w, h) = (l.width as i64, l.height as i64);
            let at = |p: &Plane, x: i64, y: i64| p.data[(y.clamp(0, h - 1) * w + x.clamp(0, w - 1)) as usize];
            let mut d = Vec::new();
            let mut s = Vec::new();
            for y in 0..h {
                for x in 0..w {
                    let mut acc = 0.0;
                    for dy in -r..=r {
                        for dx in -r..=r {
                            acc += at(l, x + dx, y + dy);
                        }
                    }
                    d.push(acc / ((2 * r + 1) * (2 * r + 1)) as f32 - at(rt, x - 20, y) + at(rt, x + 5, y));
                    s.push(at(rt, x - 20, y));
                }
            }
            Ok((Plane::new(l.width, l.height, d), Plane::new(l.width, l.height, s)))
        }
    }

    fn scene(w: usize, h: usize, seed: usize) -> Plane {
        let data = (0..w * h)
            .map(|i| (((i + seed) * 2654435761usize) >> 7 & 1023) as f32 / 1023.0)
            .collect();
        Plane::new(w, h, data)
    }

    fn tiled(plan: &Plan, l: &Plane, r: &Plane, shift: i64, rad: i64) -> (Plane, usize) {
        let mut out = Vec::new();
        let mut calls = 0;
        for (y0, y1) in plan.rows() {
            let (ya, yb) = plan.context_rows(y0, y1);
            let lb = l.crop(0, ya, l.width, yb - ya);
            let rb = r.crop(0, ya, r.width, yb - ya);
            let (d, _) = run_band(plan, &lb, &rb, ya, (y0, y1), shift, mock(rad), || calls += 1).unwrap();
            out.extend(d.data);
        }
        (Plane::new(l.width, l.height, out), calls)
    }

    #[test]
    fn spans_cover_without_overlap() {
        assert_eq!(spans(10, 4), vec![(0, 4), (4, 8), (8, 10)]);
        assert_eq!(spans(8, 8), vec![(0, 8)]);
    }

    #[test]
    fn tiled_equals_whole_image_when_the_margin_covers_the_receptive_field() {
        let (w, h) = (150usize, 97usize);
        let (l, r) = (scene(w, h, 1), scene(w, h, 99));
        let whole_plan = Plan::new(w, h, 0, 0, -5.0, 21.0);
        let (whole, calls) = tiled(&whole_plan, &l, &r, 0, 3);
        assert_eq!(calls, 1);
        let plan = Plan::new(w, h, 32, 3, -5.0, 21.0);
        assert_eq!((plan.reach_left, plan.reach_right), (21, 5));
        let (t, calls) = tiled(&plan, &l, &r, 0, 3);
        assert_eq!(calls, plan.tiles());
        assert_eq!(calls, 5 * 4);
        assert_eq!(t.data, whole.data);
    }

    #[test]
    fn too_small_a_margin_or_no_widening_breaks_agreement() {
        let (w, h) = (150usize, 97usize);
        let (l, r) = (scene(w, h, 1), scene(w, h, 99));
        let (whole, _) = tiled(&Plan::new(w, h, 0, 0, -5.0, 21.0), &l, &r, 0, 3);
        let (t, _) = tiled(&Plan::new(w, h, 32, 1, -5.0, 21.0), &l, &r, 0, 3);
        assert_ne!(t.data, whole.data, "a 1 px margin cannot cover a radius-3 filter");
        let (t, _) = tiled(&Plan::new(w, h, 32, 3, 0.0, 0.0), &l, &r, 0, 3);
        assert_ne!(t.data, whole.data, "without widening the right crop misses x - 20");
    }

    #[test]
    fn shift_is_applied_to_the_right_view_and_added_back() {
        let (w, h) = (80usize, 40usize);
        let (l, r) = (scene(w, h, 3), scene(w, h, 7));
        let plan = Plan::new(w, h, 0, 0, -5.0, 21.0);
        let (shifted, _) = tiled(&plan, &l, &r, 6, 0);
        // Reference: shift the right view by hand, run once, add 6.
        let r6 = crop_cols_shifted(&r, 0, w, 6);
        let (d, _) = mock(0)(&l, &r6).unwrap();
        let want: Vec<f32> = d.data.iter().map(|v| v + 6.0).collect();
        assert_eq!(shifted.data, want);
        assert_eq!(r6.data[10], r.data[4]);
        assert_eq!(r6.data[2], r.data[0], "columns left of the image clamp to the edge");
    }
}
