//! Repair and validation: weld vertices with identical positions, drop degenerate and duplicate faces
//! and unreferenced vertices, report topological warnings, and normalise to unit area.
//!
//! Welding is exact: two vertices merge when their positions are bit-identical (with -0.0 = 0.0).
//! That is what glTF and OBJ exporters produce when they split vertices at UV or normal seams, and
//! it never merges two distinct surface points, so the upload -> repaired map stays unambiguous.
//! Near-coincident but different positions are left apart unless [`repair_with`] is given a
//! tolerance.
//!
//! Output order is deterministic: repaired vertices keep the order of their first appearance in the
//! input vertex list, faces keep the input order (the first of duplicate faces is kept).

use super::{MeshError, TriMesh};
use crate::geometry::{cross, norm, sub};
use serde::{Deserialize, Serialize};
use std::collections::{HashMap, HashSet};

/// Things worth knowing about a mesh that do not stop processing.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case")]
pub enum Warning {
    BoundaryEdges {
        count: usize,
    },
    /// Closed chains of boundary edges: each a hole (or an open border, as at a scan's edge).
    BoundaryLoops {
        count: usize,
    },
    /// Handles of a connected, edge-manifold surface, from its Euler characteristic (2 - 2g - b):
    /// a body is 0; surfaces glued where they touched (an arm to a hip) add one each.
    Genus {
        genus: usize,
    },
    NonManifoldEdges {
        count: usize,
    },
    NonManifoldVertices {
        count: usize,
    },
    ConnectedComponents {
        count: usize,
    },
    InconsistentOrientation {
        count: usize,
    },
}

/// The similarity that maps the repaired mesh onto its unit-area normalised copy:
/// `x_unit = (x - centre) * scale`, with `centre` the area-weighted centroid.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Normalisation {
    pub centre: [f64; 3],
    pub scale: f64,
}

/// The repaired mesh and, for every vertex of the input, the repaired vertex it became.
#[derive(Clone, Debug)]
pub struct Repaired {
    pub mesh: TriMesh,
    /// `input_to_repaired[i]` = index in `mesh` of input vertex i. Unreferenced input vertices map to
    /// the nearest repaired vertex, so every input vertex has an answer.
    pub input_to_repaired: Vec<u32>,
    pub warnings: Vec<Warning>,
    pub welded_vertices: usize,
    pub removed_degenerate_faces: usize,
    pub removed_duplicate_faces: usize,
    pub removed_unreferenced_vertices: usize,
}

/// Total surface area: the sum over triangles of |(b - a) x (c - a)| / 2.
pub fn total_area(positions: &[[f64; 3]], faces: &[[u32; 3]]) -> f64 {
    faces.iter().map(|f| triangle_area(positions, f)).sum()
}

fn triangle_area(positions: &[[f64; 3]], f: &[u32; 3]) -> f64 {
    let [a, b, c] = f.map(|i| positions[i as usize]);
    0.5 * norm(cross(sub(b, a), sub(c, a)))
}

/// True when the warnings report a non-manifold edge or vertex (the robust Laplacian is then the
/// safer choice).
pub fn is_non_manifold(warnings: &[Warning]) -> bool {
    warnings.iter().any(|w| {
        matches!(
            w,
            Warning::NonManifoldEdges { .. } | Warning::NonManifoldVertices { .. }
        )
    })
}

/// Finite coordinates, indices in range, at least one face.
fn validate(mesh: &TriMesh) -> Result<(), MeshError> {
    if let Some(vertex) = mesh
        .positions
        .iter()
        .position(|p| !p.iter().all(|c| c.is_finite()))
    {
        return Err(MeshError::NonFinite { vertex });
    }
    let n = mesh.positions.len();
    for (face, f) in mesh.faces.iter().enumerate() {
        if let Some(&i) = f.iter().find(|&&i| i as usize >= n) {
            return Err(MeshError::IndexOutOfRange {
                face,
                index: i as i64,
                vertices: n,
            });
        }
    }
    if mesh.faces.is_empty() {
        return Err(MeshError::NoTriangles);
    }
    Ok(())
}

/// A triangle is degenerate when two of its corners are the same vertex or its area vanishes in
/// floating point: 2 * area <= eps * (longest edge)^2, i.e. the corners are collinear to rounding.
fn is_degenerate(positions: &[[f64; 3]], f: &[u32; 3]) -> bool {
    if f[0] == f[1] || f[1] == f[2] || f[0] == f[2] {
        return true;
    }
    let [a, b, c] = f.map(|i| positions[i as usize]);
    let twice_area = norm(cross(sub(b, a), sub(c, a)));
    let longest = norm(sub(b, a)).max(norm(sub(c, b))).max(norm(sub(a, c)));
    if longest == 0.0 {
        return true;
    }
    // divided rather than squared: with coordinates near 1e200 the area and the squared side
    // overflow to inf together, and inf <= inf made every such triangle "degenerate" (the mesh was
    // then refused as having zero area instead of an area that overflows)
    twice_area / longest <= f64::EPSILON * longest
}

