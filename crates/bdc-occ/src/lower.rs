//! Lowering trained modules to the engine: a walk over the state dict by the authors' key
//! names (the same paths the training graph's module tree has), producing `bdc-engine`
//! structures with BN folded, α computed from the latent weights, and sign bits packed.
//! A missing or mis-shaped key is an error naming the key and both shapes.
use anyhow::{bail, Result};
use bdc_engine::bconv::BinaryConvWeights;
use bdc_engine::fconv::{Affine, FloatConv};
use bdc_engine::layer::BinaryLayer;
use bdc_engine::output::{OutputStep, RPRelu, SignStep};
use bdc_engine::unit::{BdcUnit, ChannelWeightBranch, RealBinaryStage};
use bdc_nn::state_dict::{Entry, StateDict};

/// PyTorch's BN eps.
const BN_EPS: f64 = 1e-5;

fn key(prefix: &str, name: &str) -> String {
    if prefix.is_empty() {
        name.to_string()
    } else {
        format!("{prefix}.{name}")
    }
}

/// The entry at `prefix.name`, checked to hold `numel` values when given.
fn get<'a>(sd: &'a StateDict, prefix: &str, name: &str, shape: Option<&[usize]>) -> Result<&'a Entry> {
    let k = key(prefix, name);
    let Some(e) = sd.get(&k) else { bail!("checkpoint has no key `{k}`") };
    if let Some(want) = shape {
        let n: usize = want.iter().product();
        if e.values.len() != n {
            bail!("`{k}` has shape {:?}, the engine expects {:?}", e.shape, want);
        }
    }
    Ok(e)
}

/// Inference BN (`weight`, `bias`, `running_mean`, `running_var`) as an affine.
pub fn bn(sd: &StateDict, prefix: &str, c: usize) -> Result<Affine> {
    let g = get(sd, prefix, "weight", Some(&[c]))?;
    let b = get(sd, prefix, "bias", Some(&[c]))?;
    let m = get(sd, prefix, "running_mean", Some(&[c]))?;
    let v = get(sd, prefix, "running_var", Some(&[c]))?;
    Ok(Affine::from_bn(&g.values, &b.values, &m.values, &v.values, BN_EPS))
}

pub fn rprelu(sd: &StateDict, prefix: &str, c: usize) -> Result<RPRelu> {
    Ok(RPRelu {
        bias0: get(sd, prefix, "pr_bias0.bias", Some(&[1, c, 1, 1]))?.values.clone(),
        slope: get(sd, prefix, "pr_prelu.weight", Some(&[c]))?.values.clone(),
        bias1: get(sd, prefix, "pr_bias1.bias", Some(&[1, c, 1, 1]))?.values.clone(),
    })
}

/// `(co, ci, k)` of a 4-D conv weight.
fn conv_shape(e: &Entry, k: &str) -> Result<(usize, usize, usize)> {
    match e.shape.as_slice() {
        [o, i, kh, kw] if kh == kw => Ok((*o, *i, *kh)),
        s => bail!("`{k}` has shape {s:?}, expected a square conv weight (co, ci, k, k)"),
    }
}

/// `α_o·sign(W)` as OIHW floats (α = mean|W_o|, `sign(0) = 0` as the reference).
fn binarized(w: &[f32], co: usize) -> Vec<f32> {
    let per = w.len() / co;
    let mut out = Vec::with_capacity(w.len());
    for row in w.chunks_exact(per) {
        let alpha = row.iter().map(|v| v.abs()).sum::<f32>() / per as f32;
        out.extend(row.iter().map(|&v| {
            if v > 0.0 {
                alpha
            } else if v < 0.0 {
                -alpha
            } else {
                0.0
            }
        }));
    }
    out
}

