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
//! standardisation. Graphs with the `left_stats`/`right_stats` inputs are fed whole-scene
//! statistics when tiling ([`super::run`]), which removes that effect: on the shipped tiny
//! model, 1024 px, 256 px tiles, max 1.3e-2 / mean 4e-4 px instead of 3.1 / 0.07 px.

use crate::error::Result;
use cbem_core::io::tiff::Source;
use cbem_core::plane::Plane;

/// Default interior tile side. With the default margin and the default model's search reach a
/// tile's window is 1024 x 896 px, whose graph run peaks at about 0.8 GiB; the upscaled run of
/// two-scale inference is cut to the same size (docs/DESIGN.md §8). Against 512 px tiles with a
/// 128 px margin this computes 1.6x instead of 2.6x the scene's pixels (2048 px scene).
pub const DEFAULT_TILE: usize = 768;

/// Default context margin. Measured on the default model (`cbem-run dev receptive`, a real
/// WorldView-3 pair): a one-pixel change of the left view moves the output by more than 0.1 px
/// up to 37 px away and by more than 0.01 px up to 59 px; 64 px covers the latter. On a 2048 px
/// real scene tiles of 768 with this margin differ from the whole-scene run by 0.003 px on
/// average (3e-6 of the pixels by more than 1 px; 512 / 128 px: 0.0025 px, 1e-6).
pub const DEFAULT_MARGIN: usize = 64;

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
    pub fn new(
        width: usize,
        height: usize,
        tile: usize,
        margin: usize,
        dmin: f32,
        dmax: f32,
    ) -> Plan {
        let side = width.max(height);
        let tile = if tile == 0 { side } else { tile };
        // A margin or reach beyond the scene reads the whole scene, exactly as the scene's side
        // does; clamping keeps every window computation far from overflow.
        let reach = |v: f32| (v.max(0.0).ceil() as usize).min(width);
        Plan {
            width,
            height,
            tile: tile.max(1),
            margin: margin.min(side),
            reach_left: reach(dmax),
            reach_right: reach(-dmin),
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

    /// The largest window a tile is run on (columns, rows): the tile, the margin on both sides
    /// and the search reach, clipped to the scene.
    pub fn max_window(&self) -> (usize, usize) {
        let m2 = self.margin.saturating_mul(2);
        let w = self
            .tile
            .saturating_add(m2)
            .saturating_add(self.reach_left)
            .saturating_add(self.reach_right);
        (
            w.min(self.width),
            self.tile.saturating_add(m2).min(self.height),
        )
    }

    /// Number of tiles.
    pub fn tiles(&self) -> usize {
        self.rows().len() * self.cols().len()
    }

    /// Rows that must be read for the interior rows [y0, y1).
    pub fn context_rows(&self, y0: usize, y1: usize) -> (usize, usize) {
        (
            y0.saturating_sub(self.margin),
            y1.saturating_add(self.margin).min(self.height),
        )
    }

    /// Columns fed to the model for the interior columns [x0, x1).
    pub fn window_cols(&self, x0: usize, x1: usize) -> (usize, usize) {
        (
            x0.saturating_sub(self.margin.saturating_add(self.reach_left)),
            x1.saturating_add(self.margin.saturating_add(self.reach_right))
                .min(self.width),
        )
    }
}

fn spans(n: usize, step: usize) -> Vec<(usize, usize)> {
    spans_in(0, n, step)
}

/// [a, b) cut into spans of `step` from a: tile interiors over one axis of a region.
pub(crate) fn spans_in(a: usize, b: usize, step: usize) -> Vec<(usize, usize)> {
    (a..b)
        .step_by(step.max(1))
        .map(|x| (x, (x + step).min(b)))
        .collect()
}

/// Something that yields windows of an intensity image: a [`Source`] streaming a file, a
/// [`Plane`] in memory, or a [`Flipped`] view of either.
pub trait Window {
    /// Columns.
    fn width(&self) -> usize;
    /// Columns [x0, x1) and rows [y0, y1) as a plane (both ranges inside the image).
    fn window(&mut self, x0: usize, x1: usize, y0: usize, y1: usize) -> Result<Plane>;
}

impl Window for Source {
    fn width(&self) -> usize {
        self.width
    }

    fn window(&mut self, x0: usize, x1: usize, y0: usize, y1: usize) -> Result<Plane> {
        Ok(Source::window(self, x0, x1, y0, y1)?)
    }
}

impl Window for Plane {
    fn width(&self) -> usize {
        self.width
    }

    fn window(&mut self, x0: usize, x1: usize, y0: usize, y1: usize) -> Result<Plane> {
        Ok(self.crop(x0, y0, x1 - x0, y1 - y0))
    }
}

impl Window for &Plane {
    fn width(&self) -> usize {
        self.width
    }

    fn window(&mut self, x0: usize, x1: usize, y0: usize, y1: usize) -> Result<Plane> {
        Ok(self.crop(x0, y0, x1 - x0, y1 - y0))
    }
}

/// A view mirrored left to right: its column x is the inner view's column width - 1 - x.
pub struct Flipped<'a, W: Window>(pub &'a mut W);

