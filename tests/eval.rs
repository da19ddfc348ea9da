//! Tests of the evaluation additions: the descriptor-only ZoomOut baseline and partial sources
//! (`mesh::cut` with `eval::partial`), on generated meshes and, when ../shared/data is present, FAUST.

use heatcorr::eval::{baseline, partial};
use heatcorr::matching::ZoomOutParams;
use heatcorr::mesh::cut::cut_geodesic_ball;
use heatcorr::mesh::io::{self, Format, ReadOptions};
use heatcorr::mesh::repair::{is_non_manifold, topology_warnings, total_area};
use heatcorr::mesh::{generate, TriMesh};
use heatcorr::pipeline;
use heatcorr::shape::{PreprocessParams, Shape};
use heatcorr::spectral::LaplacianKind;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// A smooth closed shape without symmetries (a radially modulated icosphere).
fn bumpy(levels: u32) -> TriMesh {
    let mut m = generate::icosphere(levels);
    for p in m.positions.iter_mut() {
        let r = 1.0 + 0.25 * (3.0 * p[0]).sin() * (2.0 * p[1]).cos() + 0.1 * (5.0 * p[2]).sin();
        *p = [p[0] * r * 1.3, p[1] * r, p[2] * r * 0.8];
    }
    m
}

fn params(k: usize) -> PreprocessParams {
    PreprocessParams {
        k,
        ..PreprocessParams::default()
    }
}

fn shape(m: &TriMesh, k: usize) -> Shape {
    let bytes = io::write_mesh(m, Format::Ply);
    pipeline::preprocess(
        &bytes,
        Some(Format::Ply),
        &params(k),
        &ReadOptions::default(),
    )
    .unwrap()
    .0
}

fn random_perm(n: usize, seed: u64) -> Vec<u32> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut p: Vec<u32> = (0..n as u32).collect();
    for i in (1..n).rev() {
        p.swap(i, rng.random_range(0..=i));
    }
    p
}

/// `x` moved rigidly, its vertices and faces relabelled: the copy and the permutation (vertex i of
/// `x` is vertex `perm[i]` of the copy).
fn moved_relabelled_copy(x: &TriMesh) -> (TriMesh, Vec<u32>) {
    let perm = random_perm(x.positions.len(), 3);
    let faces: Vec<usize> = random_perm(x.faces.len(), 4)
        .into_iter()
        .map(|f| f as usize)
        .collect();
    let y = generate::permuted(
        &generate::rigid(x, [0.3, -0.7, 1.1], [2.0, -1.0, 0.5]),
        &perm,
        &faces,
    );
    (y, perm)
}

/// Mean Euclidean distance (on the unit-area target) between mapped and true target vertices.
fn mean_distance(t: &Shape, map: &[u32], truth: &[u32]) -> f64 {
    let lift = |v: u32| t.mesh.positions[t.upload_lift[v as usize].nearest as usize];
    map.iter()
        .zip(truth)
        .map(|(&a, &b)| {
            let (p, q) = (lift(a), lift(b));
            ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2)).sqrt()
        })
        .sum::<f64>()
        / map.len() as f64
}

#[test]
fn descriptor_zoomout_recovers_a_moved_and_relabelled_copy() {
    let x = bumpy(4);
    let n = x.positions.len();
    let (y, perm) = moved_relabelled_copy(&x);
    let (sx, sy) = (shape(&x, 40), shape(&y, 40));
    let zo = ZoomOutParams {
        k_start: 10,
        k_end: 40,
        step: 5,
    };
    let b = baseline::descriptor_zoomout(&sx, &sy, &zo).unwrap();
    assert_eq!(b.map.len(), n);
    assert_eq!(b.confidence.len(), n);
    // SHOT is invariant to rigid motions and relabelling: the descriptor map is the true one, and
    // ZoomOut, started from the true map, keeps it
    let exact_nn = (0..n)
        .filter(|&i| sy.processing_to_upload[b.initial_map[i] as usize] == perm[i])
        .count();
    let exact = (0..n).filter(|&i| b.map[i] == perm[i]).count();
    assert!(exact_nn as f64 > 0.99 * n as f64, "{exact_nn} of {n}");
    assert!(exact as f64 > 0.99 * n as f64, "{exact} of {n}");
    // a swapped pair of inputs gives the inverse relabelling
    let back = baseline::descriptor_zoomout(&sy, &sx, &zo).unwrap();
    let inverse_ok = (0..n)
        .filter(|&i| back.map[perm[i] as usize] == i as u32)
        .count();
    assert!(inverse_ok as f64 > 0.99 * n as f64);
}

/// The descriptor nearest-neighbour baseline, on SHOT as it is and heat-diffused: both are invariant
/// to rigid motions and relabelling (diffusion is intrinsic, and `Phi Phi^T` does not depend on the
/// eigenvectors' signs), so a moved, relabelled copy maps to itself; on a bent copy the blend gives
/// another map (the option is not a no-op).
#[test]
fn descriptor_nearest_neighbour_maps_a_moved_relabelled_copy_with_and_without_diffusion() {
    use heatcorr::descriptors::diffusion::DescriptorDiffusion;
    let x = bumpy(4);
    let n = x.positions.len();
    let (y, perm) = moved_relabelled_copy(&x);
    let (sx, sy) = (shape(&x, 40), shape(&y, 40));
    let d = DescriptorDiffusion {
        t: 0.002,
        beta: 0.5,
    };
    for diffusion in [None, Some((d, 30))] {
        let (map, pm) = baseline::descriptor_nearest_neighbour_lifted(&sx, &sy, diffusion).unwrap();
        assert_eq!((map.len(), pm.len()), (n, sx.n_vertices()));
        let exact = (0..n).filter(|&i| map[i] == perm[i]).count();
        assert!(
            exact as f64 > 0.99 * n as f64,
            "{diffusion:?}: {exact} of {n}"
        );
    }
    // the blend moved the descriptors: a different map on a bent copy
    let bent = shape(&generate::bend(&x, 0.4), 40);
    let (plain, _) = baseline::descriptor_nearest_neighbour_lifted(&sx, &bent, None).unwrap();
    let (diffused, _) =
        baseline::descriptor_nearest_neighbour_lifted(&sx, &bent, Some((d, 30))).unwrap();
    let truth: Vec<u32> = (0..n as u32).collect();
    let (e_plain, e_diffused) = (
        mean_distance(&bent, &plain, &truth),
        mean_distance(&bent, &diffused, &truth),
    );
    assert!(plain != diffused);
    eprintln!("bent copy: mean distance {e_plain:.4} (SHOT) vs {e_diffused:.4} (diffused)");
    // more eigenpairs than the shape has: an error, not a panic
    assert!(baseline::descriptor_nearest_neighbour_lifted(&sx, &sy, Some((d, 41))).is_err());
}