/// A BDC unit (`BinaryConv2dBDC`, V0–V3) at `prefix`, lowered by walking the training graph's
/// unit: its main path (conv, norm, activation per stage), the optional per-channel weight
/// branch and the optional identity BN fix the structure, and each tensor is read by the key
/// path the walk is at. The first conv is packed (binary activations); the later stages see
/// real activations and run as float GEMMs on ±α weights (spec §1.2: one sign per unit).
pub fn bdc_unit(sd: &StateDict, prefix: &str, u: &bdc_nn::units::BdcUnit) -> Result<BdcUnit> {
    use bdc_nn::units::bdc::{BranchLayer, MainPathLayer};
    let (ci, stride) = (u.in_channels, u.stride);
    let sign = SignStep {
        scale: get(sd, prefix, "move0.k", Some(&[1, ci, 1, 1]))?.values.clone(),
        shift: get(sd, prefix, "move0.b", Some(&[1, ci, 1, 1]))?.values.clone(),
    };
    let layers = &u.binary_conv_relu;
    if layers.is_empty() || !layers.len().is_multiple_of(3) {
        bail!("`{prefix}`: a BDC main path of {} layers (conv, norm, activation per stage)", layers.len());
    }
    let mut first = None;
    let mut rest = Vec::new();
    let mut c = ci;
    for (s, stage) in layers.chunks_exact(3).enumerate() {
        let (MainPathLayer::Conv(conv), MainPathLayer::Norm(norm), MainPathLayer::Act(_)) = (&stage[0], &stage[1], &stage[2]) else {
            bail!("`{prefix}`: BDC stage {s} is not conv, norm, activation");
        };
        let kname = format!("binary_conv_relu.{}.weight", 3 * s);
        let [co, cin, k, _] = conv.weight.dims();
        let e = get(sd, prefix, &kname, Some(&[co, cin, k, k]))?;
        if cin != c {
            bail!("`{}` takes {cin} channels, the previous conv gives {c}", key(prefix, &kname));
        }
        let bn_s = norm.as_ref().map(|_| bn(sd, &key(prefix, &format!("binary_conv_relu.{}", 3 * s + 1)), co)).transpose()?;
        let act = rprelu(sd, &key(prefix, &format!("binary_conv_relu.{}", 3 * s + 2)), co)?;
        if s == 0 {
            let weights = BinaryConvWeights::from_latent(&e.values, co, cin, k);
            let output = folded_output(&weights, bn_s.as_ref(), act, false);
            first = Some(BinaryLayer { weights, stride, output });
        } else {
            let conv = FloatConv::from_oihw(&binarized(&e.values, co), None, bn_s.as_ref(), co, cin, k, 1, k / 2);
            rest.push(RealBinaryStage { conv, rprelu: act });
        }
        c = co;
    }
    let co = c;
    let branch = match &u.se_block {
        None => None,
        Some(b) => {
            let (mut convs, mut acts) = (Vec::new(), Vec::new());
            for (i, layer) in b.fc.iter().enumerate() {
                match layer {
                    BranchLayer::Conv(_) => {
                        let e = get(sd, prefix, &format!("se_block.fc.{i}.weight"), Some(&[co, co, 1, 1]))?;
                        convs.push(FloatConv::from_oihw(&binarized(&e.values, co), None, None, co, co, 1, 1, 0));
                    }
                    BranchLayer::Act(_) => acts.push(rprelu(sd, &key(prefix, &format!("se_block.fc.{i}")), co)?),
                }
            }
            Some(ChannelWeightBranch { convs, acts, channels: co })
        }
    };
    let identity_bn = u.bn_fp.as_ref().map(|_| bn(sd, &key(prefix, "bn_fp"), co)).transpose()?;
    let first = first.ok_or_else(|| anyhow::anyhow!("`{prefix}`: a BDC unit without convs"))?;
    Ok(BdcUnit { ci, co, stride, sign, first, rest, branch, identity_bn })
}

// ---------------------------------------------------------------------------------------------
// Whole networks: a walk over the training graph's module tree (which fixes the structure:
// strides, shapes, which parts exist), reading every tensor from the state dict by the key
// path the walk is at.
use bdc_engine::net::{
    BevNeck, BinModule, BinaryBlock, CenterHead, DetNetwork, FinalConv, FloatBlock, HeadConv, ImgNeck, NeckLayer, Network, OccHead, Pair,
    ResNet, StageBlock, ViewTransformer,
};
use bdc_nn::layers::Conv2d;
use bdc_nn::net::bev_backbone::StageBlock as NnStageBlock;
use bdc_nn::net::bev_neck::{NeckLayer as NnNeckLayer, StepKind};
use bdc_nn::net::bevdet_occ::ImgNeck as NnImgNeck;
use bdc_nn::net::head::{FinalConv as NnFinalConv, MlpLayer};
use bdc_nn::net::resnet::{ConvOrNorm, ImgBackbone};
use bdc_nn::net::BevDetOcc;
use bdc_nn::spec::{AnyModule, AnyUnit};

/// A float conv at `prefix` (`weight`, optional `bias`), with the BN at `bn_prefix` folded in.
fn float_conv(sd: &StateDict, prefix: &str, conv: &Conv2d, bn_prefix: Option<&str>) -> Result<FloatConv> {
    let w = get(sd, prefix, "weight", None)?;
    let (co, ci, k) = conv_shape(w, &key(prefix, "weight"))?;
    let bias = if conv.bias.is_some() { Some(get(sd, prefix, "bias", Some(&[co]))?.values.as_slice()) } else { None };
    let affine = bn_prefix.map(|p| bn(sd, p, co)).transpose()?;
    Ok(FloatConv::from_oihw(&w.values, bias, affine.as_ref(), co, ci, k, conv.stride, conv.padding).with_dilation(conv.dilation))
}

/// The sign in front of a unit: `k·x + b` (redistribution) or `x + b` (learnable bias).
fn pre_sign(sd: &StateDict, prefix: &str, shift: &bdc_nn::layers::PreSignShift, c: usize) -> Result<SignStep> {
    Ok(match shift {
        bdc_nn::layers::PreSignShift::ReDistribution(_) => SignStep {
            scale: get(sd, prefix, "k", Some(&[1, c, 1, 1]))?.values.clone(),
            shift: get(sd, prefix, "b", Some(&[1, c, 1, 1]))?.values.clone(),
        },
        bdc_nn::layers::PreSignShift::LearnableBias(_) => {
            SignStep { scale: vec![1.0; c], shift: get(sd, prefix, "bias", Some(&[1, c, 1, 1]))?.values.clone() }
        }
    })
}

/// One binary conv on packed signs with its output step: α (and an optional BN) folded into
/// the per-channel affine, then RPReLU, the residual after it (or before, `residual_first`).
fn packed_layer(
    sd: &StateDict,
    conv_prefix: &str,
    conv: &bdc_nn::layers::BinaryConv2d,
    bn_prefix: Option<&str>,
    rprelu_prefix: &str,
    residual_first: bool,
) -> Result<BinaryLayer> {
    let co = get(sd, conv_prefix, "weight", None)?.shape.first().copied().unwrap_or(0);
    packed_layer_with(sd, conv_prefix, conv, bn_prefix, rprelu(sd, rprelu_prefix, co)?, residual_first)
}

