use candle_core::{Device, Tensor};
fn main() {
    let dev = Device::Cpu;
    let pairs = cbem::data::dataset::list_pairs(std::path::Path::new("/tmp/q/train"), cbem::data::dataset::Format::Us3d).unwrap();
    let tc = cbem::config::TrainConfig::preset("tiny").unwrap();
    for p in pairs.iter().take(4) {
        let s = cbem::data::dataset::load_sample(p).unwrap();
        let l = cbem::train::plane_tensor(&s.left, &dev).unwrap();
        let r = cbem::train::plane_tensor(&s.right, &dev).unwrap();
        let gt = s.disp.unwrap();
        let g: Vec<f32> = gt.data.iter().map(|v| if v.is_finite() && *v > -900.0 { *v } else { 0.0 }).collect();
        let gt = Tensor::from_vec(g, (1, 1, s.left.height, s.left.width), &dev).unwrap();
        for (name, d) in [("gt", gt.clone()), ("zero", gt.zeros_like().unwrap()), ("neg", gt.neg().unwrap()), ("gt+2", (&gt + 2.0).unwrap()), ("mean", gt.mean_all().unwrap().broadcast_as(gt.shape()).unwrap().contiguous().unwrap())] {
            let parts = cbem::loss::unsupervised(&l, &r, &d, &tc.loss, 32.0).unwrap();
            print!("{name}: ap {:.4} sm {:.5} | ", parts.appearance, parts.smoothness);
        }
        println!();
    }
}
