//! The network's product `y = x W` with bf16 inputs and f32 accumulation, on Intel AMX tiles where
//! the CPU has them, else the same rounded inputs through faer's f32 product.
//!
//! WHY: inference is 14 products of an n x 352 batch by a 352 x 352 weight (about 24 GFLOP a shape).
//! An AMX tile multiply (TDPBF16PS) does 16 x 16 x 32 multiply-adds at once, several times faster
//! than faer's f32 product on the same core (figures in docs/RESULTS.md).
//!
//! Where there are no tiles but the CPU has AVX512_BF16,
//! [`dot`] runs the same product with VDPBF16PS, which adds two bf16 products into each of 16 f32
//! lanes: twice the multiply-adds of an f32 FMA per instruction.
//!
//! Numerics: each input is rounded to bf16 (8 significant bits, round to nearest even); a product of
//! two bf16 numbers is exact in f32, so the AMX path and the fallback differ only in the order of the
//! f32 additions (the fallback's results agree with the tiles' to f32 rounding, test
//! `tiles_match_the_fallback`). What bf16 does to the maps is measured in `docs/RESULTS.md` (the network's
//! inference precision), not assumed.
//!
//! Layouts (all without padding unless stated): `x` and `y` are column-major n x d (column j is
//! `v[j n .. (j + 1) n]`, as [`super::host_net::Batch`]); the weight is burn's row-major d_in x d_out.
//! On the tiles the product is computed transposed, `y^T = W^T x^T`, so that a 16 x 16 f32 result
//! tile (16 output features x 16 vertices) is 16 rows of 16 consecutive vertices of 16 columns of
//! column-major `y`, stored in place with one instruction.

use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};
use rayon::prelude::*;
use std::sync::OnceLock;

/// `x` rounded to the nearest bf16 (ties to even), returned as the f32 it stands for. NaN stays NaN.
#[inline(always)]
pub fn round_to_bf16(x: f32) -> f32 {
    f32::from_bits((bf16_bits(x) as u32) << 16)
}

/// The bf16 bit pattern nearest to `x` (ties to even). NaN maps to a quiet NaN.
#[inline(always)]
pub(super) fn bf16_bits(x: f32) -> u16 {
    let b = x.to_bits();
    if x.is_nan() {
        return ((b >> 16) as u16) | 0x0040;
    }
    let round = 0x7fff + ((b >> 16) & 1);
    (b.wrapping_add(round) >> 16) as u16
}

/// A weight matrix prepared for [`product`]: its bf16-rounded values in the form the path that
/// runs reads, built on first use (only one of the two forms is needed on a machine, and the
/// network builds 14 of these per inference pass).
#[derive(Clone, Debug)]
pub struct PackedWeight {
    d_in: usize,
    d_out: usize,
    /// d_in padded to a multiple of 32 (the tiles' depth), zeros beyond d_in.
    kp: usize,
    /// d_out padded to a multiple of 32, zero rows beyond d_out.
    np: usize,
    /// burn's row-major d_in x d_out weight, as given.
    source: Vec<f32>,
    /// `W^T` as bf16 bits, row-major np x kp (row j = the weights into output feature j).
    wt: OnceLock<Vec<u16>>,
    /// The rounded weight as f32, row-major d_in x d_out (the fallback's operand).
    rounded: OnceLock<Vec<f32>>,
}

impl PackedWeight {
    /// From burn's row-major `d_in x d_out` weight.
    pub fn new(w_rows: &[f32], d_in: usize, d_out: usize) -> Self {
        assert_eq!(w_rows.len(), d_in * d_out, "weight of the wrong length");
        assert!(d_in > 0 && d_out > 0, "an empty weight");
        Self {
            d_in,
            d_out,
            kp: d_in.next_multiple_of(32),
            np: d_out.next_multiple_of(32),
            source: w_rows.to_vec(),
            wt: OnceLock::new(),
            rounded: OnceLock::new(),
        }
    }

    /// The tiles' form (`wt`).
    fn transposed_bits(&self) -> &[u16] {
        self.wt.get_or_init(|| {
            let (kp, d_out) = (self.kp, self.d_out);
            let mut wt = vec![0u16; self.np * kp];
            for (j, row) in wt.chunks_mut(kp).take(d_out).enumerate() {
                for (k, b) in row.iter_mut().take(self.d_in).enumerate() {
                    *b = bf16_bits(self.source[k * d_out + j]);
                }
            }
            wt
        })
    }

    /// The fallback's form (`rounded`).
    fn rounded(&self) -> &[f32] {
        self.rounded
            .get_or_init(|| self.source.iter().map(|&w| round_to_bf16(w)).collect())
    }

    pub fn d_in(&self) -> usize {
        self.d_in
    }

    pub fn d_out(&self) -> usize {
        self.d_out
    }
}

/// Scratch memory of [`product`] (the bf16 copy of the input), reused from product to product.
#[derive(Default, Debug)]
pub struct ProductScratch {
    packed: Vec<u16>,
    rounded: Vec<f32>,
}

/// How a bf16 product is computed: the same rounded inputs and f32 sums on every path, only the
/// order of the additions differs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Bf16Kernel {
    /// Intel AMX tiles (TDPBF16PS).
    Tiles,
    /// AVX-512 BF16 dot products (VDPBF16PS), [`dot`].
    Dot,
    /// The rounded inputs through faer's f32 product ([`product_fallback`]), on any CPU.
    Rounded,
}