fn packed_layer_with(
    sd: &StateDict,
    conv_prefix: &str,
    conv: &bdc_nn::layers::BinaryConv2d,
    bn_prefix: Option<&str>,
    act: RPRelu,
    residual_first: bool,
) -> Result<BinaryLayer> {
    if conv.groups != 1 {
        bail!("`{conv_prefix}`: grouped binary convs are not lowered yet");
    }
    let e = get(sd, conv_prefix, "weight", None)?;
    let (co, ci, k) = conv_shape(e, &key(conv_prefix, "weight"))?;
    if k != 1 && k != 3 || conv.padding != k / 2 {
        bail!("`{conv_prefix}`: a {k}×{k} binary conv with padding {} is not lowered", conv.padding);
    }
    let latent = match conv.binarizer {
        bdc_nn::layers::WeightBinarizer::ScaledSign => e.values.clone(),
        // BiMatting: W − mean(W_o) first (the mean in f32 sums, as the training graph's).
        bdc_nn::layers::WeightBinarizer::CenteredScaledSign => {
            let per = ci * k * k;
            e.values
                .chunks_exact(per)
                .flat_map(|row| {
                    let mean = row.iter().sum::<f32>() / per as f32;
                    row.iter().map(move |v| v - mean)
                })
                .collect()
        }
    };
    let weights = BinaryConvWeights::from_latent(&latent, co, ci, k);
    let bn_a = bn_prefix.map(|p| bn(sd, p, co)).transpose()?;
    let output = folded_output(&weights, bn_a.as_ref(), act, residual_first);
    Ok(BinaryLayer { weights, stride: conv.stride, output })
}

/// The output step of a packed binary conv: α (and the BN after the conv, if any) folded into
/// one per-channel affine, then the activation and the residual.
fn folded_output(weights: &BinaryConvWeights, bn: Option<&Affine>, act: RPRelu, residual_first: bool) -> OutputStep {
    let co = weights.co;
    OutputStep {
        scale: (0..co).map(|o| weights.alpha[o] * bn.map_or(1.0, |b| b.scale[o])).collect(),
        shift: (0..co).map(|o| bn.map_or(0.0, |b| b.shift[o])).collect(),
        rprelu: Some(act),
        residual_first,
    }
}

/// `PReLU(x + b0) + b1` from BiMatting's separate modules, channels `from..from + c`.
fn split_rprelu(sd: &StateDict, prefix: &str, names: [&str; 3], from: usize, c: usize, total: usize) -> Result<RPRelu> {
    let b0 = get(sd, prefix, &format!("{}.bias", names[0]), Some(&[1, total, 1, 1]))?;
    let a = get(sd, prefix, &format!("{}.weight", names[1]), Some(&[total]))?;
    let b1 = get(sd, prefix, &format!("{}.bias", names[2]), Some(&[1, total, 1, 1]))?;
    Ok(RPRelu {
        bias0: b0.values[from..from + c].to_vec(),
        slope: a.values[from..from + c].to_vec(),
        bias1: b1.values[from..from + c].to_vec(),
    })
}

/// A BiMatting unit at `prefix`.
fn bimatting_unit(sd: &StateDict, prefix: &str, u: &bdc_nn::units::BiMattingUnit) -> Result<BinModule> {
    let (ci, co) = (u.in_channels, u.out_channels);
    let p = |n: &str| key(prefix, n);
    let bias = |n: &str| -> Result<SignStep> {
        Ok(SignStep { scale: vec![1.0; ci], shift: get(sd, prefix, &format!("{n}.bias"), Some(&[1, ci, 1, 1]))?.values.clone() })
    };
    let first = packed_layer_with(
        sd,
        &p("binary_3x3"),
        &u.binary_3x3,
        Some(&p("bn1")),
        split_rprelu(sd, prefix, ["move12", "prelu1", "move13"], 0, ci, ci)?,
        true,
    )?;
    let convs = [
        (&u.binary_pw, &u.bn2, "binary_pw", "bn2"),
        (&u.binary_pw_down1, &u.bn2_1, "binary_pw_down1", "bn2_1"),
        (&u.binary_pw_down2, &u.bn2_2, "binary_pw_down2", "bn2_2"),
        (&u.binary_pw_down3, &u.bn2_3, "binary_pw_down3", "bn2_3"),
        (&u.binary_pw_down4, &u.bn2_4, "binary_pw_down4", "bn2_4"),
    ];
    let mut pointwise = Vec::new();
    let mut from = 0;
    for (conv, norm, cname, bname) in convs {
        if let (Some(c), Some(_)) = (conv, norm) {
            let part = c.weight.dims()[0];
            pointwise.push(packed_layer_with(
                sd,
                &p(cname),
                c,
                Some(&p(bname)),
                split_rprelu(sd, prefix, ["move22", "prelu2", "move23"], from, part, co)?,
                true,
            )?);
            from += if 2 * co == ci { 0 } else { part };
        }
    }
    Ok(BinModule::BiMatting(bdc_engine::unit::BiMattingUnit {
        ci,
        co,
        stride: u.stride,
        sign1: bias("move11")?,
        first,
        sign2: bias("move21")?,
        pointwise,
    }))
}