/// Options of [`repair_with`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct RepairOptions {
    /// 0 (the default): weld only bit-identical positions. Greater than 0: also weld a vertex into an
    /// earlier kept vertex closer than `weld_tolerance` times the bounding-box diagonal (greedy, in
    /// input order, so deterministic; the earlier vertex's position is kept).
    pub weld_tolerance: f64,
}

/// Validate and clean a mesh: weld bit-identical positions, drop degenerate faces, duplicate faces
/// (same vertex set) and unreferenced vertices, and report topological warnings. Every input vertex
/// gets a repaired vertex: its own (welded) one, or for an unreferenced vertex the nearest repaired
/// vertex by position (lowest index on ties).
pub fn repair(mesh: &TriMesh) -> Result<Repaired, MeshError> {
    repair_with(mesh, &RepairOptions::default())
}

/// Exact welding: input vertex -> welded id (ids in order of first appearance), and for each
/// welded id its first input vertex.
fn weld_exact(positions: &[[f64; 3]]) -> (Vec<u32>, Vec<usize>) {
    let mut key_to_weld: HashMap<[u64; 3], u32> = HashMap::with_capacity(positions.len());
    let mut input_to_weld = Vec::with_capacity(positions.len());
    let mut weld_first_input: Vec<usize> = Vec::new();
    for (i, p) in positions.iter().enumerate() {
        // -0.0 and 0.0 are the same position
        let key = p.map(|c| if c == 0.0 { 0u64 } else { c.to_bits() });
        let id = *key_to_weld.entry(key).or_insert_with(|| {
            weld_first_input.push(i);
            (weld_first_input.len() - 1) as u32
        });
        input_to_weld.push(id);
    }
    (input_to_weld, weld_first_input)
}

/// Tolerance welding on a uniform grid with cells of the tolerance radius: each vertex, in input
/// order, joins the first kept vertex within `radius` found in the 27 neighbouring cells (the
/// earliest kept one, for determinism), or becomes a kept vertex itself.
fn weld_within(positions: &[[f64; 3]], radius: f64) -> (Vec<u32>, Vec<usize>) {
    let cell = |p: &[f64; 3]| p.map(|c| (c / radius).floor() as i64);
    let mut grid: HashMap<[i64; 3], Vec<u32>> = HashMap::new();
    let mut input_to_weld = Vec::with_capacity(positions.len());
    let mut weld_first_input: Vec<usize> = Vec::new();
    let r2 = radius * radius;
    for (i, p) in positions.iter().enumerate() {
        let c = cell(p);
        let mut found: Option<u32> = None;
        for dx in -1..=1 {
            for dy in -1..=1 {
                for dz in -1..=1 {
                    if let Some(ids) = grid.get(&[c[0] + dx, c[1] + dy, c[2] + dz]) {
                        for &id in ids {
                            let d = sub(positions[weld_first_input[id as usize]], *p);
                            if d[0] * d[0] + d[1] * d[1] + d[2] * d[2] <= r2
                                && found.is_none_or(|f| id < f)
                            {
                                found = Some(id);
                            }
                        }
                    }
                }
            }
        }
        let id = found.unwrap_or_else(|| {
            weld_first_input.push(i);
            let id = (weld_first_input.len() - 1) as u32;
            grid.entry(c).or_default().push(id);
            id
        });
        input_to_weld.push(id);
    }
    (input_to_weld, weld_first_input)
}

