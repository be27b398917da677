//! The binary conv on AVX2 by per-weight lookup tables (issue 24, eighth step): `vpshufb`
//! used as sixteen 4-bit lookups per 128-bit lane whose *table is the weight*.
//!
//! Why. AVX2 has no vector popcount, and the nibble-table popcount (`kernels::avx2`, Muła's
//! method) spends eight vector operations per 256 binary MACs (xor, two masks, a shift, two
//! `vpshufb`, two adds): on Zen 3, whose four vector pipes run it at two cycles a vector, 128
//! binary MACs a cycle. Here a lane of `vpshufb` holds the 16-entry table
//! `T_w[a] = popcount(a XOR w)` of one weight nibble `w` (4 input channels of one tap of one
//! output channel), and its 16 index bytes are the activation nibbles of 16 *pixels* at that
//! position: one `vpshufb` and one add are 2 × 16 × 4 = 128 binary MACs, four operations per
//! 256, twice the rate. It pays with layouts: the activations become one byte per nibble
//! with the 16 pixels of a lookup adjacent ([`NibbleImage`]), the weights 16 bytes per nibble
//! ([`WeightTables`], built per run: 32 bytes per 4 × 2 weights, too many to keep).
//!
//! Padding costs nothing: a byte `0x80` makes `vpshufb` return 0, so pixels left or right of
//! the image are `0x80` and count no bits, and `valid − 2·count` takes `valid` from the taps
//! inside the image, as every other kernel does (`bconv` module doc). Rows above and below are
//! skipped. Counts go into bytes (≤ 4 a lookup, so 63 lookups before a byte could overflow),
//! then into 16-bit sums (≤ `k²·ci` ≤ 65 535, checked by [`fits`]).
//!
//! Register tile: 2 groups of 16 pixels × 8 output channels (4 `ymm` of two channels' tables,
//! lane 0 and lane 1): per position 2 activation loads, 4 table loads, 8 `vpshufb`, 8 adds.
//! Work is cut into bands of output rows × blocks of 8 output channels × chunks of
//! [`CHUNK`] positions, so that the chunk's tables (16 KiB) stay in L1 while every tile of
//! the band's rows passes.
use super::BconvGeom;
#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

/// Positions (one tap × 4 input channels) whose tables a block of 8 output channels keeps in
/// L1 at a time: 126 × 8 × 16 B = 16 KiB, two runs of 63 lookups into the byte counters.
pub const CHUNK: usize = 126;
/// Lookups a byte counter takes before it is widened: 63 × 4 ≤ 255.
const BYTE_RUN: usize = 63;
/// Output channels per block: 4 registers of two channels' tables.
pub const OC_BLOCK: usize = 8;
/// Pixels per lookup (one 128-bit lane of index bytes).
pub const GROUP: usize = 16;

/// A cache line: the tables and records are built in vectors of these, so that their 32-byte
/// loads never straddle two lines (a `Vec<u8>` of this size is only 16-byte aligned, and a
/// straddling load costs two L1 accesses: half of the table loads did).
#[derive(Debug, Clone, Copy)]
#[repr(C, align(64))]
pub struct Line(pub [u8; 64]);

/// Resizes `v` to at least `bytes` bytes and views them.
fn line_bytes(v: &mut Vec<Line>, bytes: usize) -> &mut [u8] {
    if v.len() < bytes.div_ceil(64) {
        // Zeroed pages from the allocator, not a pass of stores: `build` writes every byte.
        *v = vec![Line([0; 64]); bytes.div_ceil(64)];
    }
    // SAFETY: `Line` is 64 plain bytes without padding; the view covers the vector's lines.
    unsafe { std::slice::from_raw_parts_mut(v.as_mut_ptr() as *mut u8, bytes) }
}

/// Views the first `bytes` bytes of `v`.
fn bytes_of(v: &[Line], bytes: usize) -> &[u8] {
    assert!(bytes <= v.len() * 64);
    // SAFETY: as in `line_bytes`.
    unsafe { std::slice::from_raw_parts(v.as_ptr() as *const u8, bytes) }
}

/// Whether this kernel runs the conv: its 16-bit counts hold `k²·ci` differing bits, its
/// register tiles exist for `k` = 1 and 3, and the output channels come in blocks of 8.
pub fn fits(g: &BconvGeom) -> bool {
    g.k * g.k * g.ci <= u16::MAX as usize && g.co_pad.is_multiple_of(OC_BLOCK) && (g.k == 1 || g.k == 3) && g.stride <= 16
}