fn any_unit(sd: &StateDict, prefix: &str, u: &AnyUnit) -> Result<BinModule> {
    use bdc_engine::unit::{BasicUnit, BbcuShape, Resample};

    let pair = |shape, a: BinModule, b: BinModule| BinModule::Pair(Pair { shape, biconv_1: Box::new(a), biconv_2: Box::new(b) });
    match u {
        AnyUnit::Bdc(b) => Ok(BinModule::Unit(bdc_unit(sd, prefix, b)?)),
        AnyUnit::BdcPair(p) => Ok(pair(
            p.shape,
            BinModule::Unit(bdc_unit(sd, &key(prefix, "biconv_1"), &p.biconv_1)?),
            BinModule::Unit(bdc_unit(sd, &key(prefix, "biconv_2"), &p.biconv_2)?),
        )),
        AnyUnit::Basic(b) => basic_unit(sd, prefix, b),
        AnyUnit::Bbcu(b) => {
            let p = |n: &str| key(prefix, n);
            Ok(BinModule::Basic(BasicUnit {
                ci: b.in_channels,
                co: b.out_channels,
                stride: b.stride,
                sign: pre_sign(sd, &p("move0"), &b.move0, b.in_channels)?,
                layer: packed_layer(sd, &p("binary_conv"), &b.binary_conv, None, &p("relu"), false)?,
            }))
        }
        AnyUnit::BasicPair(pm) => Ok(pair(
            pm.shape,
            basic_unit(sd, &key(prefix, "biconv_1"), &pm.biconv_1)?,
            basic_unit(sd, &key(prefix, "biconv_2"), &pm.biconv_2)?,
        )),
        AnyUnit::BbcuShape(m) => {
            use bdc_nn::units::bbcu_shapes::BbcuShape as S;
            let (conv, name) = match (&m.binary_3x3, &m.binary_1x1) {
                (Some(c), _) => (c, "binary_3x3"),
                (None, Some(c)) => (c, "binary_1x1"),
                _ => bail!("`{prefix}`: a BBCU shape without a conv"),
            };
            let ci = m.move0.bias.dims()[1];
            Ok(BinModule::BbcuShape(BbcuShape {
                resample: match m.shape {
                    S::Down => Resample::AvgPool2,
                    S::Up => Resample::Upsample2,
                    _ => Resample::None,
                },
                sign: SignStep { scale: vec![1.0; ci], shift: get(sd, prefix, "move0.bias", Some(&[1, ci, 1, 1]))?.values.clone() },
                layer: packed_layer(sd, &key(prefix, name), conv, None, &key(prefix, "relu"), false)?,
            }))
        }
        AnyUnit::BiMatting(b) => bimatting_unit(sd, prefix, b),
        AnyUnit::BiMattingPair(pm) => Ok(pair(
            pm.shape,
            bimatting_unit(sd, &key(prefix, "biconv_1"), &pm.biconv_1)?,
            bimatting_unit(sd, &key(prefix, "biconv_2"), &pm.biconv_2)?,
        )),
    }
}

/// A BiSRNet / BBCU / ReActNet unit (`BasicUnit`) at `prefix`.
fn basic_unit(sd: &StateDict, prefix: &str, b: &bdc_nn::units::BasicUnit) -> Result<BinModule> {
    let p = |n: &str| key(prefix, n);
    let bn_p = b.batch_norm.as_ref().map(|_| p("batch_norm"));
    Ok(BinModule::Basic(bdc_engine::unit::BasicUnit {
        ci: b.in_channels,
        co: b.out_channels,
        stride: b.stride,
        sign: pre_sign(sd, &p("move0"), &b.move0, b.in_channels)?,
        layer: packed_layer(sd, &p("binary_conv"), &b.binary_conv, bn_p.as_deref(), &p("relu"), b.residual_before_activation)?,
    }))
}

/// Any unit, shape or residual block of the BDC family at `prefix`.
pub fn any_module(sd: &StateDict, prefix: &str, m: &AnyModule) -> Result<StageBlock> {
    match m {
        AnyModule::Unit(u) => Ok(StageBlock::Module(any_unit(sd, prefix, u)?)),
        AnyModule::Block(b) => Ok(StageBlock::Binary(BinaryBlock {
            conv1: any_unit(sd, &key(prefix, "conv1"), &b.conv1)?,
            conv2: any_unit(sd, &key(prefix, "conv2"), &b.conv2)?,
            downsample: b.downsample.as_ref().map(|d| any_unit(sd, &key(prefix, "downsample"), d)).transpose()?,
            relu: rprelu(sd, &key(prefix, "relu"), b.relu.pr_prelu.weight.dims()[0])?,
        })),
    }
}

/// The float image backbone (mmdet's ResNet).
fn lower_resnet(sd: &StateDict, backbone: &ImgBackbone) -> Result<ResNet> {
    // Image backbone: mmdet's ResNet (float).
    let ImgBackbone::Float(r) = backbone else {
        bail!("the engine does not lower the binarized image backbone of BDC-S yet");
    };
    let mut stages = Vec::new();
    for (s, blocks) in [&r.layer1, &r.layer2, &r.layer3, &r.layer4].iter().enumerate() {
        let mut out = Vec::new();
        for (j, b) in blocks.iter().enumerate() {
            let p = format!("img_backbone.layer{}.{j}", s + 1);
            let mut convs = vec![
                float_conv(sd, &key(&p, "conv1"), &b.conv1, Some(&key(&p, "bn1")))?,
                float_conv(sd, &key(&p, "conv2"), &b.conv2, Some(&key(&p, "bn2")))?,
            ];
            if let Some(c3) = &b.conv3 {
                convs.push(float_conv(sd, &key(&p, "conv3"), c3, Some(&key(&p, "bn3")))?);
            }
            let downsample = match &b.downsample {
                Some(layers) => match layers.first() {
                    Some(ConvOrNorm::Conv(c)) => Some(float_conv(sd, &key(&p, "downsample.0"), c, Some(&key(&p, "downsample.1")))?),
                    _ => bail!("`{p}.downsample`: expected conv then BN"),
                },
                None => None,
            };
            out.push(FloatBlock { convs, downsample });
        }
        stages.push(out);
    }
    Ok(ResNet {
        stem: float_conv(sd, "img_backbone.conv1", &r.conv1, Some("img_backbone.bn1"))?,
        stages,
        out_indices: r.out_indices.clone(),
    })
}