/// [`repair`] with options (tolerance welding).
pub fn repair_with(mesh: &TriMesh, opts: &RepairOptions) -> Result<Repaired, MeshError> {
    validate(mesh)?;
    let n_in = mesh.positions.len();
    // 1. weld: welded id in order of first appearance
    let diagonal = {
        let mut lo = [f64::INFINITY; 3];
        let mut hi = [f64::NEG_INFINITY; 3];
        for p in &mesh.positions {
            for k in 0..3 {
                lo[k] = lo[k].min(p[k]);
                hi[k] = hi[k].max(p[k]);
            }
        }
        norm(sub(hi, lo))
    };
    let radius = opts.weld_tolerance * diagonal;
    let (input_to_weld, weld_first_input) = if radius > 0.0 && radius.is_finite() {
        weld_within(&mesh.positions, radius)
    } else {
        weld_exact(&mesh.positions)
    };
    let n_weld = weld_first_input.len();
    let weld_pos: Vec<[f64; 3]> = weld_first_input
        .iter()
        .map(|&i| mesh.positions[i])
        .collect();
    // 2. faces: degenerate and duplicate ones dropped
    let mut faces_w = Vec::with_capacity(mesh.faces.len());
    let mut seen: HashSet<[u32; 3]> = HashSet::with_capacity(mesh.faces.len());
    let (mut removed_degenerate, mut removed_duplicate) = (0usize, 0usize);
    for f in &mesh.faces {
        let g = f.map(|i| input_to_weld[i as usize]);
        if is_degenerate(&weld_pos, &g) {
            removed_degenerate += 1;
            continue;
        }
        let mut key = g;
        key.sort_unstable();
        if !seen.insert(key) {
            removed_duplicate += 1;
            continue;
        }
        faces_w.push(g);
    }
    if faces_w.is_empty() {
        return Err(MeshError::ZeroArea);
    }
    // 3. unreferenced welded vertices dropped; order kept
    let mut referenced = vec![false; n_weld];
    for f in &faces_w {
        for &i in f {
            referenced[i as usize] = true;
        }
    }
    let mut weld_to_out = vec![u32::MAX; n_weld];
    let mut positions = Vec::new();
    for w in 0..n_weld {
        if referenced[w] {
            weld_to_out[w] = positions.len() as u32;
            positions.push(weld_pos[w]);
        }
    }
    let faces: Vec<[u32; 3]> = faces_w
        .iter()
        .map(|f| f.map(|i| weld_to_out[i as usize]))
        .collect();
    let colors = mesh.colors.as_ref().filter(|c| c.len() == n_in).map(|c| {
        (0..n_weld)
            .filter(|&w| referenced[w])
            .map(|w| c[weld_first_input[w]])
            .collect::<Vec<_>>()
    });
    let area = total_area(&positions, &faces);
    if area.is_infinite() {
        return Err(area_overflow(&positions));
    }
    if area <= 0.0 || !area.is_finite() {
        return Err(MeshError::ZeroArea);
    }
    // 4. every input vertex answered
    let nearest = NearestByPosition::new(&positions);
    let mut weld_answer = weld_to_out.clone();
    for w in 0..n_weld {
        if weld_answer[w] == u32::MAX {
            weld_answer[w] = nearest.nearest(weld_pos[w]);
        }
    }
    let input_to_repaired = input_to_weld
        .iter()
        .map(|&w| weld_answer[w as usize])
        .collect();
    let out = TriMesh {
        positions,
        faces,
        colors,
    };
    let warnings = topology_warnings(&out);
    Ok(Repaired {
        warnings,
        input_to_repaired,
        welded_vertices: n_in - n_weld,
        removed_degenerate_faces: removed_degenerate,
        removed_duplicate_faces: removed_duplicate,
        removed_unreferenced_vertices: n_weld - out.positions.len(),
        mesh: out,
    })
}

/// Exact nearest neighbour among points sorted by x: scan outwards from the query's x, stopping
/// when the x gap alone exceeds the best distance. Ties go to the lowest index.
struct NearestByPosition<'a> {
    points: &'a [[f64; 3]],
    by_x: Vec<u32>,
}

impl<'a> NearestByPosition<'a> {
    fn new(points: &'a [[f64; 3]]) -> Self {
        let mut by_x: Vec<u32> = (0..points.len() as u32).collect();
        by_x.sort_by(|&a, &b| {
            points[a as usize][0]
                .total_cmp(&points[b as usize][0])
                .then(a.cmp(&b))
        });
        NearestByPosition { points, by_x }
    }

    fn nearest(&self, q: [f64; 3]) -> u32 {
        let start = self
            .by_x
            .partition_point(|&i| self.points[i as usize][0] < q[0]);
        let mut best = (f64::INFINITY, u32::MAX);
        let consider = |i: u32, best: &mut (f64, u32)| {
            let d = sub(self.points[i as usize], q);
            let d2 = d[0] * d[0] + d[1] * d[1] + d[2] * d[2];
            if d2 < best.0 || (d2 == best.0 && i < best.1) {
                *best = (d2, i);
            }
        };
        for &i in &self.by_x[start..] {
            let dx = self.points[i as usize][0] - q[0];
            if dx * dx > best.0 {
                break;
            }
            consider(i, &mut best);
        }
        for &i in self.by_x[..start].iter().rev() {
            let dx = self.points[i as usize][0] - q[0];
            if dx * dx > best.0 {
                break;
            }
            consider(i, &mut best);
        }
        best.1
    }
}

struct UnionFind(Vec<u32>);