/// Whether the conv is better run here than by the nibble popcount on this CPU: stride 1 and
/// at least `min_pixels` output pixels over its `images` (`Blocking::tables_min_pixels`): the
/// tables are made once per run (about 1 ms for a 512 → 512 3 × 3 on one thread), and a
/// stride-2 conv reads each record for half as many outputs. Measured on Zen 3 (`tables_probe`,
/// 2 threads, alternating, best of 7): 128 → 128 at 100 × 100 1.11×, 512 → 512 at 100 × 100
/// 1.37×, at 200 × 200 1.32×, six images of 16 × 44 (the image neck) 1.13–1.34×; but
/// 256 → 256 at 50 × 50 1.01×, 512 → 512 at 25 × 25 0.96×, stride 2 at 100 × 100 0.85×.
/// Nor where the conv's tables exceed [`MAX_TABLE_BYTES`] (a 1024 → 1024 3 × 3's are 38 MB:
/// kept in the scratch pool, they raised a BDC-T frame's peak memory from 444–450 to 483–491
/// MiB, and six 8 × 22 cameras gain only 1.06× by them). `min_pixels == 0` runs every conv
/// the kernel fits by tables (the tests of the kernel on small shapes).
pub fn pays(g: &BconvGeom, images: usize, min_pixels: usize) -> bool {
    fits(g) && g.stride == 1 && images * g.ho * g.wo >= min_pixels && (min_pixels == 0 || table_bytes(g) <= MAX_TABLE_BYTES)
}

/// The most bytes of tables a conv run by the tables may have (where the kernel table
/// chooses): 16 MiB, above the BEV part's largest (9.4 MB, 512 → 512).
pub const MAX_TABLE_BYTES: usize = 16 << 20;

/// Bytes of a conv's [`WeightTables`]: 16 a position (tap × 4 input channels) and output.
pub fn table_bytes(g: &BconvGeom) -> usize {
    g.co_pad * g.k * g.k * g.ci.div_ceil(4) * 16
}

/// The buffers of one run (tables, nibbles), kept between runs: a conv's tables are up to
/// 9.4 MB and its nibbles 10.6 MB (512 → 512 at 200 × 200), and fresh ones would be zeroed
/// (or page-faulted) on every run. Runs on other threads at the same time make their own.
#[derive(Debug, Default)]
pub struct Scratch {
    pub tables: WeightTables,
    pub nibbles: NibbleImage,
}

static POOL: std::sync::Mutex<Vec<Scratch>> = std::sync::Mutex::new(Vec::new());

impl Scratch {
    /// A kept scratch, or a new one.
    pub fn take() -> Scratch {
        POOL.lock().ok().and_then(|mut p| p.pop()).unwrap_or_default()
    }

    /// Keeps `self` for the next run (at most two kept).
    pub fn give_back(self) {
        if let Ok(mut p) = POOL.lock() {
            if p.len() < 2 {
                p.push(self);
            }
        }
    }
}

/// One image's activation nibbles, one byte each, in records of [`RECORD`] bytes: record
/// (`iy`, `phase`, `group`, `np`) holds, for `b` in 0..32, the nibble at position `np` (input
/// channels `4·np..4·np + 4`) of column `x = (16·group + b)·stride + phase − pad`, or `0x80`
/// where `x` is outside the image. Output columns `16·group..+16` of tap `kx` are then the 16
/// bytes at `kx / stride` of phase `kx % stride`'s record: a tile's lookups walk records
/// of consecutive positions (32 bytes apart), every record serves the `k` taps of its row
/// one after another, and a 16-byte load never crosses a cache line (records are 32-byte
/// aligned, `kx / stride ≤ 16`).
#[derive(Debug, Default)]
pub struct NibbleImage {
    lines: Vec<Line>,
    bytes: usize,
    /// The first input row held (a band's rows are built, not the whole image's: a 512-channel
    /// 200 × 200 image's records are 10.6 MB, a band's a few hundred KiB).
    pub first_row: usize,
    /// Positions per pixel: `ceil(ci / 4)`.
    pub positions: usize,
    /// Groups of 16 output columns: `ceil(wo / 16)`.
    pub groups: usize,
}

