//! Building a module from the authors' class name and constructor kwargs (the `kind` / `args`
//! of a fixture JSON, spec §1–2), so a module can be made from a description alone.
use crate::blocks::BinaryBlock;
use crate::error::{NnError, Result};
use crate::shapes::{PairModule, PairShape};
use crate::state_dict::{self, LoadMode, LoadReport, StateDict};
use crate::units::basic::BasicFamily;
use crate::units::bbcu_shapes::{BbcuShape, BbcuShapeModule};
use crate::units::{BasicUnit, BasicUnitConfig, BbcuUnit, BdcConfig, BdcUnit, BdcVariant, BiMattingUnit, Forward, KernelPlan};
use burn::module::Module;
use burn::tensor::{Device, Gradients, Tensor};
use serde_json::Value;

/// Any unit or shape, so that a block can hold any of them. Variants add no key segment.
#[derive(Module, Debug)]
pub enum AnyUnit {
    Bdc(BdcUnit),
    Basic(BasicUnit),
    Bbcu(BbcuUnit),
    BiMatting(BiMattingUnit),
    BdcPair(PairModule<BdcUnit>),
    BasicPair(PairModule<BasicUnit>),
    BbcuShape(BbcuShapeModule),
    BiMattingPair(PairModule<BiMattingUnit>),
}

/// A unit, a shape or a residual block: what a module description can name.
#[derive(Module, Debug)]
pub enum AnyModule {
    Unit(AnyUnit),
    Block(BinaryBlock<AnyUnit, AnyUnit, AnyUnit>),
}

impl Forward for AnyModule {
    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        match self {
            Self::Unit(m) => m.forward(x),
            Self::Block(m) => m.forward(x),
        }
    }
}

impl AnyModule {
    fn into_unit(self, kind: &str) -> Result<AnyUnit> {
        match self {
            Self::Unit(u) => Ok(u),
            Self::Block(_) => Err(NnError::Config(format!("{kind}: a residual block cannot be a downsample"))),
        }
    }
}

impl Forward for AnyUnit {
    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        match self {
            Self::Bdc(m) => m.forward(x),
            Self::Basic(m) => m.forward(x),
            Self::Bbcu(m) => m.forward(x),
            Self::BiMatting(m) => m.forward(x),
            Self::BdcPair(m) => m.forward(x),
            Self::BasicPair(m) => m.forward(x),
            Self::BbcuShape(m) => m.forward(x),
            Self::BiMattingPair(m) => m.forward(x),
        }
    }
}

/// The description of one module: `{family, kind, args}`.
#[derive(Debug, Clone)]
pub struct ModuleSpec {
    pub family: String,
    pub kind: String,
    pub args: Value,
}

impl ModuleSpec {
    pub fn from_json(v: &Value) -> Result<Self> {
        let s = |k: &str| {
            v.get(k)
                .and_then(Value::as_str)
                .map(str::to_string)
                .ok_or_else(|| NnError::Config(format!("module description lacks string field `{k}`")))
        };
        Ok(Self { family: s("family")?, kind: s("kind")?, args: v.get("args").cloned().unwrap_or(Value::Null) })
    }

    fn usize_arg(&self, names: &[&str], default: Option<usize>) -> Result<usize> {
        for n in names {
            if let Some(v) = self.args.get(*n) {
                return v
                    .as_u64()
                    .map(|x| x as usize)
                    .ok_or_else(|| NnError::Config(format!("{}: argument `{n}` must be a non-negative integer", self.kind)));
            }
        }
        default.ok_or_else(|| NnError::Config(format!("{}: missing argument `{}`", self.kind, names[0])))
    }

    fn bool_arg(&self, name: &str, default: bool) -> bool {
        self.args.get(name).and_then(Value::as_bool).unwrap_or(default)
    }