impl<W: Window> Window for Flipped<'_, W> {
    fn width(&self) -> usize {
        self.0.width()
    }

    fn window(&mut self, x0: usize, x1: usize, y0: usize, y1: usize) -> Result<Plane> {
        let w = self.0.width();
        Ok(self.0.window(w - x1, w - x0, y0, y1)?.flip_x())
    }
}

/// Columns [u0, u1) x rows [y0, y1) of `view` shifted by `shift`: column x holds the view's
/// column x - shift, clamped to the edge (edge replication is the least surprising fill for a
/// few pixels). Only the columns that are actually used are read.
fn shifted_window<W: Window>(
    view: &mut W,
    (u0, u1): (usize, usize),
    (y0, y1): (usize, usize),
    shift: i64,
) -> Result<Plane> {
    if shift == 0 {
        return view.window(u0, u1, y0, y1);
    }
    let last = view.width() as i64 - 1;
    let src = |x: usize| (x as i64 - shift).clamp(0, last) as usize;
    let (a, b) = (src(u0), src(u1 - 1) + 1);
    let part = view.window(a, b, y0, y1)?;
    let w = u1 - u0;
    let mut data = Vec::with_capacity(w * part.height);
    for row in part.data.chunks_exact(part.width) {
        data.extend((u0..u1).map(|x| row[src(x) - a]));
    }
    Ok(Plane {
        width: w,
        height: part.height,
        data,
    })
}

/// One finished tile: (disparity, sigma) over the interior [x0, x1) x [y0, y1).
#[derive(Debug)]
pub struct TileOut {
    /// Interior columns.
    pub cols: (usize, usize),
    /// Interior rows.
    pub rows: (usize, usize),
    /// Disparity (the shift added back), `cols` wide and `rows` high.
    pub disp: Plane,
    /// The model's sigma, same size.
    pub sigma: Plane,
}

/// The interior of a tile inside its window, as (x0, x1, y0, y1) in window pixels.
pub type Interior = (usize, usize, usize, usize);

/// Runs `model` tile by tile over the band of interior rows [y0, y1), left to right, and hands
/// every finished tile to `on_tile`. `model` gets the tile's window of both views and where its
/// interior lies in it (work beyond the interior, like a post-filter, can stop there).
///
/// Each tile reads only its own window of both views ([`Plan::window_cols`] x
/// [`Plan::context_rows`]), so memory is a few tiles whatever the scene's size. The right view
/// is shifted by `shift` pixels before the model sees it (the runtime disparity range, see
/// [`super::job::resolve_range`]) and `shift` is added to the returned disparity.
pub fn run_band<L, R, F, P>(
    plan: &Plan,
    left: &mut L,
    right: &mut R,
    (y0, y1): (usize, usize),
    shift: i64,
    mut model: F,
    mut on_tile: P,
) -> Result<()>
where
    L: Window,
    R: Window,
    F: FnMut(&Plane, &Plane, Interior) -> Result<(Plane, Plane)>,
    P: FnMut(TileOut) -> Result<()>,
{
    for cols in plan.cols() {
        on_tile(run_tile(
            plan,
            left,
            right,
            cols,
            (y0, y1),
            shift,
            &mut model,
        )?)?;
    }
    Ok(())
}