impl UnionFind {
    fn new(n: usize) -> Self {
        UnionFind((0..n as u32).collect())
    }
    fn find(&mut self, mut x: u32) -> u32 {
        while self.0[x as usize] != x {
            let p = self.0[x as usize];
            self.0[x as usize] = self.0[p as usize];
            x = p;
        }
        x
    }
    fn union(&mut self, a: u32, b: u32) {
        let (ra, rb) = (self.find(a), self.find(b));
        if ra != rb {
            let (lo, hi) = if ra < rb { (ra, rb) } else { (rb, ra) };
            self.0[hi as usize] = lo;
        }
    }
}

/// Topological warnings of a mesh whose faces are valid and non-degenerate:
/// - boundary edges (one face), non-manifold edges (more than two faces);
/// - inconsistent orientation: edges with two faces that traverse them in the same direction;
/// - non-manifold vertices: the link (the opposite edges of the faces around the vertex) is not a
///   single cycle (disk) or a single path (half-disk);
/// - more than one connected component (faces connected through shared vertices);
/// - with boundary edges, the number of boundary loops (holes);
/// - a genus above 0 of a connected, edge-manifold, consistently oriented surface.
pub fn topology_warnings(mesh: &TriMesh) -> Vec<Warning> {
    let n = mesh.positions.len();
    // edges as (min, max, forward) sorted, then counted in runs
    let mut edges: Vec<(u32, u32, bool)> = Vec::with_capacity(mesh.faces.len() * 3);
    for f in &mesh.faces {
        for k in 0..3 {
            let (a, b) = (f[k], f[(k + 1) % 3]);
            edges.push((a.min(b), a.max(b), a < b));
        }
    }
    edges.sort_unstable();
    let (mut nonmanifold, mut inconsistent, mut distinct) = (0, 0, 0);
    let mut boundary_edges: Vec<(u32, u32)> = Vec::new();
    let mut s = 0;
    while s < edges.len() {
        let mut e = s;
        while e < edges.len() && edges[e].0 == edges[s].0 && edges[e].1 == edges[s].1 {
            e += 1;
        }
        distinct += 1;
        match e - s {
            1 => boundary_edges.push((edges[s].0, edges[s].1)),
            2 => {
                if edges[s].2 == edges[s + 1].2 {
                    inconsistent += 1
                }
            }
            _ => nonmanifold += 1,
        }
        s = e;
    }
    // vertex -> incident faces (CSR)
    let mut start = vec![0usize; n + 1];
    for f in &mesh.faces {
        for &v in f {
            start[v as usize + 1] += 1;
        }
    }
    for v in 0..n {
        start[v + 1] += start[v];
    }
    let mut fill = start.clone();
    let mut incident = vec![0u32; start[n]];
    for (fi, f) in mesh.faces.iter().enumerate() {
        for &v in f {
            incident[fill[v as usize]] = fi as u32;
            fill[v as usize] += 1;
        }
    }
    let mut nonmanifold_vertices = 0;
    let mut link: Vec<u32> = Vec::new();
    let mut link_edges: Vec<(u32, u32)> = Vec::new();
    for v in 0..n {
        let fs = &incident[start[v]..start[v + 1]];
        if fs.is_empty() {
            continue;
        }
        link.clear();
        link_edges.clear();
        for &fi in fs {
            let f = mesh.faces[fi as usize];
            let k = f.iter().position(|&x| x as usize == v).unwrap_or(0);
            let (a, b) = (f[(k + 1) % 3], f[(k + 2) % 3]);
            link.push(a);
            link.push(b);
            link_edges.push((a, b));
        }
        link.sort_unstable();
        link.dedup();
        let local = |x: u32| link.binary_search(&x).unwrap_or(0) as u32;
        let mut degree = vec![0u32; link.len()];
        let mut uf = UnionFind::new(link.len());
        for &(a, b) in &link_edges {
            let (la, lb) = (local(a), local(b));
            degree[la as usize] += 1;
            degree[lb as usize] += 1;
            uf.union(la, lb);
        }
        let root = uf.find(0);
        let connected = (1..link.len() as u32).all(|x| uf.find(x) == root);
        if !connected || degree.iter().any(|&d| d > 2) {
            nonmanifold_vertices += 1;
        }
    }
    let mut uf = UnionFind::new(n);
    for f in &mesh.faces {
        uf.union(f[0], f[1]);
        uf.union(f[1], f[2]);
    }
    let mut roots: Vec<u32> = (0..n as u32)
        .filter(|&v| start[v as usize + 1] > start[v as usize])
        .map(|v| uf.find(v))
        .collect();
    roots.sort_unstable();
    roots.dedup();
    let loops = boundary_loops(&boundary_edges, n);
    let mut w = Vec::new();
    if !boundary_edges.is_empty() {
        w.push(Warning::BoundaryEdges {
            count: boundary_edges.len(),
        });
        w.push(Warning::BoundaryLoops { count: loops });
    }
    if nonmanifold == 0 && inconsistent == 0 && roots.len() == 1 {
        // chi = V - E + F over the vertices in use; chi = 2 - 2g - b for a connected surface
        let used = (0..n).filter(|&v| start[v + 1] > start[v]).count();
        let chi = used as i64 - distinct as i64 + mesh.faces.len() as i64;
        let twice_genus = 2 - loops as i64 - chi;
        if twice_genus >= 2 {
            w.push(Warning::Genus {
                genus: (twice_genus / 2) as usize,
            });
        }
    }
    if nonmanifold > 0 {
        w.push(Warning::NonManifoldEdges { count: nonmanifold });
    }
    if nonmanifold_vertices > 0 {
        w.push(Warning::NonManifoldVertices {
            count: nonmanifold_vertices,
        });
    }
    if roots.len() > 1 {
        w.push(Warning::ConnectedComponents { count: roots.len() });
    }
    if inconsistent > 0 {
        w.push(Warning::InconsistentOrientation {
            count: inconsistent,
        });
    }
    w
}

