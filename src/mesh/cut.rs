//! Partial shapes: cut a region out of a mesh and keep the index map partial vertex -> original vertex,
//! which is the ground truth of a partial-to-full correspondence.
//!
//! - `cut_geodesic_ball`: remove the faces nearest (along edges, Dijkstra) to a seed vertex until a given
//!   fraction of the area is gone: a missing limb or a hole, the usual model of partiality.
//! - `cut_disks`: several such balls, each a share of the area: holes.
//! - `cut_plane`: keep the faces whose centroid lies on the positive side of a plane.
//!
//! All end with the same clean-up, so that the result is a valid mesh for the pipeline: only the
//! largest edge-connected piece is kept, and a vertex where the kept faces meet in more than one fan
//! (a "bow-tie", which would make the pipeline choose the robust Laplacian) keeps only its largest fan.
//! It can only remove more area; `Cut::removed_area_fraction` is the fraction actually removed.
//! Every vertex of the result is an original vertex at the same position; unreferenced vertices are
//! dropped.

use super::TriMesh;
use crate::geometry::{norm, sub};
use std::collections::HashMap;

/// Why a cut could not be made.
#[derive(Debug, thiserror::Error, Clone, PartialEq)]
pub enum CutError {
    #[error("the mesh has no triangles")]
    NoTriangles,
    #[error("invalid mesh: {0}")]
    InvalidMesh(String),
    #[error("seed vertex {seed} is out of range (the mesh has {len} vertices)")]
    SeedOutOfRange { seed: usize, len: usize },
    #[error("seed vertex {0} is in no triangle")]
    IsolatedSeed(usize),
    #[error("the area fraction to remove must lie in [0, 1), got {0}")]
    BadFraction(f64),
    #[error("the plane point and normal must be finite and the normal non-zero")]
    BadPlane,
    #[error("no triangle is left after the cut")]
    NothingLeft,
}

/// A partial mesh and how it relates to the original.
#[derive(Clone, Debug)]
pub struct Cut {
    pub mesh: TriMesh,
    /// `to_original[i]` = the original vertex that partial vertex i is (the same position).
    pub to_original: Vec<u32>,
    /// 1 - area(partial) / area(original).
    pub removed_area_fraction: f64,
    /// Partial vertices on the cut: endpoints of boundary edges of the partial mesh that were interior
    /// edges of the original.
    pub cut_boundary: Vec<u32>,
}

fn face_area(p: &[[f64; 3]], f: &[u32; 3]) -> f64 {
    let (a, b, c) = (p[f[0] as usize], p[f[1] as usize], p[f[2] as usize]);
    let (u, v) = (sub(b, a), sub(c, a));
    0.5 * norm([
        u[1] * v[2] - u[2] * v[1],
        u[2] * v[0] - u[0] * v[2],
        u[0] * v[1] - u[1] * v[0],
    ])
}

fn validate(mesh: &TriMesh) -> Result<(), CutError> {
    if mesh.faces.is_empty() {
        return Err(CutError::NoTriangles);
    }
    let n = mesh.positions.len();
    if let Some(v) = mesh
        .positions
        .iter()
        .position(|p| p.iter().any(|c| !c.is_finite()))
    {
        return Err(CutError::InvalidMesh(format!(
            "vertex {v} has a non-finite coordinate"
        )));
    }
    if let Some(f) = mesh
        .faces
        .iter()
        .position(|f| f.iter().any(|&i| i as usize >= n))
    {
        return Err(CutError::InvalidMesh(format!(
            "face {f} has an out-of-range vertex index"
        )));
    }
    Ok(())
}

/// Shortest distance along mesh edges from the nearest of `sources` to every vertex (Dijkstra with
/// several sources; +infinity where unreachable). An upper bound of the geodesic distance, used here
/// to order faces and to tell vertices near a cut from far ones, where a few percent do not matter.
pub fn edge_distances_from(mesh: &TriMesh, sources: &[u32]) -> Result<Vec<f64>, CutError> {
    validate(mesh)?;
    let n = mesh.positions.len();
    if let Some(&s) = sources.iter().find(|&&s| s as usize >= n) {
        return Err(CutError::SeedOutOfRange {
            seed: s as usize,
            len: n,
        });
    }
    let sources: Vec<usize> = sources.iter().map(|&s| s as usize).collect();
    crate::geodesic::dijkstra_edge_distances_from(&mesh.positions, &mesh.faces, &sources)
        .map_err(|e| CutError::InvalidMesh(e.to_string()))
}

