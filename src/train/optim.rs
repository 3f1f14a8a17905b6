//! AdamW with decoupled weight decay, global-norm gradient clipping and a learning-rate schedule, over named
//! candle `Var`s. Ours rather than candle-nn's so that the moment estimates can be checkpointed and a run resumed
//! exactly (`--resume`).

use super::TrainError;
use candle_core::backprop::GradStore;
use candle_core::{Device, Tensor, Var};
use std::collections::HashMap;
use std::path::Path;

/// Learning-rate schedule.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LrSchedule {
    /// Constant rate.
    Constant,
    /// Linear warm-up then cosine decay to `final_frac` of the base rate at `total_steps`.
    WarmupCosine {
        warmup_steps: usize,
        total_steps: usize,
        final_frac: f64,
    },
    /// Multiply by `gamma` at each milestone step (MinkUNeXt's MultiStepLR).
    MultiStep { milestones: Vec<usize>, gamma: f64 },
}

impl LrSchedule {
    /// Rate at `step` for base rate `base`.
    pub fn rate(&self, base: f64, step: usize) -> f64 {
        match self {
            Self::Constant => base,
            Self::WarmupCosine {
                warmup_steps,
                total_steps,
                final_frac,
            } => {
                if step < *warmup_steps {
                    return base * (step + 1) as f64 / *warmup_steps as f64;
                }
                let span = total_steps.saturating_sub(*warmup_steps).max(1) as f64;
                let t = ((step - warmup_steps) as f64 / span).min(1.0);
                let cos = 0.5 * (1.0 + (std::f64::consts::PI * t).cos());
                base * (final_frac + (1.0 - final_frac) * cos)
            }
            Self::MultiStep { milestones, gamma } => {
                base * gamma.powi(milestones.iter().filter(|&&m| step >= m).count() as i32)
            }
        }
    }
}

/// AdamW hyper-parameters.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct AdamWParams {
    /// Base learning rate.
    pub lr: f64,
    /// β1.
    pub beta1: f64,
    /// β2.
    pub beta2: f64,
    /// ε.
    pub eps: f64,
    /// Decoupled weight decay.
    pub weight_decay: f64,
    /// Clip the global gradient norm to this (0 = off).
    pub clip_norm: f64,
}

impl Default for AdamWParams {
    fn default() -> Self {
        Self {
            lr: 1e-3,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 1e-4,
            clip_norm: 10.0,
        }
    }
}

/// The optimiser state.
pub struct AdamW {
    vars: Vec<(String, Var)>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    /// Steps taken.
    pub step: usize,
    /// Hyper-parameters.
    pub params: AdamWParams,
}

/// What one step did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepInfo {
    /// Global gradient norm before clipping.
    pub grad_norm: f64,
    /// Learning rate used.
    pub lr: f64,
}

impl AdamW {
    /// An optimiser over named variables (names key the checkpointed state).
    pub fn new(vars: Vec<(String, Var)>, params: AdamWParams) -> Result<Self, TrainError> {
        let m = vars
            .iter()
            .map(|(_, v)| v.as_tensor().zeros_like())
            .collect::<Result<Vec<_>, _>>()?;
        let v = m.clone();
        Ok(Self {
            vars,
            m,
            v,
            step: 0,
            params,
        })
    }

    /// One update with learning rate `lr`; variables without a gradient are left alone.
    pub fn step(&mut self, grads: &GradStore, lr: f64) -> Result<StepInfo, TrainError> {
        let mut sq = 0.0f64;
        for (_, var) in &self.vars {
            if let Some(g) = grads.get(var.as_tensor()) {
                sq += g
                    .sqr()?
                    .sum_all()?
                    .to_dtype(candle_core::DType::F64)?
                    .to_scalar::<f64>()?;
            }
        }
        let grad_norm = sq.sqrt();
        let scale = if self.params.clip_norm > 0.0 && grad_norm > self.params.clip_norm {
            self.params.clip_norm / grad_norm
        } else {
            1.0
        };
        self.step += 1;
        let p = self.params;
        let (bc1, bc2) = (
            1.0 - p.beta1.powi(self.step as i32),
            1.0 - p.beta2.powi(self.step as i32),
        );
        for (i, (_, var)) in self.vars.iter().enumerate() {
            let Some(g) = grads.get(var.as_tensor()) else {
                continue;
            };
            // Gradients from `backward` still reference the forward graph: detach them, or the moment estimates
            // would keep every step's graph alive (unbounded memory).
            let g = (g.detach() * scale)?;
            self.m[i] = ((&self.m[i] * p.beta1)? + (&g * (1.0 - p.beta1))?)?.detach();
            self.v[i] = ((&self.v[i] * p.beta2)? + (g.sqr()? * (1.0 - p.beta2))?)?.detach();
            let m_hat = (&self.m[i] / bc1)?;
            let v_hat = (&self.v[i] / bc2)?;
            let update = m_hat.div(&(v_hat.sqrt()? + p.eps)?)?;
            let decayed = (var.as_tensor().detach() * (1.0 - lr * p.weight_decay))?;
            var.set(&(decayed - (update * lr)?)?.detach())?;
        }
        Ok(StepInfo { grad_norm, lr })
    }

