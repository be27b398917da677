//! The deploy file (`model.bdc`): a versioned header, a metadata string (the network's config,
//! for the tools), then the lowered network as a stream of little-endian fields in which every
//! tensor starts on a 64-byte boundary of the file, and a CRC-32 of everything after the header.
//!
//! ```text
//! 0   8  magic  "BDCOCC\r\n" (the CR LF catches text-mode transfers, as PNG's does)
//! 8   4  format version (u32)
//! 12  4  CRC-32 of bytes 32..end
//! 16  8  payload length: bytes 32..end (u64)
//! 24  8  reserved (0)
//! 32  …  metadata (u64 length + UTF-8), then the network
//! ```
//! Binary weights are stored as bits: a float conv whose every output channel has one weight
//! magnitude (a binary-weight conv on real activations, its α and BN folded in) is written as
//! sign and zero bit planes plus one scale per channel, and expanded on load; the XNOR convs
//! keep their packed words. Reading checks every length against what is left of the file and
//! every shape against its neighbours, so a truncated, corrupted or foreign file is an error,
//! never a panic.
use crate::bconv::BinaryConvWeights;
use crate::fconv::{Affine, FloatConv, Weights};
use crate::geometry::{GridConfig, LssConfig};
use crate::layer::BinaryLayer;
use crate::net::*;
use crate::output::{OutputStep, RPRelu, SignStep};
use crate::tensor::words_for;
use crate::unit::{BasicUnit, BbcuShape, BdcUnit, BiMattingUnit, ChannelWeightBranch, RealBinaryStage, Resample};
use std::path::Path;

pub const MAGIC: &[u8; 8] = b"BDCOCC\r\n";
/// 2 adds the model kind (single-frame or 4D stereo) after the metadata; version-1 files
/// (single-frame only) are still read.
pub const VERSION: u32 = 2;
const HEADER: usize = 32;
const ALIGN: usize = 64;
/// No tensor in a BDC-Occ network comes near this; a larger length is corruption.
const MAX_ELEMS: u64 = 1 << 31;

#[derive(Debug, thiserror::Error)]
pub enum FormatError {
    #[error("{path}: {source}")]
    Io { path: String, source: std::io::Error },
    #[error("not a bdc-occ model file (bad magic)")]
    Magic,
    #[error("model file format version {found}, this build reads versions 1 to {VERSION}; re-export the model")]
    Version { found: u32 },
    #[error("model file is truncated: {0}")]
    Truncated(String),
    #[error("model file is corrupt: checksum {found:08x}, expected {expected:08x}")]
    Checksum { found: u32, expected: u32 },
    #[error("model file is corrupt: {0}")]
    Corrupt(String),
}

type Result<T> = std::result::Result<T, FormatError>;

fn corrupt<T>(what: impl Into<String>) -> Result<T> {
    Err(FormatError::Corrupt(what.into()))
}

/// Appends fields; tensors are padded to start on a 64-byte file offset.
#[derive(Default)]
pub struct Writer {
    buf: Vec<u8>,
}

impl Writer {
    fn u8(&mut self, v: u8) {
        self.buf.push(v);
    }
    fn u64(&mut self, v: u64) {
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    fn usize(&mut self, v: usize) {
        self.u64(v as u64);
    }
    fn f64(&mut self, v: f64) {
        self.u64(v.to_bits());
    }
    fn align(&mut self) {
        while !(HEADER + self.buf.len()).is_multiple_of(ALIGN) {
            self.buf.push(0);
        }
    }
    fn f32s(&mut self, v: &[f32]) {
        self.usize(v.len());
        self.align();
        for x in v {
            self.buf.extend_from_slice(&x.to_le_bytes());
        }
    }
    fn u64s(&mut self, v: &[u64]) {
        self.usize(v.len());
        self.align();
        for x in v {
            self.buf.extend_from_slice(&x.to_le_bytes());
        }
    }
    fn bytes(&mut self, v: &[u8]) {
        self.usize(v.len());
        self.buf.extend_from_slice(v);
    }
}

/// Reads fields with bounds checks.
pub struct Reader<'a> {
    buf: &'a [u8],
    pos: usize,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize, what: &str) -> Result<&'a [u8]> {
        if self.buf.len() - self.pos < n {
            return Err(FormatError::Truncated(format!("{what} needs {n} bytes, {} left", self.buf.len() - self.pos)));
        }
        let s = &self.buf[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }
    fn u8(&mut self, what: &str) -> Result<u8> {
        Ok(self.take(1, what)?[0])
    }
    fn u64(&mut self, what: &str) -> Result<u64> {
        Ok(u64::from_le_bytes(self.take(8, what)?.try_into().expect("8 bytes")))
    }
    /// A size field, bounded so that no corrupt length can ask for absurd memory.
    fn usize(&mut self, what: &str) -> Result<usize> {
        let v = self.u64(what)?;
        if v > MAX_ELEMS {
            return corrupt(format!("{what} = {v} is out of range"));
        }
        Ok(v as usize)
    }
    fn f64(&mut self, what: &str) -> Result<f64> {
        let v = f64::from_bits(self.u64(what)?);
        if !v.is_finite() {
            return corrupt(format!("{what} is not finite"));
        }
        Ok(v)
    }
    fn align(&mut self, what: &str) -> Result<()> {
        let pad = (ALIGN - (HEADER + self.pos) % ALIGN) % ALIGN;
        self.take(pad, what).map(|_| ())
    }
    fn f32s(&mut self, what: &str) -> Result<Vec<f32>> {
        let n = self.usize(what)?;
        self.align(what)?;
        let raw = self.take(n.checked_mul(4).ok_or_else(|| FormatError::Corrupt(what.into()))?, what)?;
        Ok(raw.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes"))).collect())
    }
    fn u64s(&mut self, what: &str) -> Result<Vec<u64>> {
        let n = self.usize(what)?;
        self.align(what)?;
        let raw = self.take(n.checked_mul(8).ok_or_else(|| FormatError::Corrupt(what.into()))?, what)?;
        Ok(raw.chunks_exact(8).map(|c| u64::from_le_bytes(c.try_into().expect("8 bytes"))).collect())
    }
    fn bytes(&mut self, what: &str) -> Result<&'a [u8]> {
        let n = self.usize(what)?;
        self.take(n, what)
    }
    /// `f32s` of exactly `n` values.
    fn f32s_n(&mut self, n: usize, what: &str) -> Result<Vec<f32>> {
        let v = self.f32s(what)?;
        if v.len() != n {
            return corrupt(format!("{what}: {} values, expected {n}", v.len()));
        }
        Ok(v)
    }
}