/// Bytes per record: 16 output columns plus the `(k − 1) / stride` columns more that the taps
/// of a row reach (at most 16).
pub const RECORD: usize = 32;

impl NibbleImage {
    /// The record of (`iy`, `phase`, `group`, `np`); `iy` must be one of the rows built.
    #[inline(always)]
    pub fn offset(&self, g: &BconvGeom, iy: usize, phase: usize, group: usize, np: usize) -> usize {
        ((((iy - self.first_row) * g.stride + phase) * self.groups + group) * self.positions + np) * RECORD
    }

    /// The input rows that output rows `oy0..oy1` read: `(first, end)`.
    pub fn rows_for(g: &BconvGeom, oy0: usize, oy1: usize) -> (usize, usize) {
        let first = (oy0 * g.stride).saturating_sub(g.pad);
        let end = ((oy1 - 1) * g.stride + g.k).saturating_sub(g.pad).min(g.h);
        (first.min(end), end)
    }

    /// Bytes from a record of phase 0 to the same record of phase `phase`.
    fn phase_bytes(&self) -> usize {
        self.groups * self.positions * RECORD
    }

    /// Fills `self` with the records of input rows `iy0..iy1` of one packed image of geometry
    /// `g` (its buffer reused across calls), by [`records_avx2`] where the CPU has AVX2, else
    /// by [`records_portable`]: the same bytes.
    pub fn build_rows(&mut self, image: &[u64], g: &BconvGeom, iy0: usize, iy1: usize) {
        use rayon::prelude::*;
        self.positions = g.ci.div_ceil(4);
        self.groups = g.wo.div_ceil(GROUP);
        self.first_row = iy0;
        let set_bytes = self.positions * RECORD;
        self.bytes = (iy1 - iy0) * g.stride * self.groups * set_bytes;
        let (positions, groups) = (self.positions, self.groups);
        #[cfg(target_arch = "x86_64")]
        let simd = std::arch::is_x86_feature_detected!("avx2");
        line_bytes(&mut self.lines, self.bytes).par_chunks_mut(g.stride * groups * set_bytes).enumerate().for_each(|(r, row)| {
            let iy = iy0 + r;
            for (pg, records) in row.chunks_exact_mut(set_bytes).enumerate() {
                let (phase, group) = (pg / groups, pg % groups);
                let column = |b: usize| {
                    let x = ((GROUP * group + b) * g.stride + phase) as isize - g.pad as isize;
                    (x >= 0 && x < g.w as isize).then(|| &image[g.pixel(iy, x as usize)..][..g.words])
                };
                #[cfg(target_arch = "x86_64")]
                if simd {
                    // SAFETY: AVX2 was detected; `records` holds `positions` records.
                    unsafe { records_avx2(column, g.words, positions, records) };
                    continue;
                }
                records_portable(column, positions, records);
            }
        });
    }

    pub fn data(&self) -> &[u8] {
        bytes_of(&self.lines, self.bytes)
    }
}

/// The records of one (row, phase, group), byte by byte (`column(b)`: the packed words of
/// column `b`, or none outside the image).
pub fn records_portable<'a>(column: impl Fn(usize) -> Option<&'a [u64]>, positions: usize, records: &mut [u8]) {
    for b in 0..RECORD {
        match column(b) {
            None => (0..positions).for_each(|np| records[np * RECORD + b] = 0x80),
            Some(px) => (0..positions).for_each(|np| records[np * RECORD + b] = (px[np / 16] >> (4 * (np % 16)) & 15) as u8),
        }
    }
}