    /// `groups` for the families whose convs take it; an error for the others. A conv bias is
    /// never used by the configs (`bias=False`), so asking for one is an error, not ignored.
    fn groups(&self, family_has_groups: bool) -> Result<usize> {
        if self.bool_arg("bias", false) {
            return Err(NnError::Config(format!("{}: binary convs with bias are not supported (configs use bias=False)", self.kind)));
        }
        let g = self.usize_arg(&["groups"], Some(1))?;
        if g != 1 && !family_has_groups {
            return Err(NnError::Config(format!("{}: this family has no grouped convs (groups = {g})", self.kind)));
        }
        Ok(g)
    }

    fn bdc_config(&self) -> Result<BdcConfig> {
        let variant = match self.args.get("variant").and_then(Value::as_str) {
            None | Some("V3") | Some("v3") => BdcVariant::V3,
            Some("V0") | Some("v0") => BdcVariant::V0,
            Some("V1") | Some("v1") => BdcVariant::V1,
            Some("V2") | Some("v2") => BdcVariant::V2,
            Some(other) => return Err(NnError::Config(format!("unknown BDC variant `{other}`"))),
        };
        let mut cfg = BdcConfig::variant(variant, self.bool_arg("with_bn", false));
        cfg.mul_biconv_n = self.usize_arg(&["mul_biconv_n"], Some(2))?;
        cfg.groups = self.groups(true)?;
        if let Some(k) = self.args.get("kernels").and_then(Value::as_str) {
            cfg.kernels = KernelPlan::parse(k)?;
        }
        Ok(cfg)
    }

    fn nested_downsample(&self, device: &Device) -> Result<Option<AnyUnit>> {
        match self.args.get("downsample") {
            None | Some(Value::Null) => Ok(None),
            Some(v) => Ok(Some(build(&ModuleSpec::from_json(v)?, device)?.into_unit(&self.kind)?)),
        }
    }

    fn block(&self, conv1: AnyUnit, conv2: AnyUnit, co: usize, device: &Device) -> Result<AnyModule> {
        let ds = self.nested_downsample(device)?;
        Ok(AnyModule::Block(BinaryBlock::new(conv1, conv2, ds, co, device)))
    }
}

fn pair_shape(suffix: &str) -> Option<PairShape> {
    Some(match suffix {
        "_Down" => PairShape::Down,
        "_Up" => PairShape::Up,
        "_Fusion_Decrease" => PairShape::FusionDecrease,
        "_Fusion_Increase" => PairShape::FusionIncrease,
        "_Down_Constant" => PairShape::DownConstant,
        _ => return None,
    })
}

/// The channel count a pair shape builds its units from (the argument the authors use).
fn pair_channels(shape: PairShape, ci: usize, co: usize) -> usize {
    match shape {
        PairShape::Up | PairShape::FusionDecrease => co,
        _ => ci,
    }
}

