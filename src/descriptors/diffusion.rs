//! Heat-diffused descriptors: per-vertex descriptors smoothed by the truncated heat kernel,
//! `D_t = Phi_K exp(-t Lambda_K) Phi_K^T M D` (K eigenpairs, t on the unit-area shape), each row
//! blended with the raw descriptor and scaled to unit length.
//!
//! Why: FM-Net's residual blocks act on one vertex at a time, so all the spatial context the network
//! sees is SHOT's support. Diffusion is linear and intrinsic, so it keeps SHOT's handedness (the
//! descriptor of a mirrored shape is the sector-reversed one, before and after diffusion) while
//! summing it over a wider region. `eval --method descriptor-nn --descriptor-diffusion T,BETA`
//! measures how well diffused SHOT tells points apart on its own (docs/RESULTS.md "Heat-diffused SHOT").

use faer::{Mat, MatRef};

/// Diffusion time `t` (unit area) and blend `beta` of the diffused descriptor: each row is
/// `normalise((1 - beta) d + beta normalise(D_t d))`.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct DescriptorDiffusion {
    pub t: f64,
    pub beta: f64,
}

impl std::str::FromStr for DescriptorDiffusion {
    type Err = String;
    /// "T,BETA", with T >= 0 (unit area) and BETA in [0, 1].
    fn from_str(s: &str) -> Result<Self, String> {
        let bad = || format!("{s:?}: expected T,BETA with T >= 0 and BETA in [0, 1]");
        let (t, beta) = s.split_once(',').ok_or_else(bad)?;
        let (t, beta): (f64, f64) = (
            t.trim().parse().map_err(|_| bad())?,
            beta.trim().parse().map_err(|_| bad())?,
        );
        if !(t >= 0.0 && t.is_finite() && (0.0..=1.0).contains(&beta)) {
            return Err(bad());
        }
        Ok(Self { t, beta })
    }
}

