//! The fully connected layer the encoder, the attention and the decoder are made of (its own
//! module so that `attention` and `network` both use it without using each other).

use candle_core::Tensor;
use candle_nn::{Init, VarBuilder};

use crate::error::Result;

/// A fully connected layer, `y = x Wᵀ + b`, weights `weight (out, in)` and `bias (out)`.
#[derive(Clone, Debug)]
pub struct Dense {
    pub weight: Tensor,
    pub bias: Tensor,
}

impl Dense {
    pub fn new(input: usize, output: usize, vb: VarBuilder) -> Result<Self> {
        // Zeros as the hint: a VarMap-backed builder would otherwise spend time drawing from
        // candle's unseeded generator, which `init_varmap` overwrites anyway.
        Ok(Dense {
            weight: vb.get_with_hints((output, input), "weight", Init::Const(0.0))?,
            bias: vb.get_with_hints(output, "bias", Init::Const(0.0))?,
        })
    }

    /// The same layer cut from the autograd graph (shares storage).
    pub fn detached(&self) -> Dense {
        Dense {
            weight: self.weight.detach(),
            bias: self.bias.detach(),
        }
    }

    /// `x: (N, in) -> (N, out)`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        Ok(x.matmul(&self.weight.t()?)?.broadcast_add(&self.bias)?)
    }
}
