use candle_core::{Device, Tensor};
use rand::SeedableRng;
fn main() {
    let dev = Device::Cpu;
    let sup = std::env::args().nth(1).unwrap_or("sup".into()) == "sup";
    let lr: f64 = std::env::args().nth(2).map(|s| s.parse().unwrap()).unwrap_or(1e-3);
    let data = cbem::train::TrainData::load(std::path::Path::new("/tmp/q/train"), cbem::data::dataset::Format::Us3d, 0.1).unwrap();
    let cfg = cbem::config::ModelConfig::preset("tiny").unwrap();
    let tc = cbem::config::TrainConfig::preset("tiny").unwrap();
    let (vm, model) = cbem::train::build_model(&cfg).unwrap();
    cbem::train::seeded_init(&vm, 0).unwrap();
    let mut adam = cbem::train::Adam::new(cbem::train::named_vars(&vm)).unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let n: usize = std::env::var("STEPS").ok().and_then(|s| s.parse().ok()).unwrap_or(150);
    for step in 0..n {
        let mut ls = vec![]; let mut rs = vec![]; let mut gs = vec![];
        for _ in 0..4 {
            let i = rand::Rng::random_range(&mut rng, 0..data.train.len());
            let s = cbem::data::augment::random_crop(&data.train[i], 128, 128, &mut rng);
            ls.extend(s.left.data.clone()); rs.extend(s.right.data.clone());
            gs.extend(s.disp.unwrap().data.iter().map(|v| if *v > -900.0 { *v } else { 0.0 }));
        }
        let l = Tensor::from_vec(ls, (4, 1, 128, 128), &dev).unwrap();
        let r = Tensor::from_vec(rs, (4, 1, 128, 128), &dev).unwrap();
        let g = Tensor::from_vec(gs, (4, 1, 128, 128), &dev).unwrap();
        let out = model.forward(&l, &r).unwrap();
        let epe = (&out.disp - &g).unwrap().abs().unwrap().mean_all().unwrap();
        let loss = if sup { epe.clone() } else { cbem::loss::unsupervised(&l, &r, &out.disp, &tc.loss, 32.0).unwrap().total };
        let grads = loss.backward().unwrap();
        adam.step(&grads, lr).unwrap();
        if step % 10 == 0 {
            let d: Vec<f32> = out.disp.flatten_all().unwrap().to_vec1().unwrap();
            let mn = d.iter().cloned().fold(f32::INFINITY, f32::min); let mx = d.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
            println!("step {step} loss {:.4} epe {:.3} pred range [{mn:.2}, {mx:.2}]", loss.to_scalar::<f32>().unwrap(), epe.to_scalar::<f32>().unwrap());
        }
    }
}
