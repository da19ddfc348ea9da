//! The network's inference pass in bf16 on AMX tiles (`bf16_product`), in the tiles' blocked layout
//! from the first block to the last.
//!
//! WHY a layout of its own: with column-major batches the tile products spent more time moving
//! data than multiplying (writing 16 rows of a result tile 27 KB apart, then a separate pass for
//! batch norm and the activation). Here every n x w array is stored in blocks of 16 vertices
//! (element (v, j) at `((v / 16) w + j) 16 + v % 16`), a result tile is 1 KiB of consecutive memory,
//! and each product's input is written in the tiles' bf16 layout by the pass that computes it
//! (batch norm, activation, residual), so each block of the network reads and writes each array
//! about once.
//!
//! The operations and their order per element are those of `host_net`'s fused forward (batch norm
//! over the real vertices only: the padding vertices of the last block are excluded). The
//! differences: the inputs of the products are rounded to bf16, and batch norm's statistics come
//! from the sums of z and z^2 in f64 (`host_net` makes two passes, the mean first).

use super::bf16_product::{bf16_bits, tiles, vertex_blocks, TileBlock};
use super::columns::{exp_nonpositive, Batch};
use super::model::Activation;
use faer::Par;
use rayon::prelude::*;

/// Batch-norm epsilon, as in `host_net` and [`super::model::BatchStatNorm`].
const BN_EPS: f64 = 1e-5;
const TV: usize = tiles::TV;

/// Whether [`forward_rows`] can run for width `w` on this machine (AMX tiles, and a width that fills
/// whole tiles).
pub(super) fn applies(w: usize) -> bool {
    w > 0 && w.is_multiple_of(32) && tiles::available()
}

/// Per feature: `((z + bias) - mean) istd gamma + beta` with batch norm, `z + bias` without.
#[derive(Clone, Copy)]
struct Affine {
    bias: f32,
    mean: f32,
    istd: f32,
    gamma: f32,
    beta: f32,
    norm: bool,
}

impl Affine {
    /// The same operations in the same order as `host_net` (its fused pass adds the bias first).
    #[inline(always)]
    fn apply(&self, z: f32) -> f32 {
        let u = z + self.bias;
        if self.norm {
            ((u - self.mean) * self.istd) * self.gamma + self.beta
        } else {
            u
        }
    }
}

#[inline(always)]
fn activate(x: f32, a: Activation) -> f32 {
    match a {
        Activation::Elu => x.max(0.0) + exp_nonpositive(x.min(0.0)) - 1.0,
        Activation::Relu => x.max(0.0),
    }
}

