//! The feature network's forward and backward passes on faer products (CPU).
//!
//! WHY: burn 0.22's flex CPU backend multiplies with an AVX2 kernel, and inside the network its Linear
//! layers reached about 45 GFLOP/s on this machine, against 130-200 GFLOP/s for faer's f32 product of
//! the same shapes (AVX-512). The network is most of a training step and of inference, so on the CPU
//! both run here. The burn [`FmNet`] stays the model of record (parameters and their ids, model files,
//! checkpoints, the optimiser); [`HostNet`] is a copy of its weights, and its passes are checked
//! against burn's forward and autodiff backward in the tests.
//!
//! Layout: a batch is an `n x w` matrix of f32 stored column-major with no padding ([`Batch`]), so the
//! element-wise parts of a block run over plain slices, in parallel by column chunks.
//! The block (module docs of `model`): `z1 = x W1 + b1`, `u1 = BN1(z1)` (or `z1`), `a1 = act(u1)`,
//! `z2 = a1 W2 + b2`, `u2 = BN2(z2)` (or `z2`), `out = act(u2 + x)`.

use super::bf16_product::{product_with, Bf16Kernel, PackedWeight, ProductScratch, TileBlock};
pub use super::columns::Batch;
use super::columns::{exp_nonpositive, lane_dot, lane_sum};
use super::model::{Activation, FmNet, FmNetConfig};
use super::FmNetError;
use burn::module::ParamId;
use burn::optim::GradientsParams;
use burn::tensor::{Device, Tensor, TensorData};
use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};
use rayon::prelude::*;

/// Batch-norm epsilon, as in [`super::model::BatchStatNorm`].
const BN_EPS: f64 = 1e-5;

/// Parameters of one batch normalisation (per-feature scale and shift).
#[derive(Clone, Debug)]
struct HostBn {
    gamma: Vec<f32>,
    beta: Vec<f32>,
}

#[derive(Clone, Debug)]
struct HostBlock {
    /// `w x w` (d_in x d_out), y = x W + b as in burn's Linear.
    w1: Vec<f32>,
    b1: Vec<f32>,
    w2: Vec<f32>,
    b2: Vec<f32>,
    bn1: Option<HostBn>,
    bn2: Option<HostBn>,
}

/// The precision of the products in an inference pass ([`HostNet::forward_rows`]); training is
/// always [`Precision::F32`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    /// f32 inputs and accumulation (the precision the network was trained in).
    #[default]
    F32,
    /// Inputs rounded to bf16, f32 accumulation: on AMX tiles where the CPU has them
    /// (`bf16_product`, `tile_net`), else the same rounding through the f32 products.
    Bf16,
}

impl Precision {
    pub fn name(self) -> &'static str {
        match self {
            Self::F32 => "f32",
            Self::Bf16 => "bf16",
        }
    }
}

impl std::str::FromStr for Precision {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "f32" => Ok(Self::F32),
            "bf16" => Ok(Self::Bf16),
            _ => Err(format!("unknown precision {s:?} (f32 or bf16)")),
        }
    }
}

/// A copy of an [`FmNet`]'s weights with passes on faer (see the module docs).
#[derive(Clone, Debug)]
pub struct HostNet {
    width: usize,
    activation: Activation,
    blocks: Vec<HostBlock>,
}

/// Gradients of every parameter of a [`HostNet`], in its layout.
#[derive(Clone, Debug)]
pub struct HostGrads {
    blocks: Vec<HostBlock>,
}

/// What the backward pass needs of one block's forward pass.
struct BlockTape {
    /// The block's input.
    x: Batch,
    /// `a1 = act(u1)`.
    a1: Batch,
    /// Normalised `z1` and `1 / sqrt(var + eps)` per feature (batch norm only).
    n1: Option<(Batch, Vec<f32>)>,
    n2: Option<(Batch, Vec<f32>)>,
}

/// A forward pass kept for [`HostNet::backward`].
pub struct Tape {
    blocks: Vec<BlockTape>,
    /// The network's output (the last block's), which carries act' of the last activation.
    out: Batch,
}

fn values<const D: usize>(t: &Tensor<D>) -> Vec<f32> {
    super::tensor::tensor_values(t)
}

impl HostNet {
    /// A copy of `net`'s current weights.
    pub fn from_net(net: &FmNet, config: &FmNetConfig) -> Self {
        let blocks = net
            .blocks
            .iter()
            .map(|b| {
                let bias = |l: &burn::nn::Linear| {
                    l.bias
                        .as_ref()
                        .map(|p| values(&p.val()))
                        .unwrap_or_else(|| vec![0.0; config.width])
                };
                let bn = |n: &Option<super::model::BatchStatNorm>| {
                    n.as_ref().map(|n| HostBn {
                        gamma: values(&n.gamma.val()),
                        beta: values(&n.beta.val()),
                    })
                };
                HostBlock {
                    w1: values(&b.lin1.weight.val()),
                    b1: bias(&b.lin1),
                    w2: values(&b.lin2.weight.val()),
                    b2: bias(&b.lin2),
                    bn1: bn(&b.bn1),
                    bn2: bn(&b.bn2),
                }
            })
            .collect();
        Self {
            width: config.width,
            activation: config.activation,
            blocks,
        }
    }

    fn check(&self, x: &Batch) -> Result<(), FmNetError> {
        if x.w != self.width {
            return Err(super::ModelError::InputWidth {
                got: x.w,
                expected: self.width,
            }
            .into());
        }
        if x.n == 0 {
            return Err(FmNetError::InvalidShape("no vertices".into()));
        }
        Ok(())
    }

    /// Learned features `F = net(x)` (inference: nothing kept).
    pub fn forward(&self, x: &Batch) -> Result<Batch, FmNetError> {
        self.forward_par(x, Par::rayon(0))
    }

    /// [`HostNet::forward`] with the products' parallelism given: `Par::Seq` lets two shapes run
    /// side by side, one per core, instead of one after the other on both (the element-wise passes
    /// still use rayon's pool). The values are the same either way.
    pub fn forward_par(&self, x: &Batch, par: Par) -> Result<Batch, FmNetError> {
        self.check(x)?;
        self.forward_owned(x.clone(), par)
    }

    /// [`HostNet::forward_par`] consuming its input (its buffer is reused for the blocks' outputs).
    pub fn forward_owned(&self, x: Batch, par: Par) -> Result<Batch, FmNetError> {
        self.check(&x)?;
        // three n x w buffers for the whole pass (block input, first and second product), reused
        // from block to block: fresh ones per product cost page faults worth ~5 % of inference
        let mut h = x;
        let mut z1 = Batch::zeros(h.n, h.w);
        let mut z2 = Batch::zeros(h.n, h.w);
        for b in &self.blocks {
            self.block_forward_into(b, &h, &mut z1, &mut z2, par);
            std::mem::swap(&mut h, &mut z2);
        }
        Ok(h)
    }