/// As [`records_portable`], a word (16 positions) of the 32 columns at a time: the columns'
/// words gathered into a 256-byte block in the order that makes a byte transpose (`vpshufb`,
/// then 16-, 32- and 64-bit unpacks) come out in column order, then each byte's two nibbles.
///
/// # Safety
/// The CPU must have AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
pub unsafe fn records_avx2<'a>(column: impl Fn(usize) -> Option<&'a [u64]>, words: usize, positions: usize, records: &mut [u8]) {
    let cols: [Option<&[u64]>; RECORD] = std::array::from_fn(&column);
    let mut outside = [0u8; RECORD];
    for (b, c) in cols.iter().enumerate() {
        if c.is_none() {
            outside[b] = 0x80;
        }
    }
    let outside = _mm256_loadu_si256(outside.as_ptr() as *const __m256i);
    let low = _mm256_set1_epi8(0x0f);
    // Per 128-bit lane (two columns of 8 bytes): byte k of both columns side by side.
    let pair = _mm256_setr_epi8(0, 8, 1, 9, 2, 10, 3, 11, 4, 12, 5, 13, 6, 14, 7, 15, 0, 8, 1, 9, 2, 10, 3, 11, 4, 12, 5, 13, 6, 14, 7, 15);
    for j in 0..words {
        // Column `b` goes to slot 4·(m / 2) + 2·(b / 16) + m % 2, m = b % 16 (see below).
        let mut block = [0u64; RECORD];
        for (b, c) in cols.iter().enumerate() {
            let m = b % 16;
            block[4 * (m / 2) + 2 * (b / 16) + m % 2] = c.map_or(0, |c| c[j]);
        }
        let p = block.as_ptr() as *const __m256i;
        let v: [__m256i; 8] = std::array::from_fn(|i| _mm256_shuffle_epi8(_mm256_loadu_si256(p.add(i)), pair));
        // 16-bit units: (byte k of a column pair); then pairs of pairs, then quads.
        let a: [__m256i; 8] = std::array::from_fn(|i| {
            let (x, y) = (v[2 * (i / 2)], v[2 * (i / 2) + 1]);
            if i % 2 == 0 {
                _mm256_unpacklo_epi16(x, y)
            } else {
                _mm256_unpackhi_epi16(x, y)
            }
        });
        // a[2i] holds bytes 0–3 of registers 2i, 2i + 1; a[2i + 1] bytes 4–7.
        let c: [__m256i; 8] = std::array::from_fn(|i| {
            let (h, lo) = (i / 4, i % 4 / 2);
            let (x, y) = (a[4 * lo + h], a[4 * lo + 2 + h]);
            if i % 2 == 0 {
                _mm256_unpacklo_epi32(x, y)
            } else {
                _mm256_unpackhi_epi32(x, y)
            }
        });
        // c[4h + 2lo + e]: bytes 4h + 2e, 4h + 2e + 1 of registers 4lo..4lo + 4.
        for h in 0..2 {
            for e in 0..2 {
                let (x, y) = (c[4 * h + e], c[4 * h + 2 + e]);
                for (d, v) in [_mm256_unpacklo_epi64(x, y), _mm256_unpackhi_epi64(x, y)].into_iter().enumerate() {
                    let k = 4 * h + 2 * e + d;
                    for (n, nib) in [_mm256_and_si256(v, low), _mm256_and_si256(_mm256_srli_epi16::<4>(v), low)].into_iter().enumerate() {
                        let np = 16 * j + 2 * k + n;
                        if np < positions {
                            _mm256_storeu_si256(records.as_mut_ptr().add(np * RECORD) as *mut __m256i, _mm256_or_si256(nib, outside));
                        }
                    }
                }
            }
        }
    }
}

/// The weights as lookup tables: for each block of 8 output channels, each position
/// `kk = (ky · positions + np) · k + kx` and each of the 8 channels, the 16 bytes
/// `popcount(a XOR w)` for `a` in 0..16, where `w` is the channel's weight nibble there.
/// Laid out `[block][kk][channel][16]` so that a chunk of a block is one run of memory; the
/// taps of a row are innermost so that each activation record serves `k` positions in a row.
#[derive(Debug, Default)]
pub struct WeightTables {
    lines: Vec<Line>,
    bytes: usize,
    /// The chunks: runs of positions of one kernel row, decoded once (each tile walks them).
    chunks: Vec<Segment>,
    /// Positions per output channel: `k² · ceil(ci / 4)`.
    pub kk: usize,
}