impl Bf16Kernel {
    pub fn name(self) -> &'static str {
        match self {
            Bf16Kernel::Tiles => "amx-tiles",
            Bf16Kernel::Dot => "avx512-bf16",
            Bf16Kernel::Rounded => "rounded-f32",
        }
    }

    /// Whether this kernel runs on this machine (`Rounded` always does).
    pub fn available(self) -> bool {
        match self {
            Bf16Kernel::Rounded => true,
            #[cfg(target_arch = "x86_64")]
            Bf16Kernel::Tiles => tiles::available(),
            #[cfg(target_arch = "x86_64")]
            Bf16Kernel::Dot => dot::available(),
            #[cfg(not(target_arch = "x86_64"))]
            _ => false,
        }
    }

    /// The fastest kernel on this machine: tiles, then dot products, then the rounded f32 product.
    pub fn best() -> Self {
        [Bf16Kernel::Tiles, Bf16Kernel::Dot]
            .into_iter()
            .find(|k| k.available())
            .unwrap_or(Bf16Kernel::Rounded)
    }
}

/// `y = round(x) round(W)` with f32 accumulation: `x` column-major n x d_in, `y` column-major
/// n x d_out (every element overwritten). `par`: the parallelism (`Par::Seq`: this thread only).
/// Runs on [`Bf16Kernel::best`].
pub fn product(
    y: &mut [f32],
    x: &[f32],
    n: usize,
    w: &PackedWeight,
    par: Par,
    scratch: &mut ProductScratch,
) {
    product_with(Bf16Kernel::best(), (y, x), n, w, par, scratch)
}

/// [`product`] on a given kernel; one this machine lacks ([`Bf16Kernel::available`]) gives way to
/// [`Bf16Kernel::Rounded`], which computes the same rounded products.
pub fn product_with(
    kernel: Bf16Kernel,
    (y, x): (&mut [f32], &[f32]),
    n: usize,
    w: &PackedWeight,
    par: Par,
    scratch: &mut ProductScratch,
) {
    assert_eq!(x.len(), n * w.d_in, "input of the wrong length");
    assert_eq!(y.len(), n * w.d_out, "output of the wrong length");
    if n == 0 {
        return;
    }
    #[cfg(target_arch = "x86_64")]
    match kernel {
        Bf16Kernel::Tiles if tiles::available() => return tiles::product(y, x, n, w, par, scratch),
        Bf16Kernel::Dot if dot::available() => return dot::product(y, x, n, w, par, scratch),
        _ => {}
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = kernel;
    product_fallback(y, x, n, w, par, scratch)
}

/// [`product`] without the tiles: the rounded input by faer's f32 product with the rounded weight.
pub fn product_fallback(
    y: &mut [f32],
    x: &[f32],
    n: usize,
    w: &PackedWeight,
    par: Par,
    scratch: &mut ProductScratch,
) {
    let r = &mut scratch.rounded;
    r.clear();
    r.extend(x.iter().map(|&v| round_to_bf16(v)));
    let xr = MatRef::from_column_major_slice(r, n, w.d_in);
    let wm = MatRef::from_column_major_slice(w.rounded(), w.d_out, w.d_in).transpose();
    let ym = MatMut::from_column_major_slice_mut(y, n, w.d_out);
    matmul(ym, Accum::Replace, xr, wm, 1.0f32, par);
}

/// One residual block's parameters for a bf16 pass (`tile_net`, and the fallback in `host_net`).
pub struct TileBlock<'a> {
    pub w1: PackedWeight,
    pub b1: &'a [f32],
    /// Batch norm's (gamma, beta), when the block has it.
    pub bn1: Option<(&'a [f32], &'a [f32])>,
    pub w2: PackedWeight,
    pub b2: &'a [f32],
    pub bn2: Option<(&'a [f32], &'a [f32])>,
}

/// Whether [`product`] runs on AMX tiles on this machine.
pub fn uses_tiles() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        tiles::available()
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

#[cfg(target_arch = "x86_64")]
pub(super) mod tiles {
    use super::*;
    use std::arch::asm;
    use std::sync::OnceLock;

    /// Vertices per block (a result tile's 16 f32 columns).
    pub const TV: usize = 16;

    /// The tile configuration (palette 1): every tile 16 rows of 64 bytes.
    #[repr(C, align(64))]
    struct TileConfig {
        palette: u8,
        start_row: u8,
        reserved: [u8; 14],
        colsb: [u16; 16],
        rows: [u8; 16],
    }

    const CONFIG: TileConfig = TileConfig {
        palette: 1,
        start_row: 0,
        reserved: [0; 14],
        colsb: [64, 64, 64, 64, 64, 64, 64, 64, 0, 0, 0, 0, 0, 0, 0, 0],
        rows: [16, 16, 16, 16, 16, 16, 16, 16, 0, 0, 0, 0, 0, 0, 0, 0],
    };

    /// AMX-TILE and AMX-BF16 present (CPUID), enabled by the OS (XCR0), and this process allowed to
    /// use the tile data (Linux's `ARCH_REQ_XCOMP_PERM`). Checked once. `HEATCORR_NO_AMX` set (to
    /// anything) turns the tiles off, for comparisons.
    pub fn available() -> bool {
        static AVAILABLE: OnceLock<bool> = OnceLock::new();
        *AVAILABLE.get_or_init(|| std::env::var_os("HEATCORR_NO_AMX").is_none() && detect())
    }