    /// The inference pass at `precision` on row-major input (n x width, as shapes store their
    /// descriptors). [`Precision::Bf16`] runs on [`Self::bf16_kernel`]: AMX tiles when
    /// [`Self::uses_tiles`], else AVX-512 BF16 dot products where the CPU has them, else the same
    /// rounded inputs multiplied in f32.
    pub fn forward_rows(
        &self,
        rows: &[f32],
        n: usize,
        par: Par,
        precision: Precision,
    ) -> Result<Batch, FmNetError> {
        let w = self.width;
        if rows.len() != n * w {
            return Err(FmNetError::Dimension(format!(
                "{} input values for {n} vertices of width {w}",
                rows.len()
            )));
        }
        match precision {
            Precision::F32 => self.forward_owned(Batch::from_rows(rows, n, w), par),
            Precision::Bf16 => Ok(self.forward_bf16(rows, n, par, self.bf16_kernel())),
        }
    }

    /// The bf16 pass on `kernel`: the whole pass on the tiles (`Tiles`, which needs
    /// [`Self::uses_tiles`]), or block by block with each product on `kernel` (`Dot`: VDPBF16PS;
    /// `Rounded`: the rounded inputs through faer's f32 product, any machine).
    fn forward_bf16(&self, rows: &[f32], n: usize, par: Par, kernel: Bf16Kernel) -> Batch {
        let w = self.width;
        let blocks: Vec<TileBlock<'_>> = self
            .blocks
            .iter()
            .map(|b| TileBlock {
                w1: PackedWeight::new(&b.w1, w, w),
                b1: &b.b1,
                bn1: b.bn1.as_ref().map(|n| (&n.gamma[..], &n.beta[..])),
                w2: PackedWeight::new(&b.w2, w, w),
                b2: &b.b2,
                bn2: b.bn2.as_ref().map(|n| (&n.gamma[..], &n.beta[..])),
            })
            .collect();
        #[cfg(target_arch = "x86_64")]
        if kernel == Bf16Kernel::Tiles && self.uses_tiles() {
            return super::tile_net::forward_rows(&blocks, self.activation, rows, n, w, par);
        }
        // block by block: tiles that do not apply at this width give way to the next kernel
        let kernel = match kernel {
            Bf16Kernel::Tiles if Bf16Kernel::Dot.available() => Bf16Kernel::Dot,
            Bf16Kernel::Tiles => Bf16Kernel::Rounded,
            k => k,
        };
        let mut h = Batch::from_rows(rows, n, w);
        let mut z1 = Batch::zeros(n, w);
        let mut z2 = Batch::zeros(n, w);
        let mut scratch = ProductScratch::default();
        for (b, t) in self.blocks.iter().zip(&blocks) {
            product_with(kernel, (&mut z1.v, &h.v), n, &t.w1, par, &mut scratch);
            norm_residual_act(&mut z1, &b.b1, b.bn1.as_ref(), None, self.activation);
            product_with(kernel, (&mut z2.v, &z1.v), n, &t.w2, par, &mut scratch);
            norm_residual_act(&mut z2, &b.b2, b.bn2.as_ref(), Some(&h), self.activation);
            std::mem::swap(&mut h, &mut z2);
        }
        h
    }

    /// The kernel a [`Precision::Bf16`] pass runs on here: the tiles when [`Self::uses_tiles`],
    /// else the best of the rest ([`Bf16Kernel::best`] without the tiles).
    pub fn bf16_kernel(&self) -> Bf16Kernel {
        if self.uses_tiles() {
            Bf16Kernel::Tiles
        } else if Bf16Kernel::Dot.available() {
            Bf16Kernel::Dot
        } else {
            Bf16Kernel::Rounded
        }
    }

    /// Whether a [`Precision::Bf16`] pass runs on AMX tiles on this machine.
    pub fn uses_tiles(&self) -> bool {
        #[cfg(target_arch = "x86_64")]
        {
            super::tile_net::applies(self.width)
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            false
        }
    }

    /// [`HostNet::forward`], keeping what [`HostNet::backward`] needs.
    pub fn forward_taped(&self, x: &Batch) -> Result<(Batch, Tape), FmNetError> {
        self.check(x)?;
        let mut tapes = Vec::with_capacity(self.blocks.len());
        let mut h = x.clone();
        for b in &self.blocks {
            let mut t = None;
            h = self.block_forward(b, h, Some(&mut t));
            tapes.push(t.expect("taped forward fills the tape"));
        }
        Ok((
            h.clone(),
            Tape {
                blocks: tapes,
                out: h,
            },
        ))
    }

    fn block_forward(
        &self,
        b: &HostBlock,
        x: Batch,
        tape: Option<&mut Option<BlockTape>>,
    ) -> Batch {
        let keep = tape.is_some();
        if !keep {
            return self.block_forward_fused(b, x, Par::rayon(0));
        }
        let par = Par::rayon(0);
        let mut z1 = Batch::zeros(x.n, x.w);
        product_into(&mut z1, &x, &b.w1, par);
        let n1 = norm_residual_act_taped(&mut z1, &b.b1, b.bn1.as_ref(), None, self.activation);
        let a1 = z1;
        let mut z2 = Batch::zeros(x.n, x.w);
        product_into(&mut z2, &a1, &b.w2, par);
        // out = act(u2 + x)
        let n2 = norm_residual_act_taped(&mut z2, &b.b2, b.bn2.as_ref(), Some(&x), self.activation);
        if let Some(t) = tape {
            *t = Some(BlockTape { x, a1, n1, n2 });
        }
        z2
    }

    /// [`Self::block_forward`] without a tape: batch norm, the residual and the activation in one
    /// pass over each product (the same operations in the same order per element, so the same values;
    /// fewer passes over n x w buffers, which bound the element-wise part of inference).
    fn block_forward_fused(&self, b: &HostBlock, x: Batch, par: Par) -> Batch {
        let mut z1 = Batch::zeros(x.n, x.w);
        let mut z2 = Batch::zeros(x.n, x.w);
        self.block_forward_into(b, &x, &mut z1, &mut z2, par);
        z2
    }

    /// [`Self::block_forward_fused`] into given buffers (`z2` receives the block's output; `z1` is
    /// scratch), every element overwritten.
    fn block_forward_into(
        &self,
        b: &HostBlock,
        x: &Batch,
        z1: &mut Batch,
        z2: &mut Batch,
        par: Par,
    ) {
        product_into(z1, x, &b.w1, par);
        norm_residual_act(z1, &b.b1, b.bn1.as_ref(), None, self.activation);
        product_into(z2, z1, &b.w2, par);
        norm_residual_act(z2, &b.b2, b.bn2.as_ref(), Some(x), self.activation);
    }

    /// Gradients of the parameters and of the input for the output gradient `g_out` (dL/dF) of the
    /// taped pass; parameter gradients are added to `grads`.
    pub fn backward(
        &self,
        tape: Tape,
        g_out: &Batch,
        grads: &mut HostGrads,
    ) -> Result<Batch, FmNetError> {
        Ok(self
            .backward_to(tape, g_out, grads, true)?
            .expect("the input gradient was asked for"))
    }

