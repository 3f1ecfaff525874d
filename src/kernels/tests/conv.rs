//! Exactness of the kernels against naive loops, candle's own convolutions and finite
//! differences.

use candle_core::{DType, Device, Result, Tensor, Var};
use cbem_kernels::{
    conv2d, conv3d, conv_transpose2d, conv_transpose3d, Conv2dParams, Conv3dParams,
    ConvTranspose2dParams, ConvTranspose3dParams,
};

mod naive;
use naive::*;

/// The 2-D, 3-D and transposed f32 cases, forward and gradients, on the detected kernel.
#[test]
fn f32_kernels_match_naive_loops() -> Result<()> {
    check_all_f32()
}

#[test]
fn conv2d_matches_naive_loops_f64() -> Result<()> {
    for (i, c) in cases2().into_iter().enumerate() {
        check_fwd(c, 4, DType::F64, 1e-12, 31 + i as u64)?;
    }
    Ok(())
}

#[test]
fn conv2d_matches_candle() -> Result<()> {
    let dev = Device::Cpu;
    for (s, p, g) in [(1, 1, 1), (2, 1, 1), (2, 0, 3), (1, 2, 6)] {
        let x = Tensor::randn(0f32, 1., (2, 6, 13, 17), &dev)?;
        let w = Tensor::randn(0f32, 1., (6, 6 / g, 3, 3), &dev)?;
        let want = x.conv2d(&w, p, s, 1, g)?;
        let got = conv2d(&x, &w, None, Conv2dParams::new(s, p).with_groups(g))?;
        assert_close(
            &format!("s{s} p{p} g{g}"),
            &vals(&got)?,
            &vals(&want)?,
            1e-5,
        );
    }
    Ok(())
}

#[test]
fn conv_transpose2d_matches_candle() -> Result<()> {
    let dev = Device::Cpu;
    for (s, p, op) in [(1, 1, 0), (2, 1, 1), (2, 0, 0)] {
        let x = Tensor::randn(0f32, 1., (2, 5, 13, 17), &dev)?;
        let w = Tensor::randn(0f32, 1., (5, 4, 3, 3), &dev)?;
        let want = x.conv_transpose2d(&w, p, op, s, 1)?;
        let got = conv_transpose2d(&x, &w, None, ConvTranspose2dParams::new(s, p, op))?;
        assert_close(
            &format!("s{s} p{p} op{op}"),
            &vals(&got)?,
            &vals(&want)?,
            1e-5,
        );
    }
    Ok(())
}

#[test]
fn non_contiguous_inputs_are_accepted() -> Result<()> {
    let dev = Device::Cpu;
    let x = Tensor::randn(0f32, 1., (2, 13, 17, 5), &dev)?.permute((0, 3, 1, 2))?;
    let w = Tensor::randn(0f32, 1., (4, 5, 3, 3), &dev)?;
    let want = x.contiguous()?.conv2d(&w, 1, 1, 1, 1)?;
    let got = conv2d(&x, &w, None, Conv2dParams::new(1, 1))?;
    assert_close("permuted", &vals(&got)?, &vals(&want)?, 1e-5);
    Ok(())
}

/// Central differences of a scalar function of one input vector.
fn fd(v: &[f64], eps: f64, mut f: impl FnMut(&[f64]) -> Result<f64>) -> Result<Vec<f64>> {
    let mut v = v.to_vec();
    let mut g = Vec::with_capacity(v.len());
    for i in 0..v.len() {
        let o = v[i];
        v[i] = o + eps;
        let hi = f(&v)?;
        v[i] = o - eps;
        let lo = f(&v)?;
        v[i] = o;
        g.push((hi - lo) / (2.0 * eps));
    }
    Ok(g)
}

