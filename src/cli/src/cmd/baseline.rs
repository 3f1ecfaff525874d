//! `cbem baseline`: the metrics of a constant-disparity prediction, the reference a model's
//! figures are read against, or of another method's saved predictions, with the same
//! definitions as `cbem-run eval` (docs/DESIGN.md §2.3).

use crate::values::FormatArg;
use anyhow::{bail, Context, Result};
use cbem_core::contract::INVALID_DISP;
use cbem_core::dataset::{list_pairs, load_sample};
use cbem_core::io::read_disparity;
use cbem_core::metrics::disparity::HIGHEST_FRACTION;
use cbem_core::metrics::raised::RAISED_PX;
use cbem_core::metrics::{DispStats, EvalReport};
use clap::Args;
use std::path::{Path, PathBuf};

/// Arguments of `cbem baseline`.
#[derive(Debug, Args)]
pub struct BaselineArgs {
    /// Data folder with ground truth.
    #[arg(long)]
    data: PathBuf,
    /// Its layout.
    #[arg(long, value_enum, default_value_t = FormatArg::Us3d)]
    format: FormatArg,
    /// The constant disparity predicted everywhere.
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    value: f32,
    /// Evaluated range [-dmax, dmax).
    #[arg(long, default_value_t = 1e9)]
    dmax: f32,
    /// Score the predictions in this folder instead of a constant: one float32 disparity per
    /// pair, named `<pair>.tif` (as `cbem-run eval --out-dir` writes them) or
    /// `<pair>_LEFT_DSP.tif`; -999 and non-finite values count as errors of the range's width.
    #[arg(long, value_name = "DIR")]
    pred: Option<PathBuf>,
    /// Print JSON.
    #[arg(long)]
    json: bool,
}

/// The prediction file of pair `name` in `dir`.
fn prediction(dir: &Path, name: &str) -> Result<PathBuf> {
    for f in [format!("{name}.tif"), format!("{name}_LEFT_DSP.tif")] {
        let p = dir.join(f);
        if p.is_file() {
            return Ok(p);
        }
    }
    bail!("{}: no prediction for pair {name}", dir.display())
}

/// Runs `cbem baseline`.
pub fn run(a: BaselineArgs) -> Result<()> {
    let mut report = EvalReport::default();
    let (mut highest, mut raised) = (DispStats::default(), DispStats::default());
    let (lo, hi) = (-a.dmax, a.dmax);
    for p in list_pairs(&a.data, a.format.format())? {
        let s = load_sample(&p)?;
        let gt = s
            .disp
            .with_context(|| format!("{}: no ground truth", p.name))?;
        let pred = match &a.pred {
            None => vec![a.value; gt.data.len()],
            Some(dir) => {
                let f = prediction(dir, &p.name)?;
                let d = read_disparity(&f)?;
                if (d.width, d.height) != (gt.width, gt.height) {
                    bail!(
                        "{}: prediction {}x{}, ground truth {}x{}",
                        f.display(),
                        d.width,
                        d.height,
                        gt.width,
                        gt.height
                    );
                }
                // the no-answer marker is a failure with the capped error, as NaN is
                let nan = |v: f32| if v == INVALID_DISP { f32::NAN } else { v };
                d.data.into_iter().map(nan).collect()
            }
        };
        let mut st = DispStats::default();
        st.accumulate(&pred, &gt.data, lo, hi);
        highest.accumulate_highest(&pred, &gt.data, lo, hi, HIGHEST_FRACTION);
        raised.accumulate_raised(&pred, &gt.data, gt.width, gt.height, lo, hi, RAISED_PX);
        report.pooled.merge(&st);
        report.per_image.push((p.name.clone(), st));
    }
    let what = match &a.pred {
        None => format!("constant disparity {}", a.value),
        Some(d) => format!("predictions in {}", d.display()),
    };
    if a.json {
        let doc = serde_json::json!({
            "what": what,
            "metrics": report,
            "highest": highest,
            "raised": raised,
        });
        println!("{}", serde_json::to_string_pretty(&doc)?);
    } else {
        println!("{what} on {}:", a.data.display());
        print!("{}", report.table());
        println!(
            "highest 5 % of each image: EPE {:.3}; more than {RAISED_PX} px above the local ground ({} pixels): EPE {:.3}, D1 {:.2} %",
            highest.epe(),
            raised.count,
            raised.epe(),
            100.0 * raised.d1()
        );
    }
    Ok(())
}
