//! Heat-method geodesics (Crane et al. 2013) on irregular meshes, against independent truths:
//! Euclidean distance on a simplified flat square, great-circle arcs on a simplified sphere, and (when
//! ../shared/data is present) Dijkstra's edge paths and the original mesh on FAUST tr_reg_000
//! simplified by quadric collapse. Quadric simplification leaves slivers and non-Delaunay edges
//! (negative cotangent weights); with the plain cotangent Laplacian in the heat step the distances
//! break down there (see `geodesic::heat_method`), so each test also states what the plain operator
//! gives, which is the defect the intrinsic-Delaunay heat step fixes.

use heatcorr::geodesic::{dijkstra_edge_distances, GeodesicSolver, HeatMethodOptions};
use heatcorr::mesh::generate::icosphere;
use heatcorr::mesh::io::{self, ReadOptions};
use heatcorr::mesh::{repair, simplify, TriMesh};
use heatcorr::spectral::{cotan_stiffness, LaplacianKind};

/// The unit square as an nx x nx grid (one diagonal per cell), area 1.
fn square_grid(nx: usize) -> TriMesh {
    heatcorr::mesh::generate::unit_square_grid(nx)
}

/// Edges of the cotangent stiffness with a negative weight, and the most negative weight.
fn negative_cotan_weights(m: &TriMesh) -> (usize, f64) {
    let w = cotan_stiffness(&m.positions, &m.faces).unwrap();
    let (cp, ri, val) = (w.symbolic().col_ptr(), w.symbolic().row_idx(), w.val());
    let (mut count, mut worst) = (0, 0.0f64);
    for j in 0..m.positions.len() {
        for q in cp[j]..cp[j + 1] {
            // off-diagonal entries are minus the edge weights
            if ri[q] > j && val[q] > 1e-12 {
                count += 1;
                worst = worst.min(-val[q]);
            }
        }
    }
    (count, worst)
}

fn solver(m: &TriMesh, kind: LaplacianKind) -> GeodesicSolver {
    GeodesicSolver::with_heat_laplacian(&m.positions, &m.faces, &HeatMethodOptions::default(), kind)
        .unwrap()
}

/// Every (n / count)-th vertex.
fn spread_sources(n: usize, count: usize) -> Vec<usize> {
    (0..count.min(n)).map(|i| i * n / count.min(n)).collect()
}

struct Errors {
    median: f64,
    p99: f64,
    max: f64,
    /// max over source pairs |d(a, b) - d(b, a)|
    asymmetry: f64,
}

/// Relative errors against `truth` over the vertices with truth > min_d, from `sources`.
fn errors(
    s: &GeodesicSolver,
    sources: &[usize],
    truth: &dyn Fn(usize, usize) -> f64,
    min_d: f64,
) -> Errors {
    let d = s.distances_from(sources).unwrap();
    let mut rel = Vec::new();
    let mut asymmetry = 0.0f64;
    for (a, &sa) in sources.iter().enumerate() {
        assert_eq!(d[(sa, a)], 0.0);
        for v in 0..s.n_vertices_for_tests() {
            let g = truth(sa, v);
            if g > min_d {
                rel.push((d[(v, a)] - g).abs() / g);
            }
        }
        for (b, &sb) in sources.iter().enumerate() {
            asymmetry = asymmetry.max((d[(sb, a)] - d[(sa, b)]).abs());
        }
    }
    rel.sort_by(f64::total_cmp);
    let k = rel.len();
    Errors {
        median: rel[k / 2],
        p99: rel[99 * k / 100],
        max: rel[k - 1],
        asymmetry,
    }
}

trait NVertices {
    fn n_vertices_for_tests(&self) -> usize;
}
impl NVertices for GeodesicSolver {
    fn n_vertices_for_tests(&self) -> usize {
        heatcorr::geodesic::SourceDistances::n_vertices(self)
    }
}

#[test]
fn simplified_square_heat_distances_match_euclidean_distance() {
    // 10000 -> ~1000 vertices; collapses in the flat interior are free, so slivers abound
    let m = simplify::simplify(&square_grid(100), 1000).mesh;
    let n = m.positions.len();
    let (neg, worst) = negative_cotan_weights(&m);
    let p = m.positions.clone();
    let euclid = move |a: usize, b: usize| {
        ((p[a][0] - p[b][0]).powi(2) + (p[a][1] - p[b][1]).powi(2)).sqrt()
    };
    let sources = spread_sources(n, 32);
    let fixed = errors(&solver(&m, LaplacianKind::Robust), &sources, &euclid, 0.2);
    let plain = errors(&solver(&m, LaplacianKind::Cotan), &sources, &euclid, 0.2);
    let default = GeodesicSolver::new(&m.positions, &m.faces, 1.0).unwrap();
    let dflt = errors(&default, &sources, &euclid, 0.2);
    println!("square simplified to {n} vertices, {neg} negative cotangent weights (worst {worst:.2}), h = {:.4}", default.mean_edge_length());
    for (name, e) in [("intrinsic Delaunay", &fixed), ("cotangent", &plain)] {
        println!("  {name}: relative error (d > 0.2) median {:.2}% 99th {:.2}% max {:.2}%; asymmetry {:.4}", 100.0 * e.median, 100.0 * e.p99, 100.0 * e.max, e.asymmetry);
    }
    assert!(
        neg > 100,
        "the simplified square should have non-Delaunay edges: {neg}"
    );
    // the default solver is the intrinsic-Delaunay one
    assert_eq!(dflt.asymmetry, fixed.asymmetry);
    // measured: median 1.2%, 99th 4.0%, asymmetry 0.018 (cotangent: 2.1%, 15%, 0.18)
    assert!(fixed.median < 0.02, "median {}", fixed.median);
    assert!(fixed.p99 < 0.06, "99th percentile {}", fixed.p99);
    assert!(fixed.asymmetry < 0.03, "asymmetry {}", fixed.asymmetry);
    // what the plain cotangent heat step gives on the same mesh (the defect)
    assert!(plain.asymmetry > 2.0 * fixed.asymmetry && plain.p99 > 1.5 * fixed.p99);
}