/// A value that the deploy file can hold.
pub trait Persist: Sized {
    fn write(&self, w: &mut Writer);
    fn read(r: &mut Reader) -> Result<Self>;
}

impl<T: Persist> Persist for Vec<T> {
    fn write(&self, w: &mut Writer) {
        w.usize(self.len());
        for v in self {
            v.write(w);
        }
    }
    fn read(r: &mut Reader) -> Result<Self> {
        let n = r.usize("list length")?;
        if n > r.buf.len() - r.pos {
            return corrupt(format!("a list of {n} items in {} bytes", r.buf.len() - r.pos));
        }
        (0..n).map(|_| T::read(r)).collect()
    }
}

impl<T: Persist> Persist for Option<T> {
    fn write(&self, w: &mut Writer) {
        match self {
            None => w.u8(0),
            Some(v) => {
                w.u8(1);
                v.write(w);
            }
        }
    }
    fn read(r: &mut Reader) -> Result<Self> {
        match r.u8("option tag")? {
            0 => Ok(None),
            1 => Ok(Some(T::read(r)?)),
            t => corrupt(format!("option tag {t}")),
        }
    }
}

impl Persist for RPRelu {
    fn write(&self, w: &mut Writer) {
        w.f32s(&self.bias0);
        w.f32s(&self.slope);
        w.f32s(&self.bias1);
    }
    fn read(r: &mut Reader) -> Result<Self> {
        let bias0 = r.f32s("rprelu bias0")?;
        let c = bias0.len();
        Ok(Self { bias0, slope: r.f32s_n(c, "rprelu slope")?, bias1: r.f32s_n(c, "rprelu bias1")? })
    }
}

impl Persist for Affine {
    fn write(&self, w: &mut Writer) {
        w.f32s(&self.scale);
        w.f32s(&self.shift);
    }
    fn read(r: &mut Reader) -> Result<Self> {
        let scale = r.f32s("affine scale")?;
        let shift = r.f32s_n(scale.len(), "affine shift")?;
        Ok(Self { scale, shift })
    }
}

impl Persist for FloatConv {
    fn write(&self, w: &mut Writer) {
        for v in [self.co, self.ci, self.k, self.stride, self.pad] {
            w.usize(v);
        }
        w.f32s(&self.bias);
        match self.weights() {
            Weights::Signs { mags, neg, zero } => {
                w.u8(1);
                w.f32s(mags);
                w.u64s(neg);
                w.u64s(zero);
            }
            Weights::Panels(_) => {
                w.u8(0);
                w.f32s(&self.weight());
            }
        }
    }
    fn read(r: &mut Reader) -> Result<Self> {
        let (co, ci, k, stride, pad) = (r.usize("co")?, r.usize("ci")?, r.usize("k")?, r.usize("stride")?, r.usize("pad")?);
        if co == 0 || ci == 0 || k == 0 || stride == 0 || pad >= k.max(1) * 2 {
            return corrupt(format!("conv shape co {co} ci {ci} k {k} stride {stride} pad {pad}"));
        }
        let n = k.checked_mul(k).and_then(|v| v.checked_mul(ci)).and_then(|v| v.checked_mul(co)).filter(|&v| v as u64 <= MAX_ELEMS);
        let Some(n) = n else { return corrupt("conv weight size overflows") };
        let bias = r.f32s_n(co, "conv bias")?;
        let weights = match r.u8("conv weight kind")? {
            // f32 weights (`new` still holds them as bit planes if they are binary).
            0 => return Ok(Self::new(co, ci, k, stride, pad, r.f32s_n(n, "conv weight")?, bias)),
            1 => {
                let mags = r.f32s_n(co, "conv weight scales")?;
                let neg = r.u64s("conv sign bits")?;
                let zero = r.u64s("conv zero bits")?;
                if neg.len() != n.div_ceil(64) || zero.len() != n.div_ceil(64) {
                    return corrupt("conv bit planes do not match the shape");
                }
                // The writer stores |W|: a negative, infinite or NaN magnitude is not one.
                if let Some(o) = mags.iter().position(|m| !m.is_finite() || m.is_sign_negative()) {
                    return corrupt(format!("conv weight scale {o} is {}", mags[o]));
                }
                Weights::Signs { mags, neg, zero }
            }
            t => return corrupt(format!("conv weight kind {t}")),
        };
        Ok(Self::from_weights(co, ci, k, stride, pad, weights, bias))
    }
}

impl Persist for BinaryConvWeights {
    fn write(&self, w: &mut Writer) {
        for v in [self.co, self.ci, self.k] {
            w.usize(v);
        }
        w.u64s(&self.bits);
        w.f32s(&self.alpha);
        w.usize(self.zeros.len());
        for &(o, t, i) in &self.zeros {
            w.usize(o);
            w.usize(t);
            w.usize(i);
        }
    }
    fn read(r: &mut Reader) -> Result<Self> {
        let (co, ci, k) = (r.usize("co")?, r.usize("ci")?, r.usize("k")?);
        if co == 0 || ci == 0 || !(k == 1 || k == 3) {
            return corrupt(format!("binary conv shape co {co} ci {ci} k {k}"));
        }
        let words = words_for(ci);
        let co_pad = co.div_ceil(32) * 32;
        let bits = r.u64s("binary conv bits")?;
        if bits.len() != k * k * words * co_pad {
            return corrupt(format!("binary conv: {} words, expected {}", bits.len(), k * k * words * co_pad));
        }
        // Padding bits must be clear, or the popcount would count them.
        if ci % 64 != 0 {
            let high = !0u64 << (ci % 64);
            for t in 0..k * k {
                for o in 0..co_pad {
                    if bits[(t * words + words - 1) * co_pad + o] & high != 0 {
                        return corrupt("binary conv: padding bits set");
                    }
                }
            }
        }
        let alpha = r.f32s_n(co, "binary conv alpha")?;
        let nz = r.usize("zero weights")?;
        if nz > co * ci * k * k {
            return corrupt("binary conv: more zero weights than weights");
        }
        let mut zeros = Vec::with_capacity(nz);
        for _ in 0..nz {
            let (o, t, i) = (r.usize("zero o")?, r.usize("zero tap")?, r.usize("zero i")?);
            if o >= co || t >= k * k || i >= ci {
                return corrupt("binary conv: zero weight out of range");
            }
            zeros.push((o, t, i));
        }
        Ok(Self::from_parts(co, ci, k, bits, alpha, zeros))
    }
}