/// Rows of `desc` (n x width, row-major) diffused and blended as [`DescriptorDiffusion`] says, with
/// the eigenpairs `evecs` (n x K, M-orthonormal), `evals` (K) and lumped `mass` (n).
pub fn diffuse_descriptors(
    evecs: MatRef<'_, f64>,
    evals: &[f64],
    mass: &[f64],
    desc: &[f32],
    width: usize,
    d: DescriptorDiffusion,
) -> Vec<f32> {
    let (n, k) = (evecs.nrows(), evecs.ncols().min(evals.len()));
    assert_eq!(desc.len(), n * width, "descriptor rows");
    assert_eq!(mass.len(), n, "mass");
    let phi = evecs.subcols(0, k);
    // A = exp(-t Lambda) Phi^T M D (k x width)
    let md = Mat::<f64>::from_fn(n, width, |i, j| mass[i] * desc[i * width + j] as f64);
    let mut a = phi.transpose() * &md;
    for (i, &l) in evals.iter().take(k).enumerate() {
        let s = (-d.t * l).exp();
        for j in 0..width {
            a[(i, j)] *= s;
        }
    }
    let smooth = phi * &a;
    let mut out = vec![0f32; n * width];
    let mut row = vec![0f64; width];
    for i in 0..n {
        let sn = (0..width)
            .map(|j| smooth[(i, j)].powi(2))
            .sum::<f64>()
            .sqrt();
        for (j, r) in row.iter_mut().enumerate() {
            let s = if sn > 0.0 { smooth[(i, j)] / sn } else { 0.0 };
            *r = (1.0 - d.beta) * desc[i * width + j] as f64 + d.beta * s;
        }
        let rn = row.iter().map(|v| v * v).sum::<f64>().sqrt();
        let scale = if rn > 0.0 { 1.0 / rn } else { 0.0 };
        for (j, r) in row.iter().enumerate() {
            out[i * width + j] = (r * scale) as f32;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// An M-orthonormal basis (n x k) whose first column is constant (eigenvalue 0), the others
    /// random, with masses `mass`.
    fn basis(n: usize, k: usize, mass: &[f64], rng: &mut ChaCha8Rng) -> Mat<f64> {
        let mut b = Mat::<f64>::from_fn(n, k, |_, j| {
            if j == 0 {
                1.0
            } else {
                rng.random::<f64>() - 0.5
            }
        });
        for j in 0..k {
            for p in 0..j {
                let d: f64 = (0..n).map(|i| mass[i] * b[(i, j)] * b[(i, p)]).sum();
                for i in 0..n {
                    b[(i, j)] -= d * b[(i, p)];
                }
            }
            let nn: f64 = (0..n)
                .map(|i| mass[i] * b[(i, j)].powi(2))
                .sum::<f64>()
                .sqrt();
            for i in 0..n {
                b[(i, j)] /= nn;
            }
        }
        b
    }

    struct Case {
        evecs: Mat<f64>,
        evals: Vec<f64>,
        mass: Vec<f64>,
        desc: Vec<f32>,
    }

    const W: usize = 6;

    fn case(seed: u64) -> Case {
        let (n, k) = (40, 8);
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mass: Vec<f64> = (0..n).map(|_| 0.5 + rng.random::<f64>()).collect();
        let evecs = basis(n, k, &mass, &mut rng);
        let evals: Vec<f64> = (0..k).map(|i| 10.0 * i as f64).collect();
        let mut desc: Vec<f32> = (0..n * W).map(|_| rng.random::<f32>()).collect();
        for r in desc.chunks_mut(W) {
            let s = r.iter().map(|v| v * v).sum::<f32>().sqrt();
            r.iter_mut().for_each(|v| *v /= s);
        }
        Case {
            evecs,
            evals,
            mass,
            desc,
        }
    }

    fn run(c: &Case, desc: &[f32], t: f64, beta: f64) -> Vec<f32> {
        diffuse_descriptors(
            c.evecs.as_ref(),
            &c.evals,
            &c.mass,
            desc,
            W,
            DescriptorDiffusion { t, beta },
        )
    }

    fn max_diff(a: &[f32], b: &[f32]) -> f32 {
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f32::max)
    }

    #[test]
    fn no_blend_gives_the_unit_descriptors_back() {
        let c = case(1);
        assert!(max_diff(&run(&c, &c.desc, 0.01, 0.0), &c.desc) < 1e-6);
    }

    #[test]
    fn a_constant_descriptor_stays_constant() {
        let c = case(2);
        let row = [0.1f32, 0.7, 0.0, 0.3, 0.2, 0.6];
        let desc: Vec<f32> = (0..c.mass.len()).flat_map(|_| row).collect();
        let s = row.iter().map(|v| v * v).sum::<f32>().sqrt();
        let unit: Vec<f32> = desc.iter().map(|v| v / s).collect();
        for (t, beta) in [(0.0, 1.0), (0.05, 1.0), (0.05, 0.5)] {
            assert!(
                max_diff(&run(&c, &desc, t, beta), &unit) < 1e-5,
                "t {t} beta {beta}"
            );
        }
    }

    #[test]
    fn long_diffusion_gives_the_area_weighted_mean() {
        let c = case(3);
        let n = c.mass.len();
        let area: f64 = c.mass.iter().sum();
        let mean: Vec<f64> = (0..W)
            .map(|j| {
                (0..n)
                    .map(|i| c.mass[i] * c.desc[i * W + j] as f64)
                    .sum::<f64>()
                    / area
            })
            .collect();
        let s = mean.iter().map(|v| v * v).sum::<f64>().sqrt();
        let out = run(&c, &c.desc, 100.0, 1.0);
        for r in out.chunks(W) {
            for (a, m) in r.iter().zip(&mean) {
                assert!((*a as f64 - m / s).abs() < 1e-5);
            }
        }
    }

    /// Diffusion acts on each descriptor entry alike, so reordering the entries (SHOT of a mirrored
    /// shape is SHOT with its azimuth sectors reversed) commutes with it: handedness is kept.
    #[test]
    fn commutes_with_reordering_the_entries_and_the_vertices() {
        let c = case(4);
        let n = c.mass.len();
        let rev =
            |d: &[f32]| -> Vec<f32> { d.chunks(W).flat_map(|r| r.iter().rev().copied()).collect() };
        let out = run(&c, &c.desc, 0.01, 0.6);
        assert!(max_diff(&run(&c, &rev(&c.desc), 0.01, 0.6), &rev(&out)) < 1e-6);
        // vertices in reverse order: rows of the basis, masses and descriptors alike
        let p: Vec<usize> = (0..n).rev().collect();
        let c2 = Case {
            evecs: Mat::from_fn(n, c.evecs.ncols(), |i, j| c.evecs[(p[i], j)]),
            evals: c.evals.clone(),
            mass: p.iter().map(|&i| c.mass[i]).collect(),
            desc: p
                .iter()
                .flat_map(|&i| c.desc[i * W..(i + 1) * W].to_vec())
                .collect(),
        };
        let out2 = run(&c2, &c2.desc, 0.01, 0.6);
        let permuted: Vec<f32> = p
            .iter()
            .flat_map(|&i| out[i * W..(i + 1) * W].to_vec())
            .collect();
        assert!(max_diff(&out2, &permuted) < 1e-6);
    }

    #[test]
    fn parses_t_and_beta() {
        assert_eq!(
            "0.001,0.5".parse::<DescriptorDiffusion>(),
            Ok(DescriptorDiffusion {
                t: 0.001,
                beta: 0.5
            })
        );
        for bad in ["", "0.1", "-1,0.5", "0.1,1.5", "x,0.5", "inf,0.5"] {
            assert!(bad.parse::<DescriptorDiffusion>().is_err(), "{bad}");
        }
    }
}