    fn detect() -> bool {
        use std::arch::x86_64::{__cpuid, __cpuid_count};
        let max_leaf = __cpuid(0).eax;
        if max_leaf < 0xd {
            return false;
        }
        let l1 = __cpuid(1);
        let l7 = __cpuid_count(7, 0);
        let osxsave = l1.ecx & (1 << 27) != 0;
        let amx_bf16 = l7.edx & (1 << 22) != 0;
        let amx_tile = l7.edx & (1 << 24) != 0;
        // AVX-512F too: the passes around the tile products (`tile_net`) are compiled for it
        if !(osxsave && amx_bf16 && amx_tile && std::arch::is_x86_feature_detected!("avx512f")) {
            return false;
        }
        // XCR0 bits 17 (tile configuration) and 18 (tile data): the OS saves the tile state
        let xcr0: u64 = {
            let (lo, hi): (u32, u32);
            // SAFETY: XGETBV is available when OSXSAVE is set (checked above).
            unsafe {
                asm!("xgetbv", in("ecx") 0u32, out("eax") lo, out("edx") hi, options(nomem, nostack))
            };
            (hi as u64) << 32 | lo as u64
        };
        if xcr0 & (0b11 << 17) != 0b11 << 17 {
            return false;
        }
        request_permission()
    }

    #[cfg(target_os = "linux")]
    fn request_permission() -> bool {
        const ARCH_REQ_XCOMP_PERM: libc::c_long = 0x1023;
        const XFEATURE_XTILEDATA: libc::c_long = 18;
        // SAFETY: arch_prctl with these arguments only changes which state components this process
        // may use; it fails cleanly (an error code) on kernels that do not know it.
        let r = unsafe {
            libc::syscall(
                libc::SYS_arch_prctl,
                ARCH_REQ_XCOMP_PERM,
                XFEATURE_XTILEDATA,
            )
        };
        r == 0
    }

    #[cfg(not(target_os = "linux"))]
    fn request_permission() -> bool {
        false
    }

    /// The input as bf16 pairs, blocked by 16 vertices: element (v, k) at
    /// `((v / 16) (kp / 2) + k / 2) 32 + (v % 16) 2 + k % 2`, so that the tile of vertices
    /// 16b..16b+16 and depths 32s..32s+32 is 1 KiB of consecutive memory (rows of 16 vertices x
    /// 2 depths, the layout TDPBF16PS reads its second operand in). Padding (vertices beyond n,
    /// depths beyond d_in) is zero.
    pub(super) fn pack_column_major(
        packed: &mut Vec<u16>,
        x: &[f32],
        n: usize,
        d_in: usize,
        kp: usize,
        par: Par,
    ) {
        let per_block = kp / 2 * 2 * TV;
        packed.clear();
        packed.resize(vertex_blocks(n) * per_block, 0);
        let fill = |(b, out): (usize, &mut [u16])| {
            let v0 = b * TV;
            let vn = TV.min(n.saturating_sub(v0));
            if vn == 0 {
                return;
            }
            for kk in 0..kp / 2 {
                let row = &mut out[kk * 2 * TV..(kk + 1) * 2 * TV];
                for h in 0..2 {
                    let k = 2 * kk + h;
                    if k >= d_in {
                        continue;
                    }
                    let col = &x[k * n + v0..k * n + v0 + vn];
                    for (i, &v) in col.iter().enumerate() {
                        row[2 * i + h] = bf16_bits(v);
                    }
                }
            }
        };
        match par {
            Par::Seq => packed.chunks_mut(per_block).enumerate().for_each(fill),
            _ => packed.par_chunks_mut(per_block).enumerate().for_each(fill),
        }
    }

    /// [`super::product`] on the tiles: the input packed ([`pack_column_major`]), the blocked
    /// product, and its result copied into column-major `y`.
    pub fn product(
        y: &mut [f32],
        x: &[f32],
        n: usize,
        w: &PackedWeight,
        par: Par,
        scratch: &mut ProductScratch,
    ) {
        pack_column_major(&mut scratch.packed, x, n, w.d_in, w.kp, par);
        let blocks = vertex_blocks(n);
        let mut out = vec![0f32; blocks * w.np * TV];
        product_blocked(&mut out, &scratch.packed, blocks, w, par);
        for j in 0..w.d_out {
            for v in 0..n {
                y[j * n + v] = out[((v / TV) * w.np + j) * TV + v % TV];
            }
        }
    }

    /// Per output feature, the sum and the sum of squares of the product's values over the first
    /// `n` vertices (f64 per lane: a product of two f32 is exact in f64, so the variance
    /// `E[z^2] - E[z]^2` loses nothing to the f32 rounding of the terms).
    pub struct ColumnSums {
        n: usize,
        s1: Vec<[f64; TV]>,
        s2: Vec<[f64; TV]>,
    }

    impl ColumnSums {
        fn new(n: usize, np: usize) -> Self {
            Self {
                n,
                s1: vec![[0.0; TV]; np],
                s2: vec![[0.0; TV]; np],
            }
        }

