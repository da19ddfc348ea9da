//! Mesh input/output and repair: round trips through every writer, crafted inputs for every error
//! kind, fuzz-style truncations and byte flips that must never panic, and the real meshes of
//! `../shared/data` when that folder is present.

use heatcorr::mesh::generate;
use heatcorr::mesh::io::{
    detect_format, read_mesh, write_glb_scene, write_mesh, write_ply_ascii, Format, ReadOptions,
};
use heatcorr::mesh::repair::{
    is_non_manifold, normalise, repair, topology_warnings, total_area, Warning,
};
use heatcorr::mesh::{MeshError, TriMesh};
use std::path::{Path, PathBuf};

fn opts() -> ReadOptions {
    ReadOptions::default()
}

/// A mesh with awkward coordinates and colours exact in u8 (so that PLY's uchar colours round trip).
fn sample() -> TriMesh {
    let mut m = generate::rigid(
        &generate::icosphere(2),
        [0.1, 0.7, -0.4],
        [0.1, -1e-9, 123.456],
    );
    m.colors = Some(
        (0..m.n_vertices())
            .map(|i| {
                [
                    (i % 256) as f32 / 255.0,
                    ((7 * i) % 256) as f32 / 255.0,
                    1.0,
                ]
            })
            .collect(),
    );
    m
}

fn as_f32(m: &TriMesh) -> TriMesh {
    let mut m = m.clone();
    for p in m.positions.iter_mut() {
        *p = p.map(|c| c as f32 as f64);
    }
    m
}

#[test]
fn round_trip_through_every_writer() {
    let m = sample();
    for format in [
        Format::Obj,
        Format::Off,
        Format::Ply,
        Format::Glb,
        Format::Gltf,
    ] {
        let bytes = write_mesh(&m, format);
        assert_eq!(detect_format(&bytes), Some(format), "{format:?}");
        let back = read_mesh(&bytes, None, &opts()).unwrap();
        let expect = if matches!(format, Format::Glb | Format::Gltf) {
            as_f32(&m)
        } else {
            m.clone()
        };
        assert_eq!(back, expect, "{format:?}");
        // without colours too
        let mut plain = m.clone();
        plain.colors = None;
        let back = read_mesh(&write_mesh(&plain, format), None, &opts()).unwrap();
        assert_eq!(back.colors, None, "{format:?}");
        assert_eq!(back.faces, plain.faces, "{format:?}");
    }
    let ascii = write_ply_ascii(&m);
    assert_eq!(read_mesh(&ascii, None, &opts()).unwrap(), m);
}

#[test]
fn scene_of_two_meshes() {
    let a = sample();
    let b = generate::torus(1.0, 0.3, 16, 8);
    let glb = write_glb_scene(&[&a, &b]);
    let m = read_mesh(&glb, Some(Format::Glb), &opts()).unwrap();
    assert_eq!(m.n_vertices(), a.n_vertices() + b.n_vertices());
    assert_eq!(m.n_faces(), a.n_faces() + b.n_faces());
    // the torus has no colours, so the whole scene reads without colours
    assert!(m.colors.is_none());
    assert_eq!(m.positions[a.n_vertices()], as_f32(&b).positions[0]);
}

