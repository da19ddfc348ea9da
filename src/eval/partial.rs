//! Evaluation on partial sources: the source of a pair is cut (`mesh::cut`), matched to the full
//! target, and judged against the ground truth composed through the cut's index map
//! (partial vertex -> original vertex -> ground-truth target vertex).

use crate::mesh::cut::{self, Cut, CutError};
use crate::mesh::TriMesh;

/// A deterministic seed vertex for a pair: the first 8 bytes of SHA-256(`name`) modulo the vertex
/// count, so every run cuts the same region and different pairs cut different regions.
pub fn seed_vertex(name: &str, n_vertices: usize) -> usize {
    let d = <sha2::Sha256 as sha2::Digest>::digest(name.as_bytes());
    let mut b = [0u8; 8];
    b.copy_from_slice(&d[..8]);
    (u64::from_le_bytes(b) % n_vertices.max(1) as u64) as usize
}

/// A geodesic-ball cut (`cut_geodesic_ball`) removing `fraction` of the area, with a seed vertex fixed
/// by `name`. A ball that severs a limb also loses the severed piece (only the largest piece is kept),
/// so the removed area can overshoot; then the next seeds (`name#1`, `name#2`, ... up to 31) are tried
/// and the first cut within `fraction + tolerance` is returned, or else the closest one. Returns the
/// cut and the seed vertex used.
pub fn cut_to_fraction(
    mesh: &TriMesh,
    name: &str,
    fraction: f64,
    tolerance: f64,
) -> Result<(Cut, usize), CutError> {
    let mut best: Option<(Cut, usize)> = None;
    for attempt in 0..32 {
        let seed = seed_vertex(&format!("{name}#{attempt}"), mesh.positions.len());
        let c = match cut::cut_geodesic_ball(mesh, seed, fraction) {
            Ok(c) => c,
            // a seed in no triangle: try the next one
            Err(CutError::IsolatedSeed(_)) => continue,
            Err(e) => return Err(e),
        };
        if c.removed_area_fraction <= fraction + tolerance {
            return Ok((c, seed));
        }
        if best
            .as_ref()
            .is_none_or(|(b, _)| c.removed_area_fraction < b.removed_area_fraction)
        {
            best = Some((c, seed));
        }
    }
    best.ok_or(CutError::NothingLeft)
}

/// Ground truth on the partial source. `sources[j]` (original source vertex) corresponds to
/// `targets[j]`; entries whose source vertex was cut away are dropped, the others are renumbered to
/// partial vertices. Returns (partial sources, targets, the kept positions j).
pub fn compose_truth(
    to_original: &[u32],
    n_original: usize,
    sources: &[u32],
    targets: &[u32],
) -> (Vec<u32>, Vec<u32>, Vec<usize>) {
    let mut to_partial = vec![u32::MAX; n_original];
    for (p, &o) in to_original.iter().enumerate() {
        if (o as usize) < n_original {
            to_partial[o as usize] = p as u32;
        }
    }
    let mut xs = Vec::new();
    let mut gt = Vec::new();
    let mut kept = Vec::new();
    for (j, (&s, &t)) in sources.iter().zip(targets).enumerate() {
        if let Some(&p) = to_partial.get(s as usize) {
            if p != u32::MAX {
                xs.push(p);
                gt.push(t);
                kept.push(j);
            }
        }
    }
    (xs, gt, kept)
}

/// For each partial vertex, whether it lies within `radius` (edge distance along the partial mesh)
/// of the cut.
pub fn near_cut(c: &Cut, radius: f64) -> Result<Vec<bool>, CutError> {
    if c.cut_boundary.is_empty() {
        return Ok(vec![false; c.mesh.positions.len()]);
    }
    let d = cut::edge_distances_from(&c.mesh, &c.cut_boundary)?;
    Ok(d.iter().map(|&x| x < radius).collect())
}

/// Means of `values` over the entries with `mask` true and false (None where a group is empty).
pub fn split_means(values: &[f64], mask: &[bool]) -> (Option<f64>, Option<f64>) {
    let (mut s, mut c) = ([0.0f64; 2], [0usize; 2]);
    for (&v, &m) in values.iter().zip(mask) {
        let g = if m { 0 } else { 1 };
        s[g] += v;
        c[g] += 1;
    }
    let mean = |g: usize| (c[g] > 0).then(|| s[g] / c[g] as f64);
    (mean(0), mean(1))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::generate;

    #[test]
    fn truth_is_composed_through_the_index_map() {
        // original 0..6; the partial keeps 4, 1, 5 (in that order)
        let to_original = [4u32, 1, 5];
        let sources = [0u32, 1, 2, 3, 4, 5];
        let targets = [10u32, 11, 12, 13, 14, 15];
        let (xs, gt, kept) = compose_truth(&to_original, 6, &sources, &targets);
        assert_eq!(xs, vec![1, 0, 2]);
        assert_eq!(gt, vec![11, 14, 15]);
        assert_eq!(kept, vec![1, 4, 5]);
        // on a real cut: the composed truth points at the same positions
        let m = generate::icosphere(3);
        let c = cut::cut_geodesic_ball(&m, 7, 0.3).unwrap();
        let all: Vec<u32> = (0..m.positions.len() as u32).collect();
        let (xs, gt, _) = compose_truth(&c.to_original, m.positions.len(), &all, &all);
        assert_eq!(xs.len(), c.mesh.positions.len());
        for (&x, &g) in xs.iter().zip(&gt) {
            assert_eq!(c.mesh.positions[x as usize], m.positions[g as usize]);
        }
    }

    #[test]
    fn near_cut_and_split_means() {
        let m = generate::icosphere(3);
        let c = cut::cut_geodesic_ball(&m, 0, 0.2).unwrap();
        let near = near_cut(&c, 0.3).unwrap();
        for &b in &c.cut_boundary {
            assert!(near[b as usize]);
        }
        // the point farthest from the removed cap is far from the cut
        assert!(near.iter().any(|&x| !x));
        let (a, b) = split_means(&[1.0, 2.0, 3.0], &[true, false, false]);
        assert_eq!((a, b), (Some(1.0), Some(2.5)));
        assert_eq!(split_means(&[1.0], &[true]), (Some(1.0), None));
        // on a sphere no ball severs anything: the first seed is used (the limb case is tested on
        // FAUST in tests/eval.rs)
        let (c, seed) = cut_to_fraction(&m, "sphere", 0.2, 0.02).unwrap();
        assert_eq!(seed, seed_vertex("sphere#0", m.positions.len()));
        assert!(c.removed_area_fraction >= 0.2 && c.removed_area_fraction <= 0.22);
        let s = seed_vertex("a -> b", 6890);
        assert_eq!(s, seed_vertex("a -> b", 6890));
        assert!(s < 6890);
        assert_ne!(s, seed_vertex("a -> c", 6890));
    }
}
