//! What `infer` is asked to do, and the checks that a job fits together before any expensive work.

use crate::error::{Error, OutputKind, OutputProblem, Param, ParamProblem, RangeError, Result};
use crate::ort::Conv3dKernel;
use crate::post::{ScaleChoice, UpscaledPass, WeightedMedian};
use std::path::{Path, PathBuf};

pub use super::plan::{DEFAULT_MARGIN, DEFAULT_TILE};

/// When `infer` feeds whole-scene statistics to the graph's optional stats inputs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum SceneStats {
    /// When the scene runs as more than one tile (whole-image runs stay as they always were).
    #[default]
    Auto,
    /// Always, also for a single tile.
    Always,
    /// Never: every tile is standardised by its own statistics.
    Never,
}

/// How a scene is matched, whatever it is read from and written to: the part of a job that the
/// file runner and the in-memory binding share.
#[derive(Debug, Clone)]
pub struct Settings {
    /// Requested search range; `None` takes the model's.
    pub range: (Option<f32>, Option<f32>),
    /// Interior tile side; 0 for one tile over the whole scene.
    pub tile: usize,
    /// Context margin.
    pub margin: usize,
    /// When to standardise tiles by whole-scene statistics.
    pub scene_stats: SceneStats,
    /// Edge-aware post-filter of each tile's disparity (radius 0: none). It runs on the tile
    /// with its context margin, so tiles agree with a whole-image run when the margin is at
    /// least the radius.
    pub post: WeightedMedian,
    /// Input scales the core runs at, fused per tile (see [`crate::post::fusion`]).
    pub scales: ScaleChoice,
    /// How the upscaled runs compute their answer.
    pub upscaled: UpscaledPass,
    /// Show a progress bar on stderr (only drawn when stderr is a terminal).
    pub progress: bool,
}

impl Default for Settings {
    /// `cbem-run infer`'s defaults.
    fn default() -> Self {
        Settings {
            range: (None, None),
            tile: DEFAULT_TILE,
            margin: DEFAULT_MARGIN,
            scene_stats: SceneStats::Auto,
            post: WeightedMedian::DEFAULT,
            scales: ScaleChoice::Auto,
            upscaled: UpscaledPass::Full,
            progress: false,
        }
    }
}

/// What `infer` is asked to do: which files, and [`Settings`].
#[derive(Debug, Clone)]
pub struct Job {
    /// Model folder.
    pub model: PathBuf,
    /// Left view.
    pub left: PathBuf,
    /// Right view.
    pub right: PathBuf,
    /// Disparity output.
    pub out: PathBuf,
    /// Error-score output: CBEM's probability of an error > 1 px when the model has a CBEM graph,
    /// else the model's sigma in pixels.
    pub score: Option<PathBuf>,
    /// Right-view disparity output.
    pub right_out: Option<PathBuf>,
    /// Left-right consistency mask output.
    pub lr_mask: Option<PathBuf>,
    /// Colour preview output.
    pub preview: Option<PathBuf>,
    /// How the scene is matched.
    pub settings: Settings,
    /// Which kernel runs the 3-D convolutions (a load-time choice: [`crate::infer::infer`]
    /// loads the model with it; a loaded [`crate::infer::Matcher`] keeps its own).
    pub conv3d: Conv3dKernel,
}

impl Job {
    /// Whether the right view's disparity is needed (for its output or the LR mask).
    pub fn two_way(&self) -> bool {
        self.right_out.is_some() || self.lr_mask.is_some()
    }

    /// Fails unless every output can be written: its folder exists, it is no folder itself, no two
    /// outputs name the same file and none overwrites an input.
    pub fn check_outputs(&self) -> Result<()> {
        let mut names: Vec<(&Path, OutputKind)> = vec![(&self.out, OutputKind::Disparity)];
        for (p, kind) in [
            (&self.score, OutputKind::Score),
            (&self.right_out, OutputKind::RightDisparity),
            (&self.lr_mask, OutputKind::LrMask),
            (&self.preview, OutputKind::Preview),
        ] {
            if let Some(p) = p {
                names.push((p, kind));
            }
        }
        for (i, &(p, kind)) in names.iter().enumerate() {
            check_output_parent(p, kind)?;
            let problem = if let Some(&(_, other)) = names[..i].iter().find(|(q, _)| *q == p) {
                OutputProblem::SameFileAs(other)
            } else if p == self.left.as_path() || p == self.right.as_path() {
                OutputProblem::OverwritesInput
            } else {
                continue;
            };
            return Err(Error::Output {
                output: kind,
                path: p.to_path_buf(),
                problem,
            });
        }
        Ok(())
    }
}