/// The network on `rows` (n x w descriptors, row-major, as shapes store them): the same result as
/// `HostNet::forward_owned` up to the bf16 rounding of every product's inputs, column-major.
/// Needs [`applies`].
pub(super) fn forward_rows(
    blocks: &[TileBlock<'_>],
    act: Activation,
    rows: &[f32],
    n: usize,
    w: usize,
    par: Par,
) -> Batch {
    assert_eq!(rows.len(), n * w, "row-major input of the wrong length");
    let nb = vertex_blocks(n);
    let len = nb * w * TV;
    let mut h = vec![0f32; len];
    let mut z = vec![0f32; len];
    let mut packed = vec![0u16; len];
    // the input, blocked (a transpose of 16 rows at a time)
    for_chunks(par, &mut h, w, |c0, part| {
        for (q, blk) in part.chunks_mut(w * TV).enumerate() {
            let v0 = (c0 + q) * TV;
            for (i, r) in rows.chunks(w).skip(v0).take(TV).enumerate() {
                for (j, &x) in r.iter().enumerate() {
                    blk[j * TV + i] = x;
                }
            }
        }
    });
    pack_pass(par, &h, &mut packed, w, None, None);
    for (bi, b) in blocks.iter().enumerate() {
        let sums = tiles::product_blocked_sums(&mut z, &packed, nb, &b.w1, par, b.bn1.map(|_| n));
        let aff = affine(sums.as_ref(), n, w, b.b1, b.bn1);
        pack_pass(par, &z, &mut packed, w, Some(&aff), Some(act));
        let sums = tiles::product_blocked_sums(&mut z, &packed, nb, &b.w2, par, b.bn2.map(|_| n));
        let aff = affine(sums.as_ref(), n, w, b.b2, b.bn2);
        // h = act(bn(z + b2) + h), and its bf16 copy unless this is the last block
        let last = bi + 1 == blocks.len();
        let mut none = Vec::new();
        residual_pass(
            par,
            &z,
            &mut h,
            if last { &mut none } else { &mut packed },
            w,
            (&aff, act),
        );
    }
    let mut out = Batch::zeros(n, w);
    for j in 0..w {
        let col = &mut out.v[j * n..(j + 1) * n];
        for (v, c) in col.iter_mut().enumerate() {
            *c = h[((v / TV) * w + j) * TV + v % TV];
        }
    }
    out
}

/// Vertex blocks per parallel task (8 blocks of 352 features: 180 KB of f32).
const CHUNK_BLOCKS: usize = 8;

/// `f(first block, blocks)` over `a` in chunks of [`CHUNK_BLOCKS`] vertex blocks.
fn for_chunks<T: Send>(par: Par, a: &mut [T], w: usize, f: impl Fn(usize, &mut [T]) + Sync) {
    let per = CHUNK_BLOCKS * w * TV;
    match par {
        Par::Seq => a
            .chunks_mut(per)
            .enumerate()
            .for_each(|(c, p)| f(c * CHUNK_BLOCKS, p)),
        _ => a
            .par_chunks_mut(per)
            .enumerate()
            .for_each(|(c, p)| f(c * CHUNK_BLOCKS, p)),
    }
}

/// Per feature, the affine map of batch norm from the product's [`tiles::ColumnSums`] (the
/// statistics of `z + bias`: the mean moves by the bias, the biased variance does not), or the bias
/// alone without batch norm.
fn affine(
    sums: Option<&tiles::ColumnSums>,
    n: usize,
    w: usize,
    bias: &[f32],
    bn: Option<(&[f32], &[f32])>,
) -> Vec<Affine> {
    let nf = n as f64;
    (0..w)
        .map(|j| match (bn, sums) {
            (Some((gamma, beta)), Some(s)) => {
                let (s1, s2) = s.get(j);
                let m = s1 / nf;
                let var = (s2 / nf - m * m).max(0.0);
                Affine {
                    bias: bias[j],
                    mean: (m + bias[j] as f64) as f32,
                    istd: (1.0 / (var + BN_EPS).sqrt()) as f32,
                    gamma: gamma[j],
                    beta: beta[j],
                    norm: true,
                }
            }
            _ => Affine {
                bias: bias[j],
                mean: 0.0,
                istd: 1.0,
                gamma: 1.0,
                beta: 0.0,
                norm: false,
            },
        })
        .collect()
}

/// `packed = bf16(act(aff(z)))` in the tiles' input layout (see `bf16_product`): for each vertex
/// block, features 2kk and 2kk + 1 of its 16 vertices interleaved. `aff` None: the values as they
/// are; `act` None: no activation.
fn pack_pass(
    par: Par,
    z: &[f32],
    packed: &mut [u16],
    w: usize,
    aff: Option<&[Affine]>,
    act: Option<Activation>,
) {
    let per = CHUNK_BLOCKS * w * TV;
    // SAFETY (every `*_avx512` call below): `forward` runs only where `applies` holds, and
    // `tiles::available` includes AVX-512F.
    let run = |(zc, pc): (&[f32], &mut [u16])| unsafe { pack_chunk_avx512(zc, pc, w, aff, act) };
    match par {
        Par::Seq => z.chunks(per).zip(packed.chunks_mut(per)).for_each(run),
        _ => z
            .par_chunks(per)
            .zip(packed.par_chunks_mut(per))
            .for_each(run),
    }
}

#[target_feature(enable = "avx512f,avx2,fma")]
unsafe fn pack_chunk_avx512(
    zc: &[f32],
    pc: &mut [u16],
    w: usize,
    aff: Option<&[Affine]>,
    act: Option<Activation>,
) {
    for (zb, pb) in zc.chunks(w * TV).zip(pc.chunks_mut(w * TV)) {
        pack_block(zb, pb, w, aff, act);
    }
}

#[target_feature(enable = "avx512f,avx2,fma")]
unsafe fn residual_chunk_avx512(
    zc: &[f32],
    hc: &mut [f32],
    pc: Option<&mut [u16]>,
    w: usize,
    aff: &[Affine],
    act: Activation,
) {
    for (j, (zr, hr)) in zc.chunks(TV).zip(hc.chunks_mut(TV)).enumerate() {
        let a = aff[j % w];
        for (hv, &zv) in hr.iter_mut().zip(zr) {
            *hv = activate(a.apply(zv) + *hv, act);
        }
    }
    if let Some(pc) = pc {
        for (hb, pb) in hc.chunks(w * TV).zip(pc.chunks_mut(w * TV)) {
            pack_block(hb, pb, w, None, None);
        }
    }
}

#[inline(always)]
fn pack_block(
    zb: &[f32],
    pb: &mut [u16],
    w: usize,
    aff: Option<&[Affine]>,
    act: Option<Activation>,
) {
    for kk in 0..w / 2 {
        let mut pair = [[0f32; TV]; 2];
        for (h, p) in pair.iter_mut().enumerate() {
            let j = 2 * kk + h;
            let row = &zb[j * TV..(j + 1) * TV];
            match (aff, act) {
                (Some(a), Some(act)) => {
                    let a = a[j];
                    for (o, &v) in p.iter_mut().zip(row) {
                        *o = activate(a.apply(v), act);
                    }
                }
                (Some(a), None) => {
                    let a = a[j];
                    for (o, &v) in p.iter_mut().zip(row) {
                        *o = a.apply(v);
                    }
                }
                (None, Some(act)) => {
                    for (o, &v) in p.iter_mut().zip(row) {
                        *o = activate(v, act);
                    }
                }
                (None, None) => p.copy_from_slice(row),
            }
        }
        let out = &mut pb[kk * 2 * TV..(kk + 1) * 2 * TV];
        for i in 0..TV {
            out[2 * i] = bf16_bits(pair[0][i]);
            out[2 * i + 1] = bf16_bits(pair[1][i]);
        }
    }
}

/// `h = act(aff(z) + h)` (the block's output), and its bf16 copy into `packed` unless `packed` is
/// empty (the last block).
fn residual_pass(
    par: Par,
    z: &[f32],
    h: &mut [f32],
    packed: &mut [u16],
    w: usize,
    (aff, act): (&[Affine], Activation),
) {
    let per = CHUNK_BLOCKS * w * TV;
    if packed.is_empty() {
        // SAFETY: as in `pack_pass`.
        let run = |(zc, hc): (&[f32], &mut [f32])| unsafe {
            residual_chunk_avx512(zc, hc, None, w, aff, act)
        };
        match par {
            Par::Seq => z.chunks(per).zip(h.chunks_mut(per)).for_each(run),
            _ => z.par_chunks(per).zip(h.par_chunks_mut(per)).for_each(run),
        }
        return;
    }
    // SAFETY: as in `pack_pass`.
    let run = |((zc, hc), pc): ((&[f32], &mut [f32]), &mut [u16])| unsafe {
        residual_chunk_avx512(zc, hc, Some(pc), w, aff, act)
    };
    match par {
        Par::Seq => z
            .chunks(per)
            .zip(h.chunks_mut(per))
            .zip(packed.chunks_mut(per))
            .for_each(run),
        _ => z
            .par_chunks(per)
            .zip(h.par_chunks_mut(per))
            .zip(packed.par_chunks_mut(per))
            .for_each(run),
    }
}