/// The connected chains among `boundary` edges (edges of one face) of a mesh of `n` vertices.
fn boundary_loops(boundary: &[(u32, u32)], n: usize) -> usize {
    let mut uf = UnionFind::new(n);
    for &(a, b) in boundary {
        uf.union(a, b);
    }
    let mut roots: Vec<u32> = boundary.iter().map(|&(a, _)| uf.find(a)).collect();
    roots.sort_unstable();
    roots.dedup();
    roots.len()
}

/// Centre at the area-weighted centroid c = sum_f A_f g_f / sum_f A_f (g_f the centroid of triangle
/// f) and scale to unit total area, s = 1 / sqrt(A): x_unit = (x - c) * s. Unit area makes spectra
/// and descriptor radii comparable across shapes of different size (areas scale with s^2).
pub fn normalise(mesh: &TriMesh) -> Result<(TriMesh, Normalisation), MeshError> {
    normalise_by_area(mesh, None)
}

/// The error for an area that overflowed: it names the largest coordinate magnitude.
fn area_overflow(positions: &[[f64; 3]]) -> MeshError {
    let max_abs = positions
        .iter()
        .flat_map(|p| p.iter())
        .fold(0.0f64, |m, c| m.max(c.abs()));
    MeshError::AreaOverflow { max_abs }
}

/// [`normalise`], but scaled so that a surface of `reference_area` (in the mesh's units) would have
/// unit area: a part of a shape keeps its size relative to the whole (SHOT's radius, a fraction of
/// the unit, then covers the same piece of body on both). `None`: the mesh's own area.
pub fn normalise_by_area(
    mesh: &TriMesh,
    reference_area: Option<f64>,
) -> Result<(TriMesh, Normalisation), MeshError> {
    validate(mesh)?;
    let mut area = 0.0;
    let mut weighted = [0.0; 3];
    for f in &mesh.faces {
        let a = triangle_area(&mesh.positions, f);
        let [p, q, r] = f.map(|i| mesh.positions[i as usize]);
        for k in 0..3 {
            weighted[k] += a * (p[k] + q[k] + r[k]) / 3.0;
        }
        area += a;
    }
    if area.is_infinite() {
        return Err(area_overflow(&mesh.positions));
    }
    if area <= 0.0 || !area.is_finite() {
        return Err(MeshError::ZeroArea);
    }
    let centre = weighted.map(|w| w / area);
    let reference = match reference_area {
        Some(r) if r > 0.0 && r.is_finite() => r,
        Some(_) => return Err(MeshError::ZeroArea),
        None => area,
    };
    let scale = 1.0 / reference.sqrt();
    let mut out = mesh.clone();
    for p in out.positions.iter_mut() {
        *p = std::array::from_fn(|k| (p[k] - centre[k]) * scale);
    }
    Ok((out, Normalisation { centre, scale }))
}

#[cfg(test)]
mod tests {
    #[test]
    fn holes_are_counted_as_boundary_loops_and_handles_as_genus() {
        use crate::mesh::generate;
        let kinds = |m: &TriMesh| topology_warnings(m);
        assert!(kinds(&generate::icosphere(3)).is_empty());
        assert_eq!(
            kinds(&generate::torus(1.0, 0.3, 24, 12)),
            vec![Warning::Genus { genus: 1 }]
        );
        let w = kinds(&generate::unit_square_grid(6));
        assert!(w.contains(&Warning::BoundaryLoops { count: 1 }), "{w:?}");
        assert!(
            !w.iter().any(|x| matches!(x, Warning::Genus { .. })),
            "{w:?}"
        );
        // three disks around the points nearest the three axes (90 degrees apart)
        let sphere = generate::icosphere(3);
        let towards = |axis: usize| {
            (0..sphere.n_vertices())
                .max_by(|&a, &b| sphere.positions[a][axis].total_cmp(&sphere.positions[b][axis]))
                .unwrap()
        };
        let seeds = [towards(0), towards(1), towards(2)];
        let holed = crate::mesh::cut::cut_disks(&sphere, &seeds, 0.06)
            .unwrap()
            .mesh;
        let w = kinds(&holed);
        assert!(w.contains(&Warning::BoundaryLoops { count: 3 }), "{w:?}");
        assert!(
            !w.iter().any(|x| matches!(x, Warning::Genus { .. })),
            "{w:?}"
        );
    }