        fn merge(mut self, o: Self) -> Self {
            for (a, b) in self
                .s1
                .iter_mut()
                .zip(&o.s1)
                .chain(self.s2.iter_mut().zip(&o.s2))
            {
                for (x, y) in a.iter_mut().zip(b) {
                    *x += y;
                }
            }
            self
        }

        /// `(sum, sum of squares)` of feature j.
        pub fn get(&self, j: usize) -> (f64, f64) {
            (self.s1[j].iter().sum(), self.s2[j].iter().sum())
        }

        /// Adds one result tile (16 features from `j0`, 16 vertices from `v0`, row-major at `t`).
        ///
        /// # Safety
        /// `t` points to 256 readable f32; the CPU has AVX-512F.
        #[target_feature(enable = "avx512f,avx2,fma")]
        unsafe fn add_tile(&mut self, t: *const f32, j0: usize, v0: usize) {
            let vn = TV.min(self.n.saturating_sub(v0));
            if vn == 0 {
                return;
            }
            for r in 0..16 {
                let row = std::slice::from_raw_parts(t.add(r * TV), TV);
                let (a1, a2) = (&mut self.s1[j0 + r], &mut self.s2[j0 + r]);
                if vn == TV {
                    for i in 0..TV {
                        let v = row[i] as f64;
                        a1[i] += v;
                        a2[i] += v * v;
                    }
                } else {
                    for i in 0..vn {
                        let v = row[i] as f64;
                        a1[i] += v;
                        a2[i] += v * v;
                    }
                }
            }
        }
    }

    /// `out = packed W` in the blocked layout: `packed` as [`pack_column_major`] writes it
    /// (`blocks` blocks of 16 vertices, an even number), `out` element (v, j) at
    /// `((v / 16) np + j) 16 + v % 16` (a block's 16 vertices of one feature are consecutive, so a
    /// result tile is 1 KiB of consecutive memory), every element overwritten.
    pub fn product_blocked(
        out: &mut [f32],
        packed: &[u16],
        blocks: usize,
        w: &PackedWeight,
        par: Par,
    ) {
        product_blocked_sums(out, packed, blocks, w, par, None);
    }

    /// [`product_blocked`], and with `n = Some(n)` the [`ColumnSums`] of the result over its
    /// first n vertices, read from each tile while it is still in cache (a separate pass over the
    /// result for batch norm's statistics cost as much as the product).
    pub fn product_blocked_sums(
        out: &mut [f32],
        packed: &[u16],
        blocks: usize,
        w: &PackedWeight,
        par: Par,
        n: Option<usize>,
    ) -> Option<ColumnSums> {
        assert!(blocks.is_multiple_of(2), "an even number of vertex blocks");
        assert_eq!(
            packed.len(),
            blocks * w.kp * TV,
            "packed input of the wrong length"
        );
        assert_eq!(
            out.len(),
            blocks * w.np * TV,
            "blocked output of the wrong length"
        );
        let pairs = blocks / 2;
        let per_pair = 2 * w.np * TV;
        let chunk = match par {
            Par::Seq => pairs.max(1),
            _ => pairs.div_ceil(4 * rayon::current_num_threads()).max(1),
        };
        let run_chunk = |(c, part): (usize, &mut [f32])| {
            let mut sums = n.map(|n| ColumnSums::new(n, w.np));
            // SAFETY: the configuration is valid for palette 1 (8 tiles of 16 x 64 bytes); it is
            // per thread, so each run of pairs sets it and releases the tiles after.
            unsafe { asm!("ldtilecfg [{0}]", in(reg) &CONFIG, options(nostack)) };
            for (q, o) in part.chunks_mut(per_pair).enumerate() {
                // SAFETY: `o` is pair p's part of `out` (2 np 16 floats) and `packed` holds pair
                // p's two blocks (lengths checked above); the configuration is loaded.
                unsafe { pair_block(o, w, packed, c * chunk + q, sums.as_mut()) }
            }
            // SAFETY: releases this thread's tile state.
            unsafe { asm!("tilerelease", options(nostack, nomem)) };
            sums
        };
        let merge = |a: Option<ColumnSums>, b: Option<ColumnSums>| match (a, b) {
            (Some(a), Some(b)) => Some(a.merge(b)),
            (a, b) => a.or(b),
        };
        match par {
            Par::Seq => out
                .chunks_mut(chunk * per_pair)
                .enumerate()
                .map(run_chunk)
                .fold(None, merge),
            _ => out
                .par_chunks_mut(chunk * per_pair)
                .enumerate()
                .map(run_chunk)
                .reduce(|| None, merge),
        }
    }