#[test]
fn descriptor_zoomout_improves_on_descriptors_for_a_bent_copy() {
    // a near-isometric deformation: SHOT changes, the nearest neighbour makes errors, ZoomOut
    // removes most of them (identity ground truth)
    let x = bumpy(4);
    let y = generate::bend(&x, 0.4);
    let (sx, sy) = (shape(&x, 40), shape(&y, 40));
    let zo = ZoomOutParams {
        k_start: 10,
        k_end: 40,
        step: 5,
    };
    let b = baseline::descriptor_zoomout(&sx, &sy, &zo).unwrap();
    let truth: Vec<u32> = (0..x.positions.len() as u32).collect();
    let nn_upload: Vec<u32> = b
        .initial_map
        .iter()
        .map(|&v| sy.processing_to_upload[v as usize])
        .collect();
    let d_nn = mean_distance(&sy, &nn_upload, &truth);
    let d_zo = mean_distance(&sy, &b.map, &truth);
    eprintln!("bent copy: mean distance descriptor NN {d_nn:.4}, + ZoomOut {d_zo:.4}");
    assert!(d_zo < 0.5 * d_nn, "NN {d_nn}, ZoomOut {d_zo}");
    assert!(d_zo < 0.05);
}

#[test]
fn baseline_rejects_shapes_without_descriptors() {
    let x = shape(&bumpy(3), 20);
    let mut broken = x.clone();
    broken.shot.truncate(10);
    let zo = ZoomOutParams {
        k_start: 10,
        k_end: 20,
        step: 5,
    };
    assert!(baseline::descriptor_zoomout(&broken, &x, &zo).is_err());
    assert!(baseline::descriptor_zoomout(&x, &broken, &zo).is_err());
    // k_end beyond the basis is an error, not a panic
    let zo_bad = ZoomOutParams { k_end: 99, ..zo };
    assert!(baseline::descriptor_zoomout(&x, &x, &zo_bad).is_err());
}

#[test]
fn a_cut_source_preprocesses_as_a_manifold_shape_with_composed_truth() {
    let m = bumpy(4);
    let seed = partial::seed_vertex("bumpy -> bumpy #0", m.positions.len());
    let c = cut_geodesic_ball(&m, seed, 0.2).unwrap();
    assert!(c.removed_area_fraction >= 0.2 && c.removed_area_fraction < 0.22);
    let s = shape(&c.mesh, 30);
    // the cut is a clean open surface: cotangent Laplacian, every vertex kept in order
    assert_eq!(s.laplacian, LaplacianKind::Cotan);
    assert_eq!(s.upload_vertices, c.mesh.positions.len());
    // ground truth through the index map: each partial vertex is its original vertex
    let all: Vec<u32> = (0..m.positions.len() as u32).collect();
    let (xs, gt, _) = partial::compose_truth(&c.to_original, m.positions.len(), &all, &all);
    assert_eq!(xs.len(), c.mesh.positions.len());
    for (&x, &g) in xs.iter().zip(&gt) {
        assert_eq!(c.mesh.positions[x as usize], m.positions[g as usize]);
    }
    // the partial shape matched to the full one by the baseline lands near the truth for most
    // vertices away from the cut
    let full = shape(&m, 30);
    let zo = ZoomOutParams {
        k_start: 10,
        k_end: 30,
        step: 5,
    };
    let b = baseline::descriptor_zoomout(&s, &full, &zo).unwrap();
    let near = partial::near_cut(&c, 0.3 * total_area(&m.positions, &m.faces).sqrt()).unwrap();
    let far: Vec<usize> = (0..xs.len()).filter(|&i| !near[xs[i] as usize]).collect();
    assert!(!far.is_empty());
    let mapped: Vec<u32> = far.iter().map(|&i| b.map[xs[i] as usize]).collect();
    let truth: Vec<u32> = far.iter().map(|&i| gt[i]).collect();
    let d = mean_distance(&full, &mapped, &truth);
    eprintln!("partial (20% cut) -> full, far from the cut: mean distance {d:.4}");
    assert!(d < 0.1, "{d}");
}

#[test]
fn faust_registration_cut_is_valid() {
    let Some(path) = crate::common::shared_data("faust/registrations/tr_reg_080.off") else {
        return;
    };
    let bytes = std::fs::read(&path).unwrap();
    let m = io::read_mesh(
        &bytes,
        io::format_from_extension(&path),
        &ReadOptions::default(),
    )
    .unwrap();
    let mut overshoot = 0;
    for (name, frac) in [("a", 0.1), ("b", 0.2), ("c", 0.3), ("d", 0.2), ("e", 0.2)] {
        // a plain ball may sever a limb and lose it (more area removed than asked)
        let seed = partial::seed_vertex(name, m.positions.len());
        let plain = cut_geodesic_ball(&m, seed, frac).unwrap();
        assert!(plain.removed_area_fraction >= frac);
        if plain.removed_area_fraction > frac + 0.02 {
            overshoot += 1;
        }
        // cut_to_fraction keeps within the tolerance
        let (c, _) = partial::cut_to_fraction(&m, name, frac, 0.02).unwrap();
        assert!(
            c.removed_area_fraction >= frac && c.removed_area_fraction <= frac + 0.02,
            "{name}: removed {}",
            c.removed_area_fraction
        );
        let w = topology_warnings(&c.mesh);
        assert!(!is_non_manifold(&w), "{w:?}");
        assert!(!c.cut_boundary.is_empty());
        for (i, &o) in c.to_original.iter().enumerate() {
            assert_eq!(c.mesh.positions[i], m.positions[o as usize]);
        }
    }
    eprintln!("plain geodesic balls that overshot by more than 0.02: {overshoot} of 5");
}

/// Topological noise on FAUST: tr_reg_096 stands with its arms along its body; `topology:P` welds
/// more vertices as P grows (arm to torso), keeps every kept vertex where it was, and leaves the
/// surface non-manifold where it glued; tr_reg_080 is untouched at 1 %.
#[test]
fn faust_surfaces_that_touch_are_glued() {
    use heatcorr::eval::degrade::{degrade, Degradation, Degraded};
    let degrade =
        |m: &heatcorr::mesh::TriMesh, d: Degradation, name: &str| match degrade(m, d, name) {
            Ok(Degraded::Cut(c)) => c,
            other => panic!("{d}: {other:?}"),
        };
    let (Some(arms), Some(apart)) = (
        crate::common::shared_data("faust/registrations/tr_reg_096.off"),
        crate::common::shared_data("faust/registrations/tr_reg_080.off"),
    ) else {
        return;
    };
    let read = |p: &std::path::Path| {
        io::read_mesh(&std::fs::read(p).unwrap(), None, &ReadOptions::default()).unwrap()
    };
    let (m, other) = (read(&arms), read(&apart));
    let mut welded = Vec::new();
    for level in [1.0, 2.0, 4.0] {
        let g = degrade(&m, Degradation::Topology(level), "tr_reg_096");
        for (i, &o) in g.to_original.iter().enumerate() {
            assert_eq!(g.mesh.positions[i], m.positions[o as usize]);
        }
        welded.push(m.n_vertices() - g.mesh.n_vertices());
        assert!(
            is_non_manifold(&topology_warnings(&g.mesh)),
            "topology:{level}"
        );
    }
    eprintln!("tr_reg_096: vertices welded at 1 / 2 / 4 %: {welded:?}");
    assert!(
        welded[0] > 10 && welded[0] < welded[1] && welded[1] < welded[2],
        "{welded:?}"
    );
    assert!(welded[2] < m.n_vertices() / 3, "{welded:?}");
    let g = degrade(&other, Degradation::Topology(1.0), "tr_reg_080");
    assert_eq!(g.mesh.faces, other.faces);
}