/// `L = sum(y^2 * r)`: non-linear so the check exercises more than the adjoint identity.
fn fd_check(c: Case, rank: usize, transposed: Option<[usize; 3]>, seed: u64) -> Result<()> {
    let dt = DType::F64;
    let mut rng = Rng(seed);
    let (ind, outd, bn) = match transposed {
        None => (c.xd, c.yd(), c.wd[0]),
        Some(_) => (c.yd(), c.xd, c.xd[1]),
    };
    let x = rng.vec(ind.iter().product());
    let w = rng.vec(c.wd.iter().product());
    let b = rng.vec(bn);
    let r = tensor(&rng.vec(outd.iter().product()), outd, rank, dt)?;
    let run = |x: &Tensor, w: &Tensor, b: &Tensor| -> Result<Tensor> {
        let y = match transposed {
            None => forward(&c, rank, x, w, Some(b))?,
            Some(op) if rank == 5 => conv_transpose3d(
                x,
                w,
                Some(b),
                ConvTranspose3dParams {
                    stride: c.s,
                    padding: c.p,
                    output_padding: op,
                    groups: c.g,
                },
            )?,
            Some(op) => conv_transpose2d(
                x,
                w,
                Some(b),
                ConvTranspose2dParams {
                    stride: [c.s[1], c.s[2]],
                    padding: [c.p[1], c.p[2]],
                    output_padding: [op[1], op[2]],
                    groups: c.g,
                },
            )?,
        };
        y.sqr()?.mul(&r)?.sum_all()
    };
    let bt = |v: &[f64]| Tensor::new(v, &Device::Cpu);
    let (xv, wv) = (var(&x, ind, rank, dt)?, var(&w, c.wd, rank, dt)?);
    let bv = Var::from_tensor(&bt(&b)?)?;
    let gr = run(xv.as_tensor(), wv.as_tensor(), bv.as_tensor())?.backward()?;
    let an = |v: &Var| vals(gr.get(v).expect("gradient"));
    let (xt, wt, btt) = (
        tensor(&x, ind, rank, dt)?,
        tensor(&w, c.wd, rank, dt)?,
        bt(&b)?,
    );
    let eps = 1e-6;
    let fx = fd(&x, eps, |v| {
        run(&tensor(v, ind, rank, dt)?, &wt, &btt)?.to_scalar::<f64>()
    })?;
    let fw = fd(&w, eps, |v| {
        run(&xt, &tensor(v, c.wd, rank, dt)?, &btt)?.to_scalar::<f64>()
    })?;
    let fb = fd(&b, eps, |v| run(&xt, &wt, &bt(v)?)?.to_scalar::<f64>())?;
    assert_close(&format!("fd {c:?} dx"), &an(&xv)?, &fx, 1e-6);
    assert_close(&format!("fd {c:?} dw"), &an(&wv)?, &fw, 1e-6);
    assert_close(&format!("fd {c:?} db"), &an(&bv)?, &fb, 1e-6);
    Ok(())
}

#[test]
fn gradients_pass_finite_differences_f64() -> Result<()> {
    fd_check(case2(2, 3, 5, 6, 2, [3, 3], 1, 1, 1), 4, None, 91)?;
    fd_check(case2(1, 4, 7, 6, 4, [3, 3], 2, 1, 2), 4, None, 92)?;
    fd_check(case2(1, 3, 5, 6, 3, [3, 3], 1, 1, 3), 4, None, 93)?;
    let c3 = Case {
        xd: [1, 2, 5, 4, 6],
        wd: [3, 2, 3, 3, 3],
        s: [2, 1, 2],
        p: [1; 3],
        g: 1,
    };
    fd_check(c3, 5, None, 94)?;
    let up = Case {
        xd: [1, 2, 6, 4, 6],
        wd: [3, 2, 3, 3, 3],
        s: [2; 3],
        p: [1; 3],
        g: 1,
    };
    fd_check(up, 5, Some([1; 3]), 95)?;
    fd_check(
        case2(1, 2, 8, 6, 3, [3, 3], 2, 1, 1),
        4,
        Some([0, 1, 1]),
        96,
    )?;
    Ok(())
}