    /// Writes the moment estimates and the step count (safetensors).
    pub fn save_state(&self, path: &Path) -> Result<(), TrainError> {
        let mut map: HashMap<String, Tensor> = HashMap::new();
        for (i, (name, _)) in self.vars.iter().enumerate() {
            map.insert(format!("m.{name}"), self.m[i].clone());
            map.insert(format!("v.{name}"), self.v[i].clone());
        }
        map.insert(
            "step".into(),
            Tensor::new(&[self.step as u32], &Device::Cpu)?,
        );
        candle_core::safetensors::save(&map, path)?;
        Ok(())
    }

    /// Restores state written by [`AdamW::save_state`]; every variable must be present with its shape.
    pub fn load_state(&mut self, path: &Path) -> Result<(), TrainError> {
        let map = candle_core::safetensors::load(path, &Device::Cpu)?;
        for (i, (name, var)) in self.vars.iter().enumerate() {
            for (prefix, slot) in [("m", &mut self.m[i]), ("v", &mut self.v[i])] {
                let t = map.get(&format!("{prefix}.{name}")).ok_or_else(|| {
                    TrainError::Shape(format!("optimiser state lacks {prefix}.{name}"))
                })?;
                if t.dims() != var.as_tensor().dims() {
                    return Err(TrainError::Shape(format!(
                        "optimiser state {prefix}.{name} has shape {:?}",
                        t.dims()
                    )));
                }
                *slot = t.clone();
            }
        }
        let step = map
            .get("step")
            .ok_or_else(|| TrainError::Shape("optimiser state lacks step".into()))?;
        self.step = step.to_vec1::<u32>()?[0] as usize;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn minimises_a_quadratic_and_resumes_exactly() {
        let target = Tensor::new(&[3.0f32, -2.0, 0.5], &Device::Cpu).unwrap();
        let run = |steps: usize,
                   resume_from: Option<&Path>,
                   save_to: Option<&Path>,
                   start: Option<Vec<f32>>| {
            let init = start.unwrap_or(vec![0.0; 3]);
            let x = Var::from_vec(init, 3, &Device::Cpu).unwrap();
            let params = AdamWParams {
                lr: 0.1,
                weight_decay: 0.0,
                ..AdamWParams::default()
            };
            let mut opt = AdamW::new(vec![("x".into(), x.clone())], params).unwrap();
            if let Some(p) = resume_from {
                opt.load_state(p).unwrap();
            }
            for _ in 0..steps {
                let loss = x
                    .as_tensor()
                    .sub(&target)
                    .unwrap()
                    .sqr()
                    .unwrap()
                    .sum_all()
                    .unwrap();
                let g = loss.backward().unwrap();
                opt.step(&g, 0.1).unwrap();
            }
            if let Some(p) = save_to {
                opt.save_state(p).unwrap();
            }
            (x.as_tensor().to_vec1::<f32>().unwrap(), opt.step)
        };
        let (full, _) = run(200, None, None, None);
        for (a, b) in full.iter().zip([3.0, -2.0, 0.5]) {
            assert!((a - b).abs() < 0.05, "{full:?}");
        }
        let dir = tempfile::tempdir().unwrap();
        let state = dir.path().join("opt.safetensors");
        let (half, steps) = run(100, None, Some(&state), None);
        assert_eq!(steps, 100);
        let (resumed, steps) = run(100, Some(&state), None, Some(half));
        assert_eq!(steps, 200);
        for (a, b) in resumed.iter().zip(&full) {
            assert!((a - b).abs() < 1e-5, "{resumed:?} vs {full:?}");
        }
    }

    #[test]
    fn schedules() {
        let c = LrSchedule::WarmupCosine {
            warmup_steps: 10,
            total_steps: 110,
            final_frac: 0.1,
        };
        assert!((c.rate(1.0, 0) - 0.1).abs() < 1e-12);
        assert!((c.rate(1.0, 10) - 1.0).abs() < 1e-12);
        assert!((c.rate(1.0, 110) - 0.1).abs() < 1e-12);
        let m = LrSchedule::MultiStep {
            milestones: vec![5, 8],
            gamma: 0.1,
        };
        assert!((m.rate(1.0, 4) - 1.0).abs() < 1e-12 && (m.rate(1.0, 9) - 0.01).abs() < 1e-12);
    }
}