    /// Result tiles of vertex blocks 2p and 2p + 1, all output features, 2 x 2 tiles at a time:
    /// tmm0..3 accumulate, tmm4/5 hold two 16-feature rows of W^T, tmm6/7 the two vertex blocks.
    ///
    /// # Safety
    /// The tile configuration [`CONFIG`] must be loaded on this thread; `out` is 2 np 16 floats
    /// and `packed` holds blocks 2p and 2p + 1; with `sums`, the CPU has AVX-512F.
    unsafe fn pair_block(
        out: &mut [f32],
        w: &PackedWeight,
        packed: &[u16],
        p: usize,
        mut sums: Option<&mut ColumnSums>,
    ) {
        let (kp, np) = (w.kp, w.np);
        let b0 = packed.as_ptr().add(2 * p * kp * TV);
        let b1 = b0.add(kp * TV);
        let o = out.as_mut_ptr();
        let wt = w.transposed_bits();
        for j0 in (0..np).step_by(32) {
            let a0 = wt.as_ptr().add(j0 * kp);
            let a1 = a0.add(16 * kp);
            // tile (features j0 + 16 r, block t) at (t np + j0 + 16 r) 16
            let c0 = o.add(j0 * TV);
            let c1 = o.add((np + j0) * TV);
            let c2 = c0.add(16 * TV);
            let c3 = c1.add(16 * TV);
            asm!(
                "tilezero tmm0",
                "tilezero tmm1",
                "tilezero tmm2",
                "tilezero tmm3",
                "2:",
                "tileloadd tmm4, [{a0} + {sa}*1]",
                "tileloadd tmm5, [{a1} + {sa}*1]",
                "tileloadd tmm6, [{b0} + {sb}*1]",
                "tileloadd tmm7, [{b1} + {sb}*1]",
                "tdpbf16ps tmm0, tmm4, tmm6",
                "tdpbf16ps tmm1, tmm4, tmm7",
                "tdpbf16ps tmm2, tmm5, tmm6",
                "tdpbf16ps tmm3, tmm5, tmm7",
                "add {a0}, 64",
                "add {a1}, 64",
                "add {b0}, 1024",
                "add {b1}, 1024",
                "dec {steps}",
                "jnz 2b",
                "tilestored [{c0} + {sb}*1], tmm0",
                "tilestored [{c1} + {sb}*1], tmm1",
                "tilestored [{c2} + {sb}*1], tmm2",
                "tilestored [{c3} + {sb}*1], tmm3",
                a0 = inout(reg) a0 => _,
                a1 = inout(reg) a1 => _,
                b0 = inout(reg) b0 => _,
                b1 = inout(reg) b1 => _,
                steps = inout(reg) kp / 32 => _,
                sa = in(reg) kp * 2,
                sb = in(reg) 64usize,
                c0 = in(reg) c0,
                c1 = in(reg) c1,
                c2 = in(reg) c2,
                c3 = in(reg) c3,
                options(nostack),
            );
            if let Some(s) = sums.as_deref_mut() {
                let v0 = 2 * p * TV;
                s.add_tile(c0, j0, v0);
                s.add_tile(c1, j0, v0 + TV);
                s.add_tile(c2, j0 + 16, v0);
                s.add_tile(c3, j0 + 16, v0 + TV);
            }
        }
    }
}

/// The product on AVX-512 BF16 (VDPBF16PS) for CPUs without tiles.
///
/// The input is packed as for the tiles ([`tiles::pack_column_major`]: per block of 16 vertices and
/// per pair of depths, 16 lanes of two bf16), so one 64-byte load is the pair of depths of 16
/// vertices, and `W^T` as for the tiles, so one 32-bit broadcast is the same pair of depths of one
/// output feature. A kernel call keeps `VB` vertex blocks x `J` output features of f32 sums in
/// registers (24 of the 32 zmm registers) over the whole depth and stores them into column-major
/// `y`, masked at the last vertex block. Vertex blocks are split among threads; the weight (248 KiB
/// in bf16 at width 352) stays in L2 and a thread's input rows in L1.
#[cfg(target_arch = "x86_64")]
pub mod dot {
    use super::*;
    use std::arch::x86_64::*;

    /// Vertex blocks (of 16) per kernel call.
    const VB: usize = 3;
    /// Output features per kernel call.
    const J: usize = 8;
    /// Vertex blocks a thread takes at a time.
    const CHUNK_BLOCKS: usize = 8 * VB;
    const TV: usize = tiles::TV;

    /// AVX-512F and AVX512_BF16 present (the OS saves the zmm state when `is_x86_feature_detected`
    /// says so). Checked once. `HEATCORR_NO_AVX512BF16` set (to anything) turns the kernel off,
    /// for comparisons.
    pub fn available() -> bool {
        static AVAILABLE: OnceLock<bool> = OnceLock::new();
        *AVAILABLE.get_or_init(|| {
            std::env::var_os("HEATCORR_NO_AVX512BF16").is_none()
                && std::arch::is_x86_feature_detected!("avx512f")
                && std::arch::is_x86_feature_detected!("avx512bf16")
        })
    }

    /// A pointer into `y` that threads share: each writes only the rows of its own vertex blocks.
    #[derive(Clone, Copy)]
    struct Out(*mut f32);
    // SAFETY: the threads write disjoint elements (rows of distinct vertex blocks), see `product`.
    unsafe impl Send for Out {}
    unsafe impl Sync for Out {}