impl Persist for BinaryLayer {
    fn write(&self, w: &mut Writer) {
        self.weights.write(w);
        w.usize(self.stride);
        w.f32s(&self.output.scale);
        w.f32s(&self.output.shift);
        self.output.rprelu.write(w);
        w.u8(self.output.residual_first as u8);
    }
    fn read(r: &mut Reader) -> Result<Self> {
        let weights = BinaryConvWeights::read(r)?;
        let stride = r.usize("stride")?;
        if !(stride == 1 || stride == 2) {
            return corrupt(format!("binary layer stride {stride}"));
        }
        let co = weights.co;
        let scale = r.f32s_n(co, "output scale")?;
        let shift = r.f32s_n(co, "output shift")?;
        let rprelu = Option::<RPRelu>::read(r)?;
        if rprelu.as_ref().is_some_and(|p| p.bias0.len() != co) {
            return corrupt("binary layer: RPReLU width");
        }
        let residual_first = r.u8("residual order")? != 0;
        Ok(Self { weights, stride, output: OutputStep { scale, shift, rprelu, residual_first } })
    }
}

impl Persist for RealBinaryStage {
    fn write(&self, w: &mut Writer) {
        self.conv.write(w);
        self.rprelu.write(w);
    }
    fn read(r: &mut Reader) -> Result<Self> {
        let conv = FloatConv::read(r)?;
        let rprelu = RPRelu::read(r)?;
        if rprelu.bias0.len() != conv.co {
            return corrupt("real stage: RPReLU width");
        }
        Ok(Self { conv, rprelu })
    }
}

impl Persist for BdcUnit {
    fn write(&self, w: &mut Writer) {
        for v in [self.ci, self.co, self.stride] {
            w.usize(v);
        }
        w.f32s(&self.sign.scale);
        w.f32s(&self.sign.shift);
        self.first.write(w);
        self.rest.write(w);
        match &self.branch {
            None => w.u8(0),
            Some(b) => {
                w.u8(1);
                w.usize(b.channels);
                b.convs.write(w);
                b.acts.write(w);
            }
        }
        self.identity_bn.write(w);
    }
    fn read(r: &mut Reader) -> Result<Self> {
        let (ci, co, stride) = (r.usize("ci")?, r.usize("co")?, r.usize("stride")?);
        let sign = SignStep { scale: r.f32s_n(ci, "sign scale")?, shift: r.f32s_n(ci, "sign shift")? };
        let first = BinaryLayer::read(r)?;
        if first.weights.ci != ci || first.stride != stride {
            return corrupt("BDC unit: first conv does not match the unit");
        }
        let rest = Vec::<RealBinaryStage>::read(r)?;
        let mut c = first.weights.co;
        for s in &rest {
            if s.conv.ci != c || s.conv.stride != 1 || s.conv.k != 2 * s.conv.pad + 1 {
                return corrupt("BDC unit: main path channels do not chain");
            }
            c = s.conv.co;
        }
        if c != co {
            return corrupt(format!("BDC unit: main path ends at {c} channels, the unit has {co}"));
        }
        let branch = match r.u8("branch tag")? {
            0 => None,
            1 => {
                let channels = r.usize("branch channels")?;
                if channels != co {
                    return corrupt("BDC unit: branch shape");
                }
                let convs = Vec::<FloatConv>::read(r)?;
                if convs.len() > 64 || convs.iter().any(|f| f.co != co || f.ci != co || f.k != 1) {
                    return corrupt("BDC unit: branch conv shape");
                }
                let acts = Vec::<RPRelu>::read(r)?;
                if acts.len() + 1 != convs.len().max(1) || acts.iter().any(|a| a.bias0.len() != co) {
                    return corrupt("BDC unit: branch activations");
                }
                Some(ChannelWeightBranch { convs, acts, channels })
            }
            t => return corrupt(format!("branch tag {t}")),
        };
        let identity_bn = Option::<Affine>::read(r)?;
        if identity_bn.as_ref().is_some_and(|a| a.scale.len() != co) {
            return corrupt("BDC unit: identity BN width");
        }
        if !(co == ci || co == 2 * ci || 2 * co == ci) || !(stride == 1 || stride == 2) {
            return corrupt(format!("BDC unit {ci} → {co}, stride {stride}"));
        }
        Ok(Self { ci, co, stride, sign, first, rest, branch, identity_bn })
    }
}

impl Persist for Pair {
    fn write(&self, w: &mut Writer) {
        w.u8(match self.shape {
            PairShape::Down => 0,
            PairShape::Up => 1,
            PairShape::FusionDecrease => 2,
            PairShape::FusionIncrease => 3,
            PairShape::DownConstant => 4,
        });
        self.biconv_1.write(w);
        self.biconv_2.write(w);
    }
    fn read(r: &mut Reader) -> Result<Self> {
        let shape = match r.u8("pair shape")? {
            0 => PairShape::Down,
            1 => PairShape::Up,
            2 => PairShape::FusionDecrease,
            3 => PairShape::FusionIncrease,
            4 => PairShape::DownConstant,
            t => return corrupt(format!("pair shape {t}")),
        };
        let (a, b) = (BinModule::read(r)?, BinModule::read(r)?);
        match (a.unit_shape(), b.unit_shape()) {
            (Some(sa), Some(sb)) if sa == sb => {}
            _ => return corrupt("pair: the two halves must be units of one shape"),
        }
        Ok(Self { shape, biconv_1: Box::new(a), biconv_2: Box::new(b) })
    }
}

