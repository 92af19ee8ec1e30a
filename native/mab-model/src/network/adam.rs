//! [`Adam`]: plain Adam in one pass per tensor.

use super::*;

/// Adam (Kingma & Ba) with no weight decay, the same update as `candle_nn::AdamW` with
/// `weight_decay: 0.0`, done in one pass per tensor instead of a dozen candle ops (which
/// spent about a tenth of a training step). Moments are kept on the host.
pub struct Adam {
    vars: Vec<candle_core::Var>,
    /// First and second moment per variable, in the order given to [`Adam::new`].
    pub m: Vec<Vec<f32>>,
    pub v: Vec<Vec<f32>>,
    /// Steps taken (for the bias correction).
    pub step: u64,
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    /// Per variable, in order: the norms of the last step (all zero for a variable that had
    /// no gradient), for the training log.
    pub last: Vec<StepNorms>,
    /// Scale the gradients down to this global L2 norm when they exceed it (`None`: never).
    pub max_grad_norm: Option<f64>,
    /// The global gradient norm of the last step, before clipping (0 without clipping).
    pub last_global_norm: f64,
}

/// L2 norms of one variable's gradient, its update and its weights after the update.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct StepNorms {
    pub grad: f64,
    pub update: f64,
    pub weight: f64,
}

impl Adam {
    /// Betas 0.9 and 0.999, epsilon 1e-8 (candle's and PyTorch's defaults).
    pub fn new(vars: Vec<candle_core::Var>, lr: f64) -> Self {
        let m = vars.iter().map(|v| vec![0f32; v.elem_count()]).collect();
        let v = vars.iter().map(|v| vec![0f32; v.elem_count()]).collect();
        Adam {
            vars,
            m,
            v,
            step: 0,
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            last: Vec::new(),
            max_grad_norm: None,
            last_global_norm: 0.0,
        }
    }

    pub fn vars(&self) -> &[candle_core::Var] {
        &self.vars
    }

    /// One update from the gradients of a backward pass; variables without a gradient are
    /// left alone (their moments too).
    pub fn step(&mut self, grads: &candle_core::backprop::GradStore) -> Result<()> {
        let mut marks = Marks::start();
        self.step += 1;
        let t = self.step.min(i32::MAX as u64) as i32;
        let scale_m = (1.0 / (1.0 - self.beta1.powi(t))) as f32;
        let scale_v = (1.0 / (1.0 - self.beta2.powi(t))) as f32;
        // Constants rounded from f64 once, as candle does.
        let (b1, b2) = (self.beta1 as f32, self.beta2 as f32);
        let (c1, c2) = ((1.0 - self.beta1) as f32, (1.0 - self.beta2) as f32);
        let (lr, eps) = (self.lr as f32, self.eps as f32);
        // Gradient clipping by the global norm over every variable.
        let mut clip = 1f32;
        if let Some(max) = self.max_grad_norm {
            let mut sq = 0f64;
            for var in &self.vars {
                if let Some(g) = grads.get(var.as_tensor()) {
                    sq += g
                        .to_dtype(DType::F64)?
                        .sqr()?
                        .sum_all()?
                        .to_scalar::<f64>()?;
                }
            }
            let norm = sq.sqrt();
            self.last_global_norm = norm;
            if norm > max {
                clip = (max / norm) as f32;
            }
        }
        self.last.clear();
        for ((var, m), v) in self.vars.iter().zip(&mut self.m).zip(&mut self.v) {
            let Some(g) = grads.get(var.as_tensor()) else {
                self.last.push(StepNorms::default());
                continue;
            };
            let mut g = values(&g.to_dtype(DType::F32)?)?;
            if clip < 1.0 {
                g.iter_mut().for_each(|v| *v *= clip);
            }
            let mut theta = values(&var.as_tensor().to_dtype(DType::F32)?)?;
            if g.len() != theta.len() || m.len() != theta.len() {
                return Err(Error::Shape(format!(
                    "Adam: gradient of {} values for a variable of {}",
                    g.len(),
                    theta.len()
                )));
            }
            // Per chunk: sums of squares of the gradient, the update and the new weights,
            // added in chunk order (the same figures on any thread count).
            let sums: Vec<[f64; 3]> = theta
                .par_chunks_mut(16384)
                .zip(m.par_chunks_mut(16384))
                .zip(v.par_chunks_mut(16384))
                .zip(g.par_chunks(16384))
                .map(|(((th, m), v), g)| {
                    let k = AdamConsts {
                        b1,
                        b2,
                        c1,
                        c2,
                        scale_m,
                        scale_v,
                        lr,
                        eps,
                    };
                    wide(
                        #[inline(always)]
                        || adam_chunk(k, th, m, v, g),
                    )
                })
                .collect();
            let total = sums
                .iter()
                .fold([0f64; 3], |a, s| [a[0] + s[0], a[1] + s[1], a[2] + s[2]]);
            self.last.push(StepNorms {
                grad: total[0].sqrt(),
                update: total[1].sqrt(),
                weight: total[2].sqrt(),
            });
            let t = Tensor::from_vec(theta, var.shape(), var.device())?.to_dtype(var.dtype())?;
            var.set(&t)?;
        }
        marks.mark("Adam update", 0.0);
        Ok(())
    }
}

/// The update's constants, in f32.
#[derive(Clone, Copy)]
struct AdamConsts {
    b1: f32,
    b2: f32,
    c1: f32,
    c2: f32,
    scale_m: f32,
    scale_v: f32,
    lr: f32,
    eps: f32,
}

/// Lanes of the norms' partial sums: eight f64 sums per norm side by side, so the loop
/// vectorises instead of waiting on one chain of additions per norm.
const LANES: usize = 8;

/// Adam on one chunk of a variable (`th` the weights, `m` and `v` the moments, `g` the
/// gradient), returning the sums of squares of the gradient, the update and the new weights.
#[inline(always)]
fn adam_chunk(k: AdamConsts, th: &mut [f32], m: &mut [f32], v: &mut [f32], g: &[f32]) -> [f64; 3] {
    let mut acc = [[0f64; LANES]; 3];
    let one = |i: usize, th: &mut [f32], m: &mut [f32], v: &mut [f32]| -> [f64; 3] {
        m[i] = m[i] * k.b1 + g[i] * k.c1;
        v[i] = v[i] * k.b2 + g[i] * g[i] * k.c2;
        let adjusted = (m[i] * k.scale_m) / ((v[i] * k.scale_v).sqrt() + k.eps);
        let du = adjusted * k.lr;
        th[i] -= du;
        [g[i] as f64, du as f64, th[i] as f64]
    };
    let whole = th.len() / LANES * LANES;
    for base in (0..whole).step_by(LANES) {
        for lane in 0..LANES {
            let vals = one(base + lane, th, m, v);
            for (a, x) in acc.iter_mut().zip(vals) {
                a[lane] += x * x;
            }
        }
    }
    for i in whole..th.len() {
        let vals = one(i, th, m, v);
        for (a, x) in acc.iter_mut().zip(vals) {
            a[0] += x * x;
        }
    }
    acc.map(|a| a.iter().sum())
}