/// Disjoint sets of vertices; a set's root is its smallest member.
pub(super) struct UnionFind(Vec<u32>);
impl UnionFind {
    pub(super) fn new(n: usize) -> Self {
        UnionFind((0..n as u32).collect())
    }
    pub(super) fn find(&mut self, mut x: u32) -> u32 {
        while self.0[x as usize] != x {
            let p = self.0[self.0[x as usize] as usize];
            self.0[x as usize] = p;
            x = p;
        }
        x
    }
    pub(super) fn union(&mut self, a: u32, b: u32) {
        let (ra, rb) = (self.find(a), self.find(b));
        if ra != rb {
            self.0[ra.max(rb) as usize] = ra.min(rb);
        }
    }
}

fn edge_key(a: u32, b: u32) -> (u32, u32) {
    (a.min(b), a.max(b))
}

/// Keep only the largest (by area) piece of the kept faces connected through shared edges.
/// Returns whether anything was dropped.
fn keep_largest_piece(mesh: &TriMesh, area: &[f64], keep: &mut [bool]) -> bool {
    let mut uf = UnionFind::new(mesh.faces.len());
    let mut first: HashMap<(u32, u32), u32> = HashMap::new();
    for (fi, f) in mesh.faces.iter().enumerate() {
        if !keep[fi] {
            continue;
        }
        for e in 0..3 {
            match first.entry(edge_key(f[e], f[(e + 1) % 3])) {
                std::collections::hash_map::Entry::Occupied(o) => uf.union(*o.get(), fi as u32),
                std::collections::hash_map::Entry::Vacant(v) => {
                    v.insert(fi as u32);
                }
            }
        }
    }
    let mut piece_area: HashMap<u32, f64> = HashMap::new();
    for fi in 0..mesh.faces.len() {
        if keep[fi] {
            *piece_area.entry(uf.find(fi as u32)).or_default() += area[fi];
        }
    }
    if piece_area.len() <= 1 {
        return false;
    }
    // largest area; ties to the smallest root, for determinism
    let best = piece_area
        .iter()
        .max_by(|a, b| a.1.total_cmp(b.1).then(b.0.cmp(a.0)))
        .map(|(&r, _)| r)
        .unwrap();
    for fi in 0..mesh.faces.len() {
        if keep[fi] && uf.find(fi as u32) != best {
            keep[fi] = false;
        }
    }
    true
}

/// At every vertex where the kept faces form more than one fan (groups of faces around the vertex
/// connected through edges at the vertex), keep only the largest fan. Returns whether anything was
/// dropped.
fn keep_one_fan_per_vertex(mesh: &TriMesh, area: &[f64], keep: &mut [bool]) -> bool {
    let n = mesh.positions.len();
    let mut incident: Vec<Vec<u32>> = vec![Vec::new(); n];
    for (fi, f) in mesh.faces.iter().enumerate() {
        if keep[fi] {
            for &v in f {
                incident[v as usize].push(fi as u32);
            }
        }
    }
    let mut changed = false;
    for v in 0..n {
        let fs: Vec<u32> = incident[v]
            .iter()
            .copied()
            .filter(|&f| keep[f as usize])
            .collect();
        if fs.len() < 2 {
            continue;
        }
        let mut uf = UnionFind::new(fs.len());
        let mut by_neighbour: HashMap<u32, u32> = HashMap::new();
        for (li, &fi) in fs.iter().enumerate() {
            for &w in &mesh.faces[fi as usize] {
                if w as usize == v {
                    continue;
                }
                match by_neighbour.entry(w) {
                    std::collections::hash_map::Entry::Occupied(o) => uf.union(*o.get(), li as u32),
                    std::collections::hash_map::Entry::Vacant(e) => {
                        e.insert(li as u32);
                    }
                }
            }
        }
        let mut fan_area: HashMap<u32, f64> = HashMap::new();
        for (li, &fi) in fs.iter().enumerate() {
            *fan_area.entry(uf.find(li as u32)).or_default() += area[fi as usize];
        }
        if fan_area.len() <= 1 {
            continue;
        }
        let best = fan_area
            .iter()
            .max_by(|a, b| a.1.total_cmp(b.1).then(b.0.cmp(a.0)))
            .map(|(&r, _)| r)
            .unwrap();
        for (li, &fi) in fs.iter().enumerate() {
            if uf.find(li as u32) != best && keep[fi as usize] {
                keep[fi as usize] = false;
                changed = true;
            }
        }
    }
    changed
}

