//! Typed configurations with named presets. The resolved configuration is saved with every
//! checkpoint and export, so a run can always be reproduced or resumed from its folder alone.

use crate::error::{Error, Result};
use serde::{Deserialize, Serialize};

/// The names [`ModelConfig::preset`] knows, for messages.
pub const PRESETS: &str = "tiny, tiny3, small, paper, small1 or paper1";

/// Architecture of the core model.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct ModelConfig {
    /// Preset this configuration came from.
    pub preset: String,
    /// Encoder widths at 1/2, 1/4, 1/8 and 1/16 resolution.
    pub feat_channels: [usize; 4],
    /// Groups of the group-wise correlation volume.
    pub groups: usize,
    /// Channels of the concatenation features of each view.
    pub concat_channels: usize,
    /// Width of the 3-D aggregation network.
    pub agg_channels: usize,
    /// Number of 3x3x3 residual blocks in the aggregation.
    pub agg_blocks: usize,
    /// Largest |disparity| searched, in full-resolution pixels: the range is [-dmax, dmax).
    pub dmax: f32,
    /// Stages of the cascade: 1 (stage 1 at 1/8 only, the original model) or 3 (plus the
    /// refinement stages at 1/4 and 1/2). Absent in older config files, which means 1; not
    /// written when 1, so single-stage configurations serialise exactly as before.
    #[serde(default = "one", skip_serializing_if = "is_one")]
    pub stages: usize,
    /// The refinement stages, coarse to fine (1/4, then 1/2): `stages - 1` entries.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub refine: Vec<RefineConfig>,
    /// Width of the full-resolution refinement after the last stage (a 2-D hourglass over the
    /// upsampled disparity and the left image that adds a residual), or absent for none. Absent in
    /// older configuration files and not written when absent.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub full_refine: Option<usize>,
}

fn one() -> usize {
    1
}

fn is_one(v: &usize) -> bool {
    *v == 1
}

/// One refinement stage of the cascade (docs/DESIGN.md §3): a per-pixel range around the previous stage's
/// estimate, sampled by float hypotheses and scored by a small 3-D network with hourglasses.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct RefineConfig {
    /// Hypotheses per pixel, both ends included (N interior samples + 2).
    pub hypotheses: usize,
    /// Width of the stage's group-correlation feature head.
    pub gwc_channels: usize,
    /// Groups of the group-wise correlation.
    pub groups: usize,
    /// Channels of the concatenation features of each view.
    pub concat_channels: usize,
    /// Width of the 3-D aggregation network.
    pub agg_channels: usize,
    /// Number of 3-D hourglasses in the aggregation.
    pub hourglasses: usize,
    /// Radius of the neighbourhood over which the stage's range takes the previous estimate's
    /// minimum and maximum (docs/DESIGN.md §3); 0, the default, keeps each pixel's own range.
    /// Absent in older configuration files and not written when 0.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub range_pool: usize,
}

fn is_zero(v: &usize) -> bool {
    *v == 0
}

impl RefineConfig {
    fn new(
        hypotheses: usize,
        gwc_channels: usize,
        groups: usize,
        concat_channels: usize,
        agg_channels: usize,
        hourglasses: usize,
    ) -> Self {
        RefineConfig {
            hypotheses,
            gwc_channels,
            groups,
            concat_channels,
            agg_channels,
            hourglasses,
            range_pool: 0,
        }
    }
}

impl ModelConfig {
    /// Downsampling factor of stage 1 (the coarse cost volume).
    pub const STAGE1_SCALE: usize = 8;
    /// H and W are padded internally to a multiple of this.
    pub const SIZE_MULTIPLE: usize = cbem_core::contract::CORE_SIZE_MULTIPLE;
    /// Negative slope of the LeakyReLU activations.
    pub const LEAKY: f32 = 0.1;

    /// A named preset: `tiny` (stage 1 only: the quick start and CI), `tiny3` (its cascade, for
    /// tests), `small` (the CPU default) and `paper` (docs/DESIGN.md §3 widths), both three-stage cascades
    /// with refinement stages at 1/4 and 1/2; `small1` / `paper1` are their stage 1 alone.
    pub fn preset(name: &str) -> Result<Self> {
        // `small` and `paper` are the paper's core model: the cascade over the stage-1 preset of
        // the same widths (`small1`, `paper1`). `tiny` stays single-stage so the quick start and
        // CI train in seconds; `tiny3` is its cascade, used by the tests.
        if name == "small" || name == "paper" {
            let mut c = Self::preset(&format!("{name}1"))?;
            c.preset = name.into();
            return Ok(c.with_cascade(name));
        }
        if name == "tiny3" {
            let mut c = Self::preset("tiny")?;
            c.preset = name.into();
            return Ok(c.with_cascade("tiny"));
        }
        let c = match name {
            "tiny" => ModelConfig {
                preset: name.into(),
                feat_channels: [8, 16, 24, 32],
                groups: 8,
                concat_channels: 4,
                agg_channels: 12,
                agg_blocks: 1,
                dmax: 32.0,
                stages: 1,
                refine: vec![],
                full_refine: None,
            },
            "small1" => ModelConfig {
                preset: name.into(),
                feat_channels: [16, 32, 48, 64],
                groups: 16,
                concat_channels: 8,
                agg_channels: 16,
                agg_blocks: 2,
                dmax: 64.0,
                stages: 1,
                refine: vec![],
                full_refine: None,
            },
            "paper1" => ModelConfig {
                preset: name.into(),
                feat_channels: [64, 128, 192, 256],
                // CFNet's 40 groups split 320 channels; 32 groups of 6 fit our 192.
                groups: 32,
                concat_channels: 12,
                agg_channels: 32,
                agg_blocks: 2,
                dmax: 128.0,
                stages: 1,
                refine: vec![],
                full_refine: None,
            },
            other => {
                return Err(Error::UnknownPreset {
                    family: "model",
                    name: other.into(),
                    known: PRESETS,
                })
            }
        };
        Ok(c)
    }

