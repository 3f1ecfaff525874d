//! Naive-loop references for the convolution kernels and the checks built on them, shared by
//! the test binaries (each binary fixes its own kernel choice: detected, AVX2, portable), so
//! that every kernel path is held to the same cases. Not every binary uses every helper.
#![allow(dead_code)]

use candle_core::{DType, Device, Result, Tensor, Var};
use cbem_kernels::{
    conv2d, conv3d, conv_transpose2d, conv_transpose3d, Conv2dParams, Conv3dParams,
    ConvTranspose2dParams, ConvTranspose3dParams,
};

pub struct Rng(pub u64);

impl Rng {
    pub fn vec(&mut self, n: usize) -> Vec<f64> {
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
pub struct Case {
    pub xd: [usize; 5],
    pub wd: [usize; 5],
    pub s: [usize; 3],
    pub p: [usize; 3],
    pub g: usize,
}

impl Case {
    pub fn yd(&self) -> [usize; 5] {
        let o = |a: usize| (self.xd[a + 2] + 2 * self.p[a] - self.wd[a + 2]) / self.s[a] + 1;
        [self.xd[0], self.wd[0], o(0), o(1), o(2)]
    }

    /// Calls `f(y index, x index, w index)` for every multiply of the convolution.
    pub fn visit(&self, mut f: impl FnMut(usize, usize, usize)) {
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

    pub fn fwd(&self, x: &[f64], w: &[f64], b: Option<&[f64]>) -> Vec<f64> {
        let yd = self.yd();
        let sp: usize = yd[2..].iter().product();
        let mut y: Vec<f64> = (0..yd.iter().product())
            .map(|i| b.map_or(0.0, |b| b[(i / sp) % yd[1]]))
            .collect();
        self.visit(|yi, xi, wi| y[yi] += x[xi] * w[wi]);
        y
    }

    pub fn data(&self, dy: &[f64], w: &[f64]) -> Vec<f64> {
        let mut dx = vec![0.0; self.xd.iter().product()];
        self.visit(|yi, xi, wi| dx[xi] += dy[yi] * w[wi]);
        dx
    }

    pub fn weight(&self, x: &[f64], dy: &[f64]) -> Vec<f64> {
        let mut dw = vec![0.0; self.wd.iter().product()];
        self.visit(|yi, xi, wi| dw[wi] += dy[yi] * x[xi]);
        dw
    }
}

pub fn chan_sum(v: &[f64], d: [usize; 5]) -> Vec<f64> {
    let sp: usize = d[2..].iter().product();
    let mut s = vec![0.0; d[1]];
    for (i, x) in v.iter().enumerate() {
        s[(i / sp) % d[1]] += x;
    }
    s
}

/// Drops the depth axis for 2-D cases.
pub fn dims(d: [usize; 5], rank: usize) -> Vec<usize> {
    if rank == 4 {
        vec![d[0], d[1], d[3], d[4]]
    } else {
        d.to_vec()
    }
}

pub fn tensor(v: &[f64], d: [usize; 5], rank: usize, dt: DType) -> Result<Tensor> {
    Tensor::from_vec(v.to_vec(), dims(d, rank), &Device::Cpu)?.to_dtype(dt)
}

pub fn var(v: &[f64], d: [usize; 5], rank: usize, dt: DType) -> Result<Var> {
    Var::from_tensor(&tensor(v, d, rank, dt)?)
}

pub fn vals(t: &Tensor) -> Result<Vec<f64>> {
    t.to_dtype(DType::F64)?.flatten_all()?.to_vec1()
}

pub fn rel(got: &[f64], want: &[f64]) -> f64 {
    assert_eq!(got.len(), want.len());
    let scale = want.iter().fold(1e-30f64, |m, v| m.max(v.abs()));
    got.iter()
        .zip(want)
        .fold(0.0f64, |m, (a, b)| m.max((a - b).abs()))
        / scale
}

pub fn assert_close(what: &str, got: &[f64], want: &[f64], tol: f64) {
    let e = rel(got, want);
    assert!(e <= tol, "{what}: relative error {e:.3e} > {tol:.0e}");
}

pub fn forward(
    c: &Case,
    rank: usize,
    x: &Tensor,
    w: &Tensor,
    b: Option<&Tensor>,
) -> Result<Tensor> {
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
pub fn check_fwd(c: Case, rank: usize, dt: DType, tol: f64, seed: u64) -> Result<()> {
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
pub fn check_transposed(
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
pub fn case2(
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

pub fn cases2() -> Vec<Case> {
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

pub fn cases3() -> Vec<Case> {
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
        // Rows wider than one register block plus a partial one, and an output channel count
        // that fills no block shape exactly.
        c([1, 3, 4, 5, 41], 13, [3, 3, 3], [1; 3], [1; 3], 1),
        // A deeper reduction (12 x 27 = 324 taps) on rows that end in a partial block.
        c([1, 12, 4, 5, 19], 7, [3, 3, 3], [1; 3], [1; 3], 1),
    ]
}

/// Transposed 2-D cases with their output padding: the hourglass-style upsampling (stride 2,
/// padding 1, output padding 1), stride 1, and a grouped stride 2.
pub fn transposed2() -> Vec<(Case, [usize; 3])> {
    vec![
        (case2(2, 4, 14, 18, 5, [3, 3], 2, 1, 1), [0, 1, 1]),
        (case2(2, 5, 13, 17, 4, [3, 3], 1, 1, 1), [0; 3]),
        (case2(1, 6, 13, 17, 4, [3, 3], 2, 1, 2), [0; 3]),
    ]
}

/// Transposed 3-D cases: the stride-2 upsampling of the hourglasses and stride 1.
pub fn transposed3() -> Vec<(Case, [usize; 3])> {
    let up = Case {
        xd: [1, 4, 8, 10, 12],
        wd: [5, 4, 3, 3, 3],
        s: [2; 3],
        p: [1; 3],
        g: 1,
    };
    let s1 = Case {
        xd: [2, 3, 5, 6, 7],
        wd: [4, 3, 3, 3, 3],
        s: [1; 3],
        p: [1; 3],
        g: 1,
    };
    vec![(up, [1; 3]), (s1, [0; 3])]
}

/// Every f32 case above, forward and gradients, on whatever kernel this process chose.
pub fn check_all_f32() -> Result<()> {
    for (i, c) in cases2().into_iter().enumerate() {
        check_fwd(c, 4, DType::F32, 1e-5, 11 + i as u64)?;
    }
    for (i, c) in cases3().into_iter().enumerate() {
        check_fwd(c, 5, DType::F32, 1e-5, 51 + i as u64)?;
    }
    for (i, (c, op)) in transposed2().into_iter().enumerate() {
        check_transposed(c, op, 4, DType::F32, 1e-5, 71 + i as u64)?;
    }
    for (i, (c, op)) in transposed3().into_iter().enumerate() {
        check_transposed(c, op, 5, DType::F32, 1e-5, 81 + i as u64)?;
    }
    Ok(())
}