    /// [`super::product`] on VDPBF16PS. Needs [`available`].
    pub fn product(
        y: &mut [f32],
        x: &[f32],
        n: usize,
        w: &PackedWeight,
        par: Par,
        scratch: &mut ProductScratch,
    ) {
        assert!(available(), "AVX512_BF16 is not available");
        assert_eq!(x.len(), n * w.d_in, "input of the wrong length");
        assert_eq!(y.len(), n * w.d_out, "output of the wrong length");
        pack(&mut scratch.packed, x, n, w.d_in, w.kp, par);
        let packed = &scratch.packed[..];
        let wt = w.transposed_bits();
        let blocks = n.div_ceil(TV);
        let out = Out(y.as_mut_ptr());
        let run = |c: usize| {
            let b0 = c * CHUNK_BLOCKS;
            let b1 = (b0 + CHUNK_BLOCKS).min(blocks);
            // SAFETY: the CPU has AVX-512F and AVX512_BF16 (asserted); `packed` holds every block
            // below `blocks` (vertex_blocks(n) >= blocks of kp 16 values), `wt` np rows of kp with
            // np >= d_out rounded up to J, `y` n x d_out; chunk c writes only rows of blocks
            // b0..b1, so no two threads write the same element.
            unsafe { chunk(out, packed, wt, n, w, b0..b1) }
        };
        let chunks = blocks.div_ceil(CHUNK_BLOCKS);
        match par {
            Par::Seq => (0..chunks).for_each(run),
            _ => (0..chunks).into_par_iter().for_each(run),
        }
    }

    /// [`tiles::pack_column_major`]'s layout and values (the same bits: [`bf16_bits`] on 16 lanes
    /// at once), written 16 vertices x 2 depths a store. Per thread a range of vertex blocks, depth
    /// pair by depth pair, so each thread reads two columns of `x` in order at a time (the scalar
    /// packing, block by block, read 352 columns at once and cost more than the products).
    pub(super) fn pack(
        packed: &mut Vec<u16>,
        x: &[f32],
        n: usize,
        d_in: usize,
        kp: usize,
        par: Par,
    ) {
        assert!(available(), "AVX512_BF16 is not available");
        assert_eq!(x.len(), n * d_in, "input of the wrong length");
        let per_block = kp * TV;
        packed.clear();
        packed.resize(vertex_blocks(n) * per_block, 0);
        let blocks = n.div_ceil(TV);
        let chunks = match par {
            Par::Seq => 1,
            _ => 4 * rayon::current_num_threads(),
        };
        let step = blocks.div_ceil(chunks).max(1);
        let fill = |(c, part): (usize, &mut [u16])| {
            let b0 = c * step;
            let b1 = (b0 + step).min(blocks);
            // SAFETY: the CPU has AVX-512F (asserted); `part` holds blocks b0..b0 + step of
            // per_block values each (the last chunk fewer, and b1 stays within it), and `x`
            // n d_in values (asserted).
            unsafe { pack_blocks(part, x, n, d_in, kp, b0..b1) }
        };
        match par {
            Par::Seq => packed
                .chunks_mut(step * per_block)
                .enumerate()
                .for_each(fill),
            _ => packed
                .par_chunks_mut(step * per_block)
                .enumerate()
                .for_each(fill),
        }
    }

    /// Blocks `b0..b1` of the packed input into `part` (which starts at block b0).
    ///
    /// # Safety
    /// As stated where [`pack`] calls it.
    #[target_feature(enable = "avx512f")]
    unsafe fn pack_blocks(
        part: &mut [u16],
        x: &[f32],
        n: usize,
        d_in: usize,
        kp: usize,
        blocks: std::ops::Range<usize>,
    ) {
        let (b0, b1) = (blocks.start, blocks.end);
        let per_block = kp * TV;
        let out = part.as_mut_ptr();
        let zero = _mm512_setzero_si512();
        for kk in 0..kp / 2 {
            let (k0, k1) = (2 * kk, 2 * kk + 1);
            if k0 >= d_in {
                break; // the rest is padding, zero already
            }
            for b in b0..b1 {
                let v0 = b * TV;
                let vn = TV.min(n - v0);
                let mask: __mmask16 = if vn == TV { !0 } else { (1u16 << vn) - 1 };
                let lo = _mm512_maskz_loadu_epi32(mask, x.as_ptr().add(k0 * n + v0).cast());
                let hi = if k1 < d_in {
                    _mm512_maskz_loadu_epi32(mask, x.as_ptr().add(k1 * n + v0).cast())
                } else {
                    zero
                };
                let pair = _mm512_or_si512(
                    _mm512_srli_epi32::<16>(bf16_upper(lo)),
                    _mm512_and_si512(bf16_upper(hi), _mm512_set1_epi32(0xffff_0000u32 as i32)),
                );
                _mm512_storeu_si512(out.add((b - b0) * per_block + kk * 2 * TV).cast(), pair);
            }
        }
    }

    /// [`bf16_bits`] of 16 f32 lanes, in the upper 16 bits of each lane (the lower bits are not
    /// cleared): round to nearest even, NaN to a quiet NaN.
    #[target_feature(enable = "avx512f")]
    #[inline]
    unsafe fn bf16_upper(b: __m512i) -> __m512i {
        let odd = _mm512_and_si512(_mm512_srli_epi32::<16>(b), _mm512_set1_epi32(1));
        let rounded = _mm512_add_epi32(_mm512_add_epi32(b, _mm512_set1_epi32(0x7fff)), odd);
        let abs = _mm512_and_si512(b, _mm512_set1_epi32(0x7fff_ffff));
        let nan = _mm512_cmpgt_epi32_mask(abs, _mm512_set1_epi32(0x7f80_0000));
        let quiet = _mm512_or_si512(b, _mm512_set1_epi32(0x0040_0000));
        _mm512_mask_blend_epi32(nan, rounded, quiet)
    }