/// The image neck (float `CustomFPN` or the binary one).
fn lower_img_neck(sd: &StateDict, neck: &NnImgNeck) -> Result<ImgNeck> {
    Ok(match neck {
        NnImgNeck::Float(n) => ImgNeck::Float {
            laterals: n
                .lateral_convs
                .iter()
                .enumerate()
                .map(|(i, l)| float_conv(sd, &format!("img_neck.lateral_convs.{i}.conv"), &l.conv, None))
                .collect::<Result<_>>()?,
            fpn: float_conv(sd, "img_neck.fpn_convs.0.conv", &n.fpn_convs[0].conv, None)?,
        },
        NnImgNeck::Binary(n) => {
            let mut laterals = Vec::new();
            for (level, lat) in n.lateral_convs.iter().enumerate() {
                let steps: Vec<&AnyUnit> = match lat {
                    bdc_nn::net::binary_fpn::Lateral::Level0(l) => {
                        [&l.l_conv_0_0, &l.l_conv_0_1, &l.l_conv_0_2, &l.l_conv_0_3, &l.l_conv_0_4].into_iter().flatten().collect()
                    }
                    bdc_nn::net::binary_fpn::Lateral::Level1(l) => {
                        [&l.l_conv_1_0, &l.l_conv_1_1, &l.l_conv_1_2, &l.l_conv_1_3, &l.l_conv_1_4].into_iter().flatten().collect()
                    }
                };
                laterals.push(
                    steps
                        .iter()
                        .enumerate()
                        .map(|(j, u)| any_unit(sd, &format!("img_neck.lateral_convs.{level}.l_conv_{level}_{j}"), u))
                        .collect::<Result<Vec<_>>>()?,
                );
            }
            ImgNeck::Binary { laterals, fpn: any_unit(sd, "img_neck.fpn_convs.0", &n.fpn_convs[0])? }
        }
    })
}

/// The stages of a `CustomResNet`-style BEV net at `prefix` (the BEV encoder backbone, the 4D
/// model's `pre_process_net`).
fn lower_stages(sd: &StateDict, prefix: &str, layers: &[Vec<NnStageBlock>]) -> Result<Vec<Vec<StageBlock>>> {
    let mut bev_backbone = Vec::new();
    for (i, stage) in layers.iter().enumerate() {
        let mut blocks = Vec::new();
        for (j, b) in stage.iter().enumerate() {
            let p = format!("{prefix}.layers.{i}.{j}");
            blocks.push(match b {
                NnStageBlock::Float(f) => StageBlock::Float(FloatBlock {
                    convs: vec![
                        float_conv(sd, &key(&p, "conv1"), &f.conv1, Some(&key(&p, "bn1")))?,
                        float_conv(sd, &key(&p, "conv2"), &f.conv2, Some(&key(&p, "bn2")))?,
                    ],
                    downsample: f.downsample.as_ref().map(|d| float_conv(sd, &key(&p, "downsample"), d, None)).transpose()?,
                }),
                NnStageBlock::Binary(m) => any_module(sd, &p, m)?,
            });
        }
        bev_backbone.push(blocks);
    }
    Ok(bev_backbone)
}

/// The BEV neck (`FPN_LSS` or a binary `_Up` neck).
fn lower_bev_neck(sd: &StateDict, neck: &bdc_nn::net::bev_neck::BevNeck) -> Result<BevNeck> {
    let neck_layers = |name: &str, layers: &[NnNeckLayer]| -> Result<Vec<NeckLayer>> {
        let mut out: Vec<NeckLayer> = Vec::new();
        for (i, l) in layers.iter().enumerate() {
            let p = format!("img_bev_encoder_neck.{name}.{i}");
            match l {
                NnNeckLayer::Conv(c) => {
                    let bn_next = matches!(layers.get(i + 1), Some(NnNeckLayer::Norm(_)));
                    let bn_p = format!("img_bev_encoder_neck.{name}.{}", i + 1);
                    out.push(NeckLayer::Conv { conv: float_conv(sd, &p, c, bn_next.then_some(bn_p.as_str()))?, relu: false });
                }
                NnNeckLayer::Norm(_) => {} // folded into the conv before it
                NnNeckLayer::Unit(u) => out.push(NeckLayer::Module(any_unit(sd, &p, u)?)),
                NnNeckLayer::Step(s) => match s.kind {
                    StepKind::Relu => match out.last_mut() {
                        Some(NeckLayer::Conv { relu, .. }) => *relu = true,
                        _ => bail!("`{p}`: a ReLU that does not follow a conv"),
                    },
                    StepKind::Upsample2 => out.push(NeckLayer::Upsample2),
                    StepKind::Softplus | StepKind::GlobalAvgPool => bail!("`{p}`: {:?} in a BEV neck", s.kind),
                },
            }
        }
        Ok(out)
    };
    Ok(BevNeck {
        up: neck.up.iter().enumerate().map(|(i, u)| any_unit(sd, &format!("img_bev_encoder_neck.up.{i}"), u)).collect::<Result<_>>()?,
        conv: neck_layers("conv", &neck.conv)?,
        up2: neck_layers("up2", &neck.up2)?,
    })
}

