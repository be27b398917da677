//! The BDC unit in the engine (paper §3.2 Fig. 4, V0–V3; spec §1.2): one sign per unit, on
//! `k·x + b`; the first conv of the main path runs on the packed signs by XNOR/popcount with
//! its output step fused; later main-path convs and the per-channel weight branch see *real*
//! activations with binary weights (spec pitfall 1), so they run as float GEMMs on `±α`
//! weight panels unpacked once at load from the stored bits.
use crate::bitpack;
use crate::fconv::{Affine, Epilogue, FloatConv};
use crate::isa::Isa;
use crate::layer::BinaryLayer;
use crate::ops::{global_avg_pool, residual, sigmoid};
use crate::output::{RPRelu, SignStep};
use crate::tensor::Tensor;
use rayon::prelude::*;

/// A binary-weight conv on real activations (`α_o·sign(W)`), its BN folded in, then RPReLU.
#[derive(Debug, Clone, PartialEq)]
pub struct RealBinaryStage {
    pub conv: FloatConv,
    pub rprelu: RPRelu,
}

/// `σ(MulBiconv_N(AvgPool(X)))·X`: N binary-weight 1×1s on the pooled vector with RPReLU
/// between (spec §1.2, `SEBlock(C, reduction=1)`).
#[derive(Debug, Clone, PartialEq)]
pub struct ChannelWeightBranch {
    /// The 1×1s (`channels → channels`, `±α` weights in `FloatConv`'s `[ci][co]` layout, no bias).
    pub convs: Vec<FloatConv>,
    pub acts: Vec<RPRelu>,
    pub channels: usize,
}

/// Outputs per task of the branch's mat-vecs.
const BRANCH_OUTPUTS: usize = 64;

impl ChannelWeightBranch {
    /// The branch's weights of `images` pooled vectors (`images × channels`, image-major), in
    /// the same layout. Each weight row is read once for all images, straight from the conv's
    /// bit planes (`FloatConv::weight_row_into`), and the outputs are split across threads.
    pub fn weights_of_images(&self, pooled: &[f32], images: usize) -> Vec<f32> {
        let c = self.channels;
        assert_eq!(pooled.len(), images * c, "channel-weight branch: {} pooled values for {images} images of {c} channels", pooled.len());
        let mut z = pooled.to_vec();
        for (i, conv) in self.convs.iter().enumerate() {
            if i > 0 {
                for zb in z.chunks_exact_mut(c) {
                    self.acts[i - 1].apply(zb);
                }
            }
            // A 1×1 on a single pixel: a mat-vec, each output summed over the inputs in order
            // (from −0.0, as `Iterator::sum` starts), one weight row at a time: the same sums,
            // bit for bit, as a walk over the expanded panels.
            let mut next = vec![-0.0f32; images * c];
            let tasks: Vec<(usize, Vec<f32>)> = (0..c.div_ceil(BRANCH_OUTPUTS))
                .into_par_iter()
                .map(|t| {
                    let o0 = t * BRANCH_OUTPUTS;
                    let n = BRANCH_OUTPUTS.min(c - o0);
                    let mut row = vec![0.0f32; n];
                    let mut acc = vec![-0.0f32; images * n];
                    for input in 0..c {
                        conv.weight_row_into(input, o0, &mut row);
                        for (b, a) in acc.chunks_exact_mut(n).enumerate() {
                            let zi = z[b * c + input];
                            for (a, &wv) in a.iter_mut().zip(&row) {
                                *a += wv * zi;
                            }
                        }
                    }
                    (o0, acc)
                })
                .collect();
            for (o0, acc) in tasks {
                let n = acc.len() / images;
                for (b, a) in acc.chunks_exact(n).enumerate() {
                    next[b * c + o0..][..n].copy_from_slice(a);
                }
            }
            z = next;
        }
        z.iter().map(|&v| sigmoid(v)).collect()
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct BdcUnit {
    pub ci: usize,
    pub co: usize,
    pub stride: usize,
    /// The redistribution `k·x + b` whose sign the first conv reads.
    pub sign: SignStep,
    pub first: BinaryLayer,
    pub rest: Vec<RealBinaryStage>,
    pub branch: Option<ChannelWeightBranch>,
    /// `bn_fp` on the identity (BN configs only).
    pub identity_bn: Option<Affine>,
}

/// Channels `c0..c0 + c` of `x`: the channel half a `_Fusion_Decrease` hands each of its
/// units (spec §1.3), read in place instead of copied out (two passes over a 41 MiB half at
/// the BEV neck's 200 × 200 stage, issue 24 item 3).
#[derive(Debug, Clone, Copy)]
pub struct ChannelView<'a> {
    pub x: &'a Tensor,
    pub c0: usize,
    pub c: usize,
}

impl<'a> ChannelView<'a> {
    pub fn all(x: &'a Tensor) -> Self {
        Self { x, c0: 0, c: x.c }
    }

