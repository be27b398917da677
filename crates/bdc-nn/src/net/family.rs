//! Which binarized unit family a network uses, and how that family forms the network's
//! building blocks (a unit, a channel reduction, an upsample, a downsample): spec §1.3 and §2.
//! Parts are returned as [`AnyUnit`] so that one network type serves every family.
use crate::error::{NnError, Result};
use crate::shapes::{PairModule, PairShape};
use crate::spec::AnyUnit;
use crate::units::basic::BasicFamily;
use crate::units::bbcu_shapes::{BbcuShape, BbcuShapeModule};
use crate::units::{BasicUnit, BasicUnitConfig, BbcuUnit, BdcConfig, BdcUnit, BiMattingConfig, BiMattingUnit};
use burn::tensor::Device;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Family {
    Bdc,
    BiSRNet,
    Bbcu,
    ReActNet,
    BiMatting,
}

impl Family {
    pub fn name(self) -> &'static str {
        match self {
            Family::Bdc => "BDC",
            Family::BiSRNet => "BiSRNet",
            Family::Bbcu => "BBCU",
            Family::ReActNet => "ReActNet",
            Family::BiMatting => "BiMatting",
        }
    }
}

/// A family plus its options (for BDC: version, N, kernels, `with_bn`).
#[derive(Debug, Clone, PartialEq)]
pub struct BinaryRecipe {
    pub family: Family,
    pub bdc: BdcConfig,
}

impl BinaryRecipe {
    pub fn new(family: Family, with_bn: bool) -> Self {
        Self { family, bdc: BdcConfig::v3(with_bn) }
    }

    pub fn with_bn(&self) -> bool {
        self.bdc.with_bn
    }

    /// The same recipe without BN: the BEV backbone's downsample branches are built that way
    /// even in `with_bn` configs (spec pitfall 4).
    pub fn without_bn(&self) -> Self {
        let mut r = self.clone();
        r.bdc.with_bn = false;
        r
    }

    fn basic(&self, family: BasicFamily, kernel: usize) -> BasicUnitConfig {
        BasicUnitConfig::new(family, kernel)
    }

    /// One unit `ci → co` at `stride`. `kernel` is the size the authors pass (BiSRNet, BBCU and
    /// ReActNet honour it; BDC is always 3×3 → 1×1; BiMatting is always 3×3 + 1×1).
    pub fn unit(&self, ci: usize, co: usize, stride: usize, kernel: usize, device: &Device) -> Result<AnyUnit> {
        self.unit_norm(ci, co, stride, kernel, false, device)
    }

    /// As [`unit`](Self::unit), with ReActNet's per-call `with_norm` (its residual blocks and
    /// BEV neck convs use BN, its downsamples, FPN and head do not). Other families ignore it.
    pub fn unit_norm(&self, ci: usize, co: usize, stride: usize, kernel: usize, norm: bool, device: &Device) -> Result<AnyUnit> {
        Ok(match self.family {
            Family::Bdc => AnyUnit::Bdc(BdcUnit::new(&self.bdc, ci, co, stride, device)?),
            Family::ReActNet => {
                AnyUnit::Basic(BasicUnit::new(&self.basic(BasicFamily::ReActNet, kernel).with_norm(norm), ci, co, stride, device)?)
            }
            Family::BiSRNet => AnyUnit::Basic(BasicUnit::new(&self.basic(BasicFamily::BiSRNet, kernel), ci, co, stride, device)?),
            Family::Bbcu => AnyUnit::Bbcu(BbcuUnit::new(kernel, 1, ci, co, stride, device)?),
            Family::BiMatting => AnyUnit::BiMatting(BiMattingUnit::new(ci, co, stride, device)?),
        })
    }

    /// ReActNet and BiMatting build their BEV necks like the float `FPN_LSS` (`nn.Upsample`
    /// instead of `_Up` shapes, single units instead of pairs); the others use `_Up` shapes.
    pub fn interpolating_neck(&self) -> bool {
        matches!(self.family, Family::ReActNet | Family::BiMatting)
    }

    fn pair(&self, shape: PairShape, channels: usize, device: &Device) -> Result<AnyUnit> {
        Ok(match self.family {
            Family::Bdc => AnyUnit::BdcPair(PairModule::new(&self.bdc, shape, channels, 1, device)?),
            Family::BiSRNet => AnyUnit::BasicPair(PairModule::new(&self.basic(BasicFamily::BiSRNet, 3), shape, channels, 1, device)?),
            Family::ReActNet => AnyUnit::BasicPair(PairModule::new(&self.basic(BasicFamily::ReActNet, 3), shape, channels, 1, device)?),
            Family::BiMatting => AnyUnit::BiMattingPair(PairModule::new(&BiMattingConfig, shape, channels, 1, device)?),
            Family::Bbcu => unreachable!("BBCU has single-conv shapes"),
        })
    }

    /// Channel reduction `ci → co` (`_Fusion_Decrease`, `co = ci/2` except for BBCU's 1×1).
    /// ReActNet and BiMatting reduce with one halving unit, as their image FPNs do.
    pub fn reduction(&self, ci: usize, co: usize, device: &Device) -> Result<AnyUnit> {
        if self.family == Family::Bbcu {
            return Ok(AnyUnit::BbcuShape(BbcuShapeModule::new(BbcuShape::FusionDecrease, ci, co, 1, 1, device)?));
        }
        if self.interpolating_neck() {
            return self.unit(ci, co, 1, 3, device);
        }
        if ci != 2 * co {
            return Err(NnError::Config(format!("{} channel reduction needs in = 2·out, got {ci} -> {co}", self.family.name())));
        }
        self.pair(PairShape::FusionDecrease, co, device)
    }

    /// Upsampling ×2 keeping `c` channels (`_Up`).
    pub fn up(&self, c: usize, device: &Device) -> Result<AnyUnit> {
        if self.family == Family::Bbcu {
            return Ok(AnyUnit::BbcuShape(BbcuShapeModule::new(BbcuShape::Up, c, c, 1, 1, device)?));
        }
        self.pair(PairShape::Up, c, device)
    }

    /// Downsampling `ci → co = 2ci`, H → H/2 (`_Down`).
    pub fn down(&self, ci: usize, co: usize, device: &Device) -> Result<AnyUnit> {
        if self.family == Family::Bbcu {
            return Ok(AnyUnit::BbcuShape(BbcuShapeModule::new(BbcuShape::Down, ci, co, 1, 1, device)?));
        }
        if co != 2 * ci {
            return Err(NnError::Config(format!("{} downsample needs out = 2·in, got {ci} -> {co}", self.family.name())));
        }
        self.pair(PairShape::Down, ci, device)
    }
}
