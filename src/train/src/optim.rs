//! Adam (Kingma & Ba) with bias correction, as a `candle_nn::Optimizer` whose moments are saved
//! with every checkpoint and restored on resume, so a resumed run continues bit for bit.

use crate::error::{Error, Result};
use candle_core::backprop::GradStore;
use candle_core::{Device, Tensor, Var};
use candle_nn::Optimizer;
use std::collections::HashMap;
use std::path::Path;

/// Adam's hyper-parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdamConfig {
    /// Learning rate (the trainer sets it per step from its schedule).
    pub lr: f64,
    /// Decay of the first moment.
    pub beta1: f64,
    /// Decay of the second moment.
    pub beta2: f64,
    /// Added to the root of the second moment.
    pub eps: f64,
}

impl Default for AdamConfig {
    /// The paper's Adam (0.9, 0.999) with the usual epsilon.
    fn default() -> Self {
        AdamConfig {
            lr: 1e-3,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
        }
    }
}

/// Adam over named variables: the names key the saved moments.
pub struct Adam {
    vars: Vec<(String, Var)>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    t: usize,
    cfg: AdamConfig,
}

impl Adam {
    /// Adam over `vars` (name, variable), moments at zero.
    pub fn named(vars: Vec<(String, Var)>, cfg: AdamConfig) -> Result<Self> {
        let m = vars
            .iter()
            .map(|(_, v)| v.zeros_like())
            .collect::<candle_core::Result<Vec<_>>>()?;
        let v = m.clone();
        Ok(Adam {
            vars,
            m,
            v,
            t: 0,
            cfg,
        })
    }

    /// The optimizer state as named tensors (moments and the step count).
    pub fn state(&self) -> Result<HashMap<String, Tensor>> {
        let mut s = HashMap::new();
        for (i, (name, _)) in self.vars.iter().enumerate() {
            s.insert(format!("m.{name}"), self.m[i].clone());
            s.insert(format!("v.{name}"), self.v[i].clone());
        }
        s.insert("t".into(), Tensor::new(&[self.t as f32], &Device::Cpu)?);
        Ok(s)
    }

    /// Restores the state saved by [`Adam::state`].
    pub fn load_state(&mut self, path: &Path) -> Result<()> {
        let s = candle_core::safetensors::load(path, &Device::Cpu).map_err(|source| {
            Error::Weights {
                path: path.to_path_buf(),
                source,
            }
        })?;
        let missing = |key: String| Error::Checkpoint {
            path: path.to_path_buf(),
            reason: format!("the optimizer state lacks {key}"),
        };
        for (i, (name, _)) in self.vars.iter().enumerate() {
            let get = |k: String| s.get(&k).cloned().ok_or_else(|| missing(k));
            self.m[i] = get(format!("m.{name}"))?;
            self.v[i] = get(format!("v.{name}"))?;
        }
        let t = s.get("t").ok_or_else(|| missing("t".into()))?;
        self.t = t.to_vec1::<f32>()?[0] as usize;
        Ok(())
    }

    #[cfg(test)]
    fn moments(&self) -> impl Iterator<Item = &Tensor> {
        self.m.iter().chain(&self.v)
    }
}

impl Optimizer for Adam {
    type Config = AdamConfig;

    /// Variables without names get their index as name (state saved by [`Adam::named`] runs
    /// does not load into these).
    fn new(vars: Vec<Var>, cfg: AdamConfig) -> candle_core::Result<Self> {
        let named = vars
            .into_iter()
            .enumerate()
            .map(|(i, v)| (i.to_string(), v))
            .collect();
        Adam::named(named, cfg).map_err(candle_core::Error::wrap)
    }

    /// One update; variables without a gradient are left alone.
    fn step(&mut self, grads: &GradStore) -> candle_core::Result<()> {
        let AdamConfig {
            lr,
            beta1,
            beta2,
            eps,
        } = self.cfg;
        self.t += 1;
        let bc1 = 1.0 - beta1.powi(self.t as i32);
        let bc2 = 1.0 - beta2.powi(self.t as i32);
        for (i, (_, var)) in self.vars.iter().enumerate() {
            let Some(g) = grads.get(var) else { continue };
            let m = ((&self.m[i] * beta1)? + (g * (1.0 - beta1))?)?;
            let v = ((&self.v[i] * beta2)? + (g.sqr()? * (1.0 - beta2))?)?;
            let upd = ((&m / bc1)? / ((&v / bc2)?.sqrt()? + eps)?)?;
            var.set(&(var.as_tensor() - (upd * lr)?)?)?;
            // Detached: the moments would otherwise keep a chain back to every earlier step's
            // gradients alive (a leak of the whole optimizer history).
            self.m[i] = m.detach();
            self.v[i] = v.detach();
        }
        Ok(())
    }

    fn learning_rate(&self) -> f64 {
        self.cfg.lr
    }

    fn set_learning_rate(&mut self, lr: f64) {
        self.cfg.lr = lr;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::DType;
    use candle_nn::{VarBuilder, VarMap};
    use cbem_nn::init::named_vars;

    #[test]
    fn adam_moments_hold_no_graph_and_memory_stays_flat() {
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
        let w = vb.get((64, 64), "w").unwrap();
        let mut adam = Adam::named(named_vars(&vm), AdamConfig::default()).unwrap();
        adam.set_learning_rate(1e-2);
        for _ in 0..3 {
            let loss = w.sqr().unwrap().sum_all().unwrap();
            adam.backward_step(&loss).unwrap();
        }
        // a moment that tracked its op would chain every step's gradients together
        assert!(adam.moments().all(|t| !t.track_op()));
    }

    #[test]
    fn state_round_trips_through_a_file() {
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
        let w = vb.get((3, 5), "w").unwrap();
        let mut a = Adam::named(named_vars(&vm), AdamConfig::default()).unwrap();
        a.backward_step(&w.sqr().unwrap().sum_all().unwrap())
            .unwrap();
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("optim.safetensors");
        candle_core::safetensors::save(&a.state().unwrap(), &p).unwrap();
        let mut b = Adam::named(named_vars(&vm), AdamConfig::default()).unwrap();
        b.load_state(&p).unwrap();
        assert_eq!(b.t, 1);
        let flat = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(flat(&a.m[0]), flat(&b.m[0]));
        assert_eq!(flat(&a.v[0]), flat(&b.v[0]));
        // a state saved for other variables is refused with the missing name
        let vm2 = VarMap::new();
        VarBuilder::from_varmap(&vm2, DType::F32, &Device::Cpu)
            .get((3, 5), "other")
            .unwrap();
        let mut c = Adam::named(named_vars(&vm2), AdamConfig::default()).unwrap();
        let err = c.load_state(&p).unwrap_err().to_string();
        assert!(err.contains("m.other"), "{err}");
    }
}
