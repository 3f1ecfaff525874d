//! Exactness of the kernels against naive loops, candle's own convolutions and finite
//! differences.

use candle_core::{DType, Device, Result, Tensor, Var};
use cbem_kernels::{
    conv2d, conv3d, conv_transpose2d, conv_transpose3d, Conv2dParams, Conv3dParams,
    ConvTranspose2dParams, ConvTranspose3dParams,
};

struct Rng(u64);

impl Rng {
    fn vec(&mut self, n: usize) -> Vec<f64> {
        (0..n)
            .map(|_| {
                self.0 ^= self.0 << 13;
                self.0 ^= self.0 >> 7;
                self.0 ^= self.0 << 17;
                (self.0 >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
            })
            .collect()
    }
}

/// Shape, strides, padding and groups of one forward convolution in 5-D terms.
#[derive(Clone, Copy, Debug)]
struct Case {
    xd: [usize; 5],
    wd: [usize; 5],
    s: [usize; 3],
    p: [usize; 3],
    g: usize,
}

impl Case {
    fn yd(&self) -> [usize; 5] {
        let o = |a: usize| (self.xd[a + 2] + 2 * self.p[a] - self.wd[a + 2]) / self.s[a] + 1;
        [self.xd[0], self.wd[0], o(0), o(1), o(2)]
    }

    /// Calls `f(y index, x index, w index)` for every multiply of the convolution.
    fn visit(&self, mut f: impl FnMut(usize, usize, usize)) {
        let [n, cin, id, ih, iw] = self.xd;
        let [cout, cin_g, kd, kh, kw] = self.wd;
        let [_, _, od, oh, ow] = self.yd();
        let cout_g = cout / self.g;
        let at = |o: usize, k: usize, a: usize, i: usize| -> Option<usize> {
            let v = (o * self.s[a] + k) as isize - self.p[a] as isize;
            (v >= 0 && (v as usize) < i).then_some(v as usize)
        };
        for b in 0..n {
            for co in 0..cout {
                let gi = co / cout_g;
                for z in 0..od {
                    for y in 0..oh {
                        for x in 0..ow {
                            let yi = (((b * cout + co) * od + z) * oh + y) * ow + x;
                            for cl in 0..cin_g {
                                let ci = gi * cin_g + cl;
                                for a in 0..kd {
                                    for bb in 0..kh {
                                        for c in 0..kw {
                                            let (Some(iz), Some(iy), Some(ix)) = (
                                                at(z, a, 0, id),
                                                at(y, bb, 1, ih),
                                                at(x, c, 2, iw),
                                            ) else {
                                                continue;
                                            };
                                            let xi =
                                                (((b * cin + ci) * id + iz) * ih + iy) * iw + ix;
                                            let wi =
                                                (((co * cin_g + cl) * kd + a) * kh + bb) * kw + c;
                                            f(yi, xi, wi);
                                        }
                                    }
                                }
                            }
                        }
                    }
                }
            }
        }
    }

    fn fwd(&self, x: &[f64], w: &[f64], b: Option<&[f64]>) -> Vec<f64> {
        let yd = self.yd();
        let sp: usize = yd[2..].iter().product();
        let mut y: Vec<f64> = (0..yd.iter().product())
            .map(|i| b.map_or(0.0, |b| b[(i / sp) % yd[1]]))
            .collect();
        self.visit(|yi, xi, wi| y[yi] += x[xi] * w[wi]);
        y
    }

    fn data(&self, dy: &[f64], w: &[f64]) -> Vec<f64> {
        let mut dx = vec![0.0; self.xd.iter().product()];
        self.visit(|yi, xi, wi| dx[xi] += dy[yi] * w[wi]);
        dx
    }