    /// This stage-1 configuration with the refinement stages at 1/4 and 1/2 of the named width
    /// family (`tiny`, `small` or `paper`).
    fn with_cascade(mut self, family: &str) -> Self {
        self.stages = 3;
        self.refine = match family {
            // (hypotheses, gwc channels, groups, concat, aggregation width, hourglasses)
            "tiny" => vec![
                RefineConfig::new(8, 16, 8, 4, 8, 1),
                RefineConfig::new(8, 8, 4, 2, 8, 1),
            ],
            "small" => vec![
                RefineConfig::new(12, 32, 16, 8, 16, 1),
                RefineConfig::new(8, 16, 8, 4, 8, 1),
            ],
            // docs/DESIGN.md §3: 16 then 12 hypotheses, 40 / 20 groups, 12 / 6 concat, width 32 / 16.
            _ => vec![
                RefineConfig::new(16, 160, 40, 12, 32, 2),
                RefineConfig::new(12, 80, 20, 6, 16, 2),
            ],
        };
        self
    }

    /// Number of stage-1 hypotheses: one per coarse pixel of the signed range.
    pub fn stage1_hypotheses(&self) -> usize {
        (2.0 * self.dmax / Self::STAGE1_SCALE as f32).round() as usize
    }

    /// Stage-1 hypotheses in coarse pixels: -D/2 .. D/2-1, an integer shift each.
    pub fn stage1_shifts(&self) -> Vec<i64> {
        let d = self.stage1_hypotheses() as i64;
        (0..d).map(|k| k - d / 2).collect()
    }

    /// Checks the configuration for values the model cannot build with.
    pub fn validate(&self) -> Result<()> {
        let c8 = self.feat_channels[2];
        if self.groups == 0 || !c8.is_multiple_of(self.groups) {
            return Err(Error::Config {
                field: "groups",
                reason: format!("{} must divide the 1/8 feature width ({c8})", self.groups),
            });
        }
        if self.stage1_hypotheses() < 2 || self.dmax % Self::STAGE1_SCALE as f32 != 0.0 {
            return Err(Error::Config {
                field: "dmax",
                reason: format!(
                    "{} must be a positive multiple of {}",
                    self.dmax,
                    Self::STAGE1_SCALE
                ),
            });
        }
        if self.stages != 1 && self.stages != 3 {
            return Err(Error::Config {
                field: "stages",
                reason: format!("{} must be 1 or 3", self.stages),
            });
        }
        if self.refine.len() != self.stages - 1 {
            return Err(Error::Config {
                field: "refine",
                reason: format!(
                    "{} stages need {} refinement entries, got {}",
                    self.stages,
                    self.stages - 1,
                    self.refine.len()
                ),
            });
        }
        for (i, r) in self.refine.iter().enumerate() {
            if r.groups == 0 || !r.gwc_channels.is_multiple_of(r.groups) || r.hypotheses < 2 {
                return Err(Error::Config {
                    field: "refine",
                    reason: format!(
                        "stage {}: groups ({}) must divide gwc_channels ({}) and there must be \
                         at least 2 hypotheses ({})",
                        i + 2,
                        r.groups,
                        r.gwc_channels,
                        r.hypotheses
                    ),
                });
            }
        }
        if self.full_refine == Some(0) {
            return Err(Error::Config {
                field: "full_refine",
                reason: "must be a positive width (or absent)".into(),
            });
        }
        Ok(())
    }

    /// Downsampling factor of every stage, coarse to fine (8, then 4 and 2 for the cascade).
    pub fn stage_scales(&self) -> Vec<usize> {
        (0..self.stages).map(|i| Self::STAGE1_SCALE >> i).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_validate_and_unknown_is_an_error() {
        for p in ["tiny", "small", "paper", "tiny3", "small1", "paper1"] {
            ModelConfig::preset(p).unwrap().validate().unwrap();
        }
        assert!(ModelConfig::preset("huge").is_err());
    }

    #[test]
    fn old_configs_load_as_one_stage_and_serialise_unchanged() {
        let c = ModelConfig::preset("tiny").unwrap();
        let json = serde_json::to_string(&c).unwrap();
        assert!(
            !json.contains("stages") && !json.contains("refine"),
            "{json}"
        );
        let back: ModelConfig = serde_json::from_str(&json).unwrap();
        assert_eq!(back.stages, 1);
        assert_eq!(back, c);
        let c3 = ModelConfig::preset("tiny3").unwrap();
        let back3: ModelConfig =
            serde_json::from_str(&serde_json::to_string(&c3).unwrap()).unwrap();
        assert_eq!(back3, c3);
        assert_eq!(c3.stage_scales(), vec![8, 4, 2]);
    }

    #[test]
    fn shifts_cover_the_signed_range() {
        let c = ModelConfig::preset("tiny").unwrap();
        let s = c.stage1_shifts();
        assert_eq!(s.len(), 8);
        assert_eq!(s[0], -4);
        assert_eq!(*s.last().unwrap(), 3);
    }
}