    /// [`HostNet::backward`] without the gradient of the input (the training step's: the
    /// descriptors are not trained), which saves the first block's last product.
    pub fn backward_params(
        &self,
        tape: Tape,
        g_out: &Batch,
        grads: &mut HostGrads,
    ) -> Result<(), FmNetError> {
        self.backward_to(tape, g_out, grads, false).map(|_| ())
    }

    fn backward_to(
        &self,
        tape: Tape,
        g_out: &Batch,
        grads: &mut HostGrads,
        input_gradient: bool,
    ) -> Result<Option<Batch>, FmNetError> {
        let out = &tape.out;
        if g_out.n != out.n || g_out.w != out.w {
            return Err(FmNetError::Dimension(format!(
                "output gradient is {}x{}, the output {}x{}",
                g_out.n, g_out.w, out.n, out.w
            )));
        }
        let mut g = Some(g_out.clone());
        // the activation's output of the block above is the block's `out`
        let mut outs: Vec<&Batch> = tape.blocks.iter().skip(1).map(|t| &t.x).collect();
        outs.push(out);
        for (i, ((b, t), (gb, out))) in self
            .blocks
            .iter()
            .zip(&tape.blocks)
            .zip(grads.blocks.iter_mut().zip(outs))
            .enumerate()
            .rev()
        {
            let g_out = g
                .take()
                .expect("each block above returned its input gradient");
            g = self.block_backward(b, t, out, g_out, gb, i > 0 || input_gradient);
        }
        Ok(g)
    }

    /// One block's backward pass: `g` holds dL/d(out) and becomes dL/dz2; the input gradient
    /// when `input_gradient`.
    fn block_backward(
        &self,
        b: &HostBlock,
        t: &BlockTape,
        out: &Batch,
        mut g: Batch,
        gb: &mut HostBlock,
        input_gradient: bool,
    ) -> Option<Batch> {
        let w = self.width;
        // g_s = g_out * act'(s) (kept for the residual), g_z2 = BN2's backward of it, b2's gradient
        let mut g_s = input_gradient.then(|| Batch::zeros(g.n, w));
        let bn2 = BnTape::of(&b.bn2, &t.n2, &mut gb.bn2);
        act_norm_backward(&mut g, out, self.activation, bn2, &mut gb.b2, g_s.as_mut());
        let g_z2 = g;
        // W2; g_a1 = g_z2 W2^T
        weight_grad(&mut gb.w2, &t.a1, &g_z2);
        let mut g_a1 = Batch::zeros(g_z2.n, w);
        matmul(
            g_a1.as_mut(),
            Accum::Replace,
            g_z2.as_ref(),
            MatRef::from_column_major_slice(&b.w2, w, w),
            1.0f32,
            Par::rayon(0),
        );
        let bn1 = BnTape::of(&b.bn1, &t.n1, &mut gb.bn1);
        act_norm_backward(&mut g_a1, &t.a1, self.activation, bn1, &mut gb.b1, None);
        let g_z1 = g_a1;
        weight_grad(&mut gb.w1, &t.x, &g_z1);
        // g_x = g_z1 W1^T + g_s (the residual)
        let mut g_x = g_s?;
        matmul(
            g_x.as_mut(),
            Accum::Add,
            g_z1.as_ref(),
            MatRef::from_column_major_slice(&b.w1, w, w),
            1.0f32,
            Par::rayon(0),
        );
        Some(g_x)
    }

    /// Zero gradients in this network's layout.
    pub fn zero_grads(&self) -> HostGrads {
        let z = |v: &Vec<f32>| vec![0.0; v.len()];
        HostGrads {
            blocks: self
                .blocks
                .iter()
                .map(|b| HostBlock {
                    w1: z(&b.w1),
                    b1: z(&b.b1),
                    w2: z(&b.w2),
                    b2: z(&b.b2),
                    bn1: b.bn1.as_ref().map(|n| HostBn {
                        gamma: z(&n.gamma),
                        beta: z(&n.beta),
                    }),
                    bn2: b.bn2.as_ref().map(|n| HostBn {
                        gamma: z(&n.gamma),
                        beta: z(&n.beta),
                    }),
                })
                .collect(),
        }
    }
}

impl HostGrads {
    /// The gradients as burn's [`GradientsParams`], keyed by the parameter ids of `net` (the network
    /// these gradients were computed for), on `device` (the plain device under the autodiff one).
    pub fn to_params(&self, net: &FmNet, device: &Device) -> GradientsParams {
        let mut gp = GradientsParams::new();
        let w = |v: &Vec<f32>| (v.len() as f64).sqrt() as usize;
        let reg2 = |gp: &mut GradientsParams, id: ParamId, v: &Vec<f32>| {
            let d = w(v);
            gp.register(
                id,
                Tensor::<2>::from_data(TensorData::new(v.clone(), [d, d]), device),
            );
        };
        let reg1 = |gp: &mut GradientsParams, id: ParamId, v: &Vec<f32>| {
            gp.register(
                id,
                Tensor::<1>::from_data(TensorData::new(v.clone(), [v.len()]), device),
            );
        };
        for (b, g) in net.blocks.iter().zip(&self.blocks) {
            reg2(&mut gp, b.lin1.weight.id, &g.w1);
            reg2(&mut gp, b.lin2.weight.id, &g.w2);
            if let Some(p) = &b.lin1.bias {
                reg1(&mut gp, p.id, &g.b1);
            }
            if let Some(p) = &b.lin2.bias {
                reg1(&mut gp, p.id, &g.b2);
            }
            for (bn, gbn) in [(&b.bn1, &g.bn1), (&b.bn2, &g.bn2)] {
                if let (Some(bn), Some(gbn)) = (bn, gbn) {
                    reg1(&mut gp, bn.gamma.id, &gbn.gamma);
                    reg1(&mut gp, bn.beta.id, &gbn.beta);
                }
            }
        }
        gp
    }
}

/// `y = x W` (no bias; x's shape, every element overwritten). Overwriting rather than
/// accumulating onto a bias-filled `y` saves two trips through memory per product.
fn product_into(y: &mut Batch, x: &Batch, w_rows: &[f32], par: Par) {
    let d = x.w;
    debug_assert!(y.n == x.n && y.w == d);
    // W row-major d_in x d_out = (W^T) column-major; its transpose is W.
    let w = MatRef::from_column_major_slice(w_rows, d, d).transpose();
    matmul(y.as_mut(), Accum::Replace, x.as_ref(), w, 1.0f32, par);
}

/// `g_W += x^T g_z` (d_in x d_out), into the row-major layout of W.
fn weight_grad(gw_rows: &mut [f32], x: &Batch, g_z: &Batch) {
    let d = x.w;
    // row-major d_in x d_out = column-major (d_out x d_in) = (g_z^T x): write that product.
    let gw = MatMut::from_column_major_slice_mut(gw_rows, d, d);
    matmul(
        gw,
        Accum::Add,
        g_z.as_ref().transpose(),
        x.as_ref(),
        1.0f32,
        Par::rayon(0),
    );
}