    /// Vertex blocks `b0..b1`, every output feature.
    ///
    /// # Safety
    /// As stated where [`product`] calls it.
    #[target_feature(enable = "avx512f,avx512bf16")]
    unsafe fn chunk(
        out: Out,
        packed: &[u16],
        wt: &[u16],
        n: usize,
        w: &PackedWeight,
        blocks: std::ops::Range<usize>,
    ) {
        let (mut b, b1) = (blocks.start, blocks.end);
        while b < b1 {
            let vb = VB.min(b1 - b);
            for j0 in (0..w.d_out).step_by(J) {
                match vb {
                    3 => kernel::<3>(out, packed, wt, n, w, (b, j0)),
                    2 => kernel::<2>(out, packed, wt, n, w, (b, j0)),
                    _ => kernel::<1>(out, packed, wt, n, w, (b, j0)),
                }
            }
            b += vb;
        }
    }

    /// The sums of vertex blocks `b..b + B` for output features `j0..j0 + J` over the whole depth,
    /// stored into column-major `y` (features at or beyond d_out and vertices at or beyond n are
    /// computed on zero padding and not stored).
    ///
    /// # Safety
    /// As for [`chunk`]; `j0 + J <= np` (np is d_out rounded up to 32, and J divides 32).
    #[target_feature(enable = "avx512f,avx512bf16")]
    #[inline]
    unsafe fn kernel<const B: usize>(
        out: Out,
        packed: &[u16],
        wt: &[u16],
        n: usize,
        w: &PackedWeight,
        (b, j0): (usize, usize),
    ) {
        let kp2 = w.kp / 2;
        // in 32-bit units: a vertex block is kp2 rows of 16 pairs, a row of W^T kp2 pairs
        let xp = packed.as_ptr().cast::<u32>().add(b * kp2 * TV);
        let wp = wt.as_ptr().cast::<u32>().add(j0 * kp2);
        let mut acc = [[_mm512_setzero_ps(); J]; B];
        for p in 0..kp2 {
            let mut xv = [_mm512_setzero_si512(); B];
            for (i, v) in xv.iter_mut().enumerate() {
                *v = _mm512_loadu_si512(xp.add(i * kp2 * TV + p * TV).cast());
            }
            for j in 0..J {
                let wv: __m512bh = std::mem::transmute(_mm512_set1_epi32(
                    wp.add(j * kp2 + p).read_unaligned() as i32,
                ));
                for i in 0..B {
                    acc[i][j] = _mm512_dpbf16_ps(
                        acc[i][j],
                        std::mem::transmute::<__m512i, __m512bh>(xv[i]),
                        wv,
                    );
                }
            }
        }
        for (i, row) in acc.iter().enumerate() {
            let v0 = (b + i) * TV;
            let vn = TV.min(n - v0);
            let mask: __mmask16 = if vn == TV { !0 } else { (1u16 << vn) - 1 };
            for (j, a) in row.iter().enumerate() {
                if j0 + j < w.d_out {
                    _mm512_mask_storeu_ps(out.0.add((j0 + j) * n + v0), mask, *a);
                }
            }
        }
    }
}

