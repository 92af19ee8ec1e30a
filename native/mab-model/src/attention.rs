//! Multi-head self-attention over the frames of a window, with a residual connection:
//! `y = x + out_proj(attend(q_proj x, k_proj x, v_proj x))`.
//!
//! Done as a few large products: one `(B·T, D) × (D, 3D)` projection for q, k and v together
//! (the three weights are kept apart in the file, named like PyTorch's), then the heads folded
//! into the batch so scores and mixing are two batched `(B·heads, T, d)` matmuls, not a loop
//! over heads. The softmax is `candle_nn::ops::softmax`, which has a backward pass
//! (`softmax_last_dim` does not).

use candle_core::{Tensor, D};
use candle_nn::VarBuilder;

use crate::dense::Dense;
use crate::error::{Error, Result};

#[derive(Clone, Debug)]
pub struct SelfAttention {
    pub q_proj: Dense,
    pub k_proj: Dense,
    pub v_proj: Dense,
    pub out_proj: Dense,
    heads: usize,
    head_dim: usize,
}

impl SelfAttention {
    pub fn new(heads: usize, head_dim: usize, vb: VarBuilder) -> Result<Self> {
        let dim = heads * head_dim;
        if dim == 0 {
            return Err(Error::Config(
                "attention needs heads and head_dim > 0".into(),
            ));
        }
        Ok(SelfAttention {
            q_proj: Dense::new(dim, dim, vb.pp("q_proj"))?,
            k_proj: Dense::new(dim, dim, vb.pp("k_proj"))?,
            v_proj: Dense::new(dim, dim, vb.pp("v_proj"))?,
            out_proj: Dense::new(dim, dim, vb.pp("out_proj"))?,
            heads,
            head_dim,
        })
    }

    /// The same layer cut from the autograd graph (shares storage).
    pub fn detached(&self) -> SelfAttention {
        SelfAttention {
            q_proj: self.q_proj.detached(),
            k_proj: self.k_proj.detached(),
            v_proj: self.v_proj.detached(),
            out_proj: self.out_proj.detached(),
            heads: self.heads,
            head_dim: self.head_dim,
        }
    }

    /// `x: (B, T, heads·head_dim) -> (B, T, heads·head_dim)`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (b, t, dim) = x.dims3()?;
        let (nh, hd) = (self.heads, self.head_dim);
        if dim != nh * hd {
            return Err(Error::Shape(format!(
                "attention expects {} channels, got {dim}",
                nh * hd
            )));
        }
        let x2 = x.reshape((b * t, dim))?;
        let w = Tensor::cat(
            &[
                &self.q_proj.weight,
                &self.k_proj.weight,
                &self.v_proj.weight,
            ],
            0,
        )?;
        let bias = Tensor::cat(
            &[&self.q_proj.bias, &self.k_proj.bias, &self.v_proj.bias],
            0,
        )?;
        let qkv = x2.matmul(&w.t()?)?.broadcast_add(&bias)?;
        // (B·T, 3D) -> (3, B, heads, T, d) so each of q, k, v is (B·heads, T, d).
        let qkv = qkv
            .reshape((b, t, 3, nh, hd))?
            .permute((2, 0, 3, 1, 4))?
            .contiguous()?;
        let split = |i: usize| -> Result<Tensor> { Ok(qkv.get(i)?.reshape((b * nh, t, hd))?) };
        let (q, k, v) = (split(0)?, split(1)?, split(2)?);
        let scale = 1.0 / (hd as f64).sqrt();
        let scores = (q.matmul(&k.t()?)? * scale)?;
        let att = candle_nn::ops::softmax(&scores, D::Minus1)?;
        let mixed = att
            .matmul(&v)?
            .reshape((b, nh, t, hd))?
            .transpose(1, 2)?
            .contiguous()?
            .reshape((b * t, dim))?;
        let y = self.out_proj.forward(&mixed)?;
        Ok((x2 + y)?.reshape((b, t, dim))?)
    }
}