/// Builds the module a description names, with fresh parameters.
pub fn build(spec: &ModuleSpec, device: &Device) -> Result<AnyModule> {
    let family = spec.family.as_str();
    let unknown = || NnError::Config(format!("unknown module kind `{}` for family `{}`", spec.kind, spec.family));
    match family {
        "BDC" => {
            let cfg = spec.bdc_config()?;
            let stride = spec.usize_arg(&["stride"], Some(1))?;
            if let Some(rest) = spec.kind.strip_prefix("BinaryConv2dBDC") {
                let ci = spec.usize_arg(&["in_channels"], None)?;
                let co = spec.usize_arg(&["out_channels"], None)?;
                if rest.is_empty() {
                    return Ok(AnyModule::Unit(AnyUnit::Bdc(BdcUnit::new(&cfg, ci, co, stride, device)?)));
                }
                let shape = pair_shape(rest).ok_or_else(unknown)?;
                return Ok(AnyModule::Unit(AnyUnit::BdcPair(PairModule::new(&cfg, shape, pair_channels(shape, ci, co), stride, device)?)));
            }
            let ci = spec.usize_arg(&["channels_in"], None)?;
            let co = spec.usize_arg(&["channels_out"], None)?;
            match spec.kind.as_str() {
                "BasicBinaryBlockBDC" => {
                    let c1 = AnyUnit::Bdc(BdcUnit::new(&cfg, ci, co, stride, device)?);
                    let c2 = AnyUnit::Bdc(BdcUnit::new(&cfg, co, co, 1, device)?);
                    spec.block(c1, c2, co, device)
                }
                "DownsampleBinaryBlockBDC" => {
                    let c1 = AnyUnit::BdcPair(PairModule::new(&cfg, PairShape::Down, ci, stride, device)?);
                    let c2 = AnyUnit::Bdc(BdcUnit::new(&cfg, co, co, 1, device)?);
                    spec.block(c1, c2, co, device)
                }
                _ => Err(unknown()),
            }
        }
        "BiSRNet" | "ReActNet" => {
            let fam = if family == "BiSRNet" { BasicFamily::BiSRNet } else { BasicFamily::ReActNet };
            let stride = spec.usize_arg(&["stride"], Some(1))?;
            let prefix = format!("BinaryConv2d{family}");
            if let Some(rest) = spec.kind.strip_prefix(prefix.as_str()) {
                let ci = spec.usize_arg(&["in_channels"], None)?;
                let co = spec.usize_arg(&["out_channels"], None)?;
                let k = spec.usize_arg(&["kernel_size"], Some(3))?;
                let default_pad = if fam == BasicFamily::BiSRNet { 0 } else { k / 2 };
                let pad = match spec.args.get("padding") {
                    Some(Value::Null) => k / 2,
                    _ => spec.usize_arg(&["padding"], Some(default_pad))?,
                };
                let cfg = BasicUnitConfig::new(fam, k)
                    .with_padding(pad)
                    .with_norm(spec.bool_arg("with_norm", false))
                    .with_groups(spec.groups(fam == BasicFamily::BiSRNet)?);
                if rest.is_empty() {
                    return Ok(AnyModule::Unit(AnyUnit::Basic(BasicUnit::new(&cfg, ci, co, stride, device)?)));
                }
                let shape = pair_shape(rest).ok_or_else(unknown)?;
                return Ok(AnyModule::Unit(AnyUnit::BasicPair(PairModule::new(
                    &cfg,
                    shape,
                    pair_channels(shape, ci, co),
                    stride,
                    device,
                )?)));
            }
            let ci = spec.usize_arg(&["channels_in"], None)?;
            let co = spec.usize_arg(&["channels_out"], None)?;
            // Block convs are 3×3 / pad 1; ReActNet's block units use BN (`with_norm=True`).
            let cfg = BasicUnitConfig::new(fam, 3).with_norm(fam == BasicFamily::ReActNet);
            let c2 = AnyUnit::Basic(BasicUnit::new(&cfg, co, co, 1, device)?);
            match spec.kind.strip_prefix("BasicBinaryBlock").or(spec.kind.strip_prefix("DownsampleBinaryBlock")) {
                Some(f) if f == family => {}
                _ => return Err(unknown()),
            }
            let c1 = if spec.kind.starts_with("Basic") {
                AnyUnit::Basic(BasicUnit::new(&cfg, ci, co, stride, device)?)
            } else {
                AnyUnit::BasicPair(PairModule::new(&cfg, PairShape::Down, ci, stride, device)?)
            };
            spec.block(c1, c2, co, device)
        }
        "BBCU" => {
            let stride = spec.usize_arg(&["stride"], Some(1))?;
            if let Some(rest) = spec.kind.strip_prefix("BinaryConv2dBBCU") {
                let ci = spec.usize_arg(&["inplanes", "in_channels"], None)?;
                let co = spec.usize_arg(&["planes", "out_channels"], None)?;
                let shape = match rest {
                    "" => {
                        let k = spec.usize_arg(&["kernel_size"], Some(3))?;
                        return Ok(AnyModule::Unit(AnyUnit::Bbcu(BbcuUnit::new(k, spec.groups(true)?, ci, co, stride, device)?)));
                    }
                    "_Down" => BbcuShape::Down,
                    "_Up" => BbcuShape::Up,
                    "_Fusion_Decrease" => BbcuShape::FusionDecrease,
                    "_Fusion_Increase" => BbcuShape::FusionIncrease,
                    _ => return Err(unknown()),
                };
                return Ok(AnyModule::Unit(AnyUnit::BbcuShape(BbcuShapeModule::new(shape, ci, co, stride, spec.groups(true)?, device)?)));
            }
            let ci = spec.usize_arg(&["channels_in"], None)?;
            let co = spec.usize_arg(&["channels_out"], None)?;
            let c2 = AnyUnit::Bbcu(BbcuUnit::new(3, 1, co, co, 1, device)?);
            let c1 = match spec.kind.as_str() {
                "BasicBinaryBlockBBCU" => AnyUnit::Bbcu(BbcuUnit::new(3, 1, ci, co, stride, device)?),
                "DownsampleBinaryBlockBBCU" => AnyUnit::BbcuShape(BbcuShapeModule::new(BbcuShape::Down, ci, co, stride, 1, device)?),
                _ => return Err(unknown()),
            };
            spec.block(c1, c2, co, device)
        }
        "BiMatting" => {
            if spec.args.get("groups").is_some_and(|g| g.as_u64() != Some(1)) {
                return Err(NnError::Config(format!("{}: BiMatting has no grouped convs", spec.kind)));
            }
            let stride = spec.usize_arg(&["stride"], Some(1))?;
            if let Some(rest) = spec.kind.strip_prefix("BinaryConv2dBiMatting") {
                let ci = spec.usize_arg(&["inplanes", "in_channels"], None)?;
                let co = spec.usize_arg(&["planes", "out_channels"], None)?;
                if rest.is_empty() {
                    return Ok(AnyModule::Unit(AnyUnit::BiMatting(BiMattingUnit::new(ci, co, stride, device)?)));
                }
                // The authors' BiMatting file has only the unit; these shapes are ours, the same
                // two-unit compositions as BDC's (spec §1.3).
                let shape = pair_shape(rest).ok_or_else(unknown)?;
                let cfg = crate::units::BiMattingConfig;
                return Ok(AnyModule::Unit(AnyUnit::BiMattingPair(PairModule::new(
                    &cfg,
                    shape,
                    pair_channels(shape, ci, co),
                    stride,
                    device,
                )?)));
            }
            let ci = spec.usize_arg(&["channels_in"], None)?;
            let co = spec.usize_arg(&["channels_out"], None)?;
            let c2 = AnyUnit::BiMatting(BiMattingUnit::new(co, co, 1, device)?);
            let c1 = match spec.kind.as_str() {
                "BasicBinaryBlockBiMatting" => AnyUnit::BiMatting(BiMattingUnit::new(ci, co, stride, device)?),
                "DownsampleBinaryBlockBiMatting" => {
                    AnyUnit::BiMattingPair(PairModule::new(&crate::units::BiMattingConfig, PairShape::Down, ci, stride, device)?)
                }
                _ => return Err(unknown()),
            };
            spec.block(c1, c2, co, device)
        }
        _ => Err(unknown()),
    }
}

/// A built module behind an object-safe face, for tools that handle modules by description.
pub struct DescribedModule {
    pub module: AnyModule,
    pub device: Device,
}

impl DescribedModule {
    pub fn build(spec: &ModuleSpec, device: &Device) -> Result<Self> {
        Ok(Self { module: build(spec, device)?, device: device.clone() })
    }

    pub fn load(self, sd: &StateDict, mode: LoadMode) -> Result<(Self, LoadReport)> {
        let (module, report) = state_dict::load(self.module, sd, mode, &self.device)?;
        Ok((Self { module, device: self.device }, report))
    }

    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        self.module.forward(x)
    }

    pub fn keys(&self) -> Vec<(String, Vec<usize>)> {
        state_dict::module_keys(&self.module)
    }

    pub fn state(&self) -> StateDict {
        state_dict::collect(&self.module)
    }

    pub fn grads(&self, grads: &Gradients) -> StateDict {
        state_dict::collect_grads(&self.module, grads)
    }
}
