//! AdamW as `torch.optim.AdamW` computes it (decoupled decay, bias-corrected moments), with
//! its state exposed so checkpoints can save and restore it (candle's keeps it private).

use candle_core::{Result, Tensor, Var};
use std::collections::HashMap;

use super::recipe::AdamWRecipe;

pub struct AdamW {
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    /// Steps taken (bias correction uses t + 1 for the next one).
    pub t: u64,
}

impl AdamW {
    pub fn new(vars: &[Var]) -> Result<Self> {
        let zeros = |v: &Var| v.zeros_like();
        Ok(Self {
            m: vars.iter().map(zeros).collect::<Result<_>>()?,
            v: vars.iter().map(zeros).collect::<Result<_>>()?,
            t: 0,
        })
    }

    /// One update of every var with its gradient (`grads[i]` for `vars[i]`).
    pub fn step(&mut self, vars: &[Var], grads: &[Tensor], lr: f64, c: &AdamWRecipe) -> Result<()> {
        self.t += 1;
        let bc1 = 1.0 - c.beta1.powi(self.t as i32);
        let bc2 = 1.0 - c.beta2.powi(self.t as i32);
        for (i, (var, g)) in vars.iter().zip(grads).enumerate() {
            let m = ((&self.m[i] * c.beta1)? + (g * (1.0 - c.beta1))?)?;
            let v = ((&self.v[i] * c.beta2)? + (g.sqr()? * (1.0 - c.beta2))?)?;
            let denom = ((&v / bc2)?.sqrt()? + c.eps)?;
            let update = ((&m / bc1)? / denom)?;
            let decayed = (var.as_tensor() * (1.0 - lr * c.weight_decay))?;
            var.set(&(decayed - (update * lr)?)?)?;
            self.m[i] = m;
            self.v[i] = v;
        }
        Ok(())
    }

    pub fn state(&self) -> HashMap<String, Tensor> {
        let mut out = HashMap::new();
        for (i, (m, v)) in self.m.iter().zip(&self.v).enumerate() {
            out.insert(format!("exp_avg.{i}"), m.clone());
            out.insert(format!("exp_avg_sq.{i}"), v.clone());
        }
        out
    }

    pub fn restore(&mut self, state: &HashMap<String, Tensor>, t: u64) -> Result<()> {
        for i in 0..self.m.len() {
            for (key, slot) in [("exp_avg", &mut self.m[i]), ("exp_avg_sq", &mut self.v[i])] {
                let name = format!("{key}.{i}");
                let s = state.get(&name).ok_or_else(|| {
                    candle_core::Error::Msg(format!("optimizer state: no {name}"))
                })?;
                if s.dims() != slot.dims() {
                    candle_core::bail!(
                        "optimizer state {name}: shape {:?}, expected {:?}",
                        s.dims(),
                        slot.dims()
                    );
                }
                // Checkpoints are read on the CPU; the moments live where the vars do.
                *slot = s.to_device(slot.device())?;
            }
        }
        self.t = t;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn matches_torch_adamw_by_hand() {
        // torch.optim.AdamW(lr=0.1, betas=(0.9, 0.999), eps=1e-8, weight_decay=0.01) on
        // p=[1.0, -2.0] with grads [0.5, -1.0] then [0.1, 0.2], worked out from its formula.
        let c = AdamWRecipe {
            lr: 0.1,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 0.01,
            max_grad_norm: 0.0,
        };
        let dev = Device::Cpu;
        let p = Var::new(&[1.0f32, -2.0], &dev).unwrap();
        let mut opt = AdamW::new(std::slice::from_ref(&p)).unwrap();
        let (mut want, mut m, mut v) = ([1.0f64, -2.0], [0.0f64; 2], [0.0f64; 2]);
        for (t, g) in [[0.5f64, -1.0], [0.1, 0.2]].iter().enumerate() {
            let gt = Tensor::new(&[g[0] as f32, g[1] as f32], &dev).unwrap();
            opt.step(std::slice::from_ref(&p), &[gt], 0.1, &c).unwrap();
            for k in 0..2 {
                want[k] *= 1.0 - 0.1 * 0.01;
                m[k] = 0.9 * m[k] + 0.1 * g[k];
                v[k] = 0.999 * v[k] + 0.001 * g[k] * g[k];
                let mh = m[k] / (1.0 - 0.9f64.powi(t as i32 + 1));
                let vh = v[k] / (1.0 - 0.999f64.powi(t as i32 + 1));
                want[k] -= 0.1 * mh / (vh.sqrt() + 1e-8);
            }
        }
        let got = p.as_tensor().to_vec1::<f32>().unwrap();
        for k in 0..2 {
            assert!(
                (got[k] as f64 - want[k]).abs() < 1e-6,
                "{got:?} vs {want:?}"
            );
        }
    }
}
