//! SHOT descriptors: agreement with the original C++ code's output on FAUST (when ../shared/data is
//! present), invariances on generated meshes (always), speed.

use heatcorr::descriptors::normals::NormalWeighting;
use heatcorr::descriptors::shot::{
    shot, FrameWeighting, HistogramBinning, ShotDescriptors, ShotParams, SHOT_DIM,
};
use heatcorr::mesh::generate::{icosphere, permuted, rigid, scaled, torus};
use heatcorr::mesh::TriMesh;
use heatcorr::npy::read_npy_f32;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::path::PathBuf;

fn data_dir() -> Option<PathBuf> {
    crate::common::shared_data("")
}

fn read_off_private(text: &str) -> TriMesh {
    heatcorr::mesh::io::read_mesh(
        text.as_bytes(),
        Some(heatcorr::mesh::io::Format::Off),
        &Default::default(),
    )
    .expect("the OFF file parses")
}

fn surface_area(m: &TriMesh) -> f64 {
    m.faces
        .iter()
        .map(|f| {
            let [a, b, c] = f.map(|i| m.positions[i as usize]);
            let u = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
            let v = [c[0] - a[0], c[1] - a[1], c[2] - a[2]];
            let cr = [
                u[1] * v[2] - u[2] * v[1],
                u[2] * v[0] - u[0] * v[2],
                u[0] * v[1] - u[1] * v[0],
            ];
            0.5 * (cr[0] * cr[0] + cr[1] * cr[1] + cr[2] * cr[2]).sqrt()
        })
        .sum()
}

struct Agreement {
    mean_cos: f64,
    median_cos: f64,
    p5_cos: f64,
    frac_above_099: f64,
    mean_rel_l2: f64,
    median_rel_l2: f64,
    min_cos: f64,
    max_rel_l2: f64,
    invalid_mismatch: usize,
}

/// Per-row cosine similarity and relative L2 error ||ours - ref|| / ||ref|| over the rows the
/// reference computed (non-zero); a row we flag invalid there counts as cosine 0.
fn agreement(ours: &ShotDescriptors, reference: &[f32]) -> Agreement {
    let n = ours.n_vertices();
    let mut cosines = Vec::new();
    let mut rel = Vec::new();
    let mut invalid_mismatch = 0;
    for i in 0..n {
        let a = ours.row(i);
        let b = &reference[i * SHOT_DIM..(i + 1) * SHOT_DIM];
        let nb = b.iter().map(|&v| (v as f64).powi(2)).sum::<f64>().sqrt();
        let na = a.iter().map(|&v| (v as f64).powi(2)).sum::<f64>().sqrt();
        if (nb == 0.0) != ours.invalid[i] {
            invalid_mismatch += 1;
        }
        if nb == 0.0 {
            continue;
        }
        let dotp: f64 = a.iter().zip(b).map(|(&x, &y)| x as f64 * y as f64).sum();
        let diff = a
            .iter()
            .zip(b)
            .map(|(&x, &y)| (x as f64 - y as f64).powi(2))
            .sum::<f64>()
            .sqrt();
        cosines.push(if na > 0.0 { dotp / (na * nb) } else { 0.0 });
        rel.push(diff / nb);
    }
    let sorted = |mut v: Vec<f64>| {
        v.sort_by(|a, b| a.total_cmp(b));
        v
    };
    let c = sorted(cosines);
    let r = sorted(rel);
    let m = c.len();
    Agreement {
        mean_cos: c.iter().sum::<f64>() / m as f64,
        median_cos: c[m / 2],
        p5_cos: c[m / 20],
        frac_above_099: c.iter().filter(|&&v| v > 0.99).count() as f64 / m as f64,
        mean_rel_l2: r.iter().sum::<f64>() / m as f64,
        median_rel_l2: r[m / 2],
        min_cos: c[0],
        max_rel_l2: r[m - 1],
        invalid_mismatch,
    }
}