/// An untrained two-block FM-Net (fixed seed) with functional maps of size `k_net`, for shapes
/// preprocessed with `params(k_card)`.
fn small_model(k_net: usize, k_card: usize) -> heatcorr::fmnet::model_file::FmNetModel {
    use heatcorr::fmnet::{FmNet, FmNetConfig};
    let config = FmNetConfig {
        blocks: 2,
        init_seed: 7,
        ..FmNetConfig::default()
    };
    heatcorr::fmnet::model_file::FmNetModel {
        net: FmNet::init(&config, &burn::tensor::Device::flex()).unwrap(),
        config,
        k: k_net,
        preprocess: Some(params(k_card)),
        train: None,
        precision: Default::default(),
        input_diffusion: None,
        weights_sha256: None,
    }
}

/// `match --refine none` preprocesses only the eigenpairs the network reads (the model's k), not
/// the card's larger k that ZoomOut uses. The map must not change: the first k eigenpairs do not
/// depend on how many more were computed (a sign flip of a basis vector is absorbed by C).
#[test]
fn a_network_map_needs_only_the_networks_eigenpairs() {
    use burn::tensor::Device;
    use heatcorr::correspond::{correspond, CorrespondOptions};
    use heatcorr::fmnet::model_file::FmNetModel;
    use heatcorr::fmnet::FmNet;

    let x = bumpy(3);
    let y = generate::bend(&x, 0.6);
    let (k_net, k_card) = (20, 40);
    let model = small_model(k_net, k_card);
    let opts = CorrespondOptions::default();
    let full = correspond(&model, &shape(&x, k_card), &shape(&y, k_card), &opts).unwrap();
    let (sx, sy) = (shape(&x, k_net), shape(&y, k_net));
    assert!(sx
        .params
        .network_compatible(model.preprocess.as_ref().unwrap()));
    let lean = correspond(&model, &sx, &sy, &opts).unwrap();
    let same = full
        .map
        .iter()
        .zip(&lean.map)
        .filter(|(a, b)| a == b)
        .count();
    println!("{same} of {} matches identical", full.map.len());
    assert_eq!(same, full.map.len());
    let dc = full
        .confidence
        .iter()
        .zip(&lean.confidence)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    assert!(dc < 1e-4, "confidence differs by {dc}");

    // the orientation-aware solve: a map of every vertex; a negative or NaN weight is refused
    let oriented = CorrespondOptions {
        fmap_orientation: Some(10.0),
        ..CorrespondOptions::default()
    };
    let m = correspond(&model, &sx, &sy, &oriented).unwrap();
    assert_eq!(m.fmap_orientation, 10.0);
    assert_eq!(m.map.len(), sx.mesh.n_vertices());
    // a model trained through the oriented solve uses it unless told otherwise
    let trained_oriented = FmNetModel {
        // the same seed: the same weights
        net: FmNet::init(&model.config, &Device::flex()).unwrap(),
        config: model.config.clone(),
        k: model.k,
        preprocess: model.preprocess.clone(),
        train: Some(heatcorr::fmnet::train::TrainConfig {
            weights: heatcorr::fmnet::loss::LossWeights {
                fmap_orientation: 10.0,
                ..Default::default()
            },
            ..Default::default()
        }),
        precision: Default::default(),
        input_diffusion: None,
        weights_sha256: None,
    };
    let by_default =
        correspond(&trained_oriented, &sx, &sy, &CorrespondOptions::default()).unwrap();
    assert_eq!(by_default.fmap_orientation, 10.0);
    assert_eq!(by_default.map, m.map);
    let plain = correspond(&model, &sx, &sy, &CorrespondOptions::default()).unwrap();
    assert_eq!(plain.fmap_orientation, 0.0);
    let told_plain = CorrespondOptions {
        fmap_orientation: Some(0.0),
        ..CorrespondOptions::default()
    };
    let told = correspond(&trained_oriented, &sx, &sy, &told_plain).unwrap();
    assert_eq!((told.fmap_orientation, &told.map), (0.0, &plain.map));
    assert!(m.map.iter().all(|&v| (v as usize) < sy.mesh.n_vertices()));
    for bad in [-1.0, f64::NAN] {
        let o = CorrespondOptions {
            fmap_orientation: Some(bad),
            ..CorrespondOptions::default()
        };
        assert!(correspond(&model, &sx, &sy, &o).is_err(), "weight {bad}");
    }

    // fewer eigenpairs than the network reads, or another SHOT radius: refused, not guessed
    let short = shape(&x, k_net - 1);
    assert!(correspond(&model, &short, &sy, &opts).is_err());
    let other_radius = PreprocessParams {
        shot_radius: 0.05,
        ..params(k_card)
    };
    assert!(!other_radius.network_compatible(&params(k_card)));
    assert!(params(k_net).network_compatible(&params(k_card)));
}

/// Orientation-aware operators kept with a shape (`preprocess --out`, `Shape::orientation`) are
/// read instead of computed when the model's functional-map size matches, and give the map the
/// computed ones give, through a shape file round trip; kept for another size, they are ignored.
#[test]
fn stored_orientation_operators_give_the_computed_map() {
    use heatcorr::correspond::{attach_orientation_operators, correspond, CorrespondOptions};

    let x = bumpy(3);
    let y = generate::bend(&x, 0.6);
    let model = small_model(20, 40);
    let opts = CorrespondOptions {
        fmap_orientation: Some(10.0),
        ..CorrespondOptions::default()
    };
    let (sx, sy) = (shape(&x, 40), shape(&y, 40));
    let computed = correspond(&model, &sx, &sy, &opts).unwrap();
    let with_ops = |s: &Shape, k: usize| {
        let mut s = s.clone();
        attach_orientation_operators(&mut s, k).unwrap();
        let read = Shape::from_bytes(&s.to_bytes()).unwrap();
        assert_eq!(read.orientation, s.orientation);
        read
    };
    let (ox, oy) = (with_ops(&sx, 20), with_ops(&sy, 20));
    let stored = correspond(&model, &ox, &oy, &opts).unwrap();
    assert_eq!(stored.map, computed.map);
    assert_eq!(stored.confidence, computed.confidence);
    assert_eq!(stored.fmap_iterations, computed.fmap_iterations);

    // they are read: the source's operators negated (the target's kept) change the solve
    let mut flipped = ox.clone();
    for op in &mut flipped.orientation.as_mut().unwrap().ops {
        *op = -&*op;
    }
    let from_flipped = correspond(&model, &flipped, &oy, &opts).unwrap();
    assert_ne!(from_flipped.confidence, computed.confidence);

    // kept for another basis size: computed for the model's
    let (wx, wy) = (with_ops(&sx, 30), with_ops(&sy, 30));
    let other = correspond(&model, &wx, &wy, &opts).unwrap();
    assert_eq!(other.map, computed.map);
    assert_eq!(other.confidence, computed.confidence);

    // more eigenfunctions than the shape has, or none: refused
    let mut s = sx.clone();
    assert!(attach_orientation_operators(&mut s, 41).is_err());
    assert!(attach_orientation_operators(&mut s, 0).is_err());
    assert!(s.orientation.is_none());
}

