//! The CLI's wording of library errors: the same sentences with the user's flag names.

use crate::error::{Error, Naming, OutputKind, Param, RangeError};

/// Names everything by the flag that sets it.
pub struct Flags;

impl Naming for Flags {
    fn param(&self, p: Param) -> &'static str {
        match p {
            Param::Tile => "--tile",
            Param::FilterRadius => "--wmf-radius",
            Param::FilterSigma => "--wmf-sigma",
            Param::LrSupport => "--lr-fill",
            Param::Threads => "--threads",
            Param::Scales => "--scales",
        }
    }

    fn output(&self, o: OutputKind) -> &'static str {
        match o {
            OutputKind::Disparity => "--out",
            OutputKind::Score => "--score",
            OutputKind::RightDisparity => "--right-out",
            OutputKind::LrMask => "--lr-mask",
            OutputKind::Preview => "--preview",
            OutputKind::Report => "--report",
        }
    }

    fn explicit_library(&self) -> &'static str {
        "--ort-lib"
    }

    fn ort_hint(&self) -> &'static str {
        "run scripts/setup-ort.sh or pass --ort-lib PATH"
    }

    fn range_hint(&self, e: &RangeError) -> Option<&'static str> {
        match e {
            RangeError::Empty { .. } => Some("--min-disp must be below --max-disp"),
            RangeError::TooWide { .. } => Some("narrow --min-disp/--max-disp"),
            _ => None,
        }
    }

    fn model_choice(&self) -> &'static str {
        "no --model given"
    }
}

/// The one line the CLI prints for `e` (after `error: `).
pub fn message(e: &Error) -> String {
    e.one_line_with(&Flags)
}