/// Fails before any expensive work when an output cannot possibly be written.
pub fn check_output_parent(path: &Path, output: OutputKind) -> Result<()> {
    let parent = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let problem = if !parent.is_dir() {
        OutputProblem::MissingFolder(parent.to_path_buf())
    } else if path.is_dir() {
        OutputProblem::IsFolder
    } else if let Some(kind) = cbem_core::fsutil::not_regular(path) {
        OutputProblem::NotRegular(kind)
    } else {
        return Ok(());
    };
    Err(Error::Output {
        output,
        path: path.to_path_buf(),
        problem,
    })
}

/// Fails unless a `width` x `height` scene and the tile side fit the model's minimum size.
pub fn check_scene(
    (width, height): (usize, usize),
    tile: usize,
    model: &Path,
    min: usize,
) -> Result<()> {
    if width < min || height < min {
        return Err(Error::InputTooSmall {
            width,
            height,
            model: model.to_path_buf(),
            min,
        });
    }
    if tile != 0 && tile < min {
        return Err(Error::Param {
            param: Param::Tile,
            problem: ParamProblem::BelowModelMinimum { got: tile, min },
        });
    }
    Ok(())
}

/// Resolves a requested range against the model's and returns (range, shift).
///
/// The model searches [mmin, mmax). A range [a, b) no wider than that is searched by shifting the
/// right view by c = round(centre(a, b) - centre(mmin, mmax)) pixels (the model then sees
/// x_r' = x_r + c, so it finds d - c) and adding c to the output; no retraining and no graph change.
/// Because c is rounded to whole pixels, the model actually covers [mmin + c, mmax + c), which
/// contains [a, b) whenever b - a <= mmax - mmin - 1; an exactly model-wide range needs an integral
/// centre offset. Values outside [a, b) are kept (not clipped): they are the model's answer.
pub fn resolve_range(
    model: (f32, f32),
    want: (Option<f32>, Option<f32>),
) -> Result<((f32, f32), i64)> {
    let (mmin, mmax) = model;
    let (a, b) = match want {
        (None, None) => return Ok(((mmin, mmax), 0)),
        (Some(a), Some(b)) => (a, b),
        (Some(a), None) => (a, a + (mmax - mmin)),
        (None, Some(b)) => (b - (mmax - mmin), b),
    };
    if !(a.is_finite() && b.is_finite()) || a >= b {
        return Err(Error::Range(RangeError::Empty { range: (a, b) }));
    }
    if b - a > mmax - mmin {
        return Err(Error::Range(RangeError::TooWide {
            range: (a, b),
            model,
        }));
    }
    let c = ((a + b) / 2.0 - (mmin + mmax) / 2.0).round() as i64;
    if a < mmin + c as f32 || b > mmax + c as f32 {
        return Err(Error::Range(RangeError::Unaligned {
            range: (a, b),
            model,
            shift: c,
        }));
    }
    Ok(((a, b), c))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn range_resolution_shifts_by_the_centre_difference() {
        let m = (-32.0, 32.0);
        assert_eq!(resolve_range(m, (None, None)).unwrap(), ((-32.0, 32.0), 0));
        assert_eq!(
            resolve_range(m, (Some(0.0), Some(48.0))).unwrap(),
            ((0.0, 48.0), 24)
        );
        assert_eq!(resolve_range(m, (Some(-80.0), Some(-20.0))).unwrap().1, -50);
        assert_eq!(
            resolve_range(m, (Some(10.0), None)).unwrap(),
            ((10.0, 74.0), 42)
        );
        let e = resolve_range(m, (Some(-40.0), Some(40.0)))
            .unwrap_err()
            .to_string();
        assert!(e.contains("at most 64 px"), "{e}");
        let e = resolve_range(m, (Some(5.0), Some(5.0)))
            .unwrap_err()
            .to_string();
        assert!(e.contains("empty"), "{e}");
        // 64 px wide with a half-pixel centre cannot be covered after rounding.
        assert!(resolve_range(m, (Some(0.5), Some(64.5))).is_err());
    }
}