#[test]
fn simplified_sphere_heat_distances_match_great_circle_arcs() {
    // icosphere(6) (40962 vertices) simplified to ~3000: irregular, with non-Delaunay edges; all
    // vertices stay on the unit sphere, so great-circle arcs are the truth up to O(h^2)
    let m = simplify::simplify(&icosphere(6), 3000).mesh;
    let n = m.positions.len();
    let (neg, worst) = negative_cotan_weights(&m);
    let p = m.positions.clone();
    let arc = move |a: usize, b: usize| {
        let (x, y) = (p[a], p[b]);
        (x[0] * y[0] + x[1] * y[1] + x[2] * y[2])
            .clamp(-1.0, 1.0)
            .acos()
    };
    let sources = spread_sources(n, 32);
    let s = GeodesicSolver::new(&m.positions, &m.faces, 1.0).unwrap();
    let e = errors(&s, &sources, &arc, 0.3);
    println!("sphere simplified to {n} vertices, {neg} negative cotangent weights (worst {worst:.2}), h = {:.4}: relative error (d > 0.3) median {:.2}% 99th {:.2}% max {:.2}%; asymmetry {:.4} (radius 1)", s.mean_edge_length(), 100.0 * e.median, 100.0 * e.p99, 100.0 * e.max, e.asymmetry);
    assert!(neg > 100);
    // measured: median 1.1%, 99th 2.6%, max 5.5%, asymmetry 0.0135
    assert!(e.median < 0.02, "median {}", e.median);
    assert!(e.p99 < 0.04, "99th percentile {}", e.p99);
    assert!(e.max < 0.08, "max {}", e.max);
    assert!(e.asymmetry < 0.02, "asymmetry {}", e.asymmetry);
}

#[test]
fn disconnected_components_get_infinite_distance() {
    let a = simplify::simplify(&icosphere(4), 600).mesh;
    let mut positions = a.positions.clone();
    let mut faces = a.faces.clone();
    let off = positions.len() as u32;
    positions.extend(a.positions.iter().map(|p| [p[0] + 3.0, p[1], p[2]]));
    faces.extend(a.faces.iter().map(|f| f.map(|i| i + off)));
    let s = GeodesicSolver::new(&positions, &faces, 1.0).unwrap();
    let d = s.distances_from(&[0, off as usize]).unwrap();
    let n = off as usize;
    for v in 0..n {
        assert!(d[(v, 0)].is_finite() && d[(v + n, 1)].is_finite());
        assert!(d[(v + n, 0)].is_infinite() && d[(v, 1)].is_infinite());
        // the same shape: the same distances on both copies
        assert!((d[(v, 0)] - d[(v + n, 1)]).abs() < 1e-9, "{v}");
    }
}

fn faust() -> Option<TriMesh> {
    let p = crate::common::shared_data("faust/registrations/tr_reg_000.off")?;
    let p = p.as_path();
    let bytes = std::fs::read(p).unwrap();
    let raw = io::read_mesh(
        &bytes,
        io::format_from_extension(p),
        &ReadOptions::default(),
    )
    .ok()?;
    Some(repair::repair(&raw).ok()?.mesh)
}

