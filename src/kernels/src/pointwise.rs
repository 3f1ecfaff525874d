//! ReLU and MSE loss as single-pass, multi-threaded custom ops. In candle 0.11.1 a ReLU
//! backward costs four full-tensor passes (zeros, compare, cast, multiply) and an MSE loss six
//! (sub, sqr, mean and their backward); at 2x32x256x256 each pass is several ms, which
//! outweighs the convolutions of a small net once those are fast.

use candle_core::{
    backend::BackendStorage, bail, CpuStorage, CustomOp1, CustomOp2, CustomOp3, Layout, Result,
    Shape, Tensor,
};
use rayon::prelude::*;

/// Elements per parallel chunk: big enough to amortise scheduling, small enough to balance.
const CHUNK: usize = 1 << 16;

fn contiguous<'a, T>(v: &'a [T], l: &Layout, what: &str) -> Result<&'a [T]> {
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&v[a..b]),
        None => bail!("cbem-kernels: {what} must be contiguous"),
    }
}

/// `max(x, 0)`, differentiable (gradient passes where the output is positive).
pub fn relu(x: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op1(Relu)
}

/// `mean((y - t)^2)` as a scalar, differentiable in both arguments.
pub fn mse_loss(y: &Tensor, t: &Tensor) -> Result<Tensor> {
    if y.shape() != t.shape() {
        bail!(
            "cbem-kernels: mse_loss shapes differ: {:?} vs {:?}",
            y.shape(),
            t.shape()
        )
    }
    y.contiguous()?.apply_op2(&t.contiguous()?, Mse)
}

/// `v = max(v, 0)` in place, in parallel.
pub(crate) fn relu_in_place<T: Copy + Send + Sync + PartialOrd + Default>(v: &mut [T]) {
    let z = T::default();
    v.par_chunks_mut(CHUNK).for_each(|c| {
        for x in c {
            // Same rule as the out-of-place op (NaN maps to 0).
            *x = if *x > z { *x } else { z };
        }
    });
}

/// `g * (res > 0)`: the gradient through a ReLU whose output was `res`.
pub(crate) fn relu_grad(g: &Tensor, res: &Tensor) -> Result<Tensor> {
    g.contiguous()?.apply_op2(&res.contiguous()?, ReluGrad)
}

struct Relu;

impl CustomOp1 for Relu {
    fn name(&self) -> &'static str {
        "cbem-relu"
    }
    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        fn go<T: Copy + Send + Sync + PartialOrd + Default>(v: &[T]) -> Vec<T> {
            let z = T::default();
            let mut out = vec![z; v.len()];
            out.par_chunks_mut(CHUNK)
                .zip(v.par_chunks(CHUNK))
                .for_each(|(o, i)| {
                    for (o, &i) in o.iter_mut().zip(i) {
                        *o = if i > z { i } else { z };
                    }
                });
            out
        }
        let st = match s {
            CpuStorage::F32(v) => CpuStorage::F32(go(contiguous(v, l, "relu input")?)),
            CpuStorage::F64(v) => CpuStorage::F64(go(contiguous(v, l, "relu input")?)),
            s => bail!("cbem-kernels: relu supports f32/f64, got {:?}", s.dtype()),
        };
        Ok((st, l.shape().clone()))
    }
    fn bwd(&self, _arg: &Tensor, res: &Tensor, g: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(relu_grad(g, res)?))
    }
}

/// `g * (res > 0)`; linear in `g`, so its own gradient is the same mask.
struct ReluGrad;

impl CustomOp2 for ReluGrad {
    fn name(&self) -> &'static str {
        "cbem-relu-grad"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        fn go<T: Copy + Send + Sync + PartialOrd + Default>(g: &[T], r: &[T]) -> Vec<T> {
            let z = T::default();
            let mut out = vec![z; g.len()];
            out.par_chunks_mut(CHUNK)
                .zip(g.par_chunks(CHUNK).zip(r.par_chunks(CHUNK)))
                .for_each(|(o, (g, r))| {
                    for ((o, &g), &r) in o.iter_mut().zip(g).zip(r) {
                        *o = if r > z { g } else { z };
                    }
                });
            out
        }
        let st = match (s1, s2) {
            (CpuStorage::F32(g), CpuStorage::F32(r)) => CpuStorage::F32(go(
                contiguous(g, l1, "grad")?,
                contiguous(r, l2, "relu output")?,
            )),
            (CpuStorage::F64(g), CpuStorage::F64(r)) => CpuStorage::F64(go(
                contiguous(g, l1, "grad")?,
                contiguous(r, l2, "relu output")?,
            )),
            _ => bail!("cbem-kernels: relu grad needs matching f32/f64 tensors"),
        };
        Ok((st, l1.shape().clone()))
    }
    fn bwd(
        &self,
        _g: &Tensor,
        res: &Tensor,
        _out: &Tensor,
        gg: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        Ok((Some(relu_grad(gg, res)?), None))
    }
}