/// `zoomout-select` through [`correspond`] reuses the per-vertex features of its one network pass
/// for the learned-feature start; from cached spectral coefficients
/// ([`correspond_with_features`], the service's path) it runs the network again. Both must select
/// from the same three starts: the same scores, the same choice, the same map.
#[test]
fn zoomout_select_from_kept_features_equals_the_cached_path() {
    use heatcorr::correspond::{
        correspond, correspond_with_features, spectral_features, CorrespondOptions, Refine,
    };

    let x = bumpy(3);
    let y = generate::bend(&x, 0.6);
    let model = small_model(20, 40);
    let (sx, sy) = (shape(&x, 40), shape(&y, 40));
    let opts = CorrespondOptions {
        refine: Refine::ZoomoutSelect,
        ..CorrespondOptions::default()
    };
    let direct = correspond(&model, &sx, &sy, &opts).unwrap();
    let (fx, fy) = (
        spectral_features(&model, &sx).unwrap(),
        spectral_features(&model, &sy).unwrap(),
    );
    let cached = correspond_with_features(&model, &sx, &fx, &sy, &fy, &opts).unwrap();
    let selection = |c: &heatcorr::correspond::Correspondence| {
        serde_json::to_value(
            c.selection
                .as_ref()
                .expect("zoomout-select reports its selection"),
        )
        .unwrap()
    };
    assert_eq!(selection(&direct), selection(&cached));
    assert_eq!(direct.map, cached.map);
    assert_eq!(direct.confidence, cached.confidence);
}

/// `zoomout-select`'s margin: another start's answer replaces the network's only if it scores higher
/// by more than the margin. At margin 0 the best-scored start wins; at a margin just above the
/// winner's lead the network's ZoomOut answer comes back (the same map as `Refine::Zoomout`); a
/// margin outside [0, 2] is an error.
#[test]
fn zoomout_select_keeps_the_network_answer_within_the_margin() {
    use heatcorr::correspond::{correspond, CorrespondOptions, Refine};

    let x = bumpy(3);
    let y = generate::bend(&x, 0.6);
    // an untrained model: its start is a poor one, so another start can win the selection
    let model = small_model(20, 40);
    let (sx, sy) = (shape(&x, 40), shape(&y, 40));
    let select = |margin| CorrespondOptions {
        refine: Refine::ZoomoutSelect,
        select_margin: Some(margin),
        ..CorrespondOptions::default()
    };
    let zoomout = correspond(
        &model,
        &sx,
        &sy,
        &CorrespondOptions {
            refine: Refine::Zoomout,
            ..CorrespondOptions::default()
        },
    )
    .unwrap();
    let free = correspond(&model, &sx, &sy, &select(0.0)).unwrap();
    let sel = free.selection.as_ref().unwrap();
    assert_eq!(sel.margin, 0.0);
    let (other, other_score) = if sel.features.score > sel.descriptors.score {
        ("features", sel.features.score)
    } else {
        ("descriptors", sel.descriptors.score)
    };
    let lead = other_score - sel.network.score;
    assert!(
        lead > 0.0,
        "the untrained network's start won ({sel:?}): the test needs a pair where it loses"
    );
    assert_eq!(sel.chosen, other);
    assert_ne!(
        free.map, zoomout.map,
        "the other start gave the network's map"
    );
    // within the margin: the network's ZoomOut answer
    let held = correspond(&model, &sx, &sy, &select(lead * 1.01)).unwrap();
    let hsel = held.selection.as_ref().unwrap();
    assert_eq!(hsel.chosen, "network");
    assert_eq!(hsel.margin, lead * 1.01);
    assert_eq!(held.map, zoomout.map);
    assert_eq!(held.confidence, zoomout.confidence);
    // just under the lead: still the other start
    let under = correspond(&model, &sx, &sy, &select(lead * 0.99)).unwrap();
    assert_eq!(under.selection.as_ref().unwrap().chosen, other);
    assert_eq!(under.map, free.map);
    for bad in [-0.01, 2.5, f64::NAN] {
        assert!(
            correspond(&model, &sx, &sy, &select(bad)).is_err(),
            "margin {bad}"
        );
    }
}

/// A bent pair for the pullback: the source mesh, the untrained network (20 eigenfunctions), both
/// shapes (k = 40), and the dense pullback solve C_YX^T = (B B^T + eps I)^-1 B A^T (the forward
/// solve's ridge) of the network's coefficients, k x k.
struct PullbackPair {
    x: TriMesh,
    model: heatcorr::fmnet::model_file::FmNetModel,
    sx: Shape,
    sy: Shape,
    c_yx_t: faer::Mat<f64>,
    k: usize,
}

fn pullback_pair() -> PullbackPair {
    use faer::linalg::solvers::Solve;
    use heatcorr::correspond::spectral_features;
    use heatcorr::fmnet::fmap_layer::RIDGE;
    let x = bumpy(3);
    let y = generate::bend(&x, 0.6);
    let model = small_model(20, 40);
    let (sx, sy) = (shape(&x, 40), shape(&y, 40));
    let (fx, fy) = (
        spectral_features(&model, &sx).unwrap(),
        spectral_features(&model, &sy).unwrap(),
    );
    let (a, b) = (fx.coefficients.as_ref(), fy.coefficients.as_ref());
    let mut s = b * b.transpose();
    let k = s.nrows();
    let eps = RIDGE * (0..k).map(|i| s[(i, i)]).sum::<f64>() / k as f64;
    for i in 0..k {
        s[(i, i)] += eps;
    }
    let c_yx_t = s.partial_piv_lu().solve(b * a.transpose());
    PullbackPair {
        x,
        model,
        sx,
        sy,
        c_yx_t,
        k,
    }
}

/// The solve without the orientation-aware term and with a square ZoomOut slope: the pullback
/// (`partial_source`) or the forward one.
fn plain(partial_source: bool) -> heatcorr::correspond::CorrespondOptions {
    heatcorr::correspond::CorrespondOptions {
        fmap_orientation: Some(0.0),
        partial_source,
        zoomout_slope: Some(1.0),
        ..Default::default()
    }
}

impl PullbackPair {
    /// The processing map that `correspond` gives with `o`.
    fn map(&self, o: &heatcorr::correspond::CorrespondOptions) -> Vec<u32> {
        heatcorr::correspond::correspond(&self.model, &self.sx, &self.sy, o)
            .unwrap()
            .processing_map
    }

    /// The nearest-neighbour map of `c` (source columns of C_YX^T, or its transpose).
    fn map_of(&self, c: faer::MatRef<'_, f64>) -> Vec<u32> {
        let phi_x = self.sx.eigenvectors.subcols(0, self.k);
        let phi_y = self.sy.eigenvectors.subcols(0, self.k);
        heatcorr::matching::point_map_from_fmap(phi_x, phi_y, c).unwrap()
    }
}