fn print_agreement(label: &str, a: &Agreement) {
    println!(
        "{label}: cosine mean {:.5} median {:.6} p5 {:.5} frac>0.99 {:.4}; min {:.6}; rel L2 mean {:.2e} median {:.2e} max {:.2e}; invalid mismatches {}",
        a.mean_cos, a.median_cos, a.p5_cos, a.frac_above_099, a.min_cos, a.mean_rel_l2, a.median_rel_l2, a.max_rel_l2,
        a.invalid_mismatch
    );
}

#[test]
fn reference_descriptors_load() {
    let Some(dir) = data_dir() else { return };
    let bytes = std::fs::read(dir.join("reference/tr_reg_000.shot.npy")).unwrap();
    let (shape, values) = read_npy_f32(&bytes).unwrap();
    assert_eq!(shape, vec![6890, SHOT_DIM]);
    assert!(values.iter().all(|v| v.is_finite()));
    // rows are L2-normalised (or zero)
    for row in values.chunks(SHOT_DIM) {
        let n: f64 = row.iter().map(|&v| (v as f64).powi(2)).sum::<f64>().sqrt();
        assert!(n == 0.0 || (n - 1.0).abs() < 1e-5, "row norm {n}");
    }
}

#[test]
fn agrees_with_the_original_code_on_faust() {
    let Some(dir) = data_dir() else { return };
    let mesh = read_off_private(
        &std::fs::read_to_string(dir.join("faust/registrations/tr_reg_000.off")).unwrap(),
    );
    let (_, reference) =
        read_npy_f32(&std::fs::read(dir.join("reference/tr_reg_000.shot.npy")).unwrap()).unwrap();
    let area = surface_area(&mesh);
    let radius = 0.09 * area.sqrt();
    println!("tr_reg_000: area {area:.6}, radius {radius:.6}");
    assert!((radius - 0.1198).abs() < 1e-4);

    let reference_params = ShotParams::reference_code(radius);
    let ours = shot(&mesh.positions, &mesh.faces, &reference_params);
    assert!(ours.values.iter().all(|v| v.is_finite()));
    let a_ref = agreement(&ours, &reference);
    print_agreement(
        "ReferenceCode (frame R-d^2, reference binning, unit-face-sum normals)",
        &a_ref,
    );

    let paper_frame = ShotParams {
        frame_weighting: FrameWeighting::Paper,
        ..reference_params
    };
    let a_paper = agreement(
        &shot(&mesh.positions, &mesh.faces, &paper_frame),
        &reference,
    );
    print_agreement(
        "Paper frame (R-d), reference binning, unit-face-sum normals",
        &a_paper,
    );

    let paper = ShotParams::paper(radius);
    let a_full_paper = agreement(&shot(&mesh.positions, &mesh.faces, &paper), &reference);
    print_agreement(
        "ShotParams::paper (R-d, corrected binning, area normals)",
        &a_full_paper,
    );

    let ref_frame_corrected = ShotParams {
        binning: HistogramBinning::Corrected,
        ..reference_params
    };
    let a_rc = agreement(
        &shot(&mesh.positions, &mesh.faces, &ref_frame_corrected),
        &reference,
    );
    print_agreement(
        "ReferenceCode frame, corrected binning, unit-face-sum normals",
        &a_rc,
    );

    let area_normals = ShotParams {
        normals: NormalWeighting::Area,
        ..reference_params
    };
    let a_an = agreement(
        &shot(&mesh.positions, &mesh.faces, &area_normals),
        &reference,
    );
    print_agreement("ReferenceCode frame and binning, area normals", &a_an);

    // Thresholds set from what this implementation reaches (max relative L2 error 2.8e-7, float32
    // rounding of the reference): every row must agree to 1e-6.
    assert_eq!(a_ref.invalid_mismatch, 0);
    assert!(
        a_ref.max_rel_l2 < 1e-6,
        "max relative L2 error {:e}",
        a_ref.max_rel_l2
    );
    assert!(a_ref.min_cos > 0.999_999, "min cosine {}", a_ref.min_cos);
    assert_eq!(a_ref.frac_above_099, 1.0);
    // and the quirks are real: the paper's frame weights change the descriptor substantially
    assert!(a_paper.mean_cos < 0.9);
}

