//! BiMatting's unit (spec §2): a ReActNet-A-like two-stage block with mean-centred binary
//! weights. Stage 1: `sign(x + move11)` → 3×3 (ci→ci, stride) → BN, + x (ceil-mode average pool
//! for stride 2), then move12 / PReLU / move13. Stage 2: `sign(out1 + move21)` → 1×1 → BN + out1,
//! with 2 or 4 parallel 1×1 convs concatenated for `co = 2ci / 4ci`, or one conv plus the mean
//! of the channel halves of out1 for `co = ci/2`; then move22 / PReLU / move23.
use super::{Forward, UnitConfig};
use crate::error::{NnError, Result};
use crate::layers::ops::{avg_pool2_ceil, halves};
use crate::layers::{ActBinarizer, ActBinarizerKind, BatchNorm2d, BinaryConv2d, LearnableBias, PRelu, WeightBinarizer};
use burn::module::Module;
use burn::tensor::{Device, Tensor};

#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct BiMattingConfig;

#[derive(Module, Debug)]
pub struct BiMattingUnit {
    pub move11: LearnableBias,
    pub binary_3x3: BinaryConv2d,
    pub bn1: BatchNorm2d,
    pub move12: LearnableBias,
    pub prelu1: PRelu,
    pub move13: LearnableBias,
    pub move21: LearnableBias,
    /// `co = ci`: keys `binary_pw` / `bn2`.
    pub binary_pw: Option<BinaryConv2d>,
    pub bn2: Option<BatchNorm2d>,
    /// `co ≠ ci`: keys `binary_pw_down{1..4}` / `bn2_{1..4}`.
    pub binary_pw_down1: Option<BinaryConv2d>,
    pub binary_pw_down2: Option<BinaryConv2d>,
    pub binary_pw_down3: Option<BinaryConv2d>,
    pub binary_pw_down4: Option<BinaryConv2d>,
    pub bn2_1: Option<BatchNorm2d>,
    pub bn2_2: Option<BatchNorm2d>,
    pub bn2_3: Option<BatchNorm2d>,
    pub bn2_4: Option<BatchNorm2d>,
    pub move22: LearnableBias,
    pub prelu2: PRelu,
    pub move23: LearnableBias,
    pub binary_activation: ActBinarizer,
    #[module(skip)]
    pub in_channels: usize,
    #[module(skip)]
    pub out_channels: usize,
    #[module(skip)]
    pub stride: usize,
}

impl BiMattingUnit {
    pub fn new(ci: usize, co: usize, stride: usize, device: &Device) -> Result<Self> {
        if stride != 1 && stride != 2 {
            return Err(NnError::Config(format!("BiMatting unit stride must be 1 or 2, got {stride}")));
        }
        let branches = if co == ci {
            0
        } else if co == 2 * ci {
            2
        } else if co == 4 * ci {
            4
        } else if 2 * co == ci {
            1
        } else {
            return Err(NnError::Config(format!("BiMatting unit {ci} -> {co}: out must be in, 2·in, 4·in or in/2")));
        };
        let pw = |o: usize| BinaryConv2d::new(ci, o, 1, 1, 0, 1, WeightBinarizer::CenteredScaledSign, device);
        let branch_out = if branches == 1 { co } else { ci };
        let down = |i: usize| (branches >= i && branches > 0 && (branches != 1 || i == 1)).then(|| pw(branch_out));
        let bn = |i: usize| (branches >= i && branches > 0 && (branches != 1 || i == 1)).then(|| BatchNorm2d::new(branch_out, device));
        Ok(Self {
            move11: LearnableBias::new(ci, device),
            binary_3x3: BinaryConv2d::new(ci, ci, 3, stride, 1, 1, WeightBinarizer::CenteredScaledSign, device),
            bn1: BatchNorm2d::new(ci, device),
            move12: LearnableBias::new(ci, device),
            prelu1: PRelu::new(ci, device),
            move13: LearnableBias::new(ci, device),
            move21: LearnableBias::new(ci, device),
            binary_pw: (branches == 0).then(|| pw(co)),
            bn2: (branches == 0).then(|| BatchNorm2d::new(co, device)),
            binary_pw_down1: down(1),
            binary_pw_down2: down(2),
            binary_pw_down3: down(3),
            binary_pw_down4: down(4),
            bn2_1: bn(1),
            bn2_2: bn(2),
            bn2_3: bn(3),
            bn2_4: bn(4),
            move22: LearnableBias::new(co, device),
            prelu2: PRelu::new(co, device),
            move23: LearnableBias::new(co, device),
            binary_activation: ActBinarizer::new(ActBinarizerKind::ClipSte, device),
            in_channels: ci,
            out_channels: co,
            stride,
        })
    }
}

impl Forward for BiMattingUnit {
    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let out1 = self.bn1.forward(self.binary_3x3.forward(self.binary_activation.forward(self.move11.forward(x.clone()))));
        let x = if self.stride == 2 { avg_pool2_ceil(x) } else { x };
        let out1 = self.move13.forward(self.prelu1.forward(self.move12.forward(x + out1)));
        let signed = self.binary_activation.forward(self.move21.forward(out1.clone()));
        let out2 = if let (Some(pw), Some(bn)) = (&self.binary_pw, &self.bn2) {
            bn.forward(pw.forward(signed)) + out1
        } else if self.out_channels * 2 == self.in_channels {
            let (a, b) = halves(out1);
            let pw = self.binary_pw_down1.as_ref().expect("halving conv");
            let bn = self.bn2_1.as_ref().expect("halving bn");
            bn.forward(pw.forward(signed)) + (a + b) / 2.0
        } else {
            let convs = [&self.binary_pw_down1, &self.binary_pw_down2, &self.binary_pw_down3, &self.binary_pw_down4];
            let bns = [&self.bn2_1, &self.bn2_2, &self.bn2_3, &self.bn2_4];
            let parts: Vec<Tensor<4>> = convs
                .iter()
                .zip(bns.iter())
                .filter_map(|(c, b)| Some((c.as_ref()?, b.as_ref()?)))
                .map(|(c, b)| b.forward(c.forward(signed.clone())) + out1.clone())
                .collect();
            Tensor::cat(parts, 1)
        };
        self.move23.forward(self.prelu2.forward(self.move22.forward(out2)))
    }
}

impl UnitConfig for BiMattingConfig {
    type Unit = BiMattingUnit;
    fn unit(&self, ci: usize, co: usize, stride: usize, device: &Device) -> Result<BiMattingUnit> {
        BiMattingUnit::new(ci, co, stride, device)
    }
}