/// `partial_source` solves the pullback: C_YX from `A ~= C_YX B` (normal equations
/// `C_YX^T = (B B^T + eps I)^-1 B A^T`, the same ridge as the forward solve), and maps with C_YX^T
/// where C_XY stands. Checked against that dense solve on a bent pair, whose C is not symmetric, so
/// a missing or extra transpose shows.
#[test]
fn a_partial_source_solves_the_pullback() {
    let p = pullback_pair();
    let got = p.map(&plain(true));
    let forward = p.map(&plain(false));
    let want = p.map_of(p.c_yx_t.as_ref());
    assert_eq!(got, want);
    // the forward solve is another map here (C is not orthogonal between these features)
    let differ = got.iter().zip(&forward).filter(|(a, b)| a != b).count();
    assert!(differ > 0, "the two solves gave the same map");
    // the untransposed C_YX maps differently: the check above can tell them apart
    let wrong = p.map_of(p.c_yx_t.transpose());
    assert_ne!(wrong, want);
}

/// A slope s below 1 maps from the first round(k s) source columns of the pullback's C; a slope
/// outside (0, 1] is refused.
#[test]
fn a_slanted_partial_source_maps_from_the_first_source_columns() {
    use heatcorr::correspond::{correspond, CorrespondOptions};
    let p = pullback_pair();
    let want = p.map_of(p.c_yx_t.as_ref());
    // slanted: the first 11 of the 20 source columns (round(20 * 0.55)), another map
    let slanted = CorrespondOptions {
        zoomout_slope: Some(0.55),
        ..plain(true)
    };
    let want_slanted = p.map_of(p.c_yx_t.subcols(0, 11));
    assert_eq!(p.map(&slanted), want_slanted);
    assert_ne!(want_slanted, want);
    for bad in [0.0, 1.5, f64::NAN] {
        let o = CorrespondOptions {
            zoomout_slope: Some(bad),
            ..plain(true)
        };
        assert!(
            correspond(&p.model, &p.sx, &p.sy, &o).is_err(),
            "slope {bad}"
        );
    }
}

/// By default a partial source's slope is its area over the target's.
#[test]
fn a_partial_sources_default_slope_is_its_area_over_the_targets() {
    use heatcorr::correspond::CorrespondOptions;
    let p = pullback_pair();
    let share = heatcorr::correspond::partial_slope(&p.sx, &p.sy);
    let area = |s: &heatcorr::shape::Shape| s.mass.iter().sum::<f64>();
    assert_eq!(share, (area(&p.sx) / area(&p.sy)).min(1.0));
    let by_default = p.map(&CorrespondOptions {
        zoomout_slope: None,
        ..plain(true)
    });
    let cols = heatcorr::matching::slanted_k(p.k, share);
    assert_eq!(by_default, p.map_of(p.c_yx_t.subcols(0, cols)));
}

/// On a moved, relabelled copy both solves find it (the untrained network's 20-eigenfunction map
/// misses a few vertices either way), with the orientation-aware solve as well.
#[test]
fn both_solves_recover_a_moved_relabelled_copy() {
    use heatcorr::correspond::{correspond, CorrespondOptions};
    let p = pullback_pair();
    let (z, perm) = moved_relabelled_copy(&p.x);
    let sz = shape(&z, 40);
    for w in [0.0, 10.0] {
        let right = |partial_source| {
            let o = CorrespondOptions {
                fmap_orientation: Some(w),
                partial_source,
                ..CorrespondOptions::default()
            };
            let m = correspond(&p.model, &p.sx, &sz, &o).unwrap();
            m.map.iter().zip(&perm).filter(|(a, b)| a == b).count()
        };
        let (f, q) = (right(false), right(true));
        eprintln!(
            "copy, w {w}: {f} (forward) and {q} (pullback) of {} right",
            perm.len()
        );
        assert!(
            q * 100 >= 95 * perm.len(),
            "w {w}: {q} of {} right",
            perm.len()
        );
        assert!(
            q + perm.len() / 100 >= f,
            "w {w}: pullback {q}, forward {f}"
        );
    }
}

/// A part preprocessed at the whole's area (`pipeline::preprocess_at_area`) is the whole's piece at
/// the whole's scale: away from the cut (farther than two SHOT radii along edges) its SHOT
/// descriptors are the whole's at the same vertices, and its area is the part's share. At its own
/// unit area the same vertices' descriptors differ (SHOT's radius is a fraction of the unit).
#[test]
fn a_part_preprocessed_at_the_wholes_area_keeps_the_wholes_descriptors() {
    let m = bumpy(4);
    let seed = partial::seed_vertex("bumpy -> bumpy #0", m.positions.len());
    let c = cut_geodesic_ball(&m, seed, 0.2).unwrap();
    let whole_area = total_area(&m.positions, &m.faces);
    let full = shape(&m, 30);
    let bytes = io::write_mesh(&c.mesh, Format::Ply);
    let at_area = |area| {
        pipeline::preprocess_at_area(
            &bytes,
            Some(Format::Ply),
            &params(30),
            &ReadOptions::default(),
            area,
        )
        .unwrap()
        .0
    };
    let (scaled, unit) = (at_area(Some(whole_area)), at_area(None));
    let part_area = total_area(&scaled.mesh.positions, &scaled.mesh.faces);
    assert!(
        (part_area - (1.0 - c.removed_area_fraction)).abs() < 1e-9,
        "{part_area} vs {}",
        1.0 - c.removed_area_fraction
    );
    assert!((total_area(&unit.mesh.positions, &unit.mesh.faces) - 1.0).abs() < 1e-9);
    // SHOT's support is a Euclidean ball: a vertex is away from the cut when no removed vertex lies
    // within two radii of it (through space, not only along the surface)
    let radius = params(30).shot_radius * whole_area.sqrt();
    let mut kept = vec![false; m.positions.len()];
    for &o in &c.to_original {
        kept[o as usize] = true;
    }
    let removed: Vec<[f64; 3]> = (0..m.positions.len())
        .filter(|&i| !kept[i])
        .map(|i| m.positions[i])
        .collect();
    let near: Vec<bool> = c
        .mesh
        .positions
        .iter()
        .map(|p| {
            removed.iter().any(|q| {
                (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2)
                    < (2.0 * radius).powi(2)
            })
        })
        .collect();
    let w = heatcorr::descriptors::shot::SHOT_DIM;
    let row = |s: &Shape, v: usize| {
        let p = s.upload_lift[v].nearest as usize;
        s.shot[p * w..(p + 1) * w].to_vec()
    };
    let dist = |a: &[f32], b: &[f32]| {
        a.iter()
            .zip(b)
            .map(|(p, q)| (p - q).powi(2))
            .sum::<f32>()
            .sqrt()
    };
    // Equal to rounding, except at a few vertices (15 of 1252 here) where rounding-level
    // differences of the positions (the part is centred at its own centroid) turn the local
    // reference frame, whose axes and signs are decided by near-ties there.
    let (mut far, mut same_scaled, mut same_unit) = (0, 0, 0);
    for v in 0..c.mesh.positions.len() {
        if near[v] {
            continue;
        }
        far += 1;
        let whole = row(&full, c.to_original[v] as usize);
        same_scaled += (dist(&row(&scaled, v), &whole) < 1e-4) as usize;
        same_unit += (dist(&row(&unit, v), &whole) < 1e-4) as usize;
    }
    eprintln!(
        "{far} vertices away from the cut: SHOT equal to the whole's (to 1e-4) at {same_scaled} at \
         the whole's scale, at {same_unit} at the part's own unit area"
    );
    assert!(far > 100, "{far}");
    assert!(same_scaled * 100 >= 97 * far, "{same_scaled} of {far}");
    assert!(same_unit * 100 <= far, "{same_unit} of {far}");
}

