#![no_main]
//! Repair and normalisation on arbitrary meshes: the bytes are read as OFF first (any mesh the
//! readers accept goes to repair); otherwise they are decoded directly as a small vertex list
//! (f64 triples, some of them extreme) and a face list whose indices are in range.
use heatcorr_fuzz::mesh::io::{read_mesh, Format};
use heatcorr_fuzz::mesh::{repair, TriMesh};
use libfuzzer_sys::fuzz_target;

fn decode(data: &[u8]) -> Option<TriMesh> {
    let (&nv, rest) = data.split_first()?;
    let nv = (nv as usize % 64) + 3;
    let mut positions = Vec::with_capacity(nv);
    let mut it = rest.chunks_exact(2);
    for _ in 0..nv {
        let mut p = [0.0; 3];
        for c in p.iter_mut() {
            let b = it.next()?;
            // a byte picks a magnitude class, the other a mantissa: duplicates, zeros, huge values
            let m = (b[1] as f64 - 128.0) / 16.0;
            *c = match b[0] % 8 {
                0 => 0.0,
                1 => m,
                2 => m * 1e-300,
                3 => m * 1e200,
                4 => (b[1] % 4) as f64,
                _ => m * 0.25,
            };
        }
        positions.push(p);
    }
    let mut faces = Vec::new();
    for b in rest[nv * 6..].chunks_exact(3) {
        faces.push([b[0], b[1], b[2]].map(|x| (x as usize % nv) as u32));
    }
    Some(TriMesh::new(positions, faces))
}

fuzz_target!(|data: &[u8]| {
    let mesh = match read_mesh(data, Some(Format::Off), &heatcorr_fuzz::opts()) {
        Ok(m) => m,
        Err(_) => match decode(data) {
            Some(m) if !m.faces.is_empty() => m,
            _ => return,
        },
    };
    match repair::repair(&mesh) {
        Ok(out) => {
            let _ = repair::normalise(&out.mesh);
        }
        Err(e) => assert!(!e.to_string().contains('\n')),
    }
});
