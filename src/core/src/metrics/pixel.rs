//! Which ground-truth pixels count and what one prediction's error is: the definitions of
//! docs/DESIGN.md §2 that every metric shares.

/// The ground-truth invalid marker (US3D).
const INVALID: f32 = crate::contract::INVALID_DISP;

/// True where a ground-truth value counts: finite, not -999, and inside [dmin, dmax).
#[inline]
pub fn gt_valid(gt: f32, dmin: f32, dmax: f32) -> bool {
    gt.is_finite() && gt != INVALID && gt >= dmin && gt < dmax
}

/// Absolute error of one prediction. A non-finite prediction is a failure of the model, not
/// missing data, so it is counted, with its error capped at the width of the evaluated range
/// (an infinite value would make EPE meaningless for the whole set).
#[inline]
pub(crate) fn pixel_error(pred: f32, gt: f32, cap: f64) -> f64 {
    if pred.is_finite() {
        (pred as f64 - gt as f64).abs()
    } else {
        cap
    }
}

/// The error a non-finite prediction counts with: the width of the evaluated range.
pub(crate) fn cap(dmin: f32, dmax: f32) -> f64 {
    (dmax as f64 - dmin as f64).abs()
}

#[cfg(test)]
mod tests {
    use super::*;

    const NAN: f32 = f32::NAN;

    #[test]
    fn validity() {
        assert!(gt_valid(0.0, -10.0, 10.0));
        assert!(gt_valid(-10.0, -10.0, 10.0));
        assert!(!gt_valid(10.0, -10.0, 10.0));
        assert!(!gt_valid(-999.0, -1000.0, 10.0));
        assert!(!gt_valid(NAN, -10.0, 10.0));
        assert!(!gt_valid(f32::INFINITY, -10.0, f32::INFINITY));
    }
}