/// The occupancy head.
fn lower_head(sd: &StateDict, head: &bdc_nn::net::head::OccHead) -> Result<OccHead> {
    let final_conv = match &head.final_conv {
        NnFinalConv::Float(c) => FinalConv::Float(float_conv(sd, "occ_head.final_conv.conv", &c.conv, None)?),
        NnFinalConv::Binary(u) => FinalConv::Binary(any_unit(sd, "occ_head.final_conv", u)?),
    };
    let linear = |i: usize| -> Result<FloatConv> {
        let MlpLayer::Linear(_) = &head.predicter[i] else { bail!("occ_head.predicter.{i} is not a Linear") };
        let p = format!("occ_head.predicter.{i}");
        let w = get(sd, &p, "weight", None)?;
        let [out, inp] = w.shape[..] else { bail!("`{p}.weight` has shape {:?}, expected (out, in)", w.shape) };
        let b = get(sd, &p, "bias", Some(&[out]))?;
        Ok(FloatConv::from_oihw(&w.values, Some(&b.values), None, out, inp, 1, 1, 0))
    };
    Ok(OccHead { final_conv, hidden: linear(0)?, out: linear(2)?, dz: head.dz, num_classes: head.num_classes })
}

/// The single-frame LSS view transformer (its depth net).
fn lower_view_transformer(
    sd: &StateDict,
    vt: &bdc_nn::net::lss::LssViewTransformer,
    lss: &bdc_nn::net::lss::LssConfig,
) -> Result<ViewTransformer> {
    Ok(ViewTransformer {
        depth_net: float_conv(sd, "img_view_transformer.depth_net", &vt.depth_net, None)?,
        depth_bins: vt.depth_bins,
        out_channels: vt.out_channels,
        grid: vt.grid_size,
        lss: lss.clone(),
    })
}

/// BEVDet's `CenterHead` (docs/bdc-det-spec.md §2): `pts_bbox_head.shared_conv.*`, then per
/// output `task_heads.0.<name>.0` (a float `ConvModule` or a unit) and `.1` (the float output conv).
fn lower_center_head(sd: &StateDict, head: &bdc_nn::net::center_head::CenterHead) -> Result<CenterHead> {
    use bdc_nn::net::center_head::{HeadLayer, SharedConv};
    let p = "pts_bbox_head";
    let shared = match &head.shared_conv {
        SharedConv::Float(c) => {
            vec![HeadConv::Float(float_conv(sd, &format!("{p}.shared_conv.conv"), &c.conv, Some(&format!("{p}.shared_conv.bn")))?)]
        }
        SharedConv::Binary(b) => vec![
            HeadConv::Binary(any_unit(sd, &format!("{p}.shared_conv.shared_conv_0"), &b.shared_conv_0)?),
            HeadConv::Binary(any_unit(sd, &format!("{p}.shared_conv.shared_conv_1"), &b.shared_conv_1)?),
        ],
    };
    let [task] = &head.task_heads[..] else { bail!("{p}: {} tasks; the engine runs BEVDet's one", head.task_heads.len()) };
    let mut heads = Vec::new();
    for (name, layers) in task.named() {
        let h = format!("{p}.task_heads.0.{name}");
        let first = match layers.first() {
            Some(HeadLayer::Float(c)) => HeadConv::Float(float_conv(sd, &format!("{h}.0.conv"), &c.conv, Some(&format!("{h}.0.bn")))?),
            Some(HeadLayer::Unit(u)) => HeadConv::Binary(any_unit(sd, &format!("{h}.0"), u)?),
            _ => bail!("`{h}.0` is not a conv module or a unit"),
        };
        let Some(HeadLayer::Out(out)) = layers.get(1) else { bail!("`{h}.1` is not the output conv") };
        if layers.len() != 2 {
            bail!("`{h}` has {} layers; BEVDet's heads have two", layers.len());
        }
        heads.push((first, float_conv(sd, &format!("{h}.1"), out, None)?));
    }
    Ok(CenterHead { shared, heads })
}

/// Lowers the BEVDet detector (its weights as `net` holds them).
pub fn detector_network(net: &bdc_nn::net::BevDet) -> Result<DetNetwork> {
    let sd = bdc_nn::state_dict::collect(net);
    let sd = &sd;
    Ok(Network {
        img_backbone: lower_resnet(sd, &net.img_backbone)?,
        img_neck: lower_img_neck(sd, &net.img_neck)?,
        view_transformer: lower_view_transformer(sd, &net.img_view_transformer, &net.lss)?,
        bev_backbone: lower_stages(sd, "img_bev_encoder_backbone", &net.img_bev_encoder_backbone.layers)?,
        bev_neck: lower_bev_neck(sd, &net.img_bev_encoder_neck)?,
        head: lower_center_head(sd, &net.pts_bbox_head)?,
        input_size: net.lss.input_size,
    })
}

/// Lowers a whole network (its weights as `net` holds them).
pub fn network(net: &BevDetOcc) -> Result<Network> {
    let sd = bdc_nn::state_dict::collect(net);
    let sd = &sd;
    let view_transformer = lower_view_transformer(sd, &net.img_view_transformer, &net.lss)?;
    Ok(Network {
        img_backbone: lower_resnet(sd, &net.img_backbone)?,
        img_neck: lower_img_neck(sd, &net.img_neck)?,
        view_transformer,
        bev_backbone: lower_stages(sd, "img_bev_encoder_backbone", &net.img_bev_encoder_backbone.layers)?,
        bev_neck: lower_bev_neck(sd, &net.img_bev_encoder_neck)?,
        head: lower_head(sd, &net.occ_head)?,
        input_size: net.lss.input_size,
    })
}