macro_rules! persist_enum {
    ($ty:ident { $($tag:literal => $variant:ident($inner:ty)),+ $(,)? }) => {
        impl Persist for $ty {
            fn write(&self, w: &mut Writer) {
                match self {
                    $($ty::$variant(v) => { w.u8($tag); v.write(w); })+
                }
            }
            fn read(r: &mut Reader) -> Result<Self> {
                match r.u8(stringify!($ty))? {
                    $($tag => Ok($ty::$variant(<$inner>::read(r)?)),)+
                    t => corrupt(format!("{} tag {t}", stringify!($ty))),
                }
            }
        }
    };
}

persist_enum!(BinModule { 0 => Unit(BdcUnit), 1 => Pair(Pair), 2 => Basic(BasicUnit), 3 => BbcuShape(BbcuShape), 4 => BiMatting(BiMattingUnit) });

impl Persist for BiMattingUnit {
    fn write(&self, w: &mut Writer) {
        for v in [self.ci, self.co, self.stride] {
            w.usize(v);
        }
        for s in [&self.sign1, &self.sign2] {
            w.f32s(&s.scale);
            w.f32s(&s.shift);
        }
        self.first.write(w);
        self.pointwise.write(w);
    }
    fn read(r: &mut Reader) -> Result<Self> {
        let (ci, co, stride) = (r.usize("ci")?, r.usize("co")?, r.usize("stride")?);
        let sign1 = SignStep { scale: r.f32s_n(ci, "sign scale")?, shift: r.f32s_n(ci, "sign shift")? };
        let sign2 = SignStep { scale: r.f32s_n(ci, "sign scale")?, shift: r.f32s_n(ci, "sign shift")? };
        let first = BinaryLayer::read(r)?;
        let pointwise = Vec::<BinaryLayer>::read(r)?;
        let parts = if co == ci || 2 * co == ci {
            1
        } else if co == 2 * ci {
            2
        } else if co == 4 * ci {
            4
        } else {
            0
        };
        let part_co = if 2 * co == ci || parts == 1 { co } else { ci };
        if parts == 0
            || pointwise.len() != parts
            || first.weights.ci != ci
            || first.weights.co != ci
            || first.stride != stride
            || pointwise.iter().any(|l| l.weights.ci != ci || l.weights.co != part_co || l.stride != 1)
        {
            return corrupt("BiMatting unit: convs do not match the unit");
        }
        Ok(Self { ci, co, stride, sign1, first, sign2, pointwise })
    }
}

impl Persist for BasicUnit {
    fn write(&self, w: &mut Writer) {
        for v in [self.ci, self.co, self.stride] {
            w.usize(v);
        }
        w.f32s(&self.sign.scale);
        w.f32s(&self.sign.shift);
        self.layer.write(w);
    }
    fn read(r: &mut Reader) -> Result<Self> {
        let (ci, co, stride) = (r.usize("ci")?, r.usize("co")?, r.usize("stride")?);
        let sign = SignStep { scale: r.f32s_n(ci, "sign scale")?, shift: r.f32s_n(ci, "sign shift")? };
        let layer = BinaryLayer::read(r)?;
        if layer.weights.ci != ci || layer.weights.co != co || layer.stride != stride || !(co == ci || co == 2 * ci || 2 * co == ci) {
            return corrupt("basic unit: conv does not match the unit");
        }
        Ok(Self { ci, co, stride, sign, layer })
    }
}

impl Persist for BbcuShape {
    fn write(&self, w: &mut Writer) {
        w.u8(match self.resample {
            Resample::None => 0,
            Resample::AvgPool2 => 1,
            Resample::Upsample2 => 2,
        });
        w.f32s(&self.sign.scale);
        w.f32s(&self.sign.shift);
        self.layer.write(w);
    }
    fn read(r: &mut Reader) -> Result<Self> {
        let resample = match r.u8("resample")? {
            0 => Resample::None,
            1 => Resample::AvgPool2,
            2 => Resample::Upsample2,
            t => return corrupt(format!("resample tag {t}")),
        };
        let scale = r.f32s("sign scale")?;
        let sign = SignStep { shift: r.f32s_n(scale.len(), "sign shift")?, scale };
        let layer = BinaryLayer::read(r)?;
        if layer.weights.ci != sign.scale.len() {
            return corrupt("BBCU shape: conv does not match the sign");
        }
        Ok(Self { resample, sign, layer })
    }
}
persist_enum!(StageBlock { 0 => Float(FloatBlock), 1 => Binary(BinaryBlock), 2 => Module(BinModule) });
persist_enum!(FinalConv { 0 => Float(FloatConv), 1 => Binary(BinModule) });
persist_enum!(HeadConv { 0 => Float(FloatConv), 1 => Binary(BinModule) });

impl Persist for CenterHead {
    fn write(&self, w: &mut Writer) {
        self.shared.write(w);
        w.usize(self.heads.len());
        for (first, out) in &self.heads {
            first.write(w);
            out.write(w);
        }
    }
    fn read(r: &mut Reader) -> Result<Self> {
        let shared = Vec::<HeadConv>::read(r)?;
        let n = r.usize("head outputs")?;
        if n != CENTER_HEAD_OUTPUTS.len() || shared.len() > 2 {
            return corrupt(format!("a detection head of {n} outputs and {} shared convs", shared.len()));
        }
        let heads = (0..n).map(|_| Ok((HeadConv::read(r)?, FloatConv::read(r)?))).collect::<Result<Vec<_>>>()?;
        if heads.iter().any(|(_, out)| out.k != 3 || out.co == 0) {
            return corrupt("detection head output conv shape");
        }
        Ok(Self { shared, heads })
    }
}

impl Persist for BinaryBlock {
    fn write(&self, w: &mut Writer) {
        self.conv1.write(w);
        self.conv2.write(w);
        self.downsample.write(w);
        self.relu.write(w);
    }
    fn read(r: &mut Reader) -> Result<Self> {
        Ok(Self { conv1: BinModule::read(r)?, conv2: BinModule::read(r)?, downsample: Option::read(r)?, relu: RPRelu::read(r)? })
    }
}

