//! Activation binarizers: forward `sign` (sign(0) = 0, as `torch.sign`), backward by a chosen
//! straight-through estimator (spec §1.1, fixtures README §3).
use burn::module::{Module, Param};
use burn::tensor::{Device, Tensor};

/// Which straight-through estimator carries the gradient through the sign.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ActBinarizerKind {
    /// Gradient of `tanh(βx)`, β learnable (BDC, BiSRNet: `Spectral_Binary_Activation`).
    TanhSte,
    /// Gradient 1 for `|x| ≤ 1`, else 0 (BBCU, BiMatting).
    ClipSte,
    /// Bi-Real's polynomial: 2+2x on [−1,0), 2−2x on [0,1), 0 elsewhere (ReActNet).
    ApproxSign,
}

/// A sign activation as a value. Only `TanhSte` has a parameter, `beta` (key `binary_activation.beta`).
#[derive(Module, Debug)]
pub struct ActBinarizer {
    pub beta: Option<Param<Tensor<1>>>,
    #[module(skip)]
    pub kind: ActBinarizerKind,
}

impl ActBinarizer {
    pub fn new(kind: ActBinarizerKind, device: &Device) -> Self {
        let beta = match kind {
            ActBinarizerKind::TanhSte => Some(Param::from_tensor(Tensor::ones([1], device))),
            _ => None,
        };
        Self { beta, kind }
    }

    /// `sign(x)` in value; the surrogate's gradient in backward. Written as
    /// `sign(x) − s(x).detach() + s(x)` exactly like the authors, so the value is the sign up to
    /// one ulp and the gradient is `s'(x)`. Without autodiff only the sign is computed.
    ///
    /// On burn-flex the tanh STE is one fused op with the same gradient (`sign_ste`).
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        if !x.is_tracked() && !self.beta.as_ref().is_some_and(|b| b.val().is_tracked()) {
            return x.sign().detach();
        }
        if let (ActBinarizerKind::TanhSte, Some(beta)) = (self.kind, &self.beta) {
            if super::sign_ste::fused_on(&x.device()) {
                return super::sign_ste::sign_tanh_ste(x, beta.val());
            }
        }
        self.forward_composed(x)
    }

    /// The authors' expression built from burn's ops on any backend (what the fused op is
    /// tested against).
    pub fn forward_composed(&self, x: Tensor<4>) -> Tensor<4> {
        let sign = x.clone().sign().detach();
        let surrogate = self.surrogate(x);
        sign - surrogate.clone().detach() + surrogate
    }

    /// The differentiable stand-in for the sign whose gradient the STE uses.
    fn surrogate(&self, x: Tensor<4>) -> Tensor<4> {
        match self.kind {
            ActBinarizerKind::TanhSte => {
                let beta = self.beta.as_ref().expect("TanhSte has beta").val().reshape([1, 1, 1, 1]);
                (x * beta).tanh()
            }
            ActBinarizerKind::ClipSte => x.clamp(-1.0, 1.0),
            ActBinarizerKind::ApproxSign => {
                // 2c − c|c| with c = clamp(x, −1, 1): equals x²+2x on [−1,0), −x²+2x on [0,1),
                // ±1 outside; its derivative is (2 − 2|x|)·1[|x| ≤ 1], Bi-Real's estimator.
                let c = x.clamp(-1.0, 1.0);
                c.clone() * 2.0 - c.clone() * c.abs()
            }
        }
    }
}