/// `nn.Linear` at `prefix` as a 1×1 conv.
fn linear_conv(sd: &StateDict, prefix: &str) -> Result<FloatConv> {
    let w = get(sd, prefix, "weight", None)?;
    let [out, inp] = w.shape[..] else { bail!("`{prefix}.weight` has shape {:?}, expected (out, in)", w.shape) };
    let b = get(sd, prefix, "bias", Some(&[out]))?;
    Ok(FloatConv::from_oihw(&w.values, Some(&b.values), None, out, inp, 1, 1, 0))
}

/// The 4D model's stereo depth net (float; BN folded into every conv).
fn lower_stereo_depth_net(
    sd: &StateDict,
    dn: &bdc_nn::net::depthnet::DepthNet,
    depth_bins: usize,
    context: usize,
) -> Result<bdc_engine::stereo_net::StereoDepthNet> {
    use bdc_engine::stereo_net::{Aspp, DepthBlock, StereoDepthNet, TwoLayer};
    use bdc_nn::net::depthnet::{DepthConvLayer, PoolLayer};
    let p = "img_view_transformer.depth_net";
    fn conv_of(layers: &[ConvOrNorm], i: usize) -> Result<&Conv2d> {
        match layers.get(i) {
            Some(ConvOrNorm::Conv(c)) => Ok(c),
            _ => bail!("depth net: layer {i} is not a conv"),
        }
    }
    let two = |a: &str, b: &str| -> Result<TwoLayer> { Ok(TwoLayer { first: linear_conv(sd, a)?, second: linear_conv(sd, b)? }) };
    let se = |name: &str, se: &bdc_nn::net::depthnet::SeLayer| -> Result<TwoLayer> {
        Ok(TwoLayer {
            first: float_conv(sd, &format!("{p}.{name}.conv_reduce"), &se.conv_reduce, None)?,
            second: float_conv(sd, &format!("{p}.{name}.conv_expand"), &se.conv_expand, None)?,
        })
    };
    let mut blocks = Vec::new();
    let (mut aspp, mut out) = (None, None);
    for (i, layer) in dn.depth_conv.iter().enumerate() {
        let q = format!("{p}.depth_conv.{i}");
        match layer {
            DepthConvLayer::Block(b) => blocks.push(DepthBlock {
                conv1: float_conv(sd, &key(&q, "conv1"), &b.conv1, Some(&key(&q, "bn1")))?,
                conv2: float_conv(sd, &key(&q, "conv2"), &b.conv2, Some(&key(&q, "bn2")))?,
                downsample: b.downsample.as_ref().map(|d| float_conv(sd, &key(&q, "downsample"), d, None)).transpose()?,
            }),
            DepthConvLayer::Aspp(a) => {
                let branches = [&a.aspp1, &a.aspp2, &a.aspp3, &a.aspp4]
                    .iter()
                    .enumerate()
                    .map(|(j, br)| {
                        float_conv(sd, &format!("{q}.aspp{}.atrous_conv", j + 1), &br.atrous_conv, Some(&format!("{q}.aspp{}.bn", j + 1)))
                    })
                    .collect::<Result<Vec<_>>>()?;
                let pool_conv = match (a.global_avg_pool.get(1), a.global_avg_pool.get(2)) {
                    (Some(PoolLayer::Conv(c)), Some(PoolLayer::Norm(_))) => {
                        float_conv(sd, &format!("{q}.global_avg_pool.1"), c, Some(&format!("{q}.global_avg_pool.2")))?
                    }
                    _ => bail!("`{q}.global_avg_pool`: expected pool, conv, BN, ReLU"),
                };
                aspp = Some(Aspp { branches, pool_conv, conv1: float_conv(sd, &key(&q, "conv1"), &a.conv1, Some(&key(&q, "bn1")))? });
            }
            DepthConvLayer::Conv(c) => out = Some(float_conv(sd, &q, c, None)?),
        }
    }
    Ok(StereoDepthNet {
        camera_bn: bn(sd, &format!("{p}.bn"), bdc_nn::net::depthnet::MLP_INPUT)?,
        reduce_conv: float_conv(sd, &format!("{p}.reduce_conv.0"), conv_of(&dn.reduce_conv, 0)?, Some(&format!("{p}.reduce_conv.1")))?,
        context_conv: float_conv(sd, &format!("{p}.context_conv"), &dn.context_conv, None)?,
        depth_mlp: two(&format!("{p}.depth_mlp.fc1"), &format!("{p}.depth_mlp.fc2"))?,
        depth_se: se("depth_se", &dn.depth_se)?,
        context_mlp: two(&format!("{p}.context_mlp.fc1"), &format!("{p}.context_mlp.fc2"))?,
        context_se: se("context_se", &dn.context_se)?,
        cost_volume_net: vec![
            float_conv(sd, &format!("{p}.cost_volumn_net.0"), conv_of(&dn.cost_volumn_net, 0)?, Some(&format!("{p}.cost_volumn_net.1")))?,
            float_conv(sd, &format!("{p}.cost_volumn_net.2"), conv_of(&dn.cost_volumn_net, 2)?, Some(&format!("{p}.cost_volumn_net.3")))?,
        ],
        blocks,
        aspp: aspp.ok_or_else(|| anyhow::anyhow!("`{p}.depth_conv` has no ASPP"))?,
        out: out.ok_or_else(|| anyhow::anyhow!("`{p}.depth_conv` has no output conv"))?,
        depth_bins,
        context,
    })
}