    use super::*;
    use crate::mesh::generate;

    /// The icosphere with the faces of the x > 0 half using copies of their vertices: two surfaces
    /// meeting along a seam, as an exporter splitting at a UV seam produces. The originals of vertices
    /// used only by the x > 0 half are left unreferenced.
    pub(crate) fn seam_split(levels: u32) -> TriMesh {
        let mut m = generate::icosphere(levels);
        let n = m.positions.len();
        let mut copy_of = vec![u32::MAX; n];
        for fi in 0..m.faces.len() {
            let f = m.faces[fi];
            let cx: f64 = f.iter().map(|&i| m.positions[i as usize][0]).sum::<f64>() / 3.0;
            if cx > 0.0 {
                for k in 0..3 {
                    let v = f[k] as usize;
                    if copy_of[v] == u32::MAX {
                        copy_of[v] = m.positions.len() as u32;
                        let p = m.positions[v];
                        m.positions.push(p);
                    }
                    m.faces[fi][k] = copy_of[v];
                }
            }
        }
        m
    }

    #[test]
    fn an_area_that_overflows_is_named() {
        let big = 1e200;
        let m = TriMesh::new(
            vec![
                [0.0, 0.0, 0.0],
                [big, 0.0, 0.0],
                [0.0, big, 0.0],
                [0.0, 0.0, big],
            ],
            vec![[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]],
        );
        let e = repair(&m).unwrap_err();
        assert_eq!(e, MeshError::AreaOverflow { max_abs: big });
        assert!(e.to_string().contains("overflows"), "{e}");
        let tiny = TriMesh::new(
            vec![[0.0; 3], [1e-200, 0.0, 0.0], [0.0, 1e-200, 0.0]],
            vec![[0, 1, 2]],
        );
        assert_eq!(repair(&tiny).unwrap_err(), MeshError::ZeroArea);
    }

    #[test]
    fn seam_split_sphere_welds_back() {
        let whole = generate::icosphere(3);
        let split = seam_split(3);
        assert!(split.n_vertices() > whole.n_vertices() + 100);
        // before welding: two components with boundaries
        let w = topology_warnings(&split);
        assert!(w.iter().any(|w| matches!(w, Warning::BoundaryEdges { .. })));
        let r = repair(&split).unwrap();
        assert_eq!(r.mesh.n_vertices(), whole.n_vertices());
        assert_eq!(r.mesh.n_faces(), whole.n_faces());
        assert_eq!(r.welded_vertices, split.n_vertices() - whole.n_vertices());
        assert_eq!(r.removed_unreferenced_vertices, 0);
        assert!(r.warnings.is_empty(), "{:?}", r.warnings);
        // the repaired mesh is the original (order of first appearance = original order)
        assert_eq!(r.mesh.positions, whole.positions);
        assert_eq!(r.mesh.faces, whole.faces);
        for (i, &j) in r.input_to_repaired.iter().enumerate() {
            assert_eq!(split.positions[i], r.mesh.positions[j as usize]);
        }
        assert!(
            (total_area(&r.mesh.positions, &r.mesh.faces)
                - total_area(&whole.positions, &whole.faces))
            .abs()
                < 1e-12
        );
    }

    #[test]
    fn tolerance_welding_joins_near_copies_only_when_asked() {
        let whole = generate::icosphere(3);
        let mut split = seam_split(3);
        let n = whole.n_vertices();
        for p in split.positions[n..].iter_mut() {
            p[0] += 1e-10;
        }
        let exact = repair(&split).unwrap();
        assert_eq!(exact.welded_vertices, 0);
        assert!(exact
            .warnings
            .iter()
            .any(|w| matches!(w, Warning::BoundaryEdges { .. })));
        let r = repair_with(
            &split,
            &RepairOptions {
                weld_tolerance: 1e-8,
            },
        )
        .unwrap();
        assert_eq!(r.mesh.n_vertices(), n);
        assert_eq!(r.mesh.positions, whole.positions);
        assert_eq!(r.mesh.faces, whole.faces);
        assert!(r.warnings.is_empty(), "{:?}", r.warnings);
        // a tolerance below the shift keeps them apart
        let apart = repair_with(
            &split,
            &RepairOptions {
                weld_tolerance: 1e-12,
            },
        )
        .unwrap();
        assert_eq!(apart.welded_vertices, 0);
    }