/// A torus with every vertex jittered (no symmetric neighbourhoods, no exactly tied distances).
fn noisy_torus(seed: u64) -> TriMesh {
    let mut m = torus(1.0, 0.35, 80, 32);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    for p in m.positions.iter_mut() {
        for c in p.iter_mut() {
            *c += rng.random_range(-0.01..0.01);
        }
    }
    m
}

fn max_row_difference(
    a: &ShotDescriptors,
    b: &ShotDescriptors,
    map: impl Fn(usize) -> usize,
) -> (f32, usize) {
    let mut worst = 0f32;
    let mut rows_off = 0;
    for i in 0..a.n_vertices() {
        assert_eq!(
            a.invalid[i],
            b.invalid[map(i)],
            "vertex {i}: validity differs"
        );
        let d = a
            .row(i)
            .iter()
            .zip(b.row(map(i)))
            .map(|(x, y)| (x - y).abs())
            .fold(0f32, f32::max);
        if d > 1e-5 {
            rows_off += 1;
        }
        worst = worst.max(d);
    }
    (worst, rows_off)
}

fn assert_well_formed(d: &ShotDescriptors) {
    assert_eq!(d.values.len(), d.n_vertices() * SHOT_DIM);
    for i in 0..d.n_vertices() {
        let row = d.row(i);
        assert!(
            row.iter().all(|v| v.is_finite()),
            "vertex {i}: non-finite value"
        );
        let norm = row.iter().map(|&v| (v as f64).powi(2)).sum::<f64>().sqrt();
        if d.invalid[i] {
            assert_eq!(norm, 0.0, "invalid vertex {i} must have a zero row");
        } else {
            assert!((norm - 1.0).abs() < 1e-5, "vertex {i}: norm {norm}");
        }
    }
}

fn radius_for(m: &TriMesh) -> f64 {
    0.09 * surface_area(m).sqrt()
}

#[test]
fn invariant_under_rigid_motion() {
    let m = noisy_torus(1);
    let params = ShotParams::paper(radius_for(&m));
    let a = shot(&m.positions, &m.faces, &params);
    assert_well_formed(&a);
    assert_eq!(a.invalid.iter().filter(|&&b| b).count(), 0);
    let moved = rigid(&m, [0.7, -1.3, 2.1], [3.0, -0.5, 10.0]);
    let b = shot(&moved.positions, &moved.faces, &params);
    let (worst, off) = max_row_difference(&a, &b, |i| i);
    println!("rigid motion (paper): max |difference| {worst:e}, rows off by > 1e-5: {off}");
    assert!(worst < 1e-5, "max difference {worst}");

    // The reference code's frame keeps the eigen solver's sign on tied votes (an even neighbour count
    // split exactly in half: here, with about 65 neighbours, some 5% of the vertices per axis), which
    // a rotation can change: most rows, not all, survive a rotation.
    let rp = ShotParams::reference_code(radius_for(&m));
    let a = shot(&m.positions, &m.faces, &rp);
    let b = shot(&moved.positions, &moved.faces, &rp);
    let (_, off) = max_row_difference(&a, &b, |i| i);
    println!(
        "rigid motion (reference code): rows off by > 1e-5: {off} of {}",
        a.n_vertices()
    );
    assert!(off > 0 && (off as f64) < 0.15 * a.n_vertices() as f64);
}

