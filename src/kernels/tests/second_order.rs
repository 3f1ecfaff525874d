//! Gradients of gradients go through the same custom ops. A separate test binary because
//! candle only keeps gradients attached to the graph when `CANDLE_GRAD_DO_NOT_DETACH` is set
//! before the first backward pass of a thread.

use candle_core::{DType, Device, Result, Tensor, Var};
use cbem_kernels::{conv2d, conv3d, Conv2dParams, Conv3dParams};

fn rand(n: usize, seed: u64) -> Vec<f64> {
    let mut s = seed;
    (0..n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
        })
        .collect()
}

fn t(v: &[f64], d: &[usize]) -> Result<Tensor> {
    Tensor::from_vec(v.to_vec(), d, &Device::Cpu)
}

/// `h(w) = sum((dL/dx)^2)` with `L = sum(conv(x, w)^2 * r)`, differentiated w.r.t. `w` by
/// autograd and by central differences.
fn check(
    xd: &[usize],
    wd: &[usize],
    conv: impl Fn(&Tensor, &Tensor) -> Result<Tensor>,
) -> Result<()> {
    let x = Var::from_tensor(&t(&rand(xd.iter().product(), 3), xd)?)?;
    let w = rand(wd.iter().product(), 5);
    let y0 = conv(x.as_tensor(), &t(&w, wd)?)?;
    let r = t(&rand(y0.elem_count(), 9), y0.dims())?;
    let h = |wv: &Var| -> Result<Tensor> {
        let y = conv(x.as_tensor(), wv.as_tensor())?;
        let g = y.sqr()?.mul(&r)?.sum_all()?.backward()?;
        g.get(&x).expect("dx").sqr()?.sum_all()
    };
    let wv = Var::from_tensor(&t(&w, wd)?)?;
    let an: Vec<f64> = h(&wv)?
        .backward()?
        .get(&wv)
        .expect("dw")
        .flatten_all()?
        .to_vec1()?;
    let eps = 1e-6;
    let mut wp = w.clone();
    let mut worst = 0.0f64;
    let scale = an.iter().fold(1e-30f64, |m, v| m.max(v.abs()));
    for i in 0..w.len() {
        wp[i] = w[i] + eps;
        let hi = h(&Var::from_tensor(&t(&wp, wd)?)?)?.to_scalar::<f64>()?;
        wp[i] = w[i] - eps;
        let lo = h(&Var::from_tensor(&t(&wp, wd)?)?)?.to_scalar::<f64>()?;
        wp[i] = w[i];
        worst = worst.max(((hi - lo) / (2.0 * eps) - an[i]).abs() / scale);
    }
    assert!(worst < 1e-6, "second-order relative error {worst:.3e}");
    Ok(())
}

#[test]
fn second_order_gradients_pass_finite_differences() -> Result<()> {
    std::env::set_var("CANDLE_GRAD_DO_NOT_DETACH", "1");
    assert_eq!(
        Tensor::zeros(1, DType::F64, &Device::Cpu)?.dtype(),
        DType::F64
    );
    check(&[1, 3, 6, 5], &[2, 3, 3, 3], |x, w| {
        conv2d(x, w, None, Conv2dParams::new(2, 1))
    })?;
    check(&[1, 2, 4, 5, 3], &[2, 2, 3, 3, 3], |x, w| {
        conv3d(x, w, None, Conv3dParams::new(1, 1))
    })?;
    Ok(())
}
