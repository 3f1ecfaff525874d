//! The schedule overrides that `train` and `train-cbem` share.

use clap::Args;

/// `--steps`, `--epoch-steps`, `--crop`, `--batch`, `--lr`, `--seed`, `--stop-after`.
#[derive(Debug, Args)]
pub struct ScheduleArgs {
    /// Override the preset's number of steps.
    #[arg(long)]
    pub steps: Option<usize>,
    /// Override the steps per epoch (validation + checkpoint interval).
    #[arg(long)]
    pub epoch_steps: Option<usize>,
    /// Override the crop size.
    #[arg(long)]
    pub crop: Option<usize>,
    /// Override the batch size.
    #[arg(long)]
    pub batch: Option<usize>,
    /// Override the (peak) learning rate.
    #[arg(long)]
    pub lr: Option<f64>,
    /// Override the seed.
    #[arg(long)]
    pub seed: Option<u64>,
    /// Stop at the first checkpoint once this many steps are done (continue with --resume).
    #[arg(long)]
    pub stop_after: Option<usize>,
}

/// The fields of a schedule that [`ScheduleArgs`] can override.
pub struct Fields<'a> {
    /// Total steps.
    pub steps: &'a mut usize,
    /// Steps per epoch (at least 1).
    pub steps_per_epoch: &'a mut usize,
    /// Crop side.
    pub crop: &'a mut usize,
    /// Batch size (at least 1).
    pub batch: &'a mut usize,
    /// Learning rate.
    pub lr: &'a mut f64,
    /// Seed.
    pub seed: &'a mut u64,
}

impl ScheduleArgs {
    /// Writes the given overrides into `f`.
    pub fn apply(&self, f: Fields<'_>) {
        if let Some(v) = self.steps {
            *f.steps = v;
        }
        if let Some(v) = self.epoch_steps {
            *f.steps_per_epoch = v.max(1);
        }
        if let Some(v) = self.crop {
            *f.crop = v;
        }
        if let Some(v) = self.batch {
            *f.batch = v.max(1);
        }
        if let Some(v) = self.lr {
            *f.lr = v;
        }
        if let Some(v) = self.seed {
            *f.seed = v;
        }
    }
}
