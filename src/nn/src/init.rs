//! Deterministic weight initialisation. candle's CPU RNG cannot be seeded, and a run must be
//! reproducible, so every variable is drawn from a seeded ChaCha stream in name order.

use candle_core::{Result, Tensor, Var};
use candle_nn::VarMap;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Named variables of a VarMap, sorted by name (deterministic order for init and the optimizer).
pub fn named_vars(vm: &VarMap) -> Vec<(String, Var)> {
    let mut v: Vec<(String, Var)> = vm
        .data()
        .lock()
        .expect("varmap lock")
        .iter()
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

/// Re-initialises every variable from `seed`: Kaiming-normal weights (fan-in, ReLU gain), zero
/// biases. candle's CPU RNG cannot be seeded, and a run must be reproducible.
pub fn seeded_init(vm: &VarMap, seed: u64) -> Result<()> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed_1417);
    for (name, var) in named_vars(vm) {
        let shape = var.shape().clone();
        let n = shape.elem_count();
        let data: Vec<f32> =
            if name.ends_with(".weight") && !crate::model::ZERO_INIT.contains(&name.as_str()) {
                let fan_in = (n / shape.dims()[0]).max(1) as f32;
                let std = (2.0 / fan_in).sqrt();
                (0..n)
                    .map(|_| {
                        // Box-Muller
                        let u1: f32 = rng.random::<f32>().max(1e-12);
                        let u2: f32 = rng.random::<f32>();
                        std * (-2.0 * u1.ln()).sqrt() * (2.0 * std::f32::consts::PI * u2).cos()
                    })
                    .collect()
            } else {
                vec![0.0; n]
            };
        var.set(&Tensor::from_vec(data, shape, var.device())?)?;
    }
    Ok(())
}