impl Persist for FloatBlock {
    fn write(&self, w: &mut Writer) {
        self.convs.write(w);
        self.downsample.write(w);
    }
    fn read(r: &mut Reader) -> Result<Self> {
        let convs = Vec::<FloatConv>::read(r)?;
        if convs.is_empty() || convs.windows(2).any(|p| p[0].co != p[1].ci) {
            return corrupt("float block: convs do not chain");
        }
        Ok(Self { convs, downsample: Option::read(r)? })
    }
}

impl Persist for ResNet {
    fn write(&self, w: &mut Writer) {
        self.stem.write(w);
        self.stages.write(w);
        w.usize(self.out_indices.len());
        for &i in &self.out_indices {
            w.usize(i);
        }
    }
    fn read(r: &mut Reader) -> Result<Self> {
        let stem = FloatConv::read(r)?;
        let stages = Vec::<Vec<FloatBlock>>::read(r)?;
        let n = r.usize("out indices")?;
        if n == 0 || n > stages.len() {
            return corrupt("ResNet out indices");
        }
        let out_indices = (0..n).map(|_| r.usize("out index")).collect::<Result<Vec<_>>>()?;
        if out_indices.iter().any(|&i| i >= stages.len()) {
            return corrupt("ResNet out index past the last stage");
        }
        Ok(Self { stem, stages, out_indices })
    }
}

impl Persist for ImgNeck {
    fn write(&self, w: &mut Writer) {
        match self {
            ImgNeck::Float { laterals, fpn } => {
                w.u8(0);
                laterals.write(w);
                fpn.write(w);
            }
            ImgNeck::Binary { laterals, fpn } => {
                w.u8(1);
                laterals.write(w);
                fpn.write(w);
            }
        }
    }
    fn read(r: &mut Reader) -> Result<Self> {
        let neck = match r.u8("image neck")? {
            0 => ImgNeck::Float { laterals: Vec::read(r)?, fpn: FloatConv::read(r)? },
            1 => ImgNeck::Binary { laterals: Vec::read(r)?, fpn: BinModule::read(r)? },
            t => return corrupt(format!("image neck tag {t}")),
        };
        let n = match &neck {
            ImgNeck::Float { laterals, .. } => laterals.len(),
            ImgNeck::Binary { laterals, .. } => laterals.len(),
        };
        if n != 2 {
            return corrupt(format!("image neck with {n} levels"));
        }
        Ok(neck)
    }
}

impl Persist for ViewTransformer {
    fn write(&self, w: &mut Writer) {
        self.depth_net.write(w);
        w.usize(self.depth_bins);
        w.usize(self.out_channels);
        for g in self.grid {
            w.usize(g);
        }
        let l = &self.lss;
        for axis in [l.grid.x, l.grid.y, l.grid.z, l.grid.depth] {
            for v in axis {
                w.f64(v);
            }
        }
        for v in [l.input_size[0], l.input_size[1], l.in_channels, l.out_channels, l.downsample] {
            w.usize(v);
        }
    }
    fn read(r: &mut Reader) -> Result<Self> {
        let depth_net = FloatConv::read(r)?;
        let (depth_bins, out_channels) = (r.usize("depth bins")?, r.usize("context channels")?);
        let grid = [r.usize("dx")?, r.usize("dy")?, r.usize("dz")?];
        let mut axis = |name: &str| -> Result<[f64; 3]> { Ok([r.f64(name)?, r.f64(name)?, r.f64(name)?]) };
        let g = GridConfig { x: axis("grid x")?, y: axis("grid y")?, z: axis("grid z")?, depth: axis("depth bins")? };
        let lss = LssConfig {
            grid: g,
            input_size: [r.usize("input height")?, r.usize("input width")?],
            in_channels: r.usize("view transformer input")?,
            out_channels: r.usize("view transformer output")?,
            downsample: r.usize("downsample")?,
            sid: false,
        };
        if depth_net.co != depth_bins + out_channels || depth_bins == 0 || grid.iter().any(|&g| g == 0 || g > 4096) {
            return corrupt("view transformer shape");
        }
        let steps_ok = [lss.grid.x, lss.grid.y, lss.grid.z, lss.grid.depth].iter().all(|a| a[2] > 0.0 && a[1] > a[0]);
        if !steps_ok
            || lss.downsample == 0
            || lss.grid.size() != grid
            || lss.depth_channels() != depth_bins
            || lss.out_channels != out_channels
        {
            return corrupt("view transformer geometry does not match its shapes");
        }
        Ok(Self { depth_net, depth_bins, out_channels, grid, lss })
    }
}

impl Persist for NeckLayer {
    fn write(&self, w: &mut Writer) {
        match self {
            NeckLayer::Conv { conv, relu } => {
                w.u8(0);
                conv.write(w);
                w.u8(*relu as u8);
            }
            NeckLayer::Module(m) => {
                w.u8(1);
                m.write(w);
            }
            NeckLayer::Upsample2 => w.u8(2),
        }
    }
    fn read(r: &mut Reader) -> Result<Self> {
        match r.u8("neck layer")? {
            0 => Ok(NeckLayer::Conv { conv: FloatConv::read(r)?, relu: r.u8("relu flag")? != 0 }),
            1 => Ok(NeckLayer::Module(BinModule::read(r)?)),
            2 => Ok(NeckLayer::Upsample2),
            t => corrupt(format!("neck layer tag {t}")),
        }
    }
}

impl Persist for BevNeck {
    fn write(&self, w: &mut Writer) {
        self.up.write(w);
        self.conv.write(w);
        self.up2.write(w);
    }
    fn read(r: &mut Reader) -> Result<Self> {
        Ok(Self { up: Vec::read(r)?, conv: Vec::read(r)?, up2: Vec::read(r)? })
    }
}

impl Persist for OccHead {
    fn write(&self, w: &mut Writer) {
        self.final_conv.write(w);
        self.hidden.write(w);
        self.out.write(w);
        w.usize(self.dz);
        w.usize(self.num_classes);
    }
    fn read(r: &mut Reader) -> Result<Self> {
        let final_conv = FinalConv::read(r)?;
        let (hidden, out) = (FloatConv::read(r)?, FloatConv::read(r)?);
        let (dz, num_classes) = (r.usize("dz")?, r.usize("classes")?);
        if hidden.k != 1 || out.k != 1 || out.ci != hidden.co || out.co != dz * num_classes || num_classes == 0 {
            return corrupt("occupancy head shape");
        }
        Ok(Self { final_conv, hidden, out, dz, num_classes })
    }
}

