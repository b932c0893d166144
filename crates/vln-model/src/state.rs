//! State update after a step (`gru` | `direct` | `none`) and the critic head.

use candle_core::{Result, Tensor};
use candle_nn::{Init, VarBuilder};

use crate::nn::{Linear, Mode};

/// A GRU cell with PyTorch `nn.GRUCell` semantics and parameter layout: `weight_ih` and
/// `weight_hh` are `[3H, H]`, `bias_ih` and `bias_hh` are `[3H]`, gates stacked in the order
/// r, z, n.
///
/// `r = σ(W_ir x + b_ir + W_hr h + b_hr)`, `z = σ(W_iz x + b_iz + W_hz h + b_hz)`,
/// `n = tanh(W_in x + b_in + r ⊙ (W_hn h + b_hn))`, `h' = (1 − z) ⊙ n + z ⊙ h`.
#[derive(Clone, Debug)]
pub struct GruCell {
    input: Linear,
    hidden: Linear,
    size: usize,
}

impl GruCell {
    /// Loads `weight_ih`, `weight_hh`, `bias_ih`, `bias_hh` (new variables: PyTorch's
    /// uniform(-1/sqrt(H), 1/sqrt(H))).
    pub fn load(vb: VarBuilder, size: usize) -> Result<Self> {
        let k = 1.0 / (size as f64).sqrt();
        let init = Init::Uniform { lo: -k, up: k };
        let w_ih = vb.get_with_hints((3 * size, size), "weight_ih", init)?;
        let w_hh = vb.get_with_hints((3 * size, size), "weight_hh", init)?;
        let b_ih = vb.get_with_hints(3 * size, "bias_ih", init)?;
        let b_hh = vb.get_with_hints(3 * size, "bias_hh", init)?;
        Ok(GruCell {
            input: Linear::new(w_ih, Some(b_ih)),
            hidden: Linear::new(w_hh, Some(b_hh)),
            size,
        })
    }

    /// Packs both products for the inference kernel.
    pub fn pack_for_inference(&mut self, precision: crate::kernels::PackedPrecision) -> Result<()> {
        self.input.pack_for_inference_with(precision)?;
        self.hidden.pack_for_inference_with(precision)
    }

    /// `x`, `h`: `[B, H]` -> `h'`: `[B, H]`.
    pub fn forward(&self, x: &Tensor, h: &Tensor) -> Result<Tensor> {
        let gi = self.input.forward(x)?;
        let gh = self.hidden.forward(h)?;
        let s = self.size;
        let r = candle_nn::ops::sigmoid(&(gi.narrow(1, 0, s)? + gh.narrow(1, 0, s)?)?)?;
        let z = candle_nn::ops::sigmoid(&(gi.narrow(1, s, s)? + gh.narrow(1, s, s)?)?)?;
        let n = (gi.narrow(1, 2 * s, s)? + (r * gh.narrow(1, 2 * s, s)?)?)?.tanh()?;
        // (1 - z) * n + z * h == n + z * (h - n)
        n.clone() + (z * (h - n)?)?
    }
}

/// The critic (training only): `Linear(H, 512) -> ReLU -> Dropout -> Linear(512, 1)` on the
/// state, named `critic.state2value.0` and `critic.state2value.3` as in the reference code.
#[derive(Clone, Debug)]
pub struct Critic {
    first: Linear,
    second: Linear,
    dropout: f64,
}

impl Critic {
    /// Loads `state2value.0` and `state2value.3` under `vb`.
    pub fn load(vb: VarBuilder, hidden: usize, critic_hidden: usize, dropout: f64) -> Result<Self> {
        let v = vb.pp("state2value");
        Ok(Critic {
            first: Linear::load(v.pp("0"), hidden, critic_hidden)?,
            second: Linear::load(v.pp("3"), critic_hidden, 1)?,
            dropout,
        })
    }

    /// `[B, H]` -> values `[B]`.
    pub fn forward(&self, state: &Tensor, mode: Mode) -> Result<Tensor> {
        let h = self.first.forward(state)?.relu()?;
        let h = crate::nn::dropout(&h, self.dropout, mode)?;
        self.second.forward(&h)?.squeeze(1)
    }
}