/// Blocks of 16 vertices for n vertices in the tiles' layouts: an even number (the product takes
/// two blocks at a time), the last ones padded.
pub fn vertex_blocks(n: usize) -> usize {
    n.div_ceil(32) * 2
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lcg(seed: &mut u64) -> f32 {
        *seed = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((*seed >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }

    #[test]
    fn bf16_rounding_is_to_nearest_even() {
        assert_eq!(round_to_bf16(1.0), 1.0);
        // 1 + 2^-8 lies halfway between 1 and 1 + 2^-7: ties to the even one, 1
        assert_eq!(round_to_bf16(1.0 + 2f32.powi(-8)), 1.0);
        // just above halfway rounds up
        assert_eq!(
            round_to_bf16(1.0 + 2f32.powi(-8) + 2f32.powi(-20)),
            1.0 + 2f32.powi(-7)
        );
        // 1 + 3 2^-8 is halfway between 1 + 2^-7 (odd) and 1 + 2^-6: up to the even one
        assert_eq!(
            round_to_bf16(1.0 + 3.0 * 2f32.powi(-8)),
            1.0 + 2f32.powi(-6)
        );
        assert_eq!(round_to_bf16(-2.5), -2.5);
        assert!(round_to_bf16(f32::NAN).is_nan());
        assert_eq!(round_to_bf16(f32::INFINITY), f32::INFINITY);
        let mut s = 7;
        for _ in 0..10000 {
            let x = lcg(&mut s) * 100.0;
            assert!(((round_to_bf16(x) - x) / x).abs() <= 2f32.powi(-8));
        }
    }

    /// The product against an f64 sum of the rounded inputs, at sizes with every kind of
    /// remainder (vertices, depth and outputs not multiples of the tiles), both parallelisms.
    fn check_product(n: usize, d_in: usize, d_out: usize, tiles: bool) {
        let kernel = if tiles {
            Bf16Kernel::best()
        } else {
            Bf16Kernel::Rounded
        };
        check_product_on(kernel, n, d_in, d_out)
    }

    fn check_product_on(kernel: Bf16Kernel, n: usize, d_in: usize, d_out: usize) {
        let mut s = (n * 131 + d_in * 7 + d_out) as u64;
        let x: Vec<f32> = (0..n * d_in).map(|_| lcg(&mut s)).collect();
        let w: Vec<f32> = (0..d_in * d_out).map(|_| lcg(&mut s) * 0.1).collect();
        let pw = PackedWeight::new(&w, d_in, d_out);
        for par in [Par::Seq, Par::rayon(0)] {
            let mut y = vec![f32::NAN; n * d_out];
            let mut scratch = ProductScratch::default();
            product_with(kernel, (&mut y, &x), n, &pw, par, &mut scratch);
            for v in 0..n {
                for j in 0..d_out {
                    let want: f64 = (0..d_in)
                        .map(|k| {
                            round_to_bf16(x[k * n + v]) as f64
                                * round_to_bf16(w[k * d_out + j]) as f64
                        })
                        .sum();
                    // the error bound of a recursive f32 sum of d_in terms
                    let scale: f64 = (0..d_in)
                        .map(|k| (x[k * n + v] as f64 * w[k * d_out + j] as f64).abs())
                        .sum();
                    let got = y[j * n + v] as f64;
                    assert!(
                        (got - want).abs() <= d_in as f64 * 2f64.powi(-24) * 1.01 * scale,
                        "{kernel:?} n {n} d {d_in}x{d_out} ({v}, {j}): {got} vs {want}"
                    );
                }
            }
        }
    }

    #[test]
    fn product_matches_a_direct_sum_of_rounded_inputs() {
        for &(n, d_in, d_out) in &[
            (1, 1, 1),
            (33, 40, 17),
            (64, 32, 32),
            (100, 352, 352),
            (517, 70, 96),
        ] {
            check_product(n, d_in, d_out, true);
            check_product(n, d_in, d_out, false);
        }
    }

    /// The dot-product kernel at the network's sizes and at every remainder (vertices not a
    /// multiple of 16 or of a thread's chunk, depth not a multiple of 32, outputs not a multiple
    /// of 8), both parallelisms, against an f64 sum of the rounded inputs.
    #[test]
    fn dot_products_match_a_direct_sum_of_rounded_inputs() {
        if !Bf16Kernel::Dot.available() {
            eprintln!("skipped: this CPU has no AVX512_BF16");
            return;
        }
        for &(n, d_in, d_out) in &[(1, 1, 1), (17, 33, 9), (400, 352, 352), (517, 70, 96)] {
            check_product_on(Bf16Kernel::Dot, n, d_in, d_out);
        }
    }

    /// The vectorised packing writes the scalar packing's bits, for ties, NaN, infinities,
    /// denormals and every remainder of vertices and depth.
    #[test]
    #[cfg(target_arch = "x86_64")]
    fn dot_packing_equals_the_scalar_packing() {
        if !Bf16Kernel::Dot.available() {
            eprintln!("skipped: this CPU has no AVX512_BF16");
            return;
        }
        let specials = [
            1.0 + 2f32.powi(-8),
            1.0 + 3.0 * 2f32.powi(-8),
            -(1.0 + 2f32.powi(-8)),
            f32::NAN,
            f32::from_bits(0x7f80_0001),
            f32::INFINITY,
            f32::NEG_INFINITY,
            1e-40,
            -0.0,
            f32::MAX,
        ];
        for &(n, d_in) in &[(1, 1), (15, 3), (16, 32), (45, 33), (517, 70)] {
            let mut s = (n * 31 + d_in) as u64;
            let x: Vec<f32> = (0..n * d_in)
                .map(|i| {
                    if i % 7 == 0 {
                        specials[i / 7 % specials.len()]
                    } else {
                        lcg(&mut s) * 3.0
                    }
                })
                .collect();
            let kp = d_in.next_multiple_of(32);
            for par in [Par::Seq, Par::rayon(0)] {
                let (mut a, mut b) = (vec![7u16; 3], Vec::new());
                tiles::pack_column_major(&mut a, &x, n, d_in, kp, par);
                dot::pack(&mut b, &x, n, d_in, kp, par);
                assert_eq!(a, b, "n {n} d_in {d_in}");
            }
        }
    }

    #[test]
    fn tiles_match_the_fallback() {
        if !uses_tiles() {
            eprintln!("skipped: this CPU has no AMX tiles (the fallback is what runs)");
            return;
        }
        let (n, d) = (1000, 352);
        let mut s = 3;
        let x: Vec<f32> = (0..n * d).map(|_| lcg(&mut s)).collect();
        let w: Vec<f32> = (0..d * d).map(|_| lcg(&mut s) * 0.1).collect();
        let pw = PackedWeight::new(&w, d, d);
        let (mut a, mut b) = (vec![0.0; n * d], vec![0.0; n * d]);
        let mut scratch = ProductScratch::default();
        product(&mut a, &x, n, &pw, Par::Seq, &mut scratch);
        product_fallback(&mut b, &x, n, &pw, Par::Seq, &mut scratch);
        let num: f64 = a
            .iter()
            .zip(&b)
            .map(|(p, q)| ((p - q) as f64).powi(2))
            .sum();
        let den: f64 = b.iter().map(|q| (*q as f64).powi(2)).sum();
        assert!(
            (num / den).sqrt() < 1e-6,
            "relative difference {}",
            (num / den).sqrt()
        );
    }
}