/// Lowers the 4D-stereo network.
pub fn stereo_network(net: &bdc_nn::net::BevStereo4DOcc) -> Result<bdc_engine::stereo_net::StereoNetwork> {
    let sd = bdc_nn::state_dict::collect(net);
    let sd = &sd;
    Ok(bdc_engine::stereo_net::StereoNetwork {
        img_backbone: lower_resnet(sd, &net.img_backbone)?,
        img_neck: lower_img_neck(sd, &net.img_neck)?,
        depth_net: lower_stereo_depth_net(sd, &net.img_view_transformer.depth_net, net.lss.depth_channels(), net.lss.out_channels)?,
        pre_process: lower_stages(sd, "pre_process_net", &net.pre_process_net.layers)?,
        bev_backbone: lower_stages(sd, "img_bev_encoder_backbone", &net.img_bev_encoder_backbone.layers)?,
        bev_neck: lower_bev_neck(sd, &net.img_bev_encoder_neck)?,
        head: lower_head(sd, &net.occ_head)?,
        lss: net.lss.clone(),
        stereo_bias: net.stereo_bias,
        stereo_channels: net.stereo_channels,
    })
}

/// The pooling plan of one batch's calibration.
pub fn pool_plan(net: &BevDetOcc, geometry: &bdc_nn::net::CameraGeometry) -> Result<bdc_engine::net::PoolPlan> {
    Ok(bdc_engine::net::PoolPlan::from_calibration(&net.lss, geometry)?)
}

/// `nn.Conv3d` at `prefix` (`weight` `(co, ci, k, k, k)`, optional `bias`), with the BN at
/// `bn_prefix` folded in, as the engine's per-depth-tap convs.
fn conv3d(
    sd: &StateDict,
    prefix: &str,
    conv: &bdc_nn::layers::conv3d::Conv3d,
    bn_prefix: Option<&str>,
) -> Result<bdc_engine::voxel_net::Conv3d> {
    let w = get(sd, prefix, "weight", None)?;
    let (co, ci, k) = match w.shape.as_slice() {
        [o, i, kd, kh, kw] if kd == kh && kh == kw => (*o, *i, *kd),
        s => bail!("`{prefix}.weight` has shape {s:?}, expected a cubic conv weight (co, ci, k, k, k)"),
    };
    if conv.padding != k / 2 {
        bail!("`{prefix}`: padding {} with kernel {k}; the engine runs BEVDet-Occ's `k / 2`", conv.padding);
    }
    let bias = if conv.bias.is_some() { Some(get(sd, prefix, "bias", Some(&[co]))?.values.as_slice()) } else { None };
    let affine = bn_prefix.map(|p| bn(sd, p, co)).transpose()?;
    Ok(bdc_engine::voxel_net::Conv3d::from_oidhw(&w.values, bias, affine.as_ref(), co, ci, k, conv.stride))
}

/// Lowers BEVDet-Occ (FlashOcc's `bevdet_occ` config; docs/bdc-det-spec.md §5), its weights
/// as `net` holds them, by the authors' key names.
pub fn voxel_network(net: &bdc_nn::net::BevDetOcc3D) -> Result<bdc_engine::voxel_net::VoxelNetwork> {
    use bdc_engine::voxel_net::{Block3d, Fpn3d, OccHead3d, VoxelNetwork};
    let sd = bdc_nn::state_dict::collect(net);
    let sd = &sd;
    let conv_bn = |p: &str, c: &bdc_nn::net::bevdet_occ3d::Conv3dBn| conv3d(sd, &key(p, "conv"), &c.conv, Some(&key(p, "bn")));
    let mut bev_backbone = Vec::new();
    for (s, stage) in net.img_bev_encoder_backbone.layers.iter().enumerate() {
        let mut blocks = Vec::new();
        for (j, b) in stage.iter().enumerate() {
            let p = format!("img_bev_encoder_backbone.layers.{s}.{j}");
            blocks.push(Block3d {
                conv1: conv_bn(&key(&p, "conv1"), &b.conv1)?,
                conv2: conv_bn(&key(&p, "conv2"), &b.conv2)?,
                downsample: b.downsample.as_ref().map(|d| conv_bn(&key(&p, "downsample"), d)).transpose()?,
            });
        }
        bev_backbone.push(blocks);
    }
    let h = &net.occ_head;
    for (i, want) in [(0, true), (1, false), (2, true)] {
        if matches!(h.predicter.get(i), Some(MlpLayer::Linear(_))) != want {
            bail!("occ_head.predicter: expected Linear, Softplus, Linear");
        }
    }
    let network = VoxelNetwork {
        img_backbone: lower_resnet(sd, &net.img_backbone)?,
        img_neck: lower_img_neck(sd, &net.img_neck)?,
        view_transformer: lower_view_transformer(sd, &net.img_view_transformer, &net.lss)?,
        bev_backbone,
        bev_neck: Fpn3d { conv: conv_bn("img_bev_encoder_neck.conv", &net.img_bev_encoder_neck.conv)? },
        head: OccHead3d {
            final_conv: conv3d(sd, "occ_head.final_conv.conv", &h.final_conv.conv, None)?,
            hidden: linear_conv(sd, "occ_head.predicter.0")?,
            out: linear_conv(sd, "occ_head.predicter.2")?,
            num_classes: h.num_classes,
        },
        input_size: net.lss.input_size,
    };
    network.check_shapes().map_err(|e| anyhow::anyhow!("BEVDet-Occ does not lower: {e}"))?;
    Ok(network)
}
