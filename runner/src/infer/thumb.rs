//! The preview of a scene, gathered tile by tile at a subsampled size so that its buffer is
//! bounded whatever the scene.

use crate::error::Result;
use crate::preview;
use cbem_core::contract::INVALID_DISP;
use cbem_core::plane::Plane;
use std::path::Path;

/// Longest side of the preview PNG; larger scenes are subsampled by an integer factor so the
/// preview costs the same memory for every scene.
pub const PREVIEW_MAX: usize = 2048;

/// The subsampled disparity (and score) of the scene so far.
pub struct Thumb {
    factor: usize,
    width: usize,
    height: usize,
    disp: Vec<f32>,
    /// Empty unless the preview shows the score beside the disparity.
    score: Vec<f32>,
}

impl Thumb {
    /// A thumbnail of a `w` x `h` scene; it holds nothing unless `preview`, and a score only
    /// `with_score`.
    pub fn new(w: usize, h: usize, preview: bool, with_score: bool) -> Thumb {
        let factor = w.max(h).div_ceil(PREVIEW_MAX).max(1);
        let (width, height) = (w.div_ceil(factor), h.div_ceil(factor));
        debug_assert!(width.max(height) <= PREVIEW_MAX);
        // Allocated only when asked for, and at most PREVIEW_MAX squared whatever the scene.
        let disp = if preview {
            vec![INVALID_DISP; width * height]
        } else {
            Vec::new()
        };
        let score = if preview && with_score {
            vec![0.0; width * height]
        } else {
            Vec::new()
        };
        Thumb {
            factor,
            width,
            height,
            disp,
            score,
        }
    }

    /// Takes the subsampled pixels of one finished tile over columns [x0, x1) and rows [y0, y1).
    pub fn add(
        &mut self,
        (x0, x1): (usize, usize),
        (y0, y1): (usize, usize),
        disp: &Plane,
        score: &Plane,
    ) {
        if self.disp.is_empty() {
            return;
        }
        let (factor, tw) = (self.factor, x1 - x0);
        for y in (y0..y1).filter(|y| y % factor == 0) {
            let row = &disp.data[(y - y0) * tw..(y - y0 + 1) * tw];
            let srow = &score.data[(y - y0) * tw..(y - y0 + 1) * tw];
            let at = (y / factor) * self.width;
            for x in (x0.next_multiple_of(factor)..x1).step_by(factor) {
                self.disp[at + x / factor] = row[x - x0];
                if !self.score.is_empty() {
                    self.score[at + x / factor] = srow[x - x0];
                }
            }
        }
    }

    /// Writes the preview PNG. The colours span the disparities found (`found`; not the searched
    /// `range`, which would leave a scene of small disparities in one flat colour) and the
    /// legend shows that span. A CBEM score is a probability shown over [0, 1]; sigma is in
    /// pixels, shown up to its 99th percentile.
    pub fn write(
        self,
        path: &Path,
        found: Option<(f32, f32)>,
        range: (f32, f32),
        score_is_cbem: bool,
    ) -> Result<()> {
        let plane = Plane {
            width: self.width,
            height: self.height,
            data: self.disp,
        };
        let range = match found {
            Some((lo, hi)) if hi > lo => (lo, hi),
            _ => range,
        };
        if self.score.is_empty() {
            return preview::write(path, &plane, range.0, range.1);
        }
        let smax = if score_is_cbem {
            1.0
        } else {
            let mut v: Vec<f32> = self
                .score
                .iter()
                .copied()
                .filter(|v| v.is_finite())
                .collect();
            v.sort_by(f32::total_cmp);
            v.get(v.len() * 99 / 100).copied().unwrap_or(1.0).max(1e-3)
        };
        let score = Plane {
            width: self.width,
            height: self.height,
            data: self.score,
        };
        preview::write_with_score(path, &plane, range.0, range.1, &score, smax)
    }
}