impl<H: Persist> Persist for Network<H> {
    fn write(&self, w: &mut Writer) {
        self.img_backbone.write(w);
        self.img_neck.write(w);
        self.view_transformer.write(w);
        self.bev_backbone.write(w);
        self.bev_neck.write(w);
        self.head.write(w);
        w.usize(self.input_size[0]);
        w.usize(self.input_size[1]);
    }
    fn read(r: &mut Reader) -> Result<Self> {
        let net = Self {
            img_backbone: ResNet::read(r)?,
            img_neck: ImgNeck::read(r)?,
            view_transformer: ViewTransformer::read(r)?,
            bev_backbone: Vec::read(r)?,
            bev_neck: BevNeck::read(r)?,
            head: H::read(r)?,
            input_size: [r.usize("input height")?, r.usize("input width")?],
        };
        if net.bev_backbone.is_empty() || net.img_backbone.stem.ci != 3 || net.input_size.iter().any(|&s| s == 0 || s > 8192) {
            return corrupt("network shape");
        }
        Ok(net)
    }
}

impl Persist for crate::voxel_net::Conv3d {
    fn write(&self, w: &mut Writer) {
        self.taps.write(w);
        w.usize(self.stride);
    }
    fn read(r: &mut Reader) -> Result<Self> {
        let taps: Vec<FloatConv> = Vec::read(r)?;
        let stride = r.usize("conv3d stride")?;
        let Some(t0) = taps.first() else { return corrupt("a 3-D conv without depth taps") };
        if taps.len() != t0.k || !matches!(t0.k, 1 | 3) || !matches!(stride, 1 | 2) {
            return corrupt(format!("a 3-D conv of {} depth taps, kernel {}, stride {stride}", taps.len(), t0.k));
        }
        if taps.iter().any(|t| (t.co, t.ci, t.k, t.stride, t.pad) != (t0.co, t0.ci, t0.k, stride, t0.k / 2)) {
            return corrupt("a 3-D conv whose depth taps differ in shape");
        }
        Ok(Self { taps, stride })
    }
}

impl Persist for crate::voxel_net::Block3d {
    fn write(&self, w: &mut Writer) {
        self.conv1.write(w);
        self.conv2.write(w);
        self.downsample.write(w);
    }
    fn read(r: &mut Reader) -> Result<Self> {
        Ok(Self { conv1: Persist::read(r)?, conv2: Persist::read(r)?, downsample: Persist::read(r)? })
    }
}

impl Persist for crate::voxel_net::Fpn3d {
    fn write(&self, w: &mut Writer) {
        self.conv.write(w);
    }
    fn read(r: &mut Reader) -> Result<Self> {
        Ok(Self { conv: Persist::read(r)? })
    }
}

impl Persist for crate::voxel_net::OccHead3d {
    fn write(&self, w: &mut Writer) {
        self.final_conv.write(w);
        self.hidden.write(w);
        self.out.write(w);
        w.usize(self.num_classes);
    }
    fn read(r: &mut Reader) -> Result<Self> {
        let final_conv = Persist::read(r)?;
        let (hidden, out) = (FloatConv::read(r)?, FloatConv::read(r)?);
        let num_classes = r.usize("classes")?;
        Ok(Self { final_conv, hidden, out, num_classes })
    }
}

impl Persist for crate::voxel_net::VoxelNetwork {
    fn write(&self, w: &mut Writer) {
        self.img_backbone.write(w);
        self.img_neck.write(w);
        self.view_transformer.write(w);
        self.bev_backbone.write(w);
        self.bev_neck.write(w);
        self.head.write(w);
        w.usize(self.input_size[0]);
        w.usize(self.input_size[1]);
    }
    fn read(r: &mut Reader) -> Result<Self> {
        let net = Self {
            img_backbone: ResNet::read(r)?,
            img_neck: ImgNeck::read(r)?,
            view_transformer: ViewTransformer::read(r)?,
            bev_backbone: Vec::read(r)?,
            bev_neck: Persist::read(r)?,
            head: Persist::read(r)?,
            input_size: [r.usize("input height")?, r.usize("input width")?],
        };
        if net.img_backbone.stem.ci != 3 || net.input_size.iter().any(|&s| s == 0 || s > 8192) {
            return corrupt("network shape");
        }
        net.check_shapes().map_err(|e| FormatError::Corrupt(format!("BEVDet-Occ network: {e}")))?;
        Ok(net)
    }
}

/// A conv whose padding may exceed what [`FloatConv`]'s reader allows (the ASPP's dilated
/// 3×3s: padding = dilation up to 18): dilation and padding are written first.
struct Dilated(FloatConv);

impl Persist for Dilated {
    fn write(&self, w: &mut Writer) {
        w.usize(self.0.dilation);
        w.usize(self.0.pad);
        let mut c = self.0.clone();
        c.pad = 0;
        c.write(w);
    }
    fn read(r: &mut Reader) -> Result<Self> {
        let (dilation, pad) = (r.usize("dilation")?, r.usize("padding")?);
        let mut c = FloatConv::read(r)?;
        if dilation == 0 || dilation > 64 || pad > dilation * c.k {
            return corrupt(format!("dilated conv: dilation {dilation}, padding {pad}"));
        }
        c.pad = pad;
        Ok(Dilated(c.with_dilation(dilation)))
    }
}

impl Persist for crate::stereo_net::TwoLayer {
    fn write(&self, w: &mut Writer) {
        self.first.write(w);
        self.second.write(w);
    }
    fn read(r: &mut Reader) -> Result<Self> {
        let (first, second) = (FloatConv::read(r)?, FloatConv::read(r)?);
        if first.k != 1 || second.k != 1 || second.ci != first.co {
            return corrupt("depth net MLP/SE shape");
        }
        Ok(Self { first, second })
    }
}

