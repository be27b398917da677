//! The binarized image neck of the -T models, `Binary_CustomFPN_<family>` (spec §3.3): each
//! level's lateral is a chain of log2(in/out) channel reductions, keys
//! `lateral_convs.<level>.l_conv_<level>_<step>`; the coarser lateral is nearest-resized onto the
//! finer and added; `fpn_convs.0` is one unit (out → out).
use super::family::BinaryRecipe;
use crate::error::{NnError, Result};
use crate::spec::AnyUnit;
use crate::units::Forward;
use burn::module::Module;
use burn::tensor::module::interpolate;
use burn::tensor::ops::{InterpolateMode, InterpolateOptions};
use burn::tensor::{Device, Tensor};

macro_rules! lateral_level {
    ($name:ident, $($field:ident),+) => {
        /// The reduction chain of one level; step `j` is the key `l_conv_<level>_<j>`.
        #[derive(Module, Debug)]
        pub struct $name {
            $(pub $field: Option<AnyUnit>,)+
        }

        impl $name {
            fn new(mut steps: Vec<AnyUnit>) -> Result<Self> {
                steps.reverse();
                let level = Self { $($field: steps.pop(),)+ };
                if !steps.is_empty() {
                    return Err(NnError::Config("binary FPN lateral needs more than 5 reductions".into()));
                }
                Ok(level)
            }

            fn forward(&self, x: Tensor<4>) -> Tensor<4> {
                let mut h = x;
                $(if let Some(step) = &self.$field { h = step.forward(h); })+
                h
            }
        }
    };
}

lateral_level!(LateralLevel0, l_conv_0_0, l_conv_0_1, l_conv_0_2, l_conv_0_3, l_conv_0_4);
lateral_level!(LateralLevel1, l_conv_1_0, l_conv_1_1, l_conv_1_2, l_conv_1_3, l_conv_1_4);

#[derive(Module, Debug)]
pub enum Lateral {
    Level0(LateralLevel0),
    Level1(LateralLevel1),
}

impl Lateral {
    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        match self {
            Lateral::Level0(l) => l.forward(x),
            Lateral::Level1(l) => l.forward(x),
        }
    }
}

#[derive(Module, Debug)]
pub struct BinaryCustomFpn {
    pub lateral_convs: Vec<Lateral>,
    pub fpn_convs: Vec<AnyUnit>,
}

impl BinaryCustomFpn {
    pub fn new(recipe: &BinaryRecipe, in_channels: &[usize], out_channels: usize, device: &Device) -> Result<Self> {
        if in_channels.len() != 2 {
            return Err(NnError::Config(format!("binary CustomFPN takes two levels, got {in_channels:?}")));
        }
        let mut lateral_convs = Vec::new();
        for (level, &ci) in in_channels.iter().enumerate() {
            if ci < out_channels || ci % out_channels != 0 || !(ci / out_channels).is_power_of_two() {
                return Err(NnError::Config(format!("binary CustomFPN: level {level} has {ci} channels, not out·2^k of {out_channels}")));
            }
            let mut steps = Vec::new();
            let mut c = ci;
            while c > out_channels {
                steps.push(recipe.reduction(c, c / 2, device)?);
                c /= 2;
            }
            lateral_convs.push(match level {
                0 => Lateral::Level0(LateralLevel0::new(steps)?),
                _ => Lateral::Level1(LateralLevel1::new(steps)?),
            });
        }
        Ok(Self { lateral_convs, fpn_convs: vec![recipe.unit(out_channels, out_channels, 1, 3, device)?] })
    }

    pub fn forward(&self, feats: Vec<Tensor<4>>) -> Tensor<4> {
        let mut laterals: Vec<Tensor<4>> = self.lateral_convs.iter().zip(feats).map(|(l, f)| l.forward(f)).collect();
        let coarse = laterals.pop().expect("two levels");
        let fine = laterals.pop().expect("two levels");
        let [_, _, h, w] = fine.dims();
        let mut options = InterpolateOptions::new(InterpolateMode::Nearest);
        options.output_size = Some([h, w]);
        self.fpn_convs[0].forward(fine + interpolate(coarse, options))
    }
}