/// Batch norm's statistics of one feature (column): `(mean, 1/sqrt(var + eps))`, biased variance,
/// both sums in f64 (two passes over the column: the mean first, then the squared deviations).
/// Inlined into its callers so that it takes their target features.
#[inline(always)]
fn column_stats(col: &[f32]) -> (f32, f32) {
    let nf = col.len() as f64;
    let mean = lane_sum(col, |v| v as f64) / nf;
    let var = lane_sum(col, |v| (v as f64 - mean) * (v as f64 - mean)) / nf;
    (mean as f32, (1.0 / (var + BN_EPS).sqrt()) as f32)
}

/// In place, per element: `act(bn(z + bias) [+ residual])`, with `bn` skipped when None. One column
/// at a time, its bias, its statistics and then its update, so that the column is still in cache for the update
/// (a pass for the statistics over the whole batch first cost another trip through memory).
fn norm_residual_act(
    z: &mut Batch,
    bias: &[f32],
    bn: Option<&HostBn>,
    residual: Option<&Batch>,
    a: Activation,
) {
    let n = z.n;
    z.v.par_chunks_mut(n).enumerate().for_each(|(j, col)| {
        let res = residual.map(|r| &r.v[j * n..(j + 1) * n]);
        let gb = bn.map(|bn| (bn.gamma[j], bn.beta[j]));
        column_norm_residual_act(col, bias[j], gb, res, a, None);
    });
}

/// [`norm_residual_act`] for the training step's forward pass: the same values, and with batch
/// norm its `z_hat` and `1 / sqrt(var + eps)` per feature for the backward pass, written in the
/// same pass over each column.
fn norm_residual_act_taped(
    z: &mut Batch,
    bias: &[f32],
    bn: Option<&HostBn>,
    residual: Option<&Batch>,
    a: Activation,
) -> Option<(Batch, Vec<f32>)> {
    let Some(bn) = bn else {
        norm_residual_act(z, bias, None, residual, a);
        return None;
    };
    let n = z.n;
    let mut xhat = Batch::zeros(n, z.w);
    let istd: Vec<f32> =
        z.v.par_chunks_mut(n)
            .zip(xhat.v.par_chunks_mut(n))
            .enumerate()
            .map(|(j, (col, xh))| {
                let res = residual.map(|r| &r.v[j * n..(j + 1) * n]);
                let gb = Some((bn.gamma[j], bn.beta[j]));
                column_norm_residual_act(col, bias[j], gb, res, a, Some(xh))
            })
            .collect();
    Some((xhat, istd))
}

/// One column of [`norm_residual_act`]: the bias, batch norm's statistics (when `gb`, its gamma
/// and beta, is given) and the fused update. The same code compiled for AVX-512, AVX2 and the
/// portable baseline, chosen at run time: per element the same operations in the same order, so
/// the same values whichever runs (no contraction into FMA; the statistics' eight partial sums
/// keep their order). WHY the wider builds: the baseline build's SSE2 loops run at a quarter of
/// the width, and on a thread whose vector registers a faer product left dirty (`simd_state`)
/// every legacy-SSE instruction waits on the full register; VEX and EVEX code does not.
#[multiversion::multiversion(targets("x86_64+avx512f", "x86_64+avx2"))]
fn column_norm_residual_act(
    col: &mut [f32],
    bias: f32,
    gb: Option<(f32, f32)>,
    res: Option<&[f32]>,
    a: Activation,
    xhat: Option<&mut [f32]>,
) -> f32 {
    column_norm_residual_act_portable(col, bias, gb, res, a, xhat)
}

/// Returns batch norm's `1 / sqrt(var + eps)` (1 without it); with `xhat`, also writes the
/// normalised column `(z - mean) / sqrt(var + eps)` there (the training step's tape).
#[inline(always)]
fn column_norm_residual_act_portable(
    col: &mut [f32],
    bias: f32,
    gb: Option<(f32, f32)>,
    res: Option<&[f32]>,
    a: Activation,
    xhat: Option<&mut [f32]>,
) -> f32 {
    #[inline(always)]
    fn act(x: f32, a: Activation) -> f32 {
        match a {
            Activation::Elu => x.max(0.0) + exp_nonpositive(x.min(0.0)) - 1.0,
            Activation::Relu => x.max(0.0),
        }
    }
    for v in col.iter_mut() {
        *v += bias;
    }
    let aff = gb.map(|(g, b)| {
        let (m, s) = column_stats(col);
        [m, s, g, b]
    });
    // each case its own loop, so that none branches per element
    match (aff, res, xhat) {
        (Some([m, s, g, b]), Some(r), Some(xh)) => {
            for ((v, r), x) in col.iter_mut().zip(r).zip(xh.iter_mut()) {
                *x = (*v - m) * s;
                *v = act(*x * g + b + *r, a);
            }
        }
        (Some([m, s, g, b]), None, Some(xh)) => {
            for (v, x) in col.iter_mut().zip(xh.iter_mut()) {
                *x = (*v - m) * s;
                *v = act(*x * g + b, a);
            }
        }
        (Some([m, s, g, b]), Some(r), None) => {
            for (v, r) in col.iter_mut().zip(r) {
                *v = act(((*v - m) * s) * g + b + *r, a);
            }
        }
        (Some([m, s, g, b]), None, None) => {
            for v in col.iter_mut() {
                *v = act(((*v - m) * s) * g + b, a);
            }
        }
        (None, Some(r), _) => {
            for (v, r) in col.iter_mut().zip(r) {
                *v = act(*v + *r, a);
            }
        }
        (None, None, _) => {
            for v in col.iter_mut() {
                *v = act(*v, a);
            }
        }
    }
    aff.map_or(1.0, |[_, s, _, _]| s)
}

/// What the backward pass of one batch normalisation reads (its parameters and tape) and where its
/// parameter gradients go.
struct BnTape<'a> {
    bn: &'a HostBn,
    xhat: &'a Batch,
    istd: &'a [f32],
    grads: &'a mut HostBn,
}

impl<'a> BnTape<'a> {
    /// One batch normalisation's parameters, tape and gradients, where the block has one.
    fn of(
        bn: &'a Option<HostBn>,
        tape: &'a Option<(Batch, Vec<f32>)>,
        grads: &'a mut Option<HostBn>,
    ) -> Option<Self> {
        let (bn, (xhat, istd)) = bn.as_ref().zip(tape.as_ref())?;
        Some(BnTape {
            bn,
            xhat,
            istd,
            grads: grads.as_mut().expect("gradients have the net's layout"),
        })
    }
}

