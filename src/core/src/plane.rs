//! The single-band f32 image every stage of the pipeline passes around.

/// A single-band f32 image, row-major.
#[derive(Clone, Debug, PartialEq)]
pub struct Plane {
    /// Columns.
    pub width: usize,
    /// Rows.
    pub height: usize,
    /// `width * height` values, row after row.
    pub data: Vec<f32>,
}

impl Plane {
    /// Wraps `data`; panics if its length is not `width * height` (a programming error).
    pub fn new(width: usize, height: usize, data: Vec<f32>) -> Self {
        assert_eq!(
            data.len(),
            width * height,
            "Plane::new: data length does not match size"
        );
        Plane {
            width,
            height,
            data,
        }
    }

    /// A plane with every value set to `value`.
    pub fn filled(width: usize, height: usize, value: f32) -> Self {
        Plane {
            width,
            height,
            data: vec![value; width * height],
        }
    }

    /// The value at column `x`, row `y`; panics outside the plane.
    #[inline]
    pub fn get(&self, x: usize, y: usize) -> f32 {
        assert!(
            x < self.width && y < self.height,
            "Plane::get({x},{y}) outside the plane"
        );
        self.data[y * self.width + x]
    }

    /// The `w` x `h` window whose top-left corner is (`x0`, `y0`); panics if it does not fit.
    pub fn crop(&self, x0: usize, y0: usize, w: usize, h: usize) -> Plane {
        assert!(
            x0 + w <= self.width && y0 + h <= self.height,
            "Plane::crop outside the plane"
        );
        let mut data = Vec::with_capacity(w * h);
        for y in y0..y0 + h {
            let row = y * self.width;
            data.extend_from_slice(&self.data[row + x0..row + x0 + w]);
        }
        Plane {
            width: w,
            height: h,
            data,
        }
    }

    /// The horizontal mirror image (column x becomes width-1-x).
    pub fn flip_x(&self) -> Plane {
        let mut data = Vec::with_capacity(self.data.len());
        for row in self.data.chunks_exact(self.width.max(1)) {
            data.extend(row.iter().rev());
        }
        Plane {
            width: self.width,
            height: self.height,
            data,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plane_helpers() {
        let p = Plane::new(3, 2, vec![0., 1., 2., 3., 4., 5.]);
        assert_eq!(p.get(2, 1), 5.0);
        assert_eq!(p.crop(1, 0, 2, 2).data, vec![1., 2., 4., 5.]);
        assert_eq!(p.flip_x().data, vec![2., 1., 0., 5., 4., 3.]);
        assert_eq!(p.flip_x().flip_x(), p);
        assert_eq!(Plane::filled(2, 2, 7.0).data, vec![7.0; 4]);
    }
}