/// The clean-up shared by the cuts, then the compaction to the kept faces' vertices.
fn finish(mesh: &TriMesh, area: &[f64], mut keep: Vec<bool>) -> Result<Cut, CutError> {
    for _ in 0..100 {
        let a = keep_largest_piece(mesh, area, &mut keep);
        let b = keep_one_fan_per_vertex(mesh, area, &mut keep);
        if !a && !b {
            break;
        }
    }
    if !keep.iter().any(|&k| k) {
        return Err(CutError::NothingLeft);
    }
    let n = mesh.positions.len();
    let mut new_index = vec![u32::MAX; n];
    let mut to_original = Vec::new();
    let mut faces = Vec::new();
    for (fi, f) in mesh.faces.iter().enumerate() {
        if !keep[fi] {
            continue;
        }
        faces.push(f.map(|v| {
            if new_index[v as usize] == u32::MAX {
                new_index[v as usize] = to_original.len() as u32;
                to_original.push(v);
            }
            new_index[v as usize]
        }));
    }
    let positions: Vec<[f64; 3]> = to_original
        .iter()
        .map(|&v| mesh.positions[v as usize])
        .collect();
    let colors = mesh
        .colors
        .as_ref()
        .map(|c| to_original.iter().map(|&v| c[v as usize]).collect());
    let total: f64 = area.iter().sum();
    let kept: f64 = (0..mesh.faces.len())
        .filter(|&f| keep[f])
        .map(|f| area[f])
        .sum();
    // boundary edges of the partial mesh that were interior in the original
    let mut count_orig: HashMap<(u32, u32), u32> = HashMap::new();
    for f in &mesh.faces {
        for e in 0..3 {
            *count_orig
                .entry(edge_key(f[e], f[(e + 1) % 3]))
                .or_default() += 1;
        }
    }
    let mut count_part: HashMap<(u32, u32), u32> = HashMap::new();
    for f in &faces {
        for e in 0..3 {
            *count_part
                .entry(edge_key(f[e], f[(e + 1) % 3]))
                .or_default() += 1;
        }
    }
    let mut on_cut = vec![false; to_original.len()];
    for (&(a, b), &c) in &count_part {
        let orig = edge_key(to_original[a as usize], to_original[b as usize]);
        if c == 1 && count_orig.get(&orig).copied().unwrap_or(0) >= 2 {
            on_cut[a as usize] = true;
            on_cut[b as usize] = true;
        }
    }
    let cut_boundary = (0..on_cut.len() as u32)
        .filter(|&v| on_cut[v as usize])
        .collect();
    Ok(Cut {
        mesh: TriMesh {
            positions,
            faces,
            colors,
        },
        to_original,
        removed_area_fraction: 1.0 - kept / total,
        cut_boundary,
    })
}

/// Remove the region nearest to `seed` (edge distance, Dijkstra) covering `fraction` of the area:
/// faces are removed in order of the mean edge distance of their corners from the seed until the
/// removed area reaches `fraction` of the total, then the clean-up of the module docs runs.
/// `fraction = 0` removes nothing (the result is the mesh without unreferenced vertices).
pub fn cut_geodesic_ball(mesh: &TriMesh, seed: usize, fraction: f64) -> Result<Cut, CutError> {
    cut_disks(mesh, &[seed], fraction)
}

/// Remove a disk around each of `seeds` (edge distance, Dijkstra from that seed alone), each covering
/// `fraction / seeds.len()` of the area in faces not already removed by an earlier disk: holes, when
/// the seeds lie apart and inside the surface. Then the clean-up of the module docs (a disk that
/// severs a piece takes it along, so the removed area can exceed `fraction`).
pub fn cut_disks(mesh: &TriMesh, seeds: &[usize], fraction: f64) -> Result<Cut, CutError> {
    validate(mesh)?;
    let n = mesh.positions.len();
    if let Some(&seed) = seeds.iter().find(|&&s| s >= n) {
        return Err(CutError::SeedOutOfRange { seed, len: n });
    }
    if !(0.0..1.0).contains(&fraction) {
        return Err(CutError::BadFraction(fraction));
    }
    let area: Vec<f64> = mesh
        .faces
        .iter()
        .map(|f| face_area(&mesh.positions, f))
        .collect();
    let total: f64 = area.iter().sum();
    if !(total > 0.0) {
        return Err(CutError::InvalidMesh("zero total area".into()));
    }
    let mut keep = vec![true; mesh.faces.len()];
    let per_disk = fraction * total / seeds.len().max(1) as f64;
    for &seed in seeds {
        if !mesh.faces.iter().any(|f| f.contains(&(seed as u32))) {
            return Err(CutError::IsolatedSeed(seed));
        }
        let d = edge_distances_from(mesh, &[seed as u32])?;
        let key: Vec<f64> = mesh
            .faces
            .iter()
            .map(|f| f.iter().map(|&v| d[v as usize]).sum::<f64>() / 3.0)
            .collect();
        let mut order: Vec<usize> = (0..mesh.faces.len()).filter(|&f| keep[f]).collect();
        order.sort_by(|&a, &b| key[a].total_cmp(&key[b]).then(a.cmp(&b)));
        let mut removed = 0.0;
        for f in order {
            if removed >= per_disk || !key[f].is_finite() {
                break;
            }
            keep[f] = false;
            removed += area[f];
        }
    }
    finish(mesh, &area, keep)
}