impl WeightTables {
    /// The tables of `bits` (laid out `[tap][word][co_pad]`, `bconv::BinaryConvWeights`).
    pub fn build(&mut self, bits: &[u64], g: &BconvGeom) {
        use rayon::prelude::*;
        let positions = g.ci.div_ceil(4);
        self.kk = g.k * g.k * positions;
        let per_chunk = (CHUNK / g.k).max(1);
        self.chunks = (0..g.k)
            .flat_map(|ky| (0..positions).step_by(per_chunk).map(move |np0| (ky, np0)))
            .map(|(ky, np0)| Segment { kk: (ky * positions + np0) * g.k, ky, np0, nps: per_chunk.min(positions - np0) })
            .collect();
        let block_bytes = self.kk * OC_BLOCK * 16;
        self.bytes = g.co_pad / OC_BLOCK * block_bytes;
        let table: [[u8; 16]; 16] = std::array::from_fn(|w| std::array::from_fn(|a| (a ^ w).count_ones() as u8));
        let kk = self.kk;
        line_bytes(&mut self.lines, self.bytes).par_chunks_mut(block_bytes).enumerate().for_each(|(b, block)| {
            for k in 0..kk {
                let (ky, np, kx) = (k / g.k / positions, k / g.k % positions, k % g.k);
                let word = &bits[((ky * g.k + kx) * g.words + np / 16) * g.co_pad + b * OC_BLOCK..][..OC_BLOCK];
                for (o, w) in word.iter().enumerate() {
                    let nibble = (w >> (4 * (np % 16)) & 15) as usize;
                    block[(k * OC_BLOCK + o) * 16..][..16].copy_from_slice(&table[nibble]);
                }
            }
        });
    }

    pub fn data(&self) -> &[u8] {
        bytes_of(&self.lines, self.bytes)
    }
}

/// A chunk: positions `np0..np0 + nps` of kernel row `ky`, each with its `k` taps, from
/// table position `kk`.
#[derive(Debug, Clone, Copy)]
struct Segment {
    kk: usize,
    ky: usize,
    np0: usize,
    nps: usize,
}

/// The 16-bit counts of one band's tiles: per row, per tile of up to two groups, 16 `ymm`
/// (`[group][channel pair][half]`, each 8 pixels × 2 channels: `vpunpck{l,h}bw`'s order).
pub struct BandCounts {
    counts: Vec<[u16; 16]>,
    tiles: usize,
}

impl BandCounts {
    pub fn new(rows: usize, g: &BconvGeom) -> Self {
        let tiles = g.wo.div_ceil(2 * GROUP);
        BandCounts { counts: vec![[0; 16]; rows * tiles * 16], tiles }
    }
}

/// The dots of output channels `8·ob..8·ob + 8` of output rows `oy0..oy0 + rows`, from the
/// image's nibbles and the conv's tables, into `out`: row `r`'s dots at `out + r·wo·co_pad`
/// (each row `wo × co_pad`, as `bconv_row`), only this block's channels written.
///
/// # Safety
/// The CPU must have AVX2; `nib` and `tables` were built for `g`, [`fits`] holds, `counts`
/// was made for at least `rows` rows of `g`, and `out` has `rows` rows that no other thread
/// writes in this block's channels.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[allow(clippy::too_many_arguments)]
pub unsafe fn bconv_block(
    nib: &NibbleImage,
    tables: &WeightTables,
    g: &BconvGeom,
    oy0: usize,
    rows: usize,
    ob: usize,
    out: *mut i32,
    counts: &mut BandCounts,
) {
    match g.k {
        1 => block::<1>(nib, tables, g, oy0, rows, ob, out, counts),
        _ => block::<3>(nib, tables, g, oy0, rows, ob, out, counts),
    }
}

