use candle_core::{Device, Tensor, Var, DType};
use std::time::Instant;
fn t<F: FnMut()>(name: &str, mut f: F) { f(); let a = Instant::now(); for _ in 0..3 { f(); } println!("{name}: {:.1} ms", a.elapsed().as_secs_f64() * 1000.0 / 3.0); }
fn main() {
    let dev = Device::Cpu;
    let cfg = cbem::config::ModelConfig::preset("tiny").unwrap();
    let tc = cbem::config::TrainConfig::preset("tiny").unwrap();
    let l = Tensor::rand(0f32, 1., (4, 1, 128, 128), &dev).unwrap();
    let r = Tensor::rand(0f32, 1., (4, 1, 128, 128), &dev).unwrap();
    // loss only
    let d = Var::from_tensor(&Tensor::rand(-5f32, 5., (4, 1, 128, 128), &dev).unwrap()).unwrap();
    t("loss fwd+bwd", || { let p = cbem::loss::unsupervised(&l, &r, d.as_tensor(), &tc.loss, 32.0).unwrap(); p.total.backward().unwrap(); });
    let dc = Var::from_tensor(&Tensor::rand(-5f32, 5., (4, 1, 16, 16), &dev).unwrap()).unwrap();
    t("upsample fwd+bwd", || { let u = cbem::ops::upsample_bilinear(dc.as_tensor(), 8).unwrap(); u.sum_all().unwrap().backward().unwrap(); });
    // conv2d 8->8 at 64x64 batch 4
    let x = Var::from_tensor(&Tensor::rand(0f32, 1., (4, 8, 64, 64), &dev).unwrap()).unwrap();
    let w = Var::from_tensor(&Tensor::rand(0f32, 1., (8, 8, 3, 3), &dev).unwrap()).unwrap();
    t("conv2d 8->8 64^2 fwd", || { x.as_tensor().conv2d(w.as_tensor(), 1, 1, 1, 1).unwrap(); });
    t("conv2d 8->8 64^2 fwd+bwd", || { x.as_tensor().conv2d(w.as_tensor(), 1, 1, 1, 1).unwrap().sum_all().unwrap().backward().unwrap(); });
    let w2 = Var::from_tensor(&Tensor::rand(0f32, 1., (8, 8, 3, 3), &dev).unwrap()).unwrap();
    t("conv2d s2 8->8 64^2 fwd+bwd", || { x.as_tensor().conv2d(w2.as_tensor(), 1, 2, 1, 1).unwrap().sum_all().unwrap().backward().unwrap(); });
    let v = Var::from_tensor(&Tensor::rand(0f32, 1., (4, 16, 8, 16, 16), &dev).unwrap()).unwrap();
    let w3 = Var::from_tensor(&Tensor::rand(0f32, 1., (12, 16, 3, 3, 3), &dev).unwrap()).unwrap();
    t("conv3d 16->12 8x16x16 fwd", || { cbem::ops::conv3d(v.as_tensor(), w3.as_tensor(), None, 1, 1).unwrap(); });
    t("conv3d 16->12 fwd+bwd", || { cbem::ops::conv3d(v.as_tensor(), w3.as_tensor(), None, 1, 1).unwrap().sum_all().unwrap().backward().unwrap(); });
    let (vm, model) = cbem::train::build_model(&cfg).unwrap();
    let _ = vm; let _ = DType::F32;
    t("model fwd", || { model.forward(&l, &r).unwrap(); });
    t("model fwd+bwd (sum)", || { model.forward(&l, &r).unwrap().disp.sum_all().unwrap().backward().unwrap(); });
}
