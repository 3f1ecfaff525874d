//! The portable (gemm crate) f32 path, forced on with `CBEM_KERNELS_PORTABLE` so that it is
//! covered on machines whose detected kernel is AVX-512 or AVX2. A separate binary because the
//! kernel choice is made once per process: every test sets the variable before its first
//! kernel call.

mod naive;

use candle_core::{Device, Result, Tensor, Var};
use cbem_kernels::{
    conv2d, conv3d, conv_transpose2d, Conv2dParams, Conv3dParams, ConvTranspose2dParams,
};

fn max_rel(a: &Tensor, b: &Tensor) -> Result<f32> {
    let d = (a - b)?.abs()?.max_all()?.to_scalar::<f32>()?;
    let s = b.abs()?.max_all()?.to_scalar::<f32>()?.max(1e-30);
    Ok(d / s)
}

#[test]
fn portable_path_matches_candle() -> Result<()> {
    std::env::set_var("CBEM_KERNELS_PORTABLE", "1");
    let dev = Device::Cpu;
    for (s, p, g) in [(1, 1, 1), (2, 1, 1), (1, 1, 6)] {
        let x = Var::from_tensor(&Tensor::randn(0f32, 1., (2, 6, 13, 17), &dev)?)?;
        let w = Var::from_tensor(&Tensor::randn(0f32, 1., (6, 6 / g, 3, 3), &dev)?)?;
        let ours = conv2d(
            x.as_tensor(),
            w.as_tensor(),
            None,
            Conv2dParams::new(s, p).with_groups(g),
        )?;
        let theirs = x.as_tensor().conv2d(w.as_tensor(), p, s, 1, g)?;
        assert!(max_rel(&ours, &theirs)? < 1e-5);
        let go = ours.sqr()?.sum_all()?.backward()?;
        let gt = theirs.sqr()?.sum_all()?.backward()?;
        for v in [&x, &w] {
            assert!(max_rel(go.get(v).expect("grad"), gt.get(v).expect("grad"))? < 1e-5);
        }
    }
    let x = Tensor::randn(0f32, 1., (2, 5, 13, 17), &dev)?;
    let w = Tensor::randn(0f32, 1., (5, 4, 3, 3), &dev)?;
    let ours = conv_transpose2d(&x, &w, None, ConvTranspose2dParams::new(2, 1, 1))?;
    assert!(max_rel(&ours, &x.conv_transpose2d(&w, 1, 1, 2, 1)?)? < 1e-5);
    // conv3d with a depth-1 kernel equals conv2d over the flattened batch of planes.
    let x3 = Tensor::randn(0f32, 1., (1, 4, 3, 9, 11), &dev)?;
    let w3 = Tensor::randn(0f32, 1., (5, 4, 1, 3, 3), &dev)?;
    let y3 = conv3d(
        &x3,
        &w3,
        None,
        Conv3dParams {
            stride: [1; 3],
            padding: [0, 1, 1],
            groups: 1,
        },
    )?;
    let x2 = x3.permute((0, 2, 1, 3, 4))?.reshape((3, 4, 9, 11))?;
    let y2 = x2
        .conv2d(&w3.squeeze(2)?, 1, 1, 1, 1)?
        .reshape((1, 3, 5, 9, 11))?
        .permute((0, 2, 1, 3, 4))?;
    assert!(max_rel(&y3, &y2.contiguous()?)? < 1e-5);
    Ok(())
}

#[test]
fn portable_path_matches_naive_loops() -> Result<()> {
    std::env::set_var("CBEM_KERNELS_PORTABLE", "1");
    naive::check_all_f32()
}