#[test]
fn relu_and_mse_match_candle_and_finite_differences() -> Result<()> {
    use cbem_kernels::{mse_loss, relu};
    let dev = Device::Cpu;
    let mut rng = Rng(123);
    let x = Tensor::from_vec(rng.vec(2 * 3 * 70_001), (2, 3, 70_001), &dev)?;
    let t = Tensor::from_vec(rng.vec(2 * 3 * 70_001), (2, 3, 70_001), &dev)?;
    let (xf, tf) = (x.to_dtype(DType::F32)?, t.to_dtype(DType::F32)?);
    assert_close("relu", &vals(&relu(&xf)?)?, &vals(&xf.relu()?)?, 0.0);
    let want = (&xf - &tf)?.sqr()?.mean_all()?.to_scalar::<f32>()? as f64;
    let got = mse_loss(&xf, &tf)?.to_scalar::<f32>()? as f64;
    assert!((got - want).abs() <= 1e-5 * want, "mse {got} vs {want}");
    // Gradients against candle's own ops, f64.
    let (xv, tv) = (Var::from_tensor(&x)?, Var::from_tensor(&t)?);
    let ours = mse_loss(&relu(xv.as_tensor())?, tv.as_tensor())?.backward()?;
    let theirs = (xv.as_tensor().relu()? - tv.as_tensor())?
        .sqr()?
        .mean_all()?
        .backward()?;
    for v in [&xv, &tv] {
        let a = vals(ours.get(v).expect("grad"))?;
        let b = vals(theirs.get(v).expect("grad"))?;
        assert_close("relu/mse grad", &a, &b, 1e-12);
    }
    // Finite differences on a tiny case (away from the ReLU kink).
    let xs: Vec<f64> = rng.vec(7).iter().map(|v| v + v.signum() * 0.1).collect();
    let ts = rng.vec(7);
    let tt = Tensor::new(ts.as_slice(), &dev)?;
    let f = |v: &[f64]| -> Result<f64> {
        mse_loss(&relu(&Tensor::new(v, &dev)?)?, &tt)?.to_scalar::<f64>()
    };
    let xv = Var::new(xs.as_slice(), &dev)?;
    let an = vals(
        mse_loss(&relu(xv.as_tensor())?, &tt)?
            .backward()?
            .get(&xv)
            .expect("grad"),
    )?;
    assert_close("relu/mse fd", &an, &fd(&xs, 1e-6, f)?, 1e-6);
    Ok(())
}

#[test]
fn fused_conv_relu_matches_conv_then_relu() -> Result<()> {
    use cbem_kernels::{conv2d_relu, conv3d_relu, relu};
    let dev = Device::Cpu;
    let mut rng = Rng(321);
    for dt in [DType::F32, DType::F64] {
        let tol = if dt == DType::F32 { 1e-5 } else { 1e-12 };
        let x = var(&rng.vec(2 * 5 * 13 * 17), [2, 5, 1, 13, 17], 4, dt)?;
        let w = var(&rng.vec(4 * 5 * 9), [4, 5, 1, 3, 3], 4, dt)?;
        let b = Var::from_tensor(&Tensor::new(rng.vec(4).as_slice(), &dev)?.to_dtype(dt)?)?;
        let r = tensor(&rng.vec(2 * 4 * 7 * 9), [2, 4, 1, 7, 9], 4, dt)?;
        let p = Conv2dParams::new(2, 1);
        let (xt, wt, bt) = (x.as_tensor(), w.as_tensor(), b.as_tensor());
        let fused = conv2d_relu(xt, wt, Some(bt), p)?;
        let plain = relu(&conv2d(xt, wt, Some(bt), p)?)?;
        assert_close("conv2d_relu y", &vals(&fused)?, &vals(&plain)?, tol);
        let gf = fused.mul(&r)?.sum_all()?.backward()?;
        let gp = plain.mul(&r)?.sum_all()?.backward()?;
        for v in [&x, &w, &b] {
            let (a, c) = (
                vals(gf.get(v).expect("grad"))?,
                vals(gp.get(v).expect("grad"))?,
            );
            assert_close("conv2d_relu grad", &a, &c, tol);
        }
    }
    let x = var(&rng.vec(2 * 3 * 5 * 6 * 7), [2, 3, 5, 6, 7], 5, DType::F32)?;
    let w = var(&rng.vec(4 * 3 * 27), [4, 3, 3, 3, 3], 5, DType::F32)?;
    let p = Conv3dParams::new(1, 1);
    let fused = conv3d_relu(x.as_tensor(), w.as_tensor(), None, p)?;
    let plain = relu(&conv3d(x.as_tensor(), w.as_tensor(), None, p)?)?;
    assert_close("conv3d_relu y", &vals(&fused)?, &vals(&plain)?, 1e-6);
    let gf = fused.sqr()?.sum_all()?.backward()?;
    let gp = plain.sqr()?.sum_all()?.backward()?;
    for v in [&x, &w] {
        let (a, c) = (
            vals(gf.get(v).expect("grad"))?,
            vals(gp.get(v).expect("grad"))?,
        );
        assert_close("conv3d_relu grad", &a, &c, 1e-5);
    }
    Ok(())
}