    fn is_all(&self) -> bool {
        self.c0 == 0 && self.c == self.x.c
    }
}

/// Where a unit's last pass (branch weights, residual) writes: its own buffer, or straight
/// into what a pair makes of its two units' results (spec §1.3): a channel slice of the
/// concatenation (`_Up`, `_Down`), or the average with the first unit's result
/// (`_Fusion_Decrease`, in `ops::add_scaled_into`'s order: `(first + second)·scale`). So the
/// pair never copies, concatenates or adds whole activations after its units.
pub enum UnitSink<'a> {
    Own,
    /// Channels `c0..c0 + co` of `out` (same pixels as the unit's output).
    Channels {
        out: &'a mut Tensor,
        c0: usize,
    },
    /// `out = (out + y)·scale`, `out` holding the first unit's result.
    Mean {
        out: &'a mut Tensor,
        scale: f32,
    },
}

/// Pixels per task of the unit's last pass.
const LAST_PASS_PIXELS: usize = 256;

impl BdcUnit {
    pub fn forward(&self, isa: Isa, x: &Tensor) -> Tensor {
        self.forward_view(isa, ChannelView::all(x), UnitSink::Own).expect("an owned result")
    }

    /// [`forward`](Self::forward) on a channel slice, into `sink`; returns the result for
    /// `UnitSink::Own` (else `None`: it is in the sink).
    pub fn forward_view(&self, isa: Isa, view: ChannelView<'_>, sink: UnitSink<'_>) -> Option<Tensor> {
        assert_eq!(view.c, self.ci, "BDC unit: input has {} channels, weights expect {}", view.c, self.ci);
        // A slice is read in place only where it is the identity itself; otherwise (pooled,
        // widened or BN'd identity) it is copied out first, as before.
        if !view.is_all() && (self.stride != 1 || self.co != self.ci || self.identity_bn.is_some()) {
            let copy = crate::ops::channels(view.x, view.c0, view.c0 + view.c);
            return self.forward_view(isa, ChannelView::all(&copy), sink);
        }
        let x = view.x;
        let packed = bitpack::pack_channels(isa, x, view.c0, view.c, &self.sign.scale, &self.sign.shift);
        // A first real stage that is a binary-weight 1 × 1 by lookup runs on each output row of
        // the first conv as its output step writes it (then its RPReLU): the same per-pixel
        // steps as the in-place conv below, without two more passes over the whole output
        // (41 MB each in the BEV neck's 200 × 200 units).
        let fused = self.rest.first().and_then(|stage| {
            let lut = stage.conv.in_place().then(|| stage.conv.sign_lut_for(isa.kernels())).flatten()?;
            (stage.conv.ci == self.first.weights.co).then_some((stage, lut))
        });
        // With it, the branch's channel sums of each row while the row is in cache (the
        // pool's own row sums: `ops::global_avg_pool`'s bits).
        let g = self.first.weights.geometry(x.h, x.w, self.stride);
        let mut row_sums = match (fused, &self.branch) {
            (Some(_), Some(_)) if self.rest.len() == 1 => vec![0.0f64; x.n * g.ho * self.co],
            _ => Vec::new(),
        };
        let sums_ptr = crate::output::RowPtr(row_sums.as_mut_ptr());
        let mut h = match fused {
            Some((stage, (lut, kernel))) => self.first.forward_then(isa, &packed, &|r, row: &mut [f32]| {
                lut.rows_in_place(kernel, row, row.len() / lut.co);
                stage.rprelu.apply_rows(isa, row);
                if !row_sums.is_empty() {
                    // SAFETY: each output row is handed here once, and its sums are its own.
                    let sums = unsafe { sums_ptr.row(r * self.co, self.co) };
                    crate::ops::add_row_sums(row, sums);
                }
            }),
            None => self.first.forward(isa, &packed, None, true, None).real.expect("real output"),
        };
        drop(packed);
        for stage in &self.rest[fused.is_some() as usize..] {
            // The RPReLU on each tile as the conv finishes it (no second pass over `h`).
            let c = stage.conv.co;
            let act = |_: usize, rows: &mut [f32]| {
                debug_assert_eq!(stage.rprelu.bias0.len(), c);
                stage.rprelu.apply_rows(isa, rows)
            };
            if stage.conv.in_place() {
                stage.conv.forward_in_place_then(isa.kernels(), &mut h, &act);
            } else {
                h = stage.conv.forward_then(isa.kernels(), &h, Epilogue::default(), &act);
            }
        }
        // The identity path, copied only when it differs from `x` (pooled, widened, or BN'd).
        // (A slice reaches here only as the identity itself: see the copy above.)
        let plain = if view.is_all() { residual(x, self.co, self.stride) } else { None };
        let identity = match (plain, &self.identity_bn) {
            (None, None) => None,
            (id, Some(bn)) => {
                let mut t = id.unwrap_or_else(|| x.clone());
                t.data.par_chunks_mut(self.co).for_each(|px| {
                    for ((v, &s), &b) in px.iter_mut().zip(&bn.scale).zip(&bn.shift) {
                        *v = *v * s + b;
                    }
                });
                Some(t)
            }
            (id, None) => id,
        };
        // The identity's pixel `p` is `id[p·id_stride + id_c0..][..co]`.
        let (id, id_stride, id_c0) = match &identity {
            Some(t) => (t, t.c, 0),
            None => (x, x.c, view.c0),
        };
        let weights = self.branch.as_ref().map(|br| {
            let pooled =
                if row_sums.is_empty() { global_avg_pool(&h) } else { crate::ops::mean_of_row_sums(&row_sums, h.n, h.h, h.w, h.c) };
            br.weights_of_images(&pooled, h.n)
        });
        let (hw, co) = (h.h * h.w, self.co);
        let simd = Isa::clamp(isa) != Isa::Scalar;
        // Pixel `p`'s identity values and branch weights.
        let id_at = |p: usize| &id.data[p * id_stride + id_c0..][..co];
        let w_at = |p: usize| weights.as_ref().map(|wv| &wv[(p / hw) * co..][..co]);
        match sink {
            UnitSink::Own => {
                h.data.par_chunks_mut(LAST_PASS_PIXELS * co).enumerate().for_each(|(t, block)| {
                    for (q, px) in block.chunks_exact_mut(co).enumerate() {
                        let p = t * LAST_PASS_PIXELS + q;
                        finish(simd, px, id_at(p), w_at(p));
                    }
                });
                Some(h)
            }
            UnitSink::Channels { out, c0 } => {
                assert!(
                    out.shape()[..3] == h.shape()[..3] && c0 + co <= out.c,
                    "BDC unit: sink {:?} at channel {c0} for a {:?} result",
                    out.shape(),
                    h.shape()
                );
                let oc = out.c;
                out.data.par_chunks_mut(LAST_PASS_PIXELS * oc).zip(h.data.par_chunks(LAST_PASS_PIXELS * co)).enumerate().for_each(
                    |(t, (dst, src))| {
                        for (q, (o, px)) in dst.chunks_exact_mut(oc).zip(src.chunks_exact(co)).enumerate() {
                            let p = t * LAST_PASS_PIXELS + q;
                            let o = &mut o[c0..c0 + co];
                            o.copy_from_slice(px);
                            finish(simd, o, id_at(p), w_at(p));
                        }
                    },
                );
                None
            }
            UnitSink::Mean { out, scale } => {
                assert_eq!(out.shape(), h.shape(), "BDC unit: averaged sink");
                out.data.par_chunks_mut(LAST_PASS_PIXELS * co).zip(h.data.par_chunks_mut(LAST_PASS_PIXELS * co)).enumerate().for_each(
                    |(t, (dst, src))| {
                        for (q, (o, px)) in dst.chunks_exact_mut(co).zip(src.chunks_exact_mut(co)).enumerate() {
                            let p = t * LAST_PASS_PIXELS + q;
                            finish(simd, px, id_at(p), w_at(p));
                            // `ops::add_scaled_into`'s arithmetic, value for value.
                            if scale == 1.0 {
                                o.iter_mut().zip(&*px).for_each(|(o, &y)| *o += y);
                            } else {
                                o.iter_mut().zip(&*px).for_each(|(o, &y)| *o = (*o + y) * scale);
                            }
                        }
                    },
                );
                None
            }
        }
    }
}