#[cfg(target_arch = "x86_64")]
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn block<const K: usize>(
    nib: &NibbleImage,
    tables: &WeightTables,
    g: &BconvGeom,
    oy0: usize,
    rows: usize,
    ob: usize,
    out: *mut i32,
    counts: &mut BandCounts,
) {
    let groups = g.wo.div_ceil(GROUP);
    let next_group = nib.positions * RECORD;
    // Tap kx's bytes from its row's phase-0 record.
    let taps: [usize; K] = std::array::from_fn(|kx| kx % g.stride * nib.phase_bytes() + kx / g.stride);
    let data = nib.data().as_ptr();
    let block = &tables.data()[ob * tables.kk * OC_BLOCK * 16..][..tables.kk * OC_BLOCK * 16];
    counts.counts[..rows * counts.tiles * 16].fill([0; 16]);
    for seg in &tables.chunks {
        let w0 = block.as_ptr().add(seg.kk * OC_BLOCK * 16);
        let valid = |r: usize| {
            let (ky0, ky1) = g.ky_range(oy0 + r);
            seg.ky >= ky0 && seg.ky < ky1
        };
        let record = |r: usize, group: usize| data.add(nib.offset(g, (oy0 + r) * g.stride + seg.ky - g.pad, 0, group, seg.np0));
        for r in 0..rows {
            if !valid(r) {
                continue;
            }
            for t in 0..groups / 2 {
                let c = &mut counts.counts[(r * counts.tiles + t) * 16..][..16];
                segment::<K>(record(r, 2 * t), next_group, &taps, w0, seg.nps, |acc| {
                    let (c0, c1) = c.split_at_mut(8);
                    widen(acc, c0, c1);
                });
            }
        }
        // An odd last group: two rows at a time, the second row's record in place of the
        // second group's (the same lookups, the tables loaded once for both rows).
        if !groups.is_multiple_of(2) {
            let t = groups / 2;
            let mut r = 0;
            while r < rows {
                let pair = r + 1 < rows && valid(r) && valid(r + 1);
                if !pair && !valid(r) {
                    r += 1;
                    continue;
                }
                let a0 = record(r, 2 * t);
                let second = if pair { record(r + 1, 2 * t) as usize - a0 as usize } else { 0 };
                let (i0, i1) = ((r * counts.tiles + t) * 16, ((r + 1) * counts.tiles + t) * 16);
                segment::<K>(a0, second, &taps, w0, seg.nps, |acc| {
                    if pair {
                        let (head, tail) = counts.counts.split_at_mut(i1);
                        widen(acc, &mut head[i0..i0 + 8], &mut tail[..8]);
                    } else {
                        widen(acc, &mut counts.counts[i0..i0 + 8], &mut []);
                    }
                });
                r += if pair { 2 } else { 1 };
            }
        }
    }
    // The block's dots: valid taps × ci − 2·count, into each row's channels of the block.
    let (in0, in1) = g.interior_columns();
    for r in 0..rows {
        let dst = out.add(r * g.wo * g.co_pad);
        let (ky0, ky1) = g.ky_range(oy0 + r);
        let interior = [((ky1 - ky0) * g.k * g.ci) as i32; 8];
        for gi in 0..groups {
            let c = &counts.counts[(r * counts.tiles + gi / 2) * 16 + (gi % 2) * 8..][..8];
            for half in 0..2 {
                let ox0 = gi * GROUP + half * 8;
                if ox0 >= g.wo {
                    break;
                }
                // Eight columns with all their taps inside the image share one count (most).
                let mut valid = interior;
                if ox0 < in0 || ox0 + 8 > in1 {
                    for (p, v) in valid.iter_mut().enumerate() {
                        let (kx0, kx1) = g.kx_range((ox0 + p).min(g.wo - 1));
                        *v = ((ky1 - ky0) * (kx1 - kx0) * g.ci) as i32;
                    }
                }
                let px = transpose_counts(c, half);
                for (p, v) in px.iter().enumerate().take(g.wo - ox0) {
                    let d = _mm256_sub_epi32(_mm256_set1_epi32(valid[p]), _mm256_slli_epi32::<1>(*v));
                    _mm256_storeu_si256(dst.add((ox0 + p) * g.co_pad + ob * OC_BLOCK) as *mut __m256i, d);
                }
            }
        }
    }
}

/// One chunk's `nps` records from `a` (and `a + second`) against the tables from `w`, in runs
/// short enough for the byte counters: each run's counters go to `keep` (which widens them).
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn segment<const K: usize>(
    mut a: *const u8,
    second: usize,
    taps: &[usize; K],
    mut w: *const u8,
    nps: usize,
    mut keep: impl FnMut(&[__m256i; 8]),
) {
    // Records (`K` taps each) per run of the byte counters.
    let run = BYTE_RUN / K;
    let mut left = nps;
    while left > 0 {
        let n = left.min(run);
        let mut acc = [_mm256_setzero_si256(); 8];
        lookups::<K>(&mut acc, a, second, taps, w, n);
        keep(&acc);
        a = a.add(n * RECORD);
        w = w.add(n * K * OC_BLOCK * 16);
        left -= n;
    }
}