    #[test]
    fn degenerate_duplicate_and_unreferenced_are_removed() {
        let mut m = generate::icosphere(1);
        let n = m.n_vertices() as u32;
        m.positions.push([5.0, 0.0, 0.0]); // unreferenced, nearest is the vertex closest to +x
        m.positions.push([0.5, 0.5, 0.5]); // only in a degenerate face
        m.faces.push([0, 1, 1]); // repeated index
        m.faces.push([n + 1, n + 1, 2]);
        let f0 = m.faces[3];
        m.faces.push([f0[1], f0[2], f0[0]]); // duplicate, rotated
        m.faces.push([f0[0], f0[2], f0[1]]); // duplicate, flipped
        let r = repair(&m).unwrap();
        assert_eq!(r.mesh.n_vertices(), n as usize);
        assert_eq!(r.mesh.n_faces(), generate::icosphere(1).n_faces());
        assert_eq!(r.removed_degenerate_faces, 2);
        assert_eq!(r.removed_duplicate_faces, 2);
        assert_eq!(r.removed_unreferenced_vertices, 2);
        let brute = |q: [f64; 3]| {
            (0..n)
                .min_by(|&a, &b| {
                    norm(sub(r.mesh.positions[a as usize], q))
                        .total_cmp(&norm(sub(r.mesh.positions[b as usize], q)))
                })
                .unwrap()
        };
        assert_eq!(r.input_to_repaired[n as usize], brute([5.0, 0.0, 0.0]));
        assert_eq!(r.input_to_repaired[n as usize + 1], brute([0.5, 0.5, 0.5]));
        assert!(r.warnings.is_empty());
    }

    #[test]
    fn collinear_face_is_degenerate() {
        let m = TriMesh::new(
            vec![
                [0.0, 0.0, 0.0],
                [1.0, 0.0, 0.0],
                [2.0, 0.0, 0.0],
                [0.0, 1.0, 0.0],
            ],
            vec![[0, 1, 2], [0, 1, 3]],
        );
        let r = repair(&m).unwrap();
        assert_eq!(r.removed_degenerate_faces, 1);
        assert_eq!(r.mesh.n_vertices(), 3);
        assert_eq!(r.input_to_repaired, vec![0, 1, 1, 2]);
        assert_eq!(
            r.warnings,
            vec![
                Warning::BoundaryEdges { count: 3 },
                Warning::BoundaryLoops { count: 1 }
            ]
        );
    }