/// A BDC unit's last step on one pixel, in place: `v·s + i` with the branch weights `s`, else
/// `v + i` (a multiply, then an add: the training graph's two roundings on every path).
#[inline(always)]
/// `simd`: the path has AVX2 (every path above scalar), and the AVX2 kernel runs the same steps.
fn finish(simd: bool, px: &mut [f32], id: &[f32], weights: Option<&[f32]>) {
    #[cfg(target_arch = "x86_64")]
    if simd {
        // SAFETY: `simd` says the CPU has AVX2; `id` and the weights hold `co` values.
        unsafe { crate::kernels::avx2::finish_unit(px, id, weights) };
        return;
    }
    let _ = simd;
    match weights {
        Some(s) => px.iter_mut().zip(id).zip(s).for_each(|((v, &i), &s)| *v = *v * s + i),
        None => px.iter_mut().zip(id).for_each(|(v, &i)| *v += i),
    }
}

/// The one-conv unit of BiSRNet, BBCU and ReActNet (spec §2): `sign(shift(x))` → binary conv
/// (`ci → co`, any kernel) → [BN] → RPReLU, with the residual added after the activation, or
/// before it for ReActNet. The whole unit is one fused binary layer.
#[derive(Debug, Clone, PartialEq)]
pub struct BasicUnit {
    pub ci: usize,
    pub co: usize,
    pub stride: usize,
    pub sign: SignStep,
    pub layer: BinaryLayer,
}