/// One half (8 pixels) of a group's counts, per pixel its 8 channels as `i32`: the group's
/// `[channel pair][half]` vectors widened to 8 channel rows of 8 pixels, then transposed.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn transpose_counts(c: &[[u16; 16]], half: usize) -> [__m256i; 8] {
    let mut rows = [_mm256_setzero_si256(); 8];
    for q in 0..4 {
        let v = _mm256_loadu_si256(c[q * 2 + half].as_ptr() as *const __m256i);
        rows[2 * q] = _mm256_cvtepu16_epi32(_mm256_castsi256_si128(v));
        rows[2 * q + 1] = _mm256_cvtepu16_epi32(_mm256_extracti128_si256::<1>(v));
    }
    // The 8 × 8 transpose of 32-bit values: pairs, quads, then the 128-bit halves.
    let t0 = _mm256_unpacklo_epi32(rows[0], rows[1]);
    let t1 = _mm256_unpackhi_epi32(rows[0], rows[1]);
    let t2 = _mm256_unpacklo_epi32(rows[2], rows[3]);
    let t3 = _mm256_unpackhi_epi32(rows[2], rows[3]);
    let t4 = _mm256_unpacklo_epi32(rows[4], rows[5]);
    let t5 = _mm256_unpackhi_epi32(rows[4], rows[5]);
    let t6 = _mm256_unpacklo_epi32(rows[6], rows[7]);
    let t7 = _mm256_unpackhi_epi32(rows[6], rows[7]);
    let u0 = _mm256_unpacklo_epi64(t0, t2);
    let u1 = _mm256_unpackhi_epi64(t0, t2);
    let u2 = _mm256_unpacklo_epi64(t1, t3);
    let u3 = _mm256_unpackhi_epi64(t1, t3);
    let u4 = _mm256_unpacklo_epi64(t4, t6);
    let u5 = _mm256_unpackhi_epi64(t4, t6);
    let u6 = _mm256_unpacklo_epi64(t5, t7);
    let u7 = _mm256_unpackhi_epi64(t5, t7);
    [
        _mm256_permute2x128_si256::<0x20>(u0, u4),
        _mm256_permute2x128_si256::<0x20>(u1, u5),
        _mm256_permute2x128_si256::<0x20>(u2, u6),
        _mm256_permute2x128_si256::<0x20>(u3, u7),
        _mm256_permute2x128_si256::<0x31>(u0, u4),
        _mm256_permute2x128_si256::<0x31>(u1, u5),
        _mm256_permute2x128_si256::<0x31>(u2, u6),
        _mm256_permute2x128_si256::<0x31>(u3, u7),
    ]
}

/// `n` records of lookups (each `K` taps) into the byte counters: `acc[2q + i]` gets channel
/// pair `q`'s counts of the record at `a + i·second` (lane 0 channel `2q`, lane 1 channel
/// `2q + 1`): the next group of the row, or the same group of the next row; tap `kx`'s bytes
/// are `taps[kx]` after their record.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn lookups<const K: usize>(acc: &mut [__m256i; 8], mut a: *const u8, second: usize, taps: &[usize; K], mut w: *const u8, n: usize) {
    for _ in 0..n {
        for &tap in taps {
            let x0 = _mm256_broadcastsi128_si256(_mm_loadu_si128(a.add(tap) as *const __m128i));
            let x1 = _mm256_broadcastsi128_si256(_mm_loadu_si128(a.add(tap + second) as *const __m128i));
            for q in 0..4 {
                let t = _mm256_loadu_si256(w.add(32 * q) as *const __m256i);
                acc[2 * q] = _mm256_add_epi8(acc[2 * q], _mm256_shuffle_epi8(t, x0));
                acc[2 * q + 1] = _mm256_add_epi8(acc[2 * q + 1], _mm256_shuffle_epi8(t, x1));
            }
            w = w.add(OC_BLOCK * 16);
        }
        a = a.add(RECORD);
    }
}

/// Adds the byte counters into a tile's 16-bit counts: group 0's (`acc[2q]`) into `c0`, group
/// 1's (`acc[2q + 1]`) into `c1` (empty: not kept).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline(never)]
unsafe fn widen(acc: &[__m256i; 8], c0: &mut [[u16; 16]], c1: &mut [[u16; 16]]) {
    let zero = _mm256_setzero_si256();
    for q in 0..4 {
        for (gi, c) in [&mut *c0, &mut *c1].into_iter().enumerate() {
            if c.is_empty() {
                continue;
            }
            let v = acc[2 * q + gi];
            for (half, wide) in [_mm256_unpacklo_epi8(v, zero), _mm256_unpackhi_epi8(v, zero)].into_iter().enumerate() {
                let p = c[q * 2 + half].as_mut_ptr() as *mut __m256i;
                _mm256_storeu_si256(p, _mm256_add_epi16(_mm256_loadu_si256(p), wide));
            }
        }
    }
}