/// Runs `model` on the one tile of interior columns [x0, x1) and rows [y0, y1), reading its
/// window as [`run_band`] does (a distributed run computes its tiles one at a time, anywhere).
pub fn run_tile<L, R, F>(
    plan: &Plan,
    left: &mut L,
    right: &mut R,
    (x0, x1): (usize, usize),
    (y0, y1): (usize, usize),
    shift: i64,
    model: &mut F,
) -> Result<TileOut>
where
    L: Window,
    R: Window,
    F: FnMut(&Plane, &Plane, Interior) -> Result<(Plane, Plane)>,
{
    let (ya, yb) = plan.context_rows(y0, y1);
    let (u0, u1) = plan.window_cols(x0, x1);
    let l = left.window(u0, u1, ya, yb)?;
    let r = shifted_window(right, (u0, u1), (ya, yb), shift)?;
    let (d, s) = model(&l, &r, (x0 - u0, x1 - u0, y0 - ya, y1 - ya))?;
    let (tw, th) = (x1 - x0, y1 - y0);
    let mut disp = Vec::with_capacity(tw * th);
    let mut sigma = Vec::with_capacity(tw * th);
    for y in y0..y1 {
        let src = (y - ya) * d.width + (x0 - u0);
        disp.extend(d.data[src..src + tw].iter().map(|v| v + shift as f32));
        sigma.extend_from_slice(&s.data[src..src + tw]);
    }
    Ok(TileOut {
        cols: (x0, x1),
        rows: (y0, y1),
        disp: Plane::new(tw, th, disp),
        sigma: Plane::new(tw, th, sigma),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A stand-in model with a known, finite receptive field: the disparity at x is a box mean of
    /// the left view over radius `r` minus the right view at x - 20 and x + 5 (inside a [-5, 21)
    /// search), sigma the right view at x - 20. Out-of-window reads clamp, like a padded network.
    fn mock(r: i64) -> impl FnMut(&Plane, &Plane, Interior) -> Result<(Plane, Plane)> {
        move |l: &Plane, rt: &Plane, _| {
            let (w, h) = (l.width as i64, l.height as i64);
            let at = |p: &Plane, x: i64, y: i64| {
                p.data[(y.clamp(0, h - 1) * w + x.clamp(0, w - 1)) as usize]
            };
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
                    d.push(
                        acc / ((2 * r + 1) * (2 * r + 1)) as f32 - at(rt, x - 20, y)
                            + at(rt, x + 5, y),
                    );
                    s.push(at(rt, x - 20, y));
                }
            }
            Ok((
                Plane::new(l.width, l.height, d),
                Plane::new(l.width, l.height, s),
            ))
        }
    }

    fn scene(w: usize, h: usize, seed: usize) -> Plane {
        let data = (0..w * h)
            .map(|i| (((i + seed) * 2654435761usize) >> 7 & 1023) as f32 / 1023.0)
            .collect();
        Plane::new(w, h, data)
    }

    fn tiled(plan: &Plan, l: &Plane, r: &Plane, shift: i64, rad: i64) -> (Plane, usize) {
        let (w, h) = (l.width, l.height);
        let (mut l, mut r) = (l.clone(), r.clone());
        let mut out = vec![f32::NAN; w * h];
        let mut calls = 0;
        for band in plan.rows() {
            run_band(plan, &mut l, &mut r, band, shift, mock(rad), |t| {
                calls += 1;
                let (x0, x1) = t.cols;
                for (k, y) in (t.rows.0..t.rows.1).enumerate() {
                    out[y * w + x0..y * w + x1]
                        .copy_from_slice(&t.disp.data[k * (x1 - x0)..(k + 1) * (x1 - x0)]);
                }
                Ok(())
            })
            .unwrap();
        }
        (Plane::new(w, h, out), calls)
    }

    #[test]
    fn spans_cover_without_overlap() {
        assert_eq!(spans(10, 4), vec![(0, 4), (4, 8), (8, 10)]);
        assert_eq!(spans(8, 8), vec![(0, 8)]);
        assert_eq!(spans_in(114, 1550, 800), vec![(114, 914), (914, 1550)]);
        assert_eq!(spans_in(5, 5, 4), Vec::<(usize, usize)>::new());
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
        assert_ne!(
            t.data, whole.data,
            "a 1 px margin cannot cover a radius-3 filter"
        );
        let (t, _) = tiled(&Plan::new(w, h, 32, 3, 0.0, 0.0), &l, &r, 0, 3);
        assert_ne!(
            t.data, whole.data,
            "without widening the right crop misses x - 20"
        );
    }

    #[test]
    fn shift_is_applied_to_the_right_view_and_added_back() {
        let (w, h) = (80usize, 40usize);
        let (l, r) = (scene(w, h, 3), scene(w, h, 7));
        let plan = Plan::new(w, h, 0, 0, -5.0, 21.0);
        let (shifted, _) = tiled(&plan, &l, &r, 6, 0);
        // Reference: shift the right view by hand, run once, add 6.
        let r6 = shifted_window(&mut r.clone(), (0, w), (0, h), 6).unwrap();
        let (d, _) = mock(0)(&l, &r6, (0, 0, 0, 0)).unwrap();
        let want: Vec<f32> = d.data.iter().map(|v| v + 6.0).collect();
        assert_eq!(shifted.data, want);
        assert_eq!(r6.data[10], r.data[4]);
        assert_eq!(
            r6.data[2], r.data[0],
            "columns left of the image clamp to the edge"
        );
        // A window well inside reads only its own columns and agrees with the full shift.
        let part = shifted_window(&mut r.clone(), (30, 50), (5, 9), 6).unwrap();
        assert_eq!(part.data, r6.crop(30, 5, 20, 4).data);
        let neg = shifted_window(&mut r.clone(), (0, w), (0, h), -7).unwrap();
        let edge = shifted_window(&mut r.clone(), (70, 80), (0, h), -7).unwrap();
        assert_eq!(
            edge.data,
            neg.crop(70, 0, 10, h).data,
            "right edge clamps too"
        );
    }

    #[test]
    fn flipped_windows_mirror_the_view() {
        let mut p = scene(23, 5, 4);
        let whole = p.flip_x();
        let mut f = Flipped(&mut p);
        assert_eq!(
            f.window(3, 11, 1, 4).unwrap().data,
            whole.crop(3, 1, 8, 3).data
        );
    }
}