/// The icosphere with the x > 0 half on its own copies of the vertices (a UV-seam style split).
fn seam_split(levels: u32) -> TriMesh {
    let mut m = generate::icosphere(levels);
    let mut copy_of = vec![u32::MAX; m.n_vertices()];
    for fi in 0..m.faces.len() {
        let f = m.faces[fi];
        if f.iter().map(|&i| m.positions[i as usize][0]).sum::<f64>() > 0.0 {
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
fn seam_split_mesh_repairs_to_the_welded_counts_through_each_format() {
    let whole = generate::icosphere(3);
    let split = seam_split(3);
    for format in [Format::Obj, Format::Off, Format::Ply, Format::Glb] {
        let read = read_mesh(&write_mesh(&split, format), None, &opts()).unwrap();
        assert_eq!(read.n_vertices(), split.n_vertices());
        let r = repair(&read).unwrap();
        assert_eq!(r.mesh.n_vertices(), whole.n_vertices(), "{format:?}");
        assert_eq!(r.mesh.n_faces(), whole.n_faces(), "{format:?}");
        assert!(r.warnings.is_empty(), "{format:?}: {:?}", r.warnings);
        assert_eq!(r.input_to_repaired.len(), split.n_vertices());
    }
}

#[test]
fn every_error_kind_from_a_crafted_input() {
    let o = opts();
    // truncated binary PLY
    let ply = write_mesh(&sample(), Format::Ply);
    assert!(matches!(
        read_mesh(&ply[..ply.len() - 7], None, &o),
        Err(MeshError::Truncated { format: "PLY", .. })
    ));
    // truncated OFF
    let off = write_mesh(&sample(), Format::Off);
    assert!(matches!(
        read_mesh(&off[..off.len() / 2], None, &o),
        Err(MeshError::Truncated { format: "OFF", .. })
    ));
    // NaN in OBJ
    assert_eq!(
        read_mesh(b"v 0 0 0\nv 1 NaN 0\nv 0 1 0\nf 1 2 3\n", None, &o),
        Err(MeshError::NonFinite { vertex: 1 })
    );
    // index out of range in OFF
    assert_eq!(
        read_mesh(b"OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 3\n", None, &o),
        Err(MeshError::IndexOutOfRange {
            face: 0,
            index: 3,
            vertices: 3
        })
    );
    // OFF claiming 10^12 vertices fails fast, whatever the limit
    let t = std::time::Instant::now();
    let huge = b"OFF\n1000000000000 1000000000000 0\n0 0 0\n";
    assert!(matches!(
        read_mesh(huge, None, &o),
        Err(MeshError::TooManyVertices {
            count: 1_000_000_000_000,
            ..
        })
    ));
    assert!(matches!(
        read_mesh(
            huge,
            None,
            &ReadOptions {
                max_vertices: usize::MAX
            }
        ),
        Err(MeshError::Truncated { .. })
    ));
    assert!(t.elapsed().as_millis() < 200, "{:?}", t.elapsed());
    // glTF with external URIs and a POINTS primitive
    let gltf = |uri: &str, mode: u32| {
        format!(
            r#"{{"asset":{{"version":"2.0"}},"scenes":[{{"nodes":[0]}}],"nodes":[{{"mesh":0}}],
            "meshes":[{{"primitives":[{{"attributes":{{"POSITION":0}},"mode":{mode}}}]}}],
            "accessors":[{{"bufferView":0,"componentType":5126,"count":3,"type":"VEC3","min":[0,0,0],"max":[1,1,0]}}],
            "bufferViews":[{{"buffer":0,"byteLength":36}}],"buffers":[{{"byteLength":36,"uri":"{uri}"}}]}}"#
        )
        .into_bytes()
    };
    for uri in ["file:///etc/passwd", "../x.bin"] {
        assert_eq!(
            read_mesh(&gltf(uri, 4), None, &o),
            Err(MeshError::ExternalUri { uri: uri.into() })
        );
    }
    let data =
        "data:application/octet-stream;base64,AAAAAAAAAAAAAAAAAACAPwAAAAAAAAAAAAAAAAAAgD8AAAAA";
    assert_eq!(read_mesh(&gltf(data, 4), None, &o).unwrap().n_faces(), 1);
    assert_eq!(
        read_mesh(&gltf(data, 0), None, &o),
        Err(MeshError::UnsupportedPrimitive {
            mode: "POINTS".into()
        })
    );
    // too many vertices, no triangles, zero area
    assert!(matches!(
        read_mesh(&ply, None, &ReadOptions { max_vertices: 100 }),
        Err(MeshError::TooManyVertices { limit: 100, .. })
    ));
    assert_eq!(
        read_mesh(b"OFF\n3 0 0\n0 0 0\n1 0 0\n0 1 0\n", None, &o),
        Err(MeshError::NoTriangles)
    );
    let flat = read_mesh(b"OFF\n3 1 0\n0 0 0\n1 1 1\n2 2 2\n3 0 1 2\n", None, &o).unwrap();
    assert_eq!(repair(&flat).unwrap_err(), MeshError::ZeroArea);
    // malformed
    assert!(matches!(
        read_mesh(b"OFF\n3 1 0\n0 0 x\n1 0 0\n0 1 0\n3 0 1 2\n", None, &o),
        Err(MeshError::Malformed { .. })
    ));
    // empty file, random bytes
    assert_eq!(read_mesh(b"", None, &o), Err(MeshError::UnknownFormat));
    let mut state = 0x9E3779B97F4A7C15u64;
    let random: Vec<u8> = (0..10_000)
        .map(|_| {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 24) as u8
        })
        .collect();
    assert_eq!(read_mesh(&random, None, &o), Err(MeshError::UnknownFormat));
    // every error kind has a stable name
    assert_eq!(MeshError::UnknownFormat.kind(), "unknown-format");
}

/// Random truncations and byte flips of valid files in every format: any result is fine, a panic is
/// not (the test harness fails on a panic).
#[test]
fn fuzzed_inputs_never_panic() {
    let mut m = generate::torus(1.0, 0.4, 9, 7);
    m.colors = Some(vec![[0.2, 0.4, 0.6]; m.n_vertices()]);
    let mut files: Vec<Vec<u8>> = [
        Format::Obj,
        Format::Off,
        Format::Ply,
        Format::Glb,
        Format::Gltf,
    ]
    .iter()
    .map(|&f| write_mesh(&m, f))
    .collect();
    files.push(write_ply_ascii(&m));
    let o = ReadOptions {
        max_vertices: 100_000,
    };
    let mut state = 0x2545F4914F6CDD1Du64;
    let mut next = move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        state
    };
    let mut outcomes = [0usize; 2];
    for file in &files {
        let format = detect_format(file);
        for _ in 0..1000 {
            let mut f = file.clone();
            match next() % 3 {
                0 => f.truncate((next() as usize) % f.len()),
                1 => {
                    for _ in 0..1 + next() % 4 {
                        let k = (next() as usize) % f.len();
                        f[k] = next() as u8;
                    }
                }
                _ => {
                    // flip a byte that is a digit into another digit or a sign (keeps text parsable)
                    let k = (next() as usize) % f.len();
                    f[k] = b"0123456789-.e"[(next() % 13) as usize];
                    f.truncate(f.len() - (next() as usize % 3).min(f.len()));
                }
            }
            let r = read_mesh(&f, format, &o);
            outcomes[r.is_ok() as usize] += 1;
            if let Ok(mesh) = r {
                let _ = repair(&mesh).map(|r| normalise(&r.mesh));
            }
        }
    }
    // both outcomes happen: the fuzzing exercises the readers' error paths and success paths
    assert!(outcomes[0] > 100 && outcomes[1] > 100, "{outcomes:?}");
}