/// The backward pass of `act(bn(z + bias) [+ residual])` in one pass over each column (the
/// training step's; the separate passes it replaces cost as much as a third of the network's
/// backward pass): `g` holds dL/d(act's output) and becomes dL/dz; `y` is act's output. With
/// `act_grad`, dL/d(act's input) is copied there (the residual's gradient). Adds the bias's and
/// batch norm's parameter gradients: `g *= act'` (from act's output: ELU' = y + 1 below 0),
/// then batch norm's backward pass ([`batch_norm_backward_column`]), then the bias's column sums.
fn act_norm_backward(
    g: &mut Batch,
    y: &Batch,
    a: Activation,
    bn: Option<BnTape<'_>>,
    g_bias: &mut [f32],
    act_grad: Option<&mut Batch>,
) {
    let n = g.n;
    let (bn, mut bn_grads) = match bn {
        Some(t) => (Some((t.bn, t.xhat, t.istd)), Some(t.grads)),
        None => (None, None),
    };
    let mut copies: Vec<Option<&mut [f32]>> = match act_grad {
        Some(c) => c.v.chunks_mut(n).map(Some).collect(),
        None => (0..g.w).map(|_| None).collect(),
    };
    let sums: Vec<(f64, f64, f64)> = g
        .v
        .par_chunks_mut(n)
        .zip(y.v.par_chunks(n))
        .zip(copies.par_iter_mut())
        .enumerate()
        .map(|(j, ((gc, yc), copy))| {
            let bn = bn.map(|(bn, xhat, istd)| (&xhat.v[j * n..(j + 1) * n], istd[j], bn.gamma[j]));
            act_norm_backward_column(gc, yc, a, bn, copy.as_deref_mut())
        })
        .collect();
    for (j, (sg, sgx, sb)) in sums.into_iter().enumerate() {
        if let Some(gbn) = bn_grads.as_mut() {
            gbn.beta[j] += sg as f32;
            gbn.gamma[j] += sgx as f32;
        }
        g_bias[j] += sb as f32;
    }
}

/// One column of [`act_norm_backward`]: `bn` is the column's `(z_hat, 1 / sqrt(var + eps),
/// gamma)`; returns the sums for beta's, gamma's and the bias's gradients. The same code
/// compiled for AVX-512, AVX2 and the baseline, chosen at run time (see
/// [`column_norm_residual_act`]: legacy SSE after a faer product waits on the dirty upper
/// halves of the registers, which made these passes a third of the backward pass).
#[multiversion::multiversion(targets("x86_64+avx512f", "x86_64+avx2"))]
fn act_norm_backward_column(
    gc: &mut [f32],
    yc: &[f32],
    a: Activation,
    bn: Option<(&[f32], f32, f32)>,
    copy: Option<&mut [f32]>,
) -> (f64, f64, f64) {
    act_norm_backward_column_portable(gc, yc, a, bn, copy)
}

#[inline(always)]
fn act_norm_backward_column_portable(
    gc: &mut [f32],
    yc: &[f32],
    a: Activation,
    bn: Option<(&[f32], f32, f32)>,
    copy: Option<&mut [f32]>,
) -> (f64, f64, f64) {
    activation_backward_column(gc, yc, a);
    if let Some(c) = copy {
        c.copy_from_slice(gc);
    }
    let (sg, sgx) = match bn {
        Some((xc, istd, gamma)) => batch_norm_backward_column(gc, xc, istd, gamma),
        None => (0.0, 0.0),
    };
    (sg, sgx, lane_sum(gc, |v| v as f64))
}

/// Batch norm's backward pass over one column in place (`g` holds dL/dy, becomes dL/dz):
/// `dz = istd / n (n g_hat - sum g_hat - z_hat sum(g_hat z_hat))` with `g_hat = gamma g`;
/// returns `(sum g, sum g z_hat)`, the gradients of beta and gamma.
#[inline(always)]
fn batch_norm_backward_column(gc: &mut [f32], xc: &[f32], istd: f32, gamma: f32) -> (f64, f64) {
    let n = gc.len() as f64;
    let sg = lane_sum(gc, |v| v as f64);
    let sgx = lane_dot(gc, xc);
    // with g_hat = gamma g: sum g_hat = gamma sg, sum g_hat xhat = gamma sgx
    let gam = gamma as f64;
    let (a, c) = (gam * sg / n, gam * sgx / n);
    let s = istd as f64;
    for (gv, xv) in gc.iter_mut().zip(xc) {
        *gv = (s * (gam * *gv as f64 - a - *xv as f64 * c)) as f32;
    }
    (sg, sgx)
}