impl BasicUnit {
    pub fn forward(&self, isa: Isa, x: &Tensor) -> Tensor {
        let packed = bitpack::pack(isa, x, &self.sign.scale, &self.sign.shift);
        let identity = residual(x, self.co, self.stride);
        let id = identity.as_ref().unwrap_or(x);
        self.layer.forward(isa, &packed, Some(id), true, None).real.expect("real output")
    }
}

/// What a BBCU shape does to its input before the sign.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Resample {
    None,
    AvgPool2,
    /// Bilinear ×2, align_corners = False.
    Upsample2,
}

/// BBCU's own module shapes (spec §2): resample, `sign(x + b)`, one binary conv `ci → co`
/// (3×3 for Down/Up, 1×1 for the fusions), RPReLU; no residual.
#[derive(Debug, Clone, PartialEq)]
pub struct BbcuShape {
    pub resample: Resample,
    pub sign: SignStep,
    pub layer: BinaryLayer,
}

impl BbcuShape {
    pub fn forward(&self, isa: Isa, x: &Tensor) -> Tensor {
        let resampled;
        let x = match self.resample {
            Resample::None => x,
            Resample::AvgPool2 => {
                resampled = crate::ops::avg_pool2(x);
                &resampled
            }
            Resample::Upsample2 => {
                resampled = crate::ops::resize_bilinear(x, 2 * x.h, 2 * x.w, false);
                &resampled
            }
        };
        let packed = bitpack::pack(isa, x, &self.sign.scale, &self.sign.shift);
        self.layer.forward(isa, &packed, None, true, None).real.expect("real output")
    }
}

/// BiMatting's unit (spec §2): two signs. `out1 = PReLU(BN(bconv3×3(sign(x + b11))) + pool(x) + b12) + b13`,
/// then `PReLU(BN(bconv1×1(sign(out1 + b21))) + identity(out1) + b22) + b23`, where the 1×1 is
/// one conv (`co = ci`), a halving conv with the mean of `out1`'s halves as the identity
/// (`co = ci/2`), or 2 / 4 convs each with `out1` as the identity, concatenated (`co = 2ci, 4ci`).
/// Weights are centred per output channel before the sign (`CenteredScaledSign`).
#[derive(Debug, Clone, PartialEq)]
pub struct BiMattingUnit {
    pub ci: usize,
    pub co: usize,
    pub stride: usize,
    pub sign1: SignStep,
    /// 3×3, residual (pooled x) before its PReLU.
    pub first: BinaryLayer,
    pub sign2: SignStep,
    /// One layer (`co = ci` or `ci/2`) or one per concatenated part.
    pub pointwise: Vec<BinaryLayer>,
}

impl BiMattingUnit {
    pub fn forward(&self, isa: Isa, x: &Tensor) -> Tensor {
        let packed = bitpack::pack(isa, x, &self.sign1.scale, &self.sign1.shift);
        let pooled;
        let id1 = if self.stride == 2 {
            pooled = crate::ops::avg_pool2_ceil(x);
            &pooled
        } else {
            x
        };
        let out1 = self.first.forward(isa, &packed, Some(id1), true, None).real.expect("real output");
        let signed = bitpack::pack(isa, &out1, &self.sign2.scale, &self.sign2.shift);
        if 2 * self.co == self.ci {
            let half = self.ci / 2;
            let id = crate::ops::add_scaled(&crate::ops::channels(&out1, 0, half), &crate::ops::channels(&out1, half, self.ci), 0.5);
            return self.pointwise[0].forward(isa, &signed, Some(&id), true, None).real.expect("real output");
        }
        let parts: Vec<Tensor> =
            self.pointwise.iter().map(|l| l.forward(isa, &signed, Some(&out1), true, None).real.expect("real output")).collect();
        parts.into_iter().reduce(|a, b| crate::ops::concat(&a, &b)).expect("at least one pointwise conv")
    }
}