struct Mse;

impl CustomOp2 for Mse {
    fn name(&self) -> &'static str {
        "cbem-mse"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        // Fixed chunks summed in order in f64: deterministic and accurate for f32 inputs.
        fn go<T: Copy + Send + Sync + Into<f64>>(y: &[T], t: &[T]) -> f64 {
            let parts: Vec<f64> = y
                .par_chunks(CHUNK)
                .zip(t.par_chunks(CHUNK))
                .map(|(y, t)| {
                    y.iter()
                        .zip(t)
                        .map(|(&a, &b)| {
                            let d = a.into() - b.into();
                            d * d
                        })
                        .sum::<f64>()
                })
                .collect();
            parts.iter().sum::<f64>() / y.len().max(1) as f64
        }
        let st = match (s1, s2) {
            (CpuStorage::F32(y), CpuStorage::F32(t)) => CpuStorage::F32(vec![go(
                contiguous(y, l1, "mse input")?,
                contiguous(t, l2, "mse target")?,
            ) as f32]),
            (CpuStorage::F64(y), CpuStorage::F64(t)) => CpuStorage::F64(vec![go(
                contiguous(y, l1, "mse input")?,
                contiguous(t, l2, "mse target")?,
            )]),
            _ => bail!("cbem-kernels: mse_loss needs matching f32/f64 tensors"),
        };
        Ok((st, Shape::from(())))
    }
    fn bwd(
        &self,
        y: &Tensor,
        t: &Tensor,
        _res: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let dy = y.apply_op3(t, &g.contiguous()?, MseGrad)?;
        let dt = if t.track_op() { Some(dy.neg()?) } else { None };
        Ok((Some(dy), dt))
    }
}

/// `2 g (y - t) / n` for the scalar upstream gradient `g`.
struct MseGrad;

impl CustomOp3 for MseGrad {
    fn name(&self) -> &'static str {
        "cbem-mse-grad"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        fn go<T>(y: &[T], t: &[T], g: T) -> Vec<T>
        where
            T: Copy + Send + Sync + Default + std::ops::Sub<Output = T> + std::ops::Mul<Output = T>,
        {
            let mut out = vec![T::default(); y.len()];
            out.par_chunks_mut(CHUNK)
                .zip(y.par_chunks(CHUNK).zip(t.par_chunks(CHUNK)))
                .for_each(|(o, (y, t))| {
                    for ((o, &a), &b) in o.iter_mut().zip(y).zip(t) {
                        *o = (a - b) * g;
                    }
                });
            out
        }
        let n = l1.shape().elem_count().max(1) as f64;
        let st = match (s1, s2, s3) {
            (CpuStorage::F32(y), CpuStorage::F32(t), CpuStorage::F32(g)) => {
                let g = contiguous(g, l3, "grad")?[0] * (2.0 / n) as f32;
                CpuStorage::F32(go(
                    contiguous(y, l1, "input")?,
                    contiguous(t, l2, "target")?,
                    g,
                ))
            }
            (CpuStorage::F64(y), CpuStorage::F64(t), CpuStorage::F64(g)) => {
                let g = contiguous(g, l3, "grad")?[0] * (2.0 / n);
                CpuStorage::F64(go(
                    contiguous(y, l1, "input")?,
                    contiguous(t, l2, "target")?,
                    g,
                ))
            }
            _ => bail!("cbem-kernels: mse grad needs matching f32/f64 tensors"),
        };
        Ok((st, l1.shape().clone()))
    }
    fn bwd(
        &self,
        y: &Tensor,
        t: &Tensor,
        g: &Tensor,
        _res: &Tensor,
        gg: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        // out = 2 g (y - t) / n: plain candle ops suffice for this rarely used second order.
        let k = 2.0 / y.elem_count().max(1) as f64;
        let dy = gg.broadcast_mul(g)?.affine(k, 0.0)?;
        let dg = (gg * (y - t)?)?.sum_all()?.affine(k, 0.0)?;
        let dt = dy.neg()?;
        Ok((Some(dy), Some(dt), Some(dg.reshape(g.shape())?)))
    }
}