impl Persist for crate::stereo_net::DepthBlock {
    fn write(&self, w: &mut Writer) {
        self.conv1.write(w);
        self.conv2.write(w);
        self.downsample.write(w);
    }
    fn read(r: &mut Reader) -> Result<Self> {
        Ok(Self { conv1: FloatConv::read(r)?, conv2: FloatConv::read(r)?, downsample: Option::read(r)? })
    }
}

impl Persist for crate::stereo_net::StereoDepthNet {
    fn write(&self, w: &mut Writer) {
        self.camera_bn.write(w);
        self.reduce_conv.write(w);
        self.context_conv.write(w);
        self.depth_mlp.write(w);
        self.depth_se.write(w);
        self.context_mlp.write(w);
        self.context_se.write(w);
        self.cost_volume_net.write(w);
        self.blocks.write(w);
        w.usize(self.aspp.branches.len());
        for b in &self.aspp.branches {
            Dilated(b.clone()).write(w);
        }
        self.aspp.pool_conv.write(w);
        self.aspp.conv1.write(w);
        self.out.write(w);
        w.usize(self.depth_bins);
        w.usize(self.context);
    }
    fn read(r: &mut Reader) -> Result<Self> {
        let camera_bn = Affine::read(r)?;
        let (reduce_conv, context_conv) = (FloatConv::read(r)?, FloatConv::read(r)?);
        let (depth_mlp, depth_se, context_mlp, context_se) = (
            crate::stereo_net::TwoLayer::read(r)?,
            crate::stereo_net::TwoLayer::read(r)?,
            crate::stereo_net::TwoLayer::read(r)?,
            crate::stereo_net::TwoLayer::read(r)?,
        );
        let cost_volume_net = Vec::read(r)?;
        let blocks = Vec::read(r)?;
        let n = r.usize("ASPP branches")?;
        if n != 4 {
            return corrupt(format!("{n} ASPP branches"));
        }
        let branches = (0..n).map(|_| Dilated::read(r).map(|d| d.0)).collect::<Result<Vec<_>>>()?;
        let aspp = crate::stereo_net::Aspp { branches, pool_conv: FloatConv::read(r)?, conv1: FloatConv::read(r)? };
        let out = FloatConv::read(r)?;
        let (depth_bins, context) = (r.usize("depth bins")?, r.usize("context channels")?);
        if out.co != depth_bins || context_conv.co != context || camera_bn.scale.len() != 27 || depth_bins == 0 {
            return corrupt("stereo depth net shape");
        }
        Ok(Self {
            camera_bn,
            reduce_conv,
            context_conv,
            depth_mlp,
            depth_se,
            context_mlp,
            context_se,
            cost_volume_net,
            blocks,
            aspp,
            out,
            depth_bins,
            context,
        })
    }
}

fn write_lss(l: &LssConfig, w: &mut Writer) {
    for a in [l.grid.x, l.grid.y, l.grid.z, l.grid.depth] {
        for v in a {
            w.f64(v);
        }
    }
    for v in [l.input_size[0], l.input_size[1], l.in_channels, l.out_channels, l.downsample] {
        w.usize(v);
    }
    w.u8(l.sid as u8);
}

fn read_lss(r: &mut Reader) -> Result<LssConfig> {
    let mut axis = |name: &str| -> Result<[f64; 3]> { Ok([r.f64(name)?, r.f64(name)?, r.f64(name)?]) };
    let grid = GridConfig { x: axis("grid x")?, y: axis("grid y")?, z: axis("grid z")?, depth: axis("depth bins")? };
    let lss = LssConfig {
        grid,
        input_size: [r.usize("input height")?, r.usize("input width")?],
        in_channels: r.usize("view transformer input")?,
        out_channels: r.usize("view transformer output")?,
        downsample: r.usize("downsample")?,
        sid: r.u8("sid flag")? != 0,
    };
    let ok =
        [lss.grid.x, lss.grid.y, lss.grid.z, lss.grid.depth].iter().all(|a| a.iter().all(|v| v.is_finite()) && a[2] > 0.0 && a[1] > a[0])
            && lss.downsample == 16
            && lss.input_size.iter().all(|&s| s > 0 && s <= 8192 && s % 16 == 0)
            && lss.grid.size().iter().all(|&g| g > 0 && g <= 4096);
    if !ok {
        return corrupt("4D view transformer geometry");
    }
    Ok(lss)
}

impl Persist for crate::stereo_net::StereoNetwork {
    fn write(&self, w: &mut Writer) {
        self.img_backbone.write(w);
        self.img_neck.write(w);
        self.depth_net.write(w);
        self.pre_process.write(w);
        self.bev_backbone.write(w);
        self.bev_neck.write(w);
        self.head.write(w);
        write_lss(&self.lss, w);
        w.f32s(&[self.stereo_bias]);
        w.usize(self.stereo_channels);
    }
    fn read(r: &mut Reader) -> Result<Self> {
        let net = Self {
            img_backbone: ResNet::read(r)?,
            img_neck: ImgNeck::read(r)?,
            depth_net: crate::stereo_net::StereoDepthNet::read(r)?,
            pre_process: Vec::read(r)?,
            bev_backbone: Vec::read(r)?,
            bev_neck: BevNeck::read(r)?,
            head: OccHead::read(r)?,
            lss: read_lss(r)?,
            stereo_bias: r.f32s_n(1, "stereo bias")?[0],
            stereo_channels: r.usize("stereo channels")?,
        };
        if net.bev_backbone.is_empty()
            || net.pre_process.is_empty()
            || net.img_backbone.stem.ci != 3
            || net.img_backbone.out_indices.first() != Some(&0)
            || net.stereo_channels < crate::stereo::GROUP
            || !net.stereo_bias.is_finite()
            || net.depth_net.depth_bins != net.lss.depth_channels()
            || net.depth_net.context != net.lss.out_channels
        {
            return corrupt("4D network shape");
        }
        Ok(net)
    }
}

/// Either model a deploy file holds.
#[derive(Debug, Clone, PartialEq)]
pub enum Model {
    Single(Network),
    Stereo(crate::stereo_net::StereoNetwork),
    /// BEVDet (paper Table 3).
    Detector(DetNetwork),
    /// BEVDet-Occ (paper Table 1's 3-D baseline).
    Voxel(crate::voxel_net::VoxelNetwork),
}