/// A lumpy sphere `a.off`, a bent copy `b.off` and `pairs.txt` naming them, in `dir`; the sphere.
fn lumpy_pair_in(dir: &std::path::Path) -> TriMesh {
    let a = crate::common::lumpy(3, 0.0);
    std::fs::write(dir.join("a.off"), io::write_mesh(&a, Format::Off)).unwrap();
    std::fs::write(
        dir.join("b.off"),
        io::write_mesh(&generate::bend(&a, 0.2), Format::Off),
    )
    .unwrap();
    std::fs::write(dir.join("pairs.txt"), "a.off b.off\n").unwrap();
    a
}

/// `heatcorr ARGS --models-dir <the shipped models>` run in `dir`, which must succeed: its JSON.
fn heatcorr_json(dir: &std::path::Path, args: &[&str]) -> serde_json::Value {
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_heatcorr"))
        .args(args)
        .arg("--models-dir")
        .arg(crate::common::shipped_models())
        .current_dir(dir)
        .env_remove("HEATCORR_MODEL")
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "{args:?}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    serde_json::from_slice(&o.stdout).unwrap()
}

/// `eval` and `match --json` name the weights behind their figures: the SHA-256 that the model's
/// card gives for its weights file.
#[test]
fn eval_and_match_reports_name_the_weights_they_ran() {
    let tmp = crate::common::TempDir::new("eval-digest");
    let dir = tmp.path();
    lumpy_pair_in(dir);
    let models = crate::common::shipped_models();
    let card: serde_json::Value =
        serde_json::from_slice(&std::fs::read(models.join("default/card.json")).unwrap()).unwrap();
    let want = card["weights_sha256"].as_str().unwrap().to_string();
    assert_eq!(want.len(), 64);
    let run = |args: &[&str]| heatcorr_json(dir, args);
    let e = run(&[
        "eval",
        "--pairs",
        "pairs.txt",
        "--method",
        "network",
        "--sample",
        "50",
    ]);
    assert_eq!(e["weights_sha256"], want.as_str(), "{e}");
    let m = run(&["match", "a.off", "b.off", "--refine", "none", "--json"]);
    assert_eq!(m["weights_sha256"], want.as_str(), "{m}");
}