/// `g *= act'(s)` from the activation's output `y = act(s)`: ELU' is 1 for s > 0 and
/// exp(s) = y + 1 otherwise; ReLU' is 1 for y > 0, else 0.
#[inline(always)]
fn activation_backward_column(gc: &mut [f32], yc: &[f32], a: Activation) {
    match a {
        Activation::Elu => {
            for (g, &y) in gc.iter_mut().zip(yc) {
                *g *= if y > 0.0 { 1.0 } else { y + 1.0 };
            }
        }
        Activation::Relu => {
            for (g, &y) in gc.iter_mut().zip(yc) {
                *g = if y > 0.0 { *g } else { 0.0 };
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    use crate::fmnet::tensor::tensor_values;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// The element-wise pass gives the same bits from each of its builds (AVX-512, AVX2, the
    /// portable baseline), for every case of batch norm, residual and activation, on a column whose
    /// length is not a multiple of any vector width and whose values reach ELU's clamp: a build that
    /// contracted into FMA, reordered the statistics' sums or vectorised `exp` differently fails it.
    /// The portable column kernels compiled with each wider target's features, as `multiversion`
    /// compiles them for the dispatcher, to compare their bits with the baseline build's.
    #[cfg(target_arch = "x86_64")]
    mod builds {
        use super::super::{
            act_norm_backward_column_portable, column_norm_residual_act_portable, Activation,
        };

        macro_rules! build {
            ($feature:literal, $name:ident = $portable:ident($($arg:ident: $ty:ty),*) -> $ret:ty) => {
                #[target_feature(enable = $feature)]
                pub unsafe fn $name($($arg: $ty),*) -> $ret {
                    $portable($($arg),*)
                }
            };
        }
        build!("avx2", column_norm_residual_act_avx2 = column_norm_residual_act_portable(
            col: &mut [f32], bias: f32, gb: Option<(f32, f32)>, res: Option<&[f32]>, a: Activation,
            xhat: Option<&mut [f32]>) -> f32);
        build!("avx512f", column_norm_residual_act_avx512 = column_norm_residual_act_portable(
            col: &mut [f32], bias: f32, gb: Option<(f32, f32)>, res: Option<&[f32]>, a: Activation,
            xhat: Option<&mut [f32]>) -> f32);
        build!("avx2", act_norm_backward_column_avx2 = act_norm_backward_column_portable(
            gc: &mut [f32], yc: &[f32], a: Activation, bn: Option<(&[f32], f32, f32)>,
            copy: Option<&mut [f32]>) -> (f64, f64, f64));
        build!("avx512f", act_norm_backward_column_avx512 = act_norm_backward_column_portable(
            gc: &mut [f32], yc: &[f32], a: Activation, bn: Option<(&[f32], f32, f32)>,
            copy: Option<&mut [f32]>) -> (f64, f64, f64));
    }
    #[cfg(target_arch = "x86_64")]
    use builds::*;

    #[test]
    fn element_wise_pass_is_the_same_in_every_build() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let n = 1237;
        let col: Vec<f32> = (0..n)
            .map(|i| match i % 97 {
                0 => -200.0,
                1 => 0.0,
                _ => rng.random_range(-6.0f32..6.0),
            })
            .collect();
        let res: Vec<f32> = (0..n).map(|_| rng.random_range(-2.0f32..2.0)).collect();
        for a in [Activation::Elu, Activation::Relu] {
            for gb in [None, Some((1.3f32, -0.2f32))] {
                for r in [None, Some(&res[..])] {
                    let mut want = col.clone();
                    column_norm_residual_act_portable(&mut want, 0.37, gb, r, a, None);
                    let mut builds = 0;
                    #[cfg(target_arch = "x86_64")]
                    {
                        if std::arch::is_x86_feature_detected!("avx2") {
                            let mut got = col.clone();
                            // SAFETY: AVX2 checked just above.
                            unsafe {
                                column_norm_residual_act_avx2(&mut got, 0.37, gb, r, a, None)
                            };
                            assert_eq!(got, want, "avx2 {a:?} {gb:?} {}", r.is_some());
                            builds += 1;
                        }
                        if std::arch::is_x86_feature_detected!("avx512f") {
                            let mut got = col.clone();
                            // SAFETY: AVX-512F checked just above.
                            unsafe {
                                column_norm_residual_act_avx512(&mut got, 0.37, gb, r, a, None)
                            };
                            assert_eq!(got, want, "avx512 {a:?} {gb:?} {}", r.is_some());
                            builds += 1;
                        }
                    }
                    // the dispatcher gives the same bits as well
                    let mut got = col.clone();
                    column_norm_residual_act(&mut got, 0.37, gb, r, a, None);
                    assert_eq!(got, want);
                    println!(
                        "{a:?} bn {} residual {}: {builds} wider builds checked",
                        gb.is_some(),
                        r.is_some()
                    );
                }
            }
        }
    }

    /// The backward pass's column kernel gives the same bits (gradient, copy and sums) from each
    /// of its builds, with and without batch norm, for both activations.
    #[test]
    #[allow(
        clippy::type_complexity,
        reason = "a table of kernels by build, in a test"
    )]
    fn backward_column_pass_is_the_same_in_every_build() {
        let mut rng = ChaCha8Rng::seed_from_u64(13);
        let n = 1237;
        let g: Vec<f32> = (0..n).map(|_| rng.random_range(-2.0f32..2.0)).collect();
        // act's outputs: ELU's reach -1, some exactly 0
        let y: Vec<f32> = (0..n)
            .map(|i| {
                if i % 89 == 0 {
                    0.0
                } else {
                    rng.random_range(-0.99f32..3.0)
                }
            })
            .collect();
        let xhat: Vec<f32> = (0..n).map(|_| rng.random_range(-3.0f32..3.0)).collect();
        for a in [Activation::Elu, Activation::Relu] {
            for bn in [None, Some((&xhat[..], 0.7f32, 1.3f32))] {
                let run = |f: &dyn Fn(&mut [f32], &mut [f32]) -> (f64, f64, f64)| {
                    let (mut gc, mut copy) = (g.clone(), vec![0f32; n]);
                    let sums = f(&mut gc, &mut copy);
                    (gc, copy, sums)
                };
                let want = run(&|gc, c| act_norm_backward_column_portable(gc, &y, a, bn, Some(c)));
                assert!(want.0.iter().any(|v| *v != 0.0));
                #[cfg(target_arch = "x86_64")]
                {
                    if std::arch::is_x86_feature_detected!("avx2") {
                        // SAFETY: AVX2 checked just above.
                        let got = run(&|gc, c| unsafe {
                            act_norm_backward_column_avx2(gc, &y, a, bn, Some(c))
                        });
                        assert_eq!(got, want, "avx2 {a:?} bn {}", bn.is_some());
                    }
                    if std::arch::is_x86_feature_detected!("avx512f") {
                        // SAFETY: AVX-512F checked just above.
                        let got = run(&|gc, c| unsafe {
                            act_norm_backward_column_avx512(gc, &y, a, bn, Some(c))
                        });
                        assert_eq!(got, want, "avx512 {a:?} bn {}", bn.is_some());
                    }
                }
                let got = run(&|gc, c| act_norm_backward_column(gc, &y, a, bn, Some(c)));
                assert_eq!(got, want);
            }
        }
    }

    /// The training step's form of the pass, which also writes batch norm's normalised column
    /// (the tape), gives the same output bits as the inference form, and the tape is
    /// `(z + bias - mean) / sqrt(var + eps)` with the statistics of `z + bias`.
    #[test]
    fn taped_element_wise_pass_gives_the_same_values_and_the_normalised_column() {
        let mut rng = ChaCha8Rng::seed_from_u64(12);
        let n = 1001;
        let col: Vec<f32> = (0..n).map(|_| rng.random_range(-4.0f32..4.0)).collect();
        let res: Vec<f32> = (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect();
        for a in [Activation::Elu, Activation::Relu] {
            for r in [None, Some(&res[..])] {
                let gb = Some((0.8f32, 0.1f32));
                let mut want = col.clone();
                let s_plain = column_norm_residual_act(&mut want, 0.37, gb, r, a, None);
                let mut got = col.clone();
                let mut xhat = vec![f32::NAN; n];
                let s = column_norm_residual_act(&mut got, 0.37, gb, r, a, Some(&mut xhat));
                assert_eq!(got, want, "{a:?} residual {}", r.is_some());
                assert_eq!(s, s_plain);
                let shifted: Vec<f64> = col.iter().map(|&v| (v + 0.37) as f64).collect();
                let mean = shifted.iter().sum::<f64>() / n as f64;
                let var = shifted.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n as f64;
                assert!((s as f64 - 1.0 / (var + BN_EPS).sqrt()).abs() < 1e-6);
                for (x, v) in xhat.iter().zip(&shifted) {
                    assert!(
                        (*x as f64 - (v - mean) * s as f64).abs() < 1e-5,
                        "{x} vs {v}"
                    );
                }
            }
        }
    }

    /// A network with random weights, biases and batch-norm parameters (none at their defaults).
    fn random_net(cfg: &FmNetConfig, device: &Device, seed: u64) -> FmNet {
        random_net_scaled(cfg, device, seed, 0.4)
    }

    /// [`random_net`] with weights uniform in +-`wscale`.
    fn random_net_scaled(cfg: &FmNetConfig, device: &Device, seed: u64, wscale: f32) -> FmNet {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let w = cfg.width;
        let mut r = |n: usize, c: f32, s: f32| -> Vec<f32> {
            (0..n)
                .map(|_| c + s * rng.random_range(-1.0f32..1.0))
                .collect()
        };
        let weights: Vec<Vec<f32>> = (0..2 * cfg.blocks).map(|_| r(w * w, 0.0, wscale)).collect();
        let rest: Vec<[Vec<f32>; 6]> = (0..cfg.blocks)
            .map(|_| {
                [
                    r(w, 0.0, 0.3),
                    r(w, 0.0, 0.3),
                    r(w, 1.0, 0.5),
                    r(w, 0.0, 0.5),
                    r(w, 1.0, 0.5),
                    r(w, 0.0, 0.5),
                ]
            })
            .collect();
        FmNet::from_parts(cfg, &weights, Some(&rest), device)
    }

    fn configs() -> Vec<FmNetConfig> {
        let base = FmNetConfig {
            width: 24,
            blocks: 3,
            ..Default::default()
        };
        vec![
            base.clone(),
            FmNetConfig {
                batch_norm: true,
                ..base.clone()
            },
            FmNetConfig {
                batch_norm: true,
                activation: Activation::Relu,
                ..base
            },
        ]
    }

    fn norm(a: &[f32]) -> f64 {
        a.iter().map(|v| (*v as f64).powi(2)).sum::<f64>().sqrt()
    }

    fn rel_err(a: &[f32], b: &[f32]) -> f64 {
        assert_eq!(a.len(), b.len());
        let num: f64 = a.iter().zip(b).map(|(x, y)| ((x - y) as f64).powi(2)).sum();
        let den: f64 = b.iter().map(|y| (*y as f64).powi(2)).sum();
        (num / den.max(1e-30)).sqrt()
    }

    /// The host forward pass computes burn's `FmNet::forward` (up to f32 rounding), with and without
    /// batch norm, for ELU and ReLU.
    #[test]
    fn host_forward_matches_burn() {
        let dev = Device::flex();
        let n = 150;
        for (c, cfg) in configs().iter().enumerate() {
            let net = random_net(cfg, &dev, c as u64);
            let mut rng = ChaCha8Rng::seed_from_u64(99);
            let x: Vec<f32> = (0..n * cfg.width)
                .map(|_| rng.random_range(-1.0f32..1.0))
                .collect();
            let want = tensor_values(&net.forward(
                Tensor::<2>::from_data(TensorData::new(x.clone(), [n, cfg.width]), &dev),
                cfg.activation,
            ));
            let host = HostNet::from_net(&net, cfg);
            let got = host.forward(&Batch::from_rows(&x, n, cfg.width)).unwrap();
            let e = rel_err(&got.to_rows(), &want);
            assert!(e < 1e-5, "config {c}: relative error {e}");
            // the fused inference pass computes the taped pass's values bit for bit
            let (taped, _) = host
                .forward_taped(&Batch::from_rows(&x, n, cfg.width))
                .unwrap();
            assert_eq!(got, taped, "config {c}: fused and taped forward differ");
            // and with sequential products (two shapes side by side in `correspond`)
            let seq = host
                .forward_par(&Batch::from_rows(&x, n, cfg.width), Par::Seq)
                .unwrap();
            assert_eq!(got, seq, "config {c}: sequential products differ");
            assert!(host.forward(&Batch::zeros(n, cfg.width + 1)).is_err());
        }
    }

    /// At the shipped width (352, where the products split their inner dimension into blocks) the
    /// fused inference pass still computes the taped pass's values bit for bit, with sequential or
    /// parallel products.
    #[test]
    fn fused_forward_equals_taped_at_full_width() {
        let dev = Device::flex();
        let n = 700;
        for bn in [false, true] {
            let cfg = FmNetConfig {
                width: 352,
                blocks: 2,
                batch_norm: bn,
                ..Default::default()
            };
            let net = random_net(&cfg, &dev, 5);
            let mut rng = ChaCha8Rng::seed_from_u64(3);
            let x: Vec<f32> = (0..n * cfg.width)
                .map(|_| rng.random_range(-1.0f32..1.0))
                .collect();
            let host = HostNet::from_net(&net, &cfg);
            let x = Batch::from_rows(&x, n, cfg.width);
            let (taped, _) = host.forward_taped(&x).unwrap();
            assert_eq!(host.forward(&x).unwrap(), taped, "batch norm {bn}");
            assert_eq!(
                host.forward_par(&x, Par::Seq).unwrap(),
                taped,
                "batch norm {bn}"
            );
        }
    }

    /// The network in f64 with the inputs of every product rounded to bf16: an independent
    /// reference for the bf16 passes (plain loops over the block's definition in `model`).
    fn bf16_reference(host: &HostNet, x: &[f32], n: usize) -> Vec<f32> {
        use crate::fmnet::bf16_product::round_to_bf16;
        let w = host.width;
        let r = |v: f64| round_to_bf16(v as f32) as f64;
        let act = |v: f64| match host.activation {
            Activation::Elu => {
                if v > 0.0 {
                    v
                } else {
                    v.exp_m1()
                }
            }
            Activation::Relu => v.max(0.0),
        };
        // row-major n x w
        let lin = |x: &[f64], wr: &[f32], b: &[f32], bn: Option<&HostBn>| -> Vec<f64> {
            let mut z = vec![0.0; n * w];
            for i in 0..n {
                for j in 0..w {
                    z[i * w + j] = (0..w)
                        .map(|k| r(x[i * w + k]) * r(wr[k * w + j] as f64))
                        .sum::<f64>()
                        + b[j] as f64;
                }
            }
            if let Some(bn) = bn {
                for j in 0..w {
                    let m = (0..n).map(|i| z[i * w + j]).sum::<f64>() / n as f64;
                    let var = (0..n).map(|i| (z[i * w + j] - m).powi(2)).sum::<f64>() / n as f64;
                    for i in 0..n {
                        z[i * w + j] = (z[i * w + j] - m) / (var + BN_EPS).sqrt()
                            * bn.gamma[j] as f64
                            + bn.beta[j] as f64;
                    }
                }
            }
            z
        };
        let mut h: Vec<f64> = x.iter().map(|&v| v as f64).collect();
        for b in &host.blocks {
            let a1: Vec<f64> = lin(&h, &b.w1, &b.b1, b.bn1.as_ref())
                .into_iter()
                .map(act)
                .collect();
            let u2 = lin(&a1, &b.w2, &b.b2, b.bn2.as_ref());
            h = u2.iter().zip(&h).map(|(u, x)| act(u + x)).collect();
        }
        h.iter().map(|&v| v as f32).collect()
    }

    /// The bf16 passes (the tiles' where this CPU has AMX, the dot products' where it has
    /// AVX512_BF16, and the rounding fallback always)
    /// compute the network with bf16-rounded product inputs: against an f64 reference of exactly
    /// that, at a width the tiles take (64) and a vertex count that is no multiple of their blocks;
    /// and they differ from the f32 pass by about bf16's rounding, no more and no less.
    #[test]
    fn bf16_forward_rounds_the_products_inputs_only() {
        let dev = Device::flex();
        let n = 517;
        for (c, base) in configs().iter().enumerate() {
            let cfg = FmNetConfig {
                width: 64,
                ..base.clone()
            };
            // weights of about unit gain (uniform, variance 1 / w), as Glorot's initialisation
            // and trained networks have: rounding differences then neither grow nor shrink
            let net = random_net_scaled(&cfg, &dev, 10 + c as u64, (3.0 / 64.0f32).sqrt());
            let mut rng = ChaCha8Rng::seed_from_u64(4);
            let x: Vec<f32> = (0..n * cfg.width)
                .map(|_| rng.random_range(-1.0f32..1.0))
                .collect();
            let host = HostNet::from_net(&net, &cfg);
            let want = bf16_reference(&host, &x, n);
            let f32_pass = host.forward_rows(&x, n, Par::Seq, Precision::F32).unwrap();
            let fallback = host.forward_bf16(&x, n, Par::Seq, Bf16Kernel::Rounded);
            let mut paths = vec![Bf16Kernel::Rounded];
            if Bf16Kernel::Dot.available() {
                paths.push(Bf16Kernel::Dot);
            }
            if host.uses_tiles() {
                paths.push(Bf16Kernel::Tiles);
            }
            for tiles in paths {
                for par in [Par::Seq, Par::rayon(0)] {
                    let got = host.forward_bf16(&x, n, par, tiles);
                    // Where a value lies within its f32 error of a bf16 rounding boundary the
                    // f32 passes and the f64 reference round it apart (one bf16 step, 0.4 %), and
                    // batch norm carries such steps on: measured 2e-5 (no batch norm) to 4e-4
                    // apart, against 4e-3 to 6e-3 between bf16 and f32.
                    let e = rel_err(&got.to_rows(), &want);
                    assert!(e < 1e-3, "config {c}, {tiles:?}: relative error {e}");
                    let d = rel_err(&got.v, &f32_pass.v);
                    assert!(
                        d > 2e-3 && d < 2e-2,
                        "config {c}, {tiles:?}: {d} from the f32 pass"
                    );
                    // the two bf16 paths: the same rounded products, summed in another order
                    let t = rel_err(&got.v, &fallback.v);
                    assert!(t < 1e-4, "config {c}, {tiles:?}: {t} from the fallback");
                }
            }
            let via = host.forward_rows(&x, n, Par::Seq, Precision::Bf16).unwrap();
            assert_eq!(via, host.forward_bf16(&x, n, Par::Seq, host.bf16_kernel()));
            assert!(host
                .forward_rows(&x[1..], n, Par::Seq, Precision::Bf16)
                .is_err());
        }
    }

    /// The host backward pass gives burn autodiff's gradients of `sum(F o R)` (so dL/dF = R) for
    /// every parameter and for the input.
    #[test]
    fn host_backward_matches_burn_autodiff() {
        let dev = Device::flex().autodiff();
        let n = 120;
        for (c, cfg) in configs().iter().enumerate() {
            let net = random_net(cfg, &dev, 10 + c as u64);
            let mut rng = ChaCha8Rng::seed_from_u64(7);
            let w = cfg.width;
            let x: Vec<f32> = (0..n * w).map(|_| rng.random_range(-1.0f32..1.0)).collect();
            let r: Vec<f32> = (0..n * w).map(|_| rng.random_range(-1.0f32..1.0)).collect();
            let xt =
                Tensor::<2>::from_data(TensorData::new(x.clone(), [n, w]), &dev).require_grad();
            let rt = Tensor::<2>::from_data(TensorData::new(r.clone(), [n, w]), &dev);
            let loss = (net.forward(xt.clone(), cfg.activation) * rt).sum();
            let mut g = loss.backward();
            let gx_want = tensor_values(&xt.grad(&g).unwrap());
            let want = GradientsParams::from_module(&mut g, &net);

            let host = HostNet::from_net(&net, cfg);
            let (_, tape) = host.forward_taped(&Batch::from_rows(&x, n, w)).unwrap();
            let mut grads = host.zero_grads();
            let gx = host
                .backward(tape, &Batch::from_rows(&r, n, w), &mut grads)
                .unwrap();
            let e = rel_err(&gx.to_rows(), &gx_want);
            assert!(e < 1e-4, "config {c}: input gradient relative error {e}");
            let got = grads.to_params(&net, &Device::flex());
            let mut checked = 0;
            for b in &net.blocks {
                let mut ids2 = vec![b.lin1.weight.id, b.lin2.weight.id];
                let mut ids1 = vec![];
                let biases = b.lin1.bias.iter().chain(&b.lin2.bias).map(|p| p.id);
                if cfg.batch_norm {
                    // a bias right before batch norm has gradient exactly 0 (the mean is removed):
                    // both sides must be rounding noise, tiny next to the gradient of W
                    let scale = norm(&tensor_values(&want.get::<2>(b.lin1.weight.id).unwrap()));
                    for id in biases {
                        let (a, w) = (got.get::<1>(id).unwrap(), want.get::<1>(id).unwrap());
                        let (na, nw) = (norm(&tensor_values(&a)), norm(&tensor_values(&w)));
                        assert!(
                            na < 1e-5 * scale && nw < 1e-5 * scale,
                            "config {c}: bias before BN: |host| {na}, |burn| {nw}, |dW| {scale}"
                        );
                        checked += 1;
                    }
                } else {
                    ids1.extend(biases);
                }
                for bn in [&b.bn1, &b.bn2].into_iter().flatten() {
                    ids1.extend([bn.gamma.id, bn.beta.id]);
                }
                for id in ids2.drain(..) {
                    let (a, b) = (got.get::<2>(id).unwrap(), want.get::<2>(id).unwrap());
                    let e = rel_err(&tensor_values(&a), &tensor_values(&b));
                    assert!(e < 1e-4, "config {c}: weight gradient relative error {e}");
                    checked += 1;
                }
                for id in ids1 {
                    let (a, b) = (got.get::<1>(id).unwrap(), want.get::<1>(id).unwrap());
                    let e = rel_err(&tensor_values(&a), &tensor_values(&b));
                    assert!(e < 1e-4, "config {c}: bias/BN gradient relative error {e}");
                    checked += 1;
                }
            }
            assert_eq!(
                checked,
                want.len(),
                "every parameter's gradient was compared"
            );
        }
    }

    #[test]
    fn batch_round_trips_rows() {
        let rows: Vec<f32> = (0..35).map(|i| i as f32).collect();
        let b = Batch::from_rows(&rows, 7, 5);
        assert_eq!(b.as_ref()[(2, 3)], rows[2 * 5 + 3]);
        assert_eq!(b.to_rows(), rows);
    }
}