fn data_dir() -> Option<PathBuf> {
    crate::common::shared_data("")
}

fn load(path: &Path) -> TriMesh {
    let bytes = std::fs::read(path).unwrap();
    read_mesh(&bytes, None, &opts()).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

fn extent(m: &TriMesh) -> [f64; 3] {
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for p in &m.positions {
        for k in 0..3 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    std::array::from_fn(|k| hi[k] - lo[k])
}

#[test]
fn shared_meshes_load_and_repair() {
    let Some(d) = data_dir() else { return };
    let meshes = d.join("meshes");
    for name in [
        "spot.obj",
        "stanford-bunny.obj",
        "cow.obj",
        "suzanne.obj",
        "homer.obj",
        "Duck.glb",
    ] {
        let m = load(&meshes.join(name));
        let r = repair(&m).unwrap_or_else(|e| panic!("{name}: {e}"));
        let (u, _) = normalise(&r.mesh).unwrap();
        assert!((total_area(&u.positions, &u.faces) - 1.0).abs() < 1e-9);
        assert_eq!(r.input_to_repaired.len(), m.n_vertices());
        eprintln!(
            "{name}: {} v {} f -> {} v {} f, welded {}, degenerate {}, duplicate {}, unreferenced {}, extent {:?}, warnings {:?}",
            m.n_vertices(),
            m.n_faces(),
            r.mesh.n_vertices(),
            r.mesh.n_faces(),
            r.welded_vertices,
            r.removed_degenerate_faces,
            r.removed_duplicate_faces,
            r.removed_unreferenced_vertices,
            extent(&m),
            r.warnings
        );
        match name {
            "spot.obj" => {
                assert_eq!(m.n_vertices(), 2930);
                assert!(
                    r.warnings.is_empty(),
                    "spot is watertight: {:?}",
                    r.warnings
                );
            }
            "stanford-bunny.obj" => {
                assert_eq!(m.n_vertices(), 35947);
                assert!(
                    r.warnings
                        .iter()
                        .any(|w| matches!(w, Warning::BoundaryEdges { .. })),
                    "{:?}",
                    r.warnings
                );
            }
            "suzanne.obj" => {
                assert!(
                    r.warnings
                        .iter()
                        .any(|w| matches!(w, Warning::NonManifoldEdges { .. })),
                    "{:?}",
                    r.warnings
                );
                assert!(is_non_manifold(&r.warnings));
            }
            _ => {}
        }
        if name == "Duck.glb" {
            // The node matrix scales by 0.01: the raw accessor extent is about 130 x 160 x 120 units.
            let e = extent(&m);
            let longest = e.iter().cloned().fold(0.0, f64::max);
            assert!(longest > 1.0 && longest < 2.5, "{e:?}");
            // The upload is split along UV seams (2399 vertices, open along the seams); welding
            // bit-identical positions joins them (291 fewer vertices) into one closed surface.
            let before = topology_warnings(&m);
            assert!(
                before
                    .iter()
                    .any(|w| matches!(w, Warning::BoundaryEdges { count } if *count > 100)),
                "{before:?}"
            );
            assert!(r.welded_vertices > 200, "{}", r.welded_vertices);
            assert!(r.warnings.is_empty(), "{:?}", r.warnings);
        }
    }
}

#[test]
fn faust_registration_loads() {
    let Some(d) = data_dir() else { return };
    let m = load(&d.join("faust/registrations/tr_reg_000.off"));
    assert_eq!(m.n_vertices(), 6890);
    assert_eq!(m.n_faces(), 13776);
    let r = repair(&m).unwrap();
    assert_eq!(r.mesh.n_vertices(), 6890);
    assert_eq!(r.mesh.n_faces(), 13776);
    assert_eq!(r.input_to_repaired, (0..6890u32).collect::<Vec<_>>());
    // round trip through every writer keeps the vertex order
    for format in [Format::Obj, Format::Off, Format::Ply] {
        assert_eq!(
            read_mesh(&write_mesh(&m, format), None, &opts()).unwrap(),
            m,
            "{format:?}"
        );
    }
}
