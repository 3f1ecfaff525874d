//! The input scales the core runs at: 1 to 4 in quarter steps (docs/DESIGN.md §8).
//!
//! Integer scales were the first ones; a fractional one runs the core on fewer pixels (1.75:
//! 3.06x the input's instead of 4x) and on the measured sets keeps what the 2x run adds.

use serde::{Serialize, Serializer};

/// Quarters per unit: the grid of scales the runner accepts.
const QUARTERS: u32 = 4;

/// One input scale of the core's runs, a multiple of 1/4 from 1 to 4.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Scale(u8);

impl Scale {
    /// The views as given.
    pub const ONE: Scale = Scale(4);
    /// The views upsampled 2x.
    pub const TWO: Scale = Scale(8);
    /// The views upsampled 1.5x.
    pub const THREE_HALVES: Scale = Scale(6);
    /// The views upsampled 1.75x: the default's upscaled run (see `ScaleChoice::Auto`).
    pub const SEVEN_QUARTERS: Scale = Scale(7);
    /// The largest scale accepted.
    pub const MAX: Scale = Scale(16);

    /// The scale as a number.
    pub fn factor(self) -> f32 {
        self.0 as f32 / QUARTERS as f32
    }

    /// The scale when it is a whole number.
    pub fn integer(self) -> Option<usize> {
        (u32::from(self.0) % QUARTERS == 0).then_some(usize::from(self.0) / QUARTERS as usize)
    }

    /// Whether this is the views as given.
    pub fn is_one(self) -> bool {
        self == Scale::ONE
    }

    /// The number of samples an axis of `n` samples has at this scale: n times the scale,
    /// rounded half up (exact for whole scales).
    pub fn size(self, n: usize) -> usize {
        (n * usize::from(self.0) + QUARTERS as usize / 2) / QUARTERS as usize
    }
}

impl std::fmt::Display for Scale {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.integer() {
            Some(k) => write!(f, "{k}"),
            None => write!(f, "{}", self.factor()),
        }
    }
}

impl std::str::FromStr for Scale {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        let bad = || format!("scale {s:?} is not a multiple of 0.25 from 1 to 4");
        let v: f64 = s.trim().parse().map_err(|_| bad())?;
        let q = v * f64::from(QUARTERS);
        if !(q.is_finite() && q.fract() == 0.0) {
            return Err(bad());
        }
        let q = q as i64;
        if q < i64::from(Scale::ONE.0) || q > i64::from(Scale::MAX.0) {
            return Err(bad());
        }
        Ok(Scale(q as u8))
    }
}

/// Written as a JSON number: whole scales as integers (as reports have always shown them).
impl Serialize for Scale {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        match self.integer() {
            Some(k) => s.serialize_u64(k as u64),
            None => s.serialize_f32(self.factor()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scales_parse_print_and_size_on_the_quarter_grid() {
        for (text, q, shown) in [
            ("1", 4, "1"),
            ("2", 8, "2"),
            ("1.5", 6, "1.5"),
            (" 1.25", 5, "1.25"),
        ] {
            let s: Scale = text.parse().unwrap();
            assert_eq!(s, Scale(q));
            assert_eq!(s.to_string(), shown);
        }
        for bad in ["0", "0.75", "1.3", "4.25", "x", "", "NaN", "inf", "-1"] {
            assert!(bad.parse::<Scale>().is_err(), "{bad:?} parsed");
        }
        assert_eq!(Scale::TWO.integer(), Some(2));
        assert_eq!(Scale::THREE_HALVES.integer(), None);
        assert_eq!(Scale::TWO.size(513), 1026);
        // 1.5 x 513 = 769.5: rounded up
        assert_eq!(Scale::THREE_HALVES.size(513), 770);
        assert_eq!(Scale::THREE_HALVES.size(512), 768);
        assert_eq!(
            serde_json::to_string(&[Scale::ONE, Scale::THREE_HALVES]).unwrap(),
            "[1,1.5]"
        );
    }
}