    fn weight(&self, x: &[f64], dy: &[f64]) -> Vec<f64> {
        let mut dw = vec![0.0; self.wd.iter().product()];
        self.visit(|yi, xi, wi| dw[wi] += dy[yi] * x[xi]);
        dw
    }
}

fn chan_sum(v: &[f64], d: [usize; 5]) -> Vec<f64> {
    let sp: usize = d[2..].iter().product();
    let mut s = vec![0.0; d[1]];
    for (i, x) in v.iter().enumerate() {
        s[(i / sp) % d[1]] += x;
    }
    s
}

/// Drops the depth axis for 2-D cases.
fn dims(d: [usize; 5], rank: usize) -> Vec<usize> {
    if rank == 4 {
        vec![d[0], d[1], d[3], d[4]]
    } else {
        d.to_vec()
    }
}

fn tensor(v: &[f64], d: [usize; 5], rank: usize, dt: DType) -> Result<Tensor> {
    Tensor::from_vec(v.to_vec(), dims(d, rank), &Device::Cpu)?.to_dtype(dt)
}

fn var(v: &[f64], d: [usize; 5], rank: usize, dt: DType) -> Result<Var> {
    Var::from_tensor(&tensor(v, d, rank, dt)?)
}

fn vals(t: &Tensor) -> Result<Vec<f64>> {
    t.to_dtype(DType::F64)?.flatten_all()?.to_vec1()
}

fn rel(got: &[f64], want: &[f64]) -> f64 {
    assert_eq!(got.len(), want.len());
    let scale = want.iter().fold(1e-30f64, |m, v| m.max(v.abs()));
    got.iter()
        .zip(want)
        .fold(0.0f64, |m, (a, b)| m.max((a - b).abs()))
        / scale
}

fn assert_close(what: &str, got: &[f64], want: &[f64], tol: f64) {
    let e = rel(got, want);
    assert!(e <= tol, "{what}: relative error {e:.3e} > {tol:.0e}");
}

fn forward(c: &Case, rank: usize, x: &Tensor, w: &Tensor, b: Option<&Tensor>) -> Result<Tensor> {
    if rank == 4 {
        let p = Conv2dParams {
            stride: [c.s[1], c.s[2]],
            padding: [c.p[1], c.p[2]],
            groups: c.g,
        };
        conv2d(x, w, b, p)
    } else {
        conv3d(
            x,
            w,
            b,
            Conv3dParams {
                stride: c.s,
                padding: c.p,
                groups: c.g,
            },
        )
    }
}

/// Forward and all three gradients of the forward op against the naive loops.
fn check_fwd(c: Case, rank: usize, dt: DType, tol: f64, seed: u64) -> Result<()> {
    let mut rng = Rng(seed);
    let x = rng.vec(c.xd.iter().product());
    let w = rng.vec(c.wd.iter().product());
    let b = rng.vec(c.wd[0]);
    let yd = c.yd();
    let r = rng.vec(yd.iter().product());
    let (xv, wv) = (var(&x, c.xd, rank, dt)?, var(&w, c.wd, rank, dt)?);
    let bv = Var::from_tensor(&Tensor::new(b.as_slice(), &Device::Cpu)?.to_dtype(dt)?)?;
    let y = forward(
        &c,
        rank,
        xv.as_tensor(),
        wv.as_tensor(),
        Some(bv.as_tensor()),
    )?;
    assert_eq!(y.dims(), dims(yd, rank).as_slice());
    assert_close(
        &format!("{c:?} y"),
        &vals(&y)?,
        &c.fwd(&x, &w, Some(&b)),
        tol,
    );
    let gr = y.mul(&tensor(&r, yd, rank, dt)?)?.sum_all()?.backward()?;
    let got = |v: &Var| vals(gr.get(v).expect("gradient"));
    assert_close(&format!("{c:?} dx"), &got(&xv)?, &c.data(&r, &w), tol);
    assert_close(&format!("{c:?} dw"), &got(&wv)?, &c.weight(&x, &r), tol);
    assert_close(&format!("{c:?} db"), &got(&bv)?, &chan_sum(&r, yd), tol);
    Ok(())
}

/// The transposed op is the data gradient of `c`: its input lives in y-space and its output
/// in x-space.
fn check_transposed(
    c: Case,
    op: [usize; 3],
    rank: usize,
    dt: DType,
    tol: f64,
    seed: u64,
) -> Result<()> {
    let mut rng = Rng(seed);
    let yd = c.yd();
    let xt = rng.vec(yd.iter().product());
    let w = rng.vec(c.wd.iter().product());
    let b = rng.vec(c.xd[1]);
    let r = rng.vec(c.xd.iter().product());
    let (xv, wv) = (var(&xt, yd, rank, dt)?, var(&w, c.wd, rank, dt)?);
    let bv = Var::from_tensor(&Tensor::new(b.as_slice(), &Device::Cpu)?.to_dtype(dt)?)?;
    let out = if rank == 4 {
        let p = ConvTranspose2dParams {
            stride: [c.s[1], c.s[2]],
            padding: [c.p[1], c.p[2]],
            output_padding: [op[1], op[2]],
            groups: c.g,
        };
        conv_transpose2d(xv.as_tensor(), wv.as_tensor(), Some(bv.as_tensor()), p)?
    } else {
        let p = ConvTranspose3dParams {
            stride: c.s,
            padding: c.p,
            output_padding: op,
            groups: c.g,
        };
        conv_transpose3d(xv.as_tensor(), wv.as_tensor(), Some(bv.as_tensor()), p)?
    };
    assert_eq!(out.dims(), dims(c.xd, rank).as_slice());
    let mut want = c.data(&xt, &w);
    let sp: usize = c.xd[2..].iter().product();
    for (i, v) in want.iter_mut().enumerate() {
        *v += b[(i / sp) % c.xd[1]];
    }
    assert_close(&format!("T{c:?} y"), &vals(&out)?, &want, tol);
    let gr = out
        .mul(&tensor(&r, c.xd, rank, dt)?)?
        .sum_all()?
        .backward()?;
    let got = |v: &Var| vals(gr.get(v).expect("gradient"));
    assert_close(&format!("T{c:?} dx"), &got(&xv)?, &c.fwd(&r, &w, None), tol);
    assert_close(&format!("T{c:?} dw"), &got(&wv)?, &c.weight(&r, &xt), tol);
    assert_close(&format!("T{c:?} db"), &got(&bv)?, &chan_sum(&r, c.xd), tol);
    Ok(())
}

#[allow(clippy::too_many_arguments)]
fn case2(
    n: usize,
    cin: usize,
    h: usize,
    w: usize,
    cout: usize,
    k: [usize; 2],
    s: usize,
    p: usize,
    g: usize,
) -> Case {
    Case {
        xd: [n, cin, 1, h, w],
        wd: [cout, cin / g, 1, k[0], k[1]],
        s: [1, s, s],
        p: [0, p, p],
        g,
    }
}

fn cases2() -> Vec<Case> {
    vec![
        case2(2, 5, 13, 17, 4, [3, 3], 1, 1, 1),
        case2(2, 5, 13, 17, 4, [3, 3], 2, 1, 1),
        case2(1, 5, 13, 17, 7, [3, 3], 2, 0, 1),
        case2(2, 5, 13, 17, 5, [3, 3], 1, 1, 5),
        case2(2, 5, 13, 17, 5, [3, 3], 2, 1, 5),
        case2(2, 6, 13, 17, 4, [3, 3], 1, 1, 2),
        case2(1, 3, 11, 9, 6, [5, 3], 2, 2, 3),
        case2(2, 5, 13, 17, 3, [1, 1], 1, 0, 1),
        case2(1, 4, 8, 9, 3, [3, 3], 3, 2, 1),
    ]
}

fn cases3() -> Vec<Case> {
    let c =
        |xd: [usize; 5], cout: usize, k: [usize; 3], s: [usize; 3], p: [usize; 3], g: usize| Case {
            xd,
            wd: [cout, xd[1] / g, k[0], k[1], k[2]],
            s,
            p,
            g,
        };
    vec![
        c([1, 5, 7, 9, 11], 4, [3, 3, 3], [1; 3], [1; 3], 1),
        c([2, 3, 7, 9, 11], 4, [3, 3, 3], [2; 3], [1; 3], 1),
        c([1, 4, 6, 7, 5], 6, [3, 3, 3], [2, 1, 2], [1, 0, 1], 2),
        c([1, 3, 5, 6, 7], 2, [1, 3, 3], [1; 3], [0, 1, 1], 1),
    ]
}

#[test]
fn conv2d_matches_naive_loops_f32() -> Result<()> {
    for (i, c) in cases2().into_iter().enumerate() {
        check_fwd(c, 4, DType::F32, 1e-5, 11 + i as u64)?;
    }
    Ok(())
}

#[test]
fn conv2d_matches_naive_loops_f64() -> Result<()> {
    for (i, c) in cases2().into_iter().enumerate() {
        check_fwd(c, 4, DType::F64, 1e-12, 31 + i as u64)?;
    }
    Ok(())
}

#[test]
fn conv3d_matches_naive_loops_f32() -> Result<()> {
    for (i, c) in cases3().into_iter().enumerate() {
        check_fwd(c, 5, DType::F32, 1e-5, 51 + i as u64)?;
    }
    Ok(())
}

#[test]
fn conv_transpose2d_matches_naive_loops_f32() -> Result<()> {
    // The hourglass-style upsampling (stride 2, padding 1, output padding 1) and stride 1.
    let up = case2(2, 4, 14, 18, 5, [3, 3], 2, 1, 1);
    check_transposed(up, [0, 1, 1], 4, DType::F32, 1e-5, 71)?;
    check_transposed(
        case2(2, 5, 13, 17, 4, [3, 3], 1, 1, 1),
        [0; 3],
        4,
        DType::F32,
        1e-5,
        72,
    )?;
    check_transposed(
        case2(1, 6, 13, 17, 4, [3, 3], 2, 1, 2),
        [0; 3],
        4,
        DType::F32,
        1e-5,
        73,
    )?;
    Ok(())
}

#[test]
fn conv_transpose3d_matches_naive_loops_f32() -> Result<()> {
    let up = Case {
        xd: [1, 4, 8, 10, 12],
        wd: [5, 4, 3, 3, 3],
        s: [2; 3],
        p: [1; 3],
        g: 1,
    };
    check_transposed(up, [1; 3], 5, DType::F32, 1e-5, 81)?;
    let s1 = Case {
        xd: [2, 3, 5, 6, 7],
        wd: [4, 3, 3, 3, 3],
        s: [1; 3],
        p: [1; 3],
        g: 1,
    };
    check_transposed(s1, [0; 3], 5, DType::F32, 1e-5, 82)?;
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