/// `eval --degrade`: each kind runs through the whole evaluation and reports what it did (holes:
/// about the asked area gone); a pose change leaves the network's map near-perfect on a bent copy
/// (the pipeline normalises position, scale and rotation away; rounding moves a few near-ties),
/// and on a FAUST pair, when the shared data is there, the same to within 1 %.
#[test]
fn eval_degrades_sources_and_scores_them_on_the_clean_target() {
    let tmp = crate::common::TempDir::new("eval-degrade");
    let dir = tmp.path();
    let a = lumpy_pair_in(dir);
    let run_on = |pairs: &str, extra: &[&str]| {
        let mut args = vec![
            "eval", "--pairs", pairs, "--method", "network", "--sample", "200",
        ];
        args.extend_from_slice(extra);
        heatcorr_json(dir, &args)
    };
    let run = |extra: &[&str]| run_on("pairs.txt", extra);
    let error = |v: &serde_json::Value| v["results"][0]["mean_error_x100"].as_f64().unwrap();
    let clean = run(&[]);
    assert!(clean["degradation"].is_null());
    let posed = run(&["--degrade", "pose"]);
    assert_eq!(posed["degradation"]["degradation"], "pose", "{posed}");
    assert!(
        error(&clean) < 1.0 && error(&posed) < 1.0,
        "pose spoiled the map: {} against {}",
        error(&posed),
        error(&clean)
    );
    let holes = run(&["--degrade", "holes:10"]);
    let removed = holes["degradation"]["mean_removed_area_fraction"]
        .as_f64()
        .unwrap();
    assert!((0.09..0.2).contains(&removed), "{removed}");
    let pair = &holes["results"][0]["per_pair"][0]["partial"];
    assert!(
        pair["source_vertices"].as_u64().unwrap() < a.n_vertices() as u64,
        "{pair}"
    );
    let noisy = run(&["--degrade", "noise:1"]);
    assert!(error(&noisy).is_finite());
    // a remesh: no area removed and no vertex lost (not applicable), the count reached, and the
    // snap: the distance to the original vertex whose truth a vertex takes, and the error the
    // truth's own map (each vertex to the target vertex nearest its true counterpart) is charged
    let remeshed = run(&["--degrade", "resolution:1000"]);
    let d = &remeshed["degradation"];
    assert!(
        d["mean_removed_area_fraction"].is_null() && d["mean_vertex_loss_fraction"].is_null(),
        "{d}"
    );
    let n = d["mean_source_vertices"].as_f64().unwrap();
    assert!((n / 1000.0 - 1.0).abs() <= 0.02, "{d}");
    let (snap, truth) = (
        d["mean_snap_distance_x100"].as_f64().unwrap(),
        d["mean_truth_map_error_x100"].as_f64().unwrap(),
    );
    assert!(snap > 0.0 && truth < snap, "{d}");
    let row = &remeshed["results"][0]["per_pair"][0]["partial"];
    assert!(row["removed_area_fraction"].is_null(), "{row}");
    assert!(error(&remeshed).is_finite());
    if let (Some(a), Some(b)) = (
        crate::common::shared_data("faust/registrations/tr_reg_080.off"),
        crate::common::shared_data("faust/registrations/tr_reg_090.off"),
    ) {
        std::fs::write(
            dir.join("faust.txt"),
            format!("{} {}\n", a.display(), b.display()),
        )
        .unwrap();
        let (clean, posed) = (
            run_on("faust.txt", &[]),
            run_on("faust.txt", &["--degrade", "pose"]),
        );
        assert!(
            (error(&posed) / error(&clean) - 1.0).abs() < 0.01,
            "pose changed the FAUST error: {} against {}",
            error(&posed),
            error(&clean)
        );
    }
    // a bad level is a plain error
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_heatcorr"))
        .args(["eval", "--pairs", "pairs.txt", "--degrade", "noise"])
        .current_dir(dir)
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("noise needs a level"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_heatcorr"))
        .args(["eval", "--pairs", "pairs.txt", "--degrade", "resolution:10"])
        .current_dir(dir)
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("must be a vertex count"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
}

/// Barycentric vertex areas: a third of each incident triangle's.
fn vertex_areas(m: &TriMesh) -> Vec<f64> {
    let mut a = vec![0.0; m.n_vertices()];
    for f in &m.faces {
        let t = total_area(&m.positions, &[*f]) / 3.0;
        for &v in f {
            a[v as usize] += t;
        }
    }
    a
}

/// How many times denser one end of `m` is than the other: log(1 / vertex area) fitted linearly in
/// the position (least squares), its range between the 5 % and 95 % (area) quantiles along the
/// fitted gradient.
fn fitted_density_ratio(m: &TriMesh) -> f64 {
    let areas = vertex_areas(m);
    let (mut ata, mut atb) = ([[0.0f64; 4]; 4], [0.0f64; 4]);
    for (p, &a) in m.positions.iter().zip(&areas) {
        let row = [1.0, p[0], p[1], p[2]];
        for i in 0..4 {
            for j in 0..4 {
                ata[i][j] += row[i] * row[j];
            }
            atb[i] += row[i] * -a.ln();
        }
    }
    // Gaussian elimination with partial pivoting
    for c in 0..4 {
        let piv = (c..4)
            .max_by(|&x, &y| ata[x][c].abs().total_cmp(&ata[y][c].abs()))
            .unwrap();
        ata.swap(c, piv);
        atb.swap(c, piv);
        for r in c + 1..4 {
            let f = ata[r][c] / ata[c][c];
            for k in c..4 {
                ata[r][k] -= f * ata[c][k];
            }
            atb[r] -= f * atb[c];
        }
    }
    let mut x = [0.0; 4];
    for c in (0..4).rev() {
        x[c] = (atb[c] - (c + 1..4).map(|k| ata[c][k] * x[k]).sum::<f64>()) / ata[c][c];
    }
    let g = [x[1], x[2], x[3]];
    let gn = (g[0] * g[0] + g[1] * g[1] + g[2] * g[2]).sqrt();
    let mut along: Vec<(f64, f64)> = m
        .positions
        .iter()
        .zip(&areas)
        .map(|(p, &a)| ((p[0] * g[0] + p[1] * g[1] + p[2] * g[2]) / gn, a))
        .collect();
    along.sort_by(|a, b| a.0.total_cmp(&b.0));
    let total: f64 = areas.iter().sum();
    let quantile = |q: f64| {
        let mut acc = 0.0;
        along
            .iter()
            .find(|x| {
                acc += x.1;
                acc >= q * total
            })
            .unwrap()
            .0
    };
    (gn * (quantile(0.95) - quantile(0.05))).exp()
}

fn closed_manifold(m: &TriMesh) -> bool {
    use heatcorr::mesh::repair::Warning;
    !topology_warnings(m).iter().any(|w| {
        matches!(
            w,
            Warning::BoundaryEdges { .. }
                | Warning::NonManifoldEdges { .. }
                | Warning::NonManifoldVertices { .. }
                | Warning::InconsistentOrientation { .. }
        )
    })
}

fn remeshed(m: &TriMesh, d: &str, name: &str) -> heatcorr::mesh::remesh::Remeshed {
    use heatcorr::eval::degrade::{degrade, Degraded};
    match degrade(m, d.parse().unwrap(), name).unwrap() {
        Degraded::Remeshed(r) => r,
        Degraded::Cut(_) => panic!("{d} kept the original vertices"),
    }
}

fn mean_edge(m: &TriMesh) -> f64 {
    let d = |a: [f64; 3], b: [f64; 3]| {
        ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
    };
    let s: f64 = m
        .faces
        .iter()
        .flat_map(|f| (0..3).map(move |c| (f[c], f[(c + 1) % 3])))
        .map(|(a, b)| d(m.positions[a as usize], m.positions[b as usize]))
        .sum();
    s / (3 * m.n_faces()) as f64
}

/// `resolution:N` remeshes isotropically: the vertex count within 2 %, the same mesh on every run
/// (and for every pair: it draws nothing), a closed manifold whose vertices lie on the original
/// surface, vertex areas within a few times of each other, and a map onto the original that is
/// a corner of the original triangle each vertex lies on, within an original edge of it.
#[test]
fn resolution_remeshes_isotropically_onto_the_surface_with_a_corner_of_its_triangle_as_truth() {
    let m = bumpy(3);
    let h = mean_edge(&m);
    for n in [500usize, 2000] {
        let level = format!("resolution:{n}");
        let r = remeshed(&m, &level, "a -> b");
        let got = r.mesh.n_vertices();
        assert!(
            (got as f64 / n as f64 - 1.0).abs() <= 0.02,
            "{level}: {got}"
        );
        assert_eq!(r.mesh, remeshed(&m, &level, "a -> b").mesh);
        assert_eq!(r.mesh, remeshed(&m, &level, "c -> d").mesh);
        assert!(closed_manifold(&r.mesh), "{level}");
        // on the surface: the closest point of the original is the vertex itself
        let lifts = heatcorr::mesh::simplify::lift_to_surface(&r.mesh.positions, &m);
        let projector = heatcorr::mesh::simplify::Projector::new(&m);
        let off = r
            .mesh
            .positions
            .iter()
            .zip(&lifts)
            .map(|(&p, l)| {
                let q = projector.point(l);
                ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2)).sqrt()
            })
            .fold(0.0, f64::max);
        assert!(off < 1e-3 * h, "{level}: a vertex {off} off the surface");
        // the map: the nearest corner of the original triangle the vertex lies on, within an
        // original edge of it, and nearly always the nearest original vertex too (brute force)
        let snap = r.snap_distances(&m);
        let mut nearest = 0;
        for (i, &o) in r.to_original().iter().enumerate() {
            let p = r.mesh.positions[i];
            let corners = m.faces[r.on_original[i].triangle as usize];
            assert!(corners.contains(&o), "{level}: vertex {i} -> {o}");
            let d = |q: [f64; 3]| {
                ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2)).sqrt()
            };
            let best = m
                .positions
                .iter()
                .map(|&q| d(q))
                .fold(f64::INFINITY, f64::min);
            assert!((snap[i] - d(m.positions[o as usize])).abs() < 1e-12);
            assert!(
                snap[i] < h,
                "{level}: vertex {i} {} from its original",
                snap[i]
            );
            nearest += (snap[i] - best < 1e-12) as usize;
        }
        assert!(
            nearest * 100 >= 95 * got,
            "{level}: {nearest} of {got} nearest"
        );
        let areas = vertex_areas(&r.mesh);
        let mut sorted = areas.clone();
        sorted.sort_by(f64::total_cmp);
        let spread = sorted[sorted.len() * 95 / 100] / sorted[sorted.len() * 5 / 100];
        let fitted = fitted_density_ratio(&r.mesh);
        eprintln!(
            "{level}: {got} vertices, area p95/p5 {spread:.2}, fitted density ratio {fitted:.2}"
        );
        assert!(spread < 3.0 && fitted < 1.6, "{level}: {spread} {fitted}");
        // the scored map is injective and picks, per original vertex, its closest remeshed vertex
        let reps = r.representatives(&m);
        let mut seen = std::collections::HashSet::new();
        for (i, &o) in reps.iter().enumerate() {
            if o != u32::MAX {
                assert!(seen.insert(o));
                assert_eq!(o, r.on_original[i].nearest);
            }
        }
        assert!(
            seen.len() >= n.min(m.n_vertices()) * 3 / 4,
            "{level}: {}",
            seen.len()
        );
    }
}