/// Keep the faces whose centroid c satisfies (c - point) . normal >= 0, then the clean-up of the
/// module docs.
pub fn cut_plane(mesh: &TriMesh, point: [f64; 3], normal: [f64; 3]) -> Result<Cut, CutError> {
    validate(mesh)?;
    if point.iter().chain(normal.iter()).any(|c| !c.is_finite()) || !(norm(normal) > 0.0) {
        return Err(CutError::BadPlane);
    }
    let area: Vec<f64> = mesh
        .faces
        .iter()
        .map(|f| face_area(&mesh.positions, f))
        .collect();
    if !(area.iter().sum::<f64>() > 0.0) {
        return Err(CutError::InvalidMesh("zero total area".into()));
    }
    let keep: Vec<bool> = mesh
        .faces
        .iter()
        .map(|f| {
            let c = [0, 1, 2].map(|d| {
                f.iter()
                    .map(|&v| mesh.positions[v as usize][d])
                    .sum::<f64>()
                    / 3.0
            });
            let r = sub(c, point);
            r[0] * normal[0] + r[1] * normal[1] + r[2] * normal[2] >= 0.0
        })
        .collect();
    finish(mesh, &area, keep)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::generate;
    use crate::mesh::repair::{is_non_manifold, topology_warnings, total_area, Warning};

    fn check_valid(orig: &TriMesh, c: &Cut) {
        // every vertex referenced, index map correct, one component, manifold
        let mut used = vec![false; c.mesh.positions.len()];
        for f in &c.mesh.faces {
            for &v in f {
                used[v as usize] = true;
            }
        }
        assert!(used.iter().all(|&u| u), "unreferenced vertex");
        assert_eq!(c.to_original.len(), c.mesh.positions.len());
        for (i, &o) in c.to_original.iter().enumerate() {
            assert_eq!(c.mesh.positions[i], orig.positions[o as usize]);
        }
        let mut sorted = c.to_original.clone();
        sorted.sort_unstable();
        sorted.dedup();
        assert_eq!(sorted.len(), c.to_original.len(), "index map not injective");
        // every partial face is an original face
        let orig_faces: std::collections::HashSet<[u32; 3]> = orig.faces.iter().copied().collect();
        for f in &c.mesh.faces {
            assert!(orig_faces.contains(&f.map(|v| c.to_original[v as usize])));
        }
        let w = topology_warnings(&c.mesh);
        assert!(!is_non_manifold(&w), "{w:?}");
        assert!(!w
            .iter()
            .any(|x| matches!(x, Warning::ConnectedComponents { .. })));
        let fr = 1.0
            - total_area(&c.mesh.positions, &c.mesh.faces)
                / total_area(&orig.positions, &orig.faces);
        assert!((fr - c.removed_area_fraction).abs() < 1e-12);
    }

    #[test]
    fn geodesic_ball_removes_the_requested_area_around_the_seed() {
        let m = generate::icosphere(4);
        for (seed, frac) in [(0usize, 0.2), (100, 0.05), (1000, 0.5)] {
            let c = cut_geodesic_ball(&m, seed, frac).unwrap();
            check_valid(&m, &c);
            // at least the fraction, at most one ring of faces more
            assert!(c.removed_area_fraction >= frac - 1e-12);
            assert!(
                c.removed_area_fraction < frac + 0.01,
                "{}",
                c.removed_area_fraction
            );
            // the seed is gone, the antipode is kept
            assert!(!c.to_original.contains(&(seed as u32)));
            let p = m.positions[seed];
            let anti = (0..m.positions.len())
                .min_by(|&a, &b| {
                    let da = norm(sub(m.positions[a], [-p[0], -p[1], -p[2]]));
                    let db = norm(sub(m.positions[b], [-p[0], -p[1], -p[2]]));
                    da.total_cmp(&db)
                })
                .unwrap();
            assert!(c.to_original.contains(&(anti as u32)));
            // a spherical cap of area fraction f has its rim at height 1 - 2f from the seed's pole
            // (Archimedes): cut vertices lie near that height, on average closely (edge distances
            // are anisotropic by some percent, so single rim vertices less so)
            let h_rim = 1.0 - 2.0 * frac;
            assert!(!c.cut_boundary.is_empty());
            let mut mean = 0.0;
            for &b in &c.cut_boundary {
                let q = c.mesh.positions[b as usize];
                let h = (q[0] * p[0] + q[1] * p[1] + q[2] * p[2]) / norm(p) / norm(q);
                assert!((h - h_rim).abs() < 0.15, "rim height {h}, expected {h_rim}");
                mean += h / c.cut_boundary.len() as f64;
            }
            assert!(
                (mean - h_rim).abs() < 0.05,
                "mean rim height {mean}, expected {h_rim}"
            );
        }
        let c0 = cut_geodesic_ball(&m, 3, 0.0).unwrap();
        assert_eq!(c0.mesh.faces.len(), m.faces.len());
        assert!(c0.removed_area_fraction.abs() < 1e-12);
        assert!(c0.cut_boundary.is_empty());
    }

    #[test]
    fn plane_cut_keeps_one_side() {
        let m = generate::icosphere(4);
        let c = cut_plane(&m, [0.0, 0.0, 0.3], [0.0, 0.0, 1.0]).unwrap();
        check_valid(&m, &c);
        // cap above z = 0.3 on the unit sphere: area fraction (1 - 0.3) / 2 kept
        assert!((1.0 - c.removed_area_fraction - 0.35).abs() < 0.02);
        for f in &c.mesh.faces {
            let z: f64 = f
                .iter()
                .map(|&v| c.mesh.positions[v as usize][2])
                .sum::<f64>()
                / 3.0;
            assert!(z >= 0.3);
        }
        for &b in &c.cut_boundary {
            assert!((c.mesh.positions[b as usize][2] - 0.3).abs() < 0.15);
        }
    }

    #[test]
    fn clean_up_drops_islands_and_bow_ties() {
        // two triangles sharing one vertex (a bow-tie) plus a far island: only the largest fan stays
        let positions = vec![
            [0.0, 0.0, 0.0],
            [2.0, 0.0, 0.0],
            [0.0, 2.0, 0.0],
            [-1.0, 0.0, 0.0],
            [0.0, -1.0, 0.0],
            [10.0, 0.0, 0.0],
            [11.0, 0.0, 0.0],
            [10.0, 1.0, 0.0],
        ];
        let faces = vec![[0, 1, 2], [0, 3, 4], [5, 6, 7]];
        let m = TriMesh::new(positions, faces);
        let c = cut_plane(&m, [-100.0, 0.0, 0.0], [1.0, 0.0, 0.0]).unwrap();
        check_valid(&m, &c);
        assert_eq!(c.mesh.faces.len(), 1);
        assert_eq!(c.to_original, vec![0, 1, 2]);
    }

    #[test]
    fn bad_input_is_an_error() {
        let m = generate::icosphere(1);
        assert_eq!(
            cut_geodesic_ball(&m, 10_000, 0.2).unwrap_err(),
            CutError::SeedOutOfRange {
                seed: 10_000,
                len: m.positions.len()
            }
        );
        assert!(matches!(
            cut_geodesic_ball(&m, 0, 1.0),
            Err(CutError::BadFraction(_))
        ));
        assert!(matches!(
            cut_geodesic_ball(&m, 0, f64::NAN),
            Err(CutError::BadFraction(_))
        ));
        assert_eq!(
            cut_plane(&m, [0.0; 3], [0.0; 3]).unwrap_err(),
            CutError::BadPlane
        );
        assert_eq!(
            cut_plane(&m, [0.0, 0.0, 5.0], [0.0, 0.0, 1.0]).unwrap_err(),
            CutError::NothingLeft
        );
        assert_eq!(
            cut_geodesic_ball(&TriMesh::default(), 0, 0.2).unwrap_err(),
            CutError::NoTriangles
        );
        let mut iso = m.clone();
        iso.positions.push([5.0, 5.0, 5.0]);
        let last = iso.positions.len() - 1;
        assert_eq!(
            cut_geodesic_ball(&iso, last, 0.2).unwrap_err(),
            CutError::IsolatedSeed(last)
        );
    }
}