#[test]
fn invariant_under_vertex_and_face_permutation() {
    let m = noisy_torus(2);
    let n = m.positions.len();
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let mut perm: Vec<u32> = (0..n as u32).collect();
    let mut order: Vec<usize> = (0..m.faces.len()).collect();
    for i in (1..n).rev() {
        perm.swap(i, rng.random_range(0..=i));
    }
    for i in (1..order.len()).rev() {
        order.swap(i, rng.random_range(0..=i));
    }
    let pm = permuted(&m, &perm, &order);
    for params in [
        ShotParams::paper(radius_for(&m)),
        ShotParams::reference_code(radius_for(&m)),
    ] {
        let a = shot(&m.positions, &m.faces, &params);
        let b = shot(&pm.positions, &pm.faces, &params);
        assert_well_formed(&b);
        let (worst, _) = max_row_difference(&a, &b, |i| perm[i] as usize);
        println!(
            "permutation ({:?}): max |difference| {worst:e}",
            params.frame_weighting
        );
        assert!(worst < 1e-5, "max difference {worst}");
    }
}

#[test]
fn scale_invariant_when_the_radius_scales() {
    let m = noisy_torus(3);
    let r = radius_for(&m);
    let a = shot(&m.positions, &m.faces, &ShotParams::paper(r));
    for s in [0.01, 3.7, 250.0] {
        let big = scaled(&m, s);
        let b = shot(&big.positions, &big.faces, &ShotParams::paper(r * s));
        let (worst, _) = max_row_difference(&a, &b, |i| i);
        println!("scale {s} (paper): max |difference| {worst:e}");
        assert!(worst < 1e-5, "scale {s}: max difference {worst}");
    }
    // the reference code's frame weights R - d^2 are not scale invariant (and above R = 1 some become
    // negative; here R = 0.67 after scaling)
    let rp = ShotParams::reference_code(r);
    let a = shot(&m.positions, &m.faces, &rp);
    let big = scaled(&m, 2.0);
    let b = shot(
        &big.positions,
        &big.faces,
        &ShotParams::reference_code(r * 2.0),
    );
    let (_, off) = max_row_difference(&a, &b, |i| i);
    println!(
        "scale 2 (reference code): rows off by > 1e-5: {off} of {}",
        a.n_vertices()
    );
    assert!(off > a.n_vertices() / 2);
}

#[test]
fn too_few_neighbours_and_bad_input_are_flagged_not_nan() {
    let m = icosphere(3);
    // a radius below the edge length: nobody has 5 neighbours
    let tiny = shot(&m.positions, &m.faces, &ShotParams::paper(1e-3));
    assert!(tiny.invalid.iter().all(|&b| b));
    assert_well_formed(&tiny);

    // an outlier vertex far away, a non-finite vertex, a collinear cluster: flagged, others intact
    let mut p = m.positions.clone();
    let base = p.len();
    p.push([50.0, 0.0, 0.0]);
    p.push([f64::NAN, 0.0, 0.0]);
    for k in 0..8 {
        p.push([-50.0 + 0.01 * k as f64, 0.0, 0.0]);
    }
    let mut faces = m.faces.clone();
    faces.push([base as u32, base as u32 + 1, 0]);
    let d = shot(&p, &faces, &ShotParams::paper(0.4));
    assert_well_formed(&d);
    assert!(d.invalid[base] && d.invalid[base + 1]);
    assert!(
        (base + 2..base + 10).all(|i| d.invalid[i]),
        "collinear neighbourhoods give no frame"
    );
    assert!(d.invalid[..base].iter().all(|&b| !b));

    // radius zero, negative or NaN, and an empty mesh
    for r in [0.0, -1.0, f64::NAN, f64::INFINITY] {
        let d = shot(&m.positions, &m.faces, &ShotParams::paper(r));
        assert!(d.invalid.iter().all(|&b| b));
        assert_well_formed(&d);
    }
    let empty = shot(&[], &[], &ShotParams::paper(1.0));
    assert_eq!(empty.n_vertices(), 0);
    assert!(empty.values.is_empty());
}