#[test]
fn faust_simplified_and_subdivided_distances_agree_with_the_original() {
    let Some(base) = faust() else {
        return;
    };
    let (base, _) = repair::normalise(&base).unwrap();
    // the original mesh's distances between the kept vertices are the reference (it has few
    // non-Delaunay edges and its asymmetry is small); Dijkstra on each mesh bounds from above
    let reference = GeodesicSolver::new(&base.positions, &base.faces, 1.0).unwrap();
    for (target, subdivisions) in [(1000usize, 0u32), (2000, 0), (5000, 0), (3500, 1)] {
        let simp = simplify::simplify(&base, target);
        let mut m = simp.mesh.clone();
        for _ in 0..subdivisions {
            m = heatcorr::mesh::generate::subdivide_midpoint(&m);
        }
        let n = m.positions.len();
        let (neg, worst) = negative_cotan_weights(&m);
        // sources among the kept vertices (midpoint subdivision appends, so indices stay)
        let sources = spread_sources(simp.kept.len(), 32);
        let original: Vec<usize> = sources.iter().map(|&s| simp.kept[s] as usize).collect();
        let dref = reference.distances_from(&original).unwrap();
        let mut line =
            format!("FAUST at {n} vertices ({neg} negative cotangent weights, worst {worst:.2}):");
        for kind in [LaplacianKind::Robust, LaplacianKind::Cotan] {
            // the default solver (intrinsic Delaunay), and the plain cotangent heat step
            let s = match kind {
                LaplacianKind::Robust => GeodesicSolver::new(&m.positions, &m.faces, 1.0).unwrap(),
                LaplacianKind::Cotan => solver(&m, kind),
            };
            let d = s.distances_from(&sources).unwrap();
            let (mut asym, mut rel, mut over) = (0.0f64, Vec::new(), 0.0f64);
            for (a, &sa) in sources.iter().enumerate() {
                for (b, &sb) in sources.iter().enumerate() {
                    asym = asym.max((d[(sb, a)] - d[(sa, b)]).abs());
                    let r = dref[(original[b], a)];
                    if r > 0.1 {
                        rel.push((d[(sb, a)] - r).abs() / r);
                    }
                }
            }
            for &sa in sources.iter().take(4) {
                let a = sources.iter().position(|&x| x == sa).unwrap();
                let dj = dijkstra_edge_distances(&m.positions, &m.faces, sa).unwrap();
                for v in 0..n {
                    over = over.max(d[(v, a)] - dj[v]);
                }
            }
            rel.sort_by(f64::total_cmp);
            let (med, p95) = (rel[rel.len() / 2], rel[95 * rel.len() / 100]);
            line += &format!(" {kind:?}: asymmetry {asym:.4}, vs original median {:.2}% 95th {:.2}%, above Dijkstra by at most {over:.4};", 100.0 * med, 100.0 * p95);
            if kind == LaplacianKind::Robust {
                assert!(asym < 0.05, "{n}: asymmetry {asym}");
                // measured (1001 (a non-manifold edge) / 2001 / 5000 / 13998 vertices): asymmetry
                // 0.034 / 0.030 / 0.021 / 0.016, median 1.8% / 1.2% / 0.6% / 0.5%, 95th 5.6% / 4.0% /
                // 1.5% / 1.4%, above Dijkstra <= 0.041 / 0.027 / 0.017 / 0.008 (at most about one
                // mean edge length h)
                assert!(med < 0.025 && p95 < 0.07, "{n}: median {med}, 95th {p95}");
                let h = s.mean_edge_length();
                assert!(over < 1.5 * h, "{n}: {over} above Dijkstra (h = {h})");
            } else {
                // the plain cotangent heat step: the defect that was reported by the bench
                assert!(
                    asym > 0.3 && p95 > 0.5,
                    "{n}: cotangent asymmetry {asym}, 95th {p95}"
                );
            }
        }
        println!("{line}");
    }
}

#[test]
fn a_non_manifold_mesh_keeps_its_non_manifold_edge_and_flips_the_rest() {
    // a simplified sphere with a fin: one extra triangle on an existing edge (three faces there)
    let mut m = simplify::simplify(&icosphere(5), 1000).mesh;
    let [a, b, _] = m.faces[0];
    let (p, q) = (m.positions[a as usize], m.positions[b as usize]);
    let mid = [
        0.5 * (p[0] + q[0]),
        0.5 * (p[1] + q[1]),
        0.5 * (p[2] + q[2]),
    ];
    let fin = m.positions.len() as u32;
    m.positions.push([1.1 * mid[0], 1.1 * mid[1], 1.1 * mid[2]]);
    m.faces.push([a, b, fin]);
    let s = GeodesicSolver::new(&m.positions, &m.faces, 1.0).unwrap();
    let method = heatcorr::geodesic::SourceDistances::method(&s);
    assert!(method.contains("intrinsic Delaunay"), "{method}");
    let p = m.positions.clone();
    let arc = move |a: usize, b: usize| {
        if a == fin as usize || b == fin as usize {
            return 0.0; // not on the sphere: left out
        }
        let (x, y) = (p[a], p[b]);
        (x[0] * y[0] + x[1] * y[1] + x[2] * y[2])
            .clamp(-1.0, 1.0)
            .acos()
    };
    let e = errors(&s, &spread_sources(m.positions.len() - 1, 16), &arc, 0.3);
    println!(
        "non-manifold sphere ({method}): median {:.2}% 99th {:.2}%, asymmetry {:.4}",
        100.0 * e.median,
        100.0 * e.p99,
        e.asymmetry
    );
    // measured: median 1.6%, 99th 4.9%, asymmetry 0.060 (h = 0.128 on the unit sphere); with the
    // whole non-manifold mesh left to the tufted-cover heat step and the mesh's own triangles for
    // steps II-III it was 2.2%, 6.8%, 0.068
    assert!(e.median < 0.025 && e.p99 < 0.07 && e.asymmetry < 0.08);
}