/// `uneven:N`: the vertex count within 2 %, reproducible per pair and different between pairs, and
/// the density 10 times higher at one end than at the other (fitted; the isotropic remesh's ratio
/// is near 1).
#[test]
fn uneven_remeshes_vary_the_density_tenfold() {
    let m = bumpy(3);
    let r = remeshed(&m, "uneven:2000", "a -> b");
    let got = r.mesh.n_vertices();
    assert!((got as f64 / 2000.0 - 1.0).abs() <= 0.02, "{got}");
    assert!(closed_manifold(&r.mesh));
    assert_eq!(r.mesh, remeshed(&m, "uneven:2000", "a -> b").mesh);
    assert_ne!(r.mesh, remeshed(&m, "uneven:2000", "c -> d").mesh);
    let ratio = fitted_density_ratio(&r.mesh);
    eprintln!("uneven:2000: {got} vertices, fitted density ratio {ratio:.2}");
    assert!((6.0..16.0).contains(&ratio), "{ratio}");
    let h = mean_edge(&m);
    assert!(r.snap_distances(&m).iter().all(|&d| d < h));
}

/// `caps:P`: the isotropic 5000-vertex remesh with P % of its vertices moved, half making a
/// 179-degree corner, half an edge of 1 % of its length (two needles on it); reproducible per pair.
#[test]
fn caps_make_caps_and_needles() {
    use heatcorr::eval::degrade::CAPS_VERTICES;
    let m = bumpy(3);
    let r = remeshed(&m, "caps:10", "a -> b");
    let n = r.mesh.n_vertices();
    assert!((n as f64 / CAPS_VERTICES as f64 - 1.0).abs() <= 0.02, "{n}");
    assert!(closed_manifold(&r.mesh));
    assert_eq!(r.mesh, remeshed(&m, "caps:10", "a -> b").mesh);
    let (mut caps, mut needles) = (0, 0);
    for f in &r.mesh.faces {
        let [a, b, c] = f.map(|i| r.mesh.positions[i as usize]);
        let len = |p: [f64; 3], q: [f64; 3]| {
            ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2)).sqrt()
        };
        let e = [len(b, c), len(c, a), len(a, b)];
        let (lo, hi) = (
            e.iter().cloned().fold(f64::INFINITY, f64::min),
            e.iter().cloned().fold(0.0, f64::max),
        );
        // the widest corner, opposite the longest edge, by the law of cosines
        let [x, y] = {
            let mut o: Vec<f64> = e.iter().cloned().filter(|&l| l != hi).collect();
            o.resize(2, hi);
            [o[0], o[1]]
        };
        let widest = ((x * x + y * y - hi * hi) / (2.0 * x * y))
            .clamp(-1.0, 1.0)
            .acos()
            .to_degrees();
        if widest >= 178.9 {
            caps += 1;
        }
        if lo <= 0.02 * hi {
            needles += 1;
        }
    }
    let moved = n / 10;
    eprintln!(
        "caps:10 on {n} vertices: {caps} caps, {needles} needle triangles ({moved} moves asked)"
    );
    assert!(caps >= moved / 2 * 9 / 10 && caps <= moved, "{caps}");
    assert!(needles >= moved * 9 / 10, "{needles}");
    let q = heatcorr::spectral::triangle_quality(&r.mesh.positions, &r.mesh.faces);
    assert!(q.max_angle_deg >= 178.9, "{q:?}");
    // the truth follows the moved vertices: each still within an original edge of its original
    let h = mean_edge(&m);
    assert!(r.snap_distances(&m).iter().all(|&d| d < h));
}

/// Remeshing refuses what it cannot do with a clear error: an open surface, too few vertices.
#[test]
fn remeshing_refuses_open_surfaces_and_bad_levels() {
    use heatcorr::eval::degrade::{degrade, Degradation};
    let open = generate::unit_square_grid(20);
    let e = degrade(&open, Degradation::Resolution(1000), "x").unwrap_err();
    assert!(e.to_string().contains("boundary edges"), "{e}");
    for bad in [
        "resolution:10",
        "uneven:1.5k",
        "caps:15",
        "caps:0",
        "resolution",
    ] {
        let e = bad.parse::<Degradation>().unwrap_err();
        assert!(e.contains(bad.split(':').next().unwrap()), "{bad}: {e}");
    }
    let e = heatcorr::mesh::remesh::remesh(&bumpy(2), 50, &|_| 1.0).unwrap_err();
    assert!(e.to_string().contains("too few"), "{e}");
}

/// The remeshes on a FAUST registration, when ../shared/data is there: each level's vertex count,
/// the density ratio, and the snap distance of the scored vertices (each original vertex's closest
/// remeshed vertex), which falls towards 0 as the resolution grows.
#[test]
fn faust_remeshes_hit_their_counts_and_snap_less_as_they_refine() {
    let Some(path) = crate::common::shared_data("faust/registrations/tr_reg_080.off") else {
        return;
    };
    let m = io::read_mesh(&std::fs::read(path).unwrap(), None, &ReadOptions::default()).unwrap();
    let unit = total_area(&m.positions, &m.faces).sqrt();
    let mut snaps = Vec::new();
    for level in [
        "resolution:2000",
        "resolution:5000",
        "resolution:15000",
        "uneven:5000",
        "caps:5",
    ] {
        let t = std::time::Instant::now();
        let r = remeshed(&m, level, "tr_reg_080 -> tr_reg_081");
        let ms = t.elapsed().as_secs_f64() * 1e3;
        let n: usize = if level.starts_with("caps") {
            heatcorr::eval::degrade::CAPS_VERTICES
        } else {
            level.split(':').nth(1).unwrap().parse().unwrap()
        };
        let got = r.mesh.n_vertices();
        let snap = r.snap_distances(&m);
        let reps = r.representatives(&m);
        let scored: Vec<f64> = (0..got)
            .filter(|&i| reps[i] != u32::MAX)
            .map(|i| snap[i] / unit)
            .collect();
        let mean_snap = 100.0 * scored.iter().sum::<f64>() / scored.len() as f64;
        let ratio = fitted_density_ratio(&r.mesh);
        let q = heatcorr::spectral::triangle_quality(&r.mesh.positions, &r.mesh.faces);
        eprintln!(
            "tr_reg_080 {level}: {got} vertices in {ms:.0} ms, {} scored, snap x100 {mean_snap:.3}, \
             fitted density ratio {ratio:.2}, widest corner {:.1}",
            scored.len(),
            q.max_angle_deg
        );
        assert!(
            (got as f64 / n as f64 - 1.0).abs() <= 0.02,
            "{level}: {got}"
        );
        assert!(closed_manifold(&r.mesh), "{level}");
        if level.starts_with("resolution") {
            snaps.push(mean_snap);
            assert!(ratio < 1.6, "{level}: {ratio}");
        }
        if level.starts_with("uneven") {
            // along the body's axes the first and last tenths came 8.1 (up), 9.5 (front to back)
            // and 4.9 (across, both ends hands) times apart, 7.9 asked: fingers keep more vertices
            // than the field asks for where it asks for few
            assert!((5.0..16.0).contains(&ratio), "{level}: {ratio}");
        }
    }
    assert!(snaps.windows(2).all(|w| w[1] < w[0]), "{snaps:?}");
}