    #[test]
    fn errors() {
        let mut m = generate::icosphere(0);
        m.positions[3][1] = f64::INFINITY;
        assert_eq!(repair(&m).unwrap_err(), MeshError::NonFinite { vertex: 3 });
        let mut m = generate::icosphere(0);
        m.faces[2][1] = 99;
        assert!(matches!(
            repair(&m),
            Err(MeshError::IndexOutOfRange {
                face: 2,
                index: 99,
                ..
            })
        ));
        assert_eq!(
            repair(&TriMesh::new(vec![[0.0; 3]; 3], vec![])).unwrap_err(),
            MeshError::NoTriangles
        );
        assert_eq!(
            repair(&TriMesh::new(
                vec![[0.0; 3], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]],
                vec![[0, 1, 2]]
            ))
            .unwrap_err(),
            MeshError::ZeroArea
        );
        assert_eq!(
            normalise(&TriMesh::new(vec![[0.0; 3]; 3], vec![[0, 1, 2]])).unwrap_err(),
            MeshError::ZeroArea
        );
    }

    #[test]
    fn warnings_for_each_defect() {
        // two tetrahedra sharing an edge: that edge has 4 faces; its two ends are non-manifold
        let p = vec![
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [0.0, 1.0, 0.0],
            [0.0, 0.0, 1.0],
            [0.0, -1.0, 0.0],
            [0.0, 0.0, -1.0],
        ];
        let tet = |a: u32, b: u32, c: u32, d: u32| vec![[a, c, b], [a, b, d], [b, c, d], [a, d, c]];
        let mut faces = tet(0, 1, 2, 3);
        faces.extend(tet(0, 1, 4, 5));
        let w = topology_warnings(&TriMesh::new(p, faces));
        assert!(w.contains(&Warning::NonManifoldEdges { count: 1 }), "{w:?}");
        assert!(
            w.contains(&Warning::NonManifoldVertices { count: 2 }),
            "{w:?}"
        );
        // two cones touching at a vertex (bow tie): non-manifold vertex, manifold edges
        let p = vec![
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [1.0, 1.0, 0.0],
            [-1.0, 0.0, 0.0],
            [-1.0, -1.0, 0.0],
        ];
        let bow = TriMesh::new(p, vec![[0, 1, 2], [0, 3, 4]]);
        let w = topology_warnings(&bow);
        assert_eq!(
            w,
            vec![
                Warning::BoundaryEdges { count: 6 },
                Warning::BoundaryLoops { count: 1 },
                Warning::NonManifoldVertices { count: 1 }
            ]
        );
        // one flipped face of a sphere: its three edges are inconsistent
        let mut s = generate::icosphere(1);
        s.faces[0] = [s.faces[0][0], s.faces[0][2], s.faces[0][1]];
        assert_eq!(
            topology_warnings(&s),
            vec![Warning::InconsistentOrientation { count: 3 }]
        );
        // two separate spheres
        let a = generate::icosphere(1);
        let mut two = a.clone();
        let off = a.n_vertices() as u32;
        two.positions
            .extend(a.positions.iter().map(|p| [p[0] + 3.0, p[1], p[2]]));
        two.faces.extend(a.faces.iter().map(|f| f.map(|i| i + off)));
        assert_eq!(
            topology_warnings(&two),
            vec![Warning::ConnectedComponents { count: 2 }]
        );
        assert!(is_non_manifold(&[Warning::NonManifoldEdges { count: 1 }]));
        assert!(!is_non_manifold(&[Warning::BoundaryEdges { count: 1 }]));
    }

    #[test]
    fn normalise_by_area_keeps_a_part_at_the_wholes_scale() {
        let m = generate::scaled(&generate::icosphere(3), 3.0);
        let a = total_area(&m.positions, &m.faces);
        // at its own area it is the unit-area normalisation, to the bit
        let (own, n_own) = normalise_by_area(&m, Some(a)).unwrap();
        let (unit, n_unit) = normalise(&m).unwrap();
        assert_eq!(own.positions, unit.positions);
        assert_eq!(n_own.scale, n_unit.scale);
        // at four times its area it has a quarter of the unit, about the same centre
        let (q, n_q) = normalise_by_area(&m, Some(4.0 * a)).unwrap();
        assert!((total_area(&q.positions, &q.faces) - 0.25).abs() < 1e-12);
        assert!((n_q.scale - 0.5 * n_unit.scale).abs() < 1e-15);
        assert_eq!(n_q.centre, n_unit.centre);
        for bad in [0.0, -1.0, f64::NAN, f64::INFINITY] {
            assert!(normalise_by_area(&m, Some(bad)).is_err(), "{bad}");
        }
    }

    #[test]
    fn normalise_to_unit_area_at_the_area_centroid() {
        // a sphere of radius 3 centred at (1, 2, 3): area 36 pi approximately, centroid the centre
        let m = generate::rigid(
            &generate::scaled(&generate::icosphere(3), 3.0),
            [0.3, 0.2, 0.1],
            [1.0, 2.0, 3.0],
        );
        let (u, n) = normalise(&m).unwrap();
        assert!((total_area(&u.positions, &u.faces) - 1.0).abs() < 1e-12);
        for k in 0..3 {
            assert!(
                (n.centre[k] - [1.0, 2.0, 3.0][k]).abs() < 1e-9,
                "{:?}",
                n.centre
            );
        }
        let a = total_area(&m.positions, &m.faces);
        assert!((n.scale - 1.0 / a.sqrt()).abs() < 1e-15);
        for (p, q) in m.positions.iter().zip(&u.positions) {
            for k in 0..3 {
                assert!(((p[k] - n.centre[k]) * n.scale - q[k]).abs() < 1e-15);
            }
        }
        // a right triangle with legs 1 and 2 plus a unit square: centroid by hand
        let t = TriMesh::new(
            vec![
                [0.0, 0.0, 0.0],
                [1.0, 0.0, 0.0],
                [0.0, 2.0, 0.0],
                [10.0, 0.0, 0.0],
                [11.0, 0.0, 0.0],
                [11.0, 1.0, 0.0],
                [10.0, 1.0, 0.0],
            ],
            vec![[0, 1, 2], [3, 4, 5], [3, 5, 6]],
        );
        let (_, n) = normalise(&t).unwrap();
        // triangle: area 1, centroid (1/3, 2/3); square: area 1, centroid (10.5, 0.5)
        assert!((n.centre[0] - (1.0 / 3.0 + 10.5) / 2.0).abs() < 1e-12);
        assert!((n.centre[1] - (2.0 / 3.0 + 0.5) / 2.0).abs() < 1e-12);
        assert!((n.scale - 1.0 / 2f64.sqrt()).abs() < 1e-15);
    }
}