/// A model to write, borrowed.
#[derive(Debug, Clone, Copy)]
pub enum ModelRef<'a> {
    Single(&'a Network),
    Stereo(&'a crate::stereo_net::StereoNetwork),
    Detector(&'a DetNetwork),
    Voxel(&'a crate::voxel_net::VoxelNetwork),
}

/// The file's bytes for `net` with `meta`.
pub fn to_bytes(net: &Network, meta: &str) -> Vec<u8> {
    model_to_bytes(ModelRef::Single(net), meta)
}

/// The file's bytes for either model with `meta`.
pub fn model_to_bytes(model: ModelRef, meta: &str) -> Vec<u8> {
    encode(model, meta, VERSION)
}

/// A version-1 file (single-frame only, no model-kind byte), as earlier builds wrote it: kept
/// so that the compatibility of the reader is tested against real version-1 bytes.
#[doc(hidden)]
pub fn to_bytes_version1(net: &Network, meta: &str) -> Vec<u8> {
    encode(ModelRef::Single(net), meta, 1)
}

fn encode(model: ModelRef, meta: &str, version: u32) -> Vec<u8> {
    let mut w = Writer::default();
    w.bytes(meta.as_bytes());
    if version == 1 {
        if let ModelRef::Single(net) = model {
            net.write(&mut w);
        }
        return frame(w.buf, version);
    }
    match model {
        ModelRef::Single(net) => {
            w.u8(0);
            net.write(&mut w);
        }
        ModelRef::Stereo(net) => {
            w.u8(1);
            net.write(&mut w);
        }
        ModelRef::Detector(net) => {
            w.u8(2);
            net.write(&mut w);
        }
        ModelRef::Voxel(net) => {
            w.u8(3);
            net.write(&mut w);
        }
    }
    frame(w.buf, version)
}

/// Header (magic, version, CRC-32, length, reserved) + payload.
fn frame(payload: Vec<u8>, version: u32) -> Vec<u8> {
    let mut out = Vec::with_capacity(HEADER + payload.len());
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&version.to_le_bytes());
    out.extend_from_slice(&crc32fast::hash(&payload).to_le_bytes());
    out.extend_from_slice(&(payload.len() as u64).to_le_bytes());
    out.extend_from_slice(&0u64.to_le_bytes());
    out.extend_from_slice(&payload);
    out
}

/// Parses a single-frame model file's bytes; `(network, meta)` (a 4D model is refused with a
/// pointer to [`model_from_bytes`]).
pub fn from_bytes(bytes: &[u8]) -> Result<(Network, String)> {
    match model_from_bytes(bytes)? {
        (Model::Single(net), meta) => Ok((net, meta)),
        (Model::Stereo(_), _) => corrupt("this file holds a 4D-stereo model, not a single-frame one"),
        (Model::Detector(_), _) => corrupt("this file holds a detector (BEVDet), not an occupancy network"),
        (Model::Voxel(_), _) => corrupt("this file holds BEVDet-Occ (3-D convolutions), not a single-frame BEV network"),
    }
}

/// Parses a model file's bytes (either model); `(model, meta)`.
pub fn model_from_bytes(bytes: &[u8]) -> Result<(Model, String)> {
    if bytes.len() < 8 || &bytes[..8] != MAGIC {
        return Err(FormatError::Magic);
    }
    if bytes.len() < HEADER {
        return Err(FormatError::Truncated(format!("{} bytes, the header alone is {HEADER}", bytes.len())));
    }
    let version = u32::from_le_bytes(bytes[8..12].try_into().expect("4 bytes"));
    if version == 0 || version > VERSION {
        return Err(FormatError::Version { found: version });
    }
    let expected = u32::from_le_bytes(bytes[12..16].try_into().expect("4 bytes"));
    let len = u64::from_le_bytes(bytes[16..24].try_into().expect("8 bytes"));
    let payload = &bytes[HEADER..];
    if (payload.len() as u64) < len {
        return Err(FormatError::Truncated(format!("the header promises {len} bytes of payload, the file has {}", payload.len())));
    }
    if (payload.len() as u64) > len {
        return corrupt(format!("{} bytes after the payload", payload.len() as u64 - len));
    }
    let found = crc32fast::hash(payload);
    if found != expected {
        return Err(FormatError::Checksum { found, expected });
    }
    parse_model_payload(payload, version)
}

/// The payload of a `version` file: metadata, then (from version 2) the model kind, then the network.
pub fn parse_model_payload(payload: &[u8], version: u32) -> Result<(Model, String)> {
    let mut r = Reader { buf: payload, pos: 0 };
    let meta = std::str::from_utf8(r.bytes("metadata")?).map_err(|_| FormatError::Corrupt("metadata is not UTF-8".into()))?.to_string();
    let kind = if version >= 2 { r.u8("model kind")? } else { 0 };
    let model = match kind {
        0 => Model::Single(Network::read(&mut r)?),
        1 => Model::Stereo(crate::stereo_net::StereoNetwork::read(&mut r)?),
        2 => Model::Detector(DetNetwork::read(&mut r)?),
        3 => Model::Voxel(crate::voxel_net::VoxelNetwork::read(&mut r)?),
        k => return corrupt(format!("model kind {k}")),
    };
    if r.pos != payload.len() {
        return corrupt(format!("{} bytes left after the network", payload.len() - r.pos));
    }
    Ok((model, meta))
}

/// Writes atomically: a temporary file beside `path`, then a rename.
pub fn save(net: &Network, meta: &str, path: &Path) -> Result<()> {
    save_model(ModelRef::Single(net), meta, path)
}

/// [`save`] for either model.
pub fn save_model(model: ModelRef, meta: &str, path: &Path) -> Result<()> {
    let io = |e| FormatError::Io { path: path.display().to_string(), source: e };
    let tmp = path.with_extension("bdc.tmp");
    std::fs::write(&tmp, model_to_bytes(model, meta)).map_err(io)?;
    std::fs::rename(&tmp, path).map_err(io)
}

pub fn load(path: &Path) -> Result<(Network, String)> {
    let bytes = std::fs::read(path).map_err(|e| FormatError::Io { path: path.display().to_string(), source: e })?;
    from_bytes(&bytes)
}
