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

fn has(sd: &StateDict, prefix: &str, name: &str) -> bool {
    sd.get(&key(prefix, name)).is_some()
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
        out.extend(row.iter().map(|&v| if v > 0.0 { alpha } else if v < 0.0 { -alpha } else { 0.0 }));
    }
    out
}

/// A BDC unit (`BinaryConv2dBDC`, V0–V3 by what its keys hold) at `prefix`.
pub fn bdc_unit(sd: &StateDict, prefix: &str, stride: usize) -> Result<BdcUnit> {
    let k0 = key(prefix, "binary_conv_relu.0.weight");
    let first_w = get(sd, prefix, "binary_conv_relu.0.weight", None)?;
    let (c_first, ci, k_first) = conv_shape(first_w, &k0)?;
    let sign = SignStep {
        scale: get(sd, prefix, "move0.k", Some(&[1, ci, 1, 1]))?.values.clone(),
        shift: get(sd, prefix, "move0.b", Some(&[1, ci, 1, 1]))?.values.clone(),
    };
    let with_bn = has(sd, prefix, "binary_conv_relu.1.weight");
    let stage_bn = |s: usize, c: usize| -> Result<Option<Affine>> {
        if with_bn {
            Ok(Some(bn(sd, &key(prefix, &format!("binary_conv_relu.{}", 3 * s + 1)), c)?))
        } else {
            Ok(None)
        }
    };
    let weights = BinaryConvWeights::from_latent(&first_w.values, c_first, ci, k_first);
    let bn0 = stage_bn(0, c_first)?;
    let output = OutputStep {
        scale: (0..c_first).map(|o| weights.alpha[o] * bn0.as_ref().map_or(1.0, |b| b.scale[o])).collect(),
        shift: (0..c_first).map(|o| bn0.as_ref().map_or(0.0, |b| b.shift[o])).collect(),
        rprelu: Some(rprelu(sd, &key(prefix, "binary_conv_relu.2"), c_first)?),
    };
    let first = BinaryLayer { weights, stride, output };
    let mut rest = Vec::new();
    let mut c = c_first;
    let mut s = 1;
    while has(sd, prefix, &format!("binary_conv_relu.{}.weight", 3 * s)) {
        let kname = format!("binary_conv_relu.{}.weight", 3 * s);
        let e = get(sd, prefix, &kname, None)?;
        let (co, cin, k) = conv_shape(e, &key(prefix, &kname))?;
        if cin != c {
            bail!("`{}` takes {cin} channels, the previous conv gives {c}", key(prefix, &kname));
        }
        let bn_s = stage_bn(s, co)?;
        let conv = FloatConv::from_oihw(&binarized(&e.values, co), None, bn_s.as_ref(), co, cin, k, 1, k / 2);
        rest.push(RealBinaryStage { conv, rprelu: rprelu(sd, &key(prefix, &format!("binary_conv_relu.{}", 3 * s + 2)), co)? });
        c = co;
        s += 1;
    }
    let co = c;
    let branch = if has(sd, prefix, "se_block.fc.0.weight") {
        let mut convs = Vec::new();
        let mut acts = Vec::new();
        let mut i = 0;
        while has(sd, prefix, &format!("se_block.fc.{i}.weight")) || has(sd, prefix, &format!("se_block.fc.{i}.pr_prelu.weight")) {
            if has(sd, prefix, &format!("se_block.fc.{i}.weight")) {
                let e = get(sd, prefix, &format!("se_block.fc.{i}.weight"), Some(&[co, co, 1, 1]))?;
                convs.push(binarized(&e.values, co));
            } else {
                acts.push(rprelu(sd, &key(prefix, &format!("se_block.fc.{i}")), co)?);
            }
            i += 1;
        }
        Some(ChannelWeightBranch { convs, acts, channels: co })
    } else {
        None
    };
    let identity_bn = if has(sd, prefix, "bn_fp.weight") { Some(bn(sd, &key(prefix, "bn_fp"), co)?) } else { None };
    Ok(BdcUnit { ci, co, stride, sign, first, rest, branch, identity_bn })
}
