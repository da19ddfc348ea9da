//! glTF 2.0: GLB and `.gltf` JSON with embedded (`data:` URI, base64) buffers. The document is parsed
//! and validated by the `gltf` crate (without its `import` feature: it never opens anything);
//! accessors are decoded here with explicit bounds checks.
//!
//! What is read: every TRIANGLES primitive of every mesh node of the default scene (scene 0 when none
//! is marked; the root nodes when the file has no scene), with node transforms composed through the
//! hierarchy. Vertex order: primitives' vertices concatenated in depth-first traversal order (see the
//! module `io`). Positions must be f32 VEC3; indices u8/u16/u32 or absent (non-indexed); `COLOR_0`
//! (f32, or normalised u8/u16, VEC3 or VEC4) is read when every primitive has it. Refused clearly:
//! external URIs (`ExternalUri`), other primitive modes (`UnsupportedPrimitive`), sparse accessors,
//! required extensions (e.g. Draco compression). A node whose transform mirrors (negative
//! determinant) has its triangles' winding reversed, as glTF prescribes.

use super::{check_vertex_count, one_line, ReadOptions};
use crate::mesh::{MeshError, TriMesh};
use base64::Engine as _;
use gltf::accessor::{DataType, Dimensions};
use gltf::buffer::Source;
use gltf::mesh::{Mode, Semantic};
use serde_json::json;

const FORMAT: &str = "glTF";

fn malformed(detail: impl Into<String>) -> MeshError {
    MeshError::Malformed {
        format: FORMAT,
        detail: one_line(&detail.into()),
    }
}

fn truncated(detail: impl Into<String>) -> MeshError {
    MeshError::Truncated {
        format: FORMAT,
        detail: one_line(&detail.into()),
    }
}

pub(crate) fn read_gltf(bytes: &[u8], opts: &ReadOptions) -> Result<TriMesh, MeshError> {
    if bytes.starts_with(b"glTF") {
        if bytes.len() < 12 {
            return Err(truncated("GLB header shorter than 12 bytes"));
        }
        let declared = u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize;
        if declared > bytes.len() {
            return Err(truncated(format!(
                "GLB header declares {declared} bytes, the file has {}",
                bytes.len()
            )));
        }
        if declared < bytes.len() {
            return Err(malformed(format!(
                "GLB header declares {declared} bytes, but {} follow",
                bytes.len()
            )));
        }
    }
    // The gltf crate's accessors unwrap fields its validation has checked, and its validation of
    // primitives (gltf-json 1.4.1) indexes the POSITION accessor before checking that it exists; we
    // check attribute indices first, and a panic that still happens in that crate is turned into an
    // error rather than taking the process down.
    match std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        let raw = gltf::Gltf::from_slice_without_validation(bytes)
            .map_err(|e| malformed(e.to_string()))?;
        check_attribute_indices(raw.document.as_json())?;
        let version = &raw.document.as_json().asset.version;
        if version.split('.').next() != Some("2") {
            return Err(malformed(format!(
                "asset version '{}': only glTF 2.x is read",
                version.escape_debug()
            )));
        }
        let doc = gltf::Gltf::from_slice(bytes).map_err(|e| malformed(e.to_string()))?;
        read_document(&doc, opts)
    })) {
        Ok(r) => r,
        Err(_) => Err(malformed("the document could not be decoded")),
    }
}

fn check_attribute_indices(root: &gltf::json::Root) -> Result<(), MeshError> {
    let n = root.accessors.len();
    for (m, mesh) in root.meshes.iter().enumerate() {
        for prim in &mesh.primitives {
            let targets = prim
                .targets
                .iter()
                .flatten()
                .flat_map(|t| t.positions.iter().chain(&t.normals).chain(&t.tangents));
            if prim
                .attributes
                .values()
                .chain(targets)
                .chain(prim.indices.iter())
                .any(|a| a.value() >= n)
            {
                return Err(malformed(format!("mesh {m} refers to a missing accessor")));
            }
        }
    }
    Ok(())
}

/// The data of every buffer: the GLB binary chunk or a decoded `data:` URI.
fn buffers(doc: &gltf::Gltf) -> Result<Vec<Vec<u8>>, MeshError> {
    let mut out = Vec::new();
    for b in doc.document.buffers() {
        let data = match b.source() {
            Source::Bin => doc.blob.clone().ok_or_else(|| {
                malformed("a buffer refers to the GLB binary chunk, which is absent")
            })?,
            Source::Uri(uri) => decode_data_uri(uri)?,
        };
        if data.len() < b.length() {
            return Err(truncated(format!(
                "buffer {} has {} bytes, {} declared",
                b.index(),
                data.len(),
                b.length()
            )));
        }
        out.push(data);
    }
    Ok(out)
}

fn decode_data_uri(uri: &str) -> Result<Vec<u8>, MeshError> {
    let Some(rest) = uri.strip_prefix("data:") else {
        return Err(MeshError::ExternalUri {
            uri: uri.to_string(),
        });
    };
    let Some(k) = rest.find(',') else {
        return Err(malformed("data: URI without a comma"));
    };
    let (meta, payload) = (&rest[..k], &rest[k + 1..]);
    if !meta.ends_with(";base64") {
        return Err(malformed("only base64 data: URIs are supported"));
    }
    base64::engine::general_purpose::STANDARD
        .decode(payload.trim())
        .map_err(|e| malformed(format!("bad base64 in data: URI: {e}")))
}

fn component_size(t: DataType) -> usize {
    match t {
        DataType::I8 | DataType::U8 => 1,
        DataType::I16 | DataType::U16 => 2,
        DataType::U32 | DataType::F32 => 4,
    }
}

fn n_components(d: Dimensions) -> usize {
    match d {
        Dimensions::Scalar => 1,
        Dimensions::Vec2 => 2,
        Dimensions::Vec3 => 3,
        Dimensions::Vec4 => 4,
        Dimensions::Mat2 => 4,
        Dimensions::Mat3 => 9,
        Dimensions::Mat4 => 16,
    }
}

/// A bounds-checked view of an accessor's elements.
struct Elements<'a> {
    data: &'a [u8],
    stride: usize,
    count: usize,
    component: DataType,
    n: usize,
}

impl Elements<'_> {
    fn element(&self, k: usize) -> &[u8] {
        let s = k * self.stride;
        &self.data[s..s + component_size(self.component) * self.n]
    }
    fn f32s(&self, k: usize, out: &mut [f32]) {
        let e = self.element(k);
        for (j, o) in out.iter_mut().enumerate().take(self.n) {
            *o = match self.component {
                DataType::F32 => {
                    f32::from_le_bytes([e[4 * j], e[4 * j + 1], e[4 * j + 2], e[4 * j + 3]])
                }
                DataType::U8 => e[j] as f32 / 255.0,
                DataType::U16 => u16::from_le_bytes([e[2 * j], e[2 * j + 1]]) as f32 / 65535.0,
                _ => 0.0,
            };
        }
    }
    fn index(&self, k: usize) -> u32 {
        let e = self.element(k);
        match self.component {
            DataType::U8 => e[0] as u32,
            DataType::U16 => u16::from_le_bytes([e[0], e[1]]) as u32,
            _ => u32::from_le_bytes([e[0], e[1], e[2], e[3]]),
        }
    }
}

fn elements<'a>(
    acc: &gltf::Accessor,
    buffers: &'a [Vec<u8>],
    what: &str,
) -> Result<Elements<'a>, MeshError> {
    if acc.sparse().is_some() {
        return Err(malformed(format!(
            "{what}: sparse accessors are not supported"
        )));
    }
    let view = acc.view().ok_or_else(|| {
        malformed(format!(
            "{what}: accessor {} has no bufferView",
            acc.index()
        ))
    })?;
    let elem = component_size(acc.data_type()) * n_components(acc.dimensions());
    let stride = view.stride().unwrap_or(elem);
    if stride < elem {
        return Err(malformed(format!(
            "{what}: byteStride {stride} is smaller than the element ({elem} bytes)"
        )));
    }
    let buf = buffers
        .get(view.buffer().index())
        .ok_or_else(|| malformed("bufferView refers to a missing buffer"))?;
    let v_end = view
        .offset()
        .checked_add(view.length())
        .filter(|&e| e <= buf.len());
    let Some(v_end) = v_end else {
        return Err(truncated(format!(
            "{what}: bufferView {} extends beyond its buffer",
            view.index()
        )));
    };
    let vdata = &buf[view.offset()..v_end];
    let count = acc.count();
    let start = acc.offset();
    let need = if count == 0 {
        Some(start)
    } else {
        (count - 1)
            .checked_mul(stride)
            .and_then(|x| x.checked_add(elem))
            .and_then(|x| x.checked_add(start))
    };
    match need {
        Some(n) if n <= vdata.len() => {}
        _ => {
            return Err(truncated(format!(
                "{what}: accessor {} extends beyond its bufferView",
                acc.index()
            )))
        }
    }
    Ok(Elements {
        data: &vdata[start..],
        stride,
        count,
        component: acc.data_type(),
        n: n_components(acc.dimensions()),
    })
}

type Mat4 = [[f64; 4]; 4]; // column-major, m[col][row]

fn mat_mul(a: &Mat4, b: &Mat4) -> Mat4 {
    let mut r = [[0.0; 4]; 4];
    for c in 0..4 {
        for row in 0..4 {
            r[c][row] = (0..4).map(|k| a[k][row] * b[c][k]).sum();
        }
    }
    r
}

fn det3(m: &Mat4) -> f64 {
    m[0][0] * (m[1][1] * m[2][2] - m[2][1] * m[1][2])
        - m[1][0] * (m[0][1] * m[2][2] - m[2][1] * m[0][2])
        + m[2][0] * (m[0][1] * m[1][2] - m[1][1] * m[0][2])
}

/// Refuse a node graph that is not a forest: a node listed as a child twice (by one parent or by
/// two) or as its own child. Linear in the number of child links.
fn check_node_forest(doc: &gltf::Document) -> Result<(), MeshError> {
    let mut parent: Vec<Option<usize>> = vec![None; doc.nodes().count()];
    for n in doc.nodes() {
        for c in n.children() {
            let c = c.index();
            if c == n.index() {
                return Err(malformed(format!("node {c} is its own child")));
            }
            if let Some(p) = parent[c].replace(n.index()) {
                return Err(malformed(format!(
                    "node {c} is a child of node {p} and of node {}: the node hierarchy is not a set of trees",
                    n.index()
                )));
            }
        }
    }
    Ok(())
}

/// The nodes a scene starts from: the default scene's (else the first scene's), or with no scene
/// every node that is no other node's child.
fn scene_roots(doc: &gltf::Gltf) -> Vec<gltf::Node<'_>> {
    match doc
        .document
        .default_scene()
        .or_else(|| doc.document.scenes().next())
    {
        Some(scene) => scene.nodes().collect(),
        None => {
            let mut is_child = vec![false; doc.document.nodes().count()];
            for n in doc.document.nodes() {
                for c in n.children() {
                    is_child[c.index()] = true;
                }
            }
            doc.document
                .nodes()
                .filter(|n| !is_child[n.index()])
                .collect()
        }
    }
}

/// What the traversal has gathered: positions in world coordinates, per-vertex colours while every
/// primitive has them, and triangles.
struct Gathered {
    positions: Vec<[f64; 3]>,
    colors: Vec<[f32; 3]>,
    all_coloured: bool,
    faces: Vec<[u32; 3]>,
}

/// Adds one triangle primitive of a node with world transform `world` (`flip`: it mirrors, so the
/// triangles turn over to keep their orientation).
fn read_primitive(
    prim: &gltf::Primitive,
    world: &Mat4,
    flip: bool,
    buffers: &[Vec<u8>],
    opts: &ReadOptions,
    out: &mut Gathered,
) -> Result<(), MeshError> {
    if prim.mode() != Mode::Triangles {
        return Err(MeshError::UnsupportedPrimitive {
            mode: format!("{:?}", prim.mode()).to_uppercase(),
        });
    }
    let pacc = prim
        .get(&Semantic::Positions)
        .ok_or_else(|| malformed("a primitive without POSITION"))?;
    if pacc.data_type() != DataType::F32 || pacc.dimensions() != Dimensions::Vec3 {
        return Err(malformed("POSITION must be f32 VEC3"));
    }
    let pos = elements(&pacc, buffers, "POSITION")?;
    let base = out.positions.len();
    check_vertex_count((base + pos.count) as u64, opts)?;
    out.positions.reserve(pos.count);
    let mut p = [0f32; 4];
    for k in 0..pos.count {
        pos.f32s(k, &mut p);
        let (x, y, z) = (p[0] as f64, p[1] as f64, p[2] as f64);
        out.positions.push(std::array::from_fn(|r| {
            world[0][r] * x + world[1][r] * y + world[2][r] * z + world[3][r]
        }));
    }
    match prim.get(&Semantic::Colors(0)) {
        Some(cacc) if out.all_coloured => {
            let ok_type = matches!(cacc.data_type(), DataType::F32)
                || (matches!(cacc.data_type(), DataType::U8 | DataType::U16) && cacc.normalized());
            if !ok_type || !matches!(cacc.dimensions(), Dimensions::Vec3 | Dimensions::Vec4) {
                return Err(malformed(
                    "COLOR_0 must be f32 or normalised u8/u16, VEC3 or VEC4",
                ));
            }
            let col = elements(&cacc, buffers, "COLOR_0")?;
            if col.count != pos.count {
                return Err(malformed("COLOR_0 and POSITION counts differ"));
            }
            for k in 0..col.count {
                col.f32s(k, &mut p);
                out.colors.push([p[0], p[1], p[2]]);
            }
        }
        _ => out.all_coloured = false,
    }
    let n_prim = pos.count;
    let tri = |t: [usize; 3], faces: &mut Vec<[u32; 3]>| -> Result<(), MeshError> {
        for &i in &t {
            if i >= n_prim {
                return Err(MeshError::IndexOutOfRange {
                    face: faces.len(),
                    index: (base + i) as i64,
                    vertices: base + n_prim,
                });
            }
        }
        let g = t.map(|i| (base + i) as u32);
        faces.push(if flip { [g[0], g[2], g[1]] } else { g });
        Ok(())
    };
    match prim.indices() {
        Some(iacc) => {
            if !matches!(
                iacc.data_type(),
                DataType::U8 | DataType::U16 | DataType::U32
            ) || iacc.dimensions() != Dimensions::Scalar
            {
                return Err(malformed("indices must be u8, u16 or u32 scalars"));
            }
            let idx = elements(&iacc, buffers, "indices")?;
            if idx.count % 3 != 0 {
                return Err(malformed(format!(
                    "{} triangle indices is not a multiple of 3",
                    idx.count
                )));
            }
            out.faces.reserve(idx.count / 3);
            for t in 0..idx.count / 3 {
                let i = [idx.index(3 * t), idx.index(3 * t + 1), idx.index(3 * t + 2)];
                tri(i.map(|v| v as usize), &mut out.faces)?;
            }
        }
        None => {
            if n_prim % 3 != 0 {
                return Err(malformed(format!(
                    "{n_prim} non-indexed vertices is not a multiple of 3"
                )));
            }
            for t in 0..n_prim / 3 {
                tri([3 * t, 3 * t + 1, 3 * t + 2], &mut out.faces)?;
            }
        }
    }
    Ok(())
}

fn read_document(doc: &gltf::Gltf, opts: &ReadOptions) -> Result<TriMesh, MeshError> {
    if let Some(ext) = doc.document.extensions_required().next() {
        return Err(malformed(format!(
            "the file requires the extension '{ext}', which is not supported"
        )));
    }
    let buffers = buffers(doc)?;
    let roots = scene_roots(doc);
    // glTF 2.0 requires the node hierarchy to be disjoint strict trees (3.5.3): no node is the child
    // of two parents or of itself. A file that shares children (a DAG) would otherwise make the
    // traversal below visit 2^depth paths, so it is refused before any node is visited.
    check_node_forest(&doc.document)?;
    // Depth-first, own mesh before children; each node is visited at most once (checked again as it
    // is visited, so a scene that lists one root twice is refused too).
    let identity: Mat4 = [
        [1., 0., 0., 0.],
        [0., 1., 0., 0.],
        [0., 0., 1., 0.],
        [0., 0., 0., 1.],
    ];
    let mut stack: Vec<(gltf::Node, Mat4, usize)> =
        roots.into_iter().rev().map(|n| (n, identity, 0)).collect();
    let mut out = Gathered {
        positions: Vec::new(),
        colors: Vec::new(),
        all_coloured: true,
        faces: Vec::new(),
    };
    let mut visited = vec![false; doc.document.nodes().count()];
    while let Some((node, parent, depth)) = stack.pop() {
        if depth > 64 {
            return Err(malformed("node hierarchy deeper than 64 (or cyclic)"));
        }
        if std::mem::replace(&mut visited[node.index()], true) {
            return Err(malformed(format!(
                "node {} is reached twice: the node hierarchy is not a set of trees",
                node.index()
            )));
        }
        let local = node.transform().matrix();
        let local: Mat4 = std::array::from_fn(|c| std::array::from_fn(|r| local[c][r] as f64));
        let world = mat_mul(&parent, &local);
        if let Some(mesh) = node.mesh() {
            let flip = det3(&world) < 0.0;
            for prim in mesh.primitives() {
                read_primitive(&prim, &world, flip, &buffers, opts, &mut out)?;
            }
        }
        let children: Vec<gltf::Node> = node.children().collect();
        for c in children.into_iter().rev() {
            stack.push((c, world, depth + 1));
        }
    }
    let colors = (out.all_coloured && !out.positions.is_empty()).then_some(out.colors);
    Ok(TriMesh {
        positions: out.positions,
        faces: out.faces,
        colors,
    })
}

/// The binary buffer and JSON document of a scene with one node per mesh (no transforms).
fn build_scene(meshes: &[&TriMesh]) -> (serde_json::Value, Vec<u8>) {
    let mut bin: Vec<u8> = Vec::new();
    let mut views = Vec::new();
    let mut accessors = Vec::new();
    let mut gmeshes = Vec::new();
    let mut nodes = Vec::new();
    let mut push_view = |bin: &mut Vec<u8>, bytes: Vec<u8>, target: u32| -> usize {
        while !bin.len().is_multiple_of(4) {
            bin.push(0);
        }
        views.push(json!({"buffer": 0, "byteOffset": bin.len(), "byteLength": bytes.len(), "target": target}));
        bin.extend_from_slice(&bytes);
        views.len() - 1
    };
    for (m_i, mesh) in meshes.iter().enumerate() {
        if mesh.positions.is_empty() || mesh.faces.is_empty() {
            nodes.push(json!({"name": format!("mesh{m_i}")}));
            continue;
        }
        let mut lo = [f32::INFINITY; 3];
        let mut hi = [f32::NEG_INFINITY; 3];
        let mut pbytes = Vec::with_capacity(mesh.positions.len() * 12);
        for p in &mesh.positions {
            for k in 0..3 {
                let v = p[k] as f32;
                lo[k] = lo[k].min(v);
                hi[k] = hi[k].max(v);
                pbytes.extend_from_slice(&v.to_le_bytes());
            }
        }
        let pv = push_view(&mut bin, pbytes, 34962);
        accessors.push(
            json!({"bufferView": pv, "componentType": 5126, "count": mesh.positions.len(),
            "type": "VEC3", "min": lo, "max": hi}),
        );
        let pa = accessors.len() - 1;
        let mut attributes = json!({"POSITION": pa});
        if let Some(colors) = &mesh.colors {
            let mut cbytes = Vec::with_capacity(mesh.positions.len() * 12);
            for i in 0..mesh.positions.len() {
                let c = colors.get(i).copied().unwrap_or([1.0; 3]);
                for v in c {
                    cbytes.extend_from_slice(&v.to_le_bytes());
                }
            }
            let cv = push_view(&mut bin, cbytes, 34962);
            accessors.push(json!({"bufferView": cv, "componentType": 5126, "count": mesh.positions.len(), "type": "VEC3"}));
            attributes["COLOR_0"] = json!(accessors.len() - 1);
        }
        let mut ibytes = Vec::with_capacity(mesh.faces.len() * 12);
        for f in &mesh.faces {
            for i in f {
                ibytes.extend_from_slice(&i.to_le_bytes());
            }
        }
        let iv = push_view(&mut bin, ibytes, 34963);
        accessors.push(json!({"bufferView": iv, "componentType": 5125, "count": mesh.faces.len() * 3, "type": "SCALAR"}));
        let ia = accessors.len() - 1;
        gmeshes.push(json!({"name": format!("mesh{m_i}"), "primitives": [{"attributes": attributes, "indices": ia, "mode": 4}]}));
        nodes.push(json!({"name": format!("mesh{m_i}"), "mesh": gmeshes.len() - 1}));
    }
    while !bin.len().is_multiple_of(4) {
        bin.push(0);
    }
    let mut root = json!({
        "asset": {"version": "2.0", "generator": "heatcorr"},
        "scene": 0,
        "scenes": [{"nodes": (0..nodes.len()).collect::<Vec<_>>()}],
        "nodes": nodes,
    });
    if !gmeshes.is_empty() {
        root["meshes"] = json!(gmeshes);
        root["accessors"] = json!(accessors);
        root["bufferViews"] = json!(views);
        root["buffers"] = json!([{"byteLength": bin.len()}]);
    }
    (root, bin)
}

/// Several meshes as separate nodes (one mesh each, no transform, in the given order) of one GLB:
/// f32 positions, u32 indices, `COLOR_0` when the mesh has colours. Placing the meshes side by side is
/// the caller's business (translate the positions before).
pub fn write_glb_scene(meshes: &[&TriMesh]) -> Vec<u8> {
    let (root, bin) = build_scene(meshes);
    let mut json_bytes = serde_json::to_vec(&root).unwrap_or_default();
    while json_bytes.len() % 4 != 0 {
        json_bytes.push(b' ');
    }
    let has_bin = !bin.is_empty();
    let total = 12 + 8 + json_bytes.len() + if has_bin { 8 + bin.len() } else { 0 };
    let mut out = Vec::with_capacity(total);
    out.extend_from_slice(b"glTF");
    out.extend_from_slice(&2u32.to_le_bytes());
    out.extend_from_slice(&(total as u32).to_le_bytes());
    out.extend_from_slice(&(json_bytes.len() as u32).to_le_bytes());
    out.extend_from_slice(b"JSON");
    out.extend_from_slice(&json_bytes);
    if has_bin {
        out.extend_from_slice(&(bin.len() as u32).to_le_bytes());
        out.extend_from_slice(b"BIN\0");
        out.extend_from_slice(&bin);
    }
    out
}

/// The same scene as [`write_glb_scene`] as a `.gltf` JSON document, the buffer a base64 `data:` URI.
pub fn write_gltf_json(meshes: &[&TriMesh]) -> Vec<u8> {
    let (mut root, bin) = build_scene(meshes);
    if !bin.is_empty() {
        let uri = format!(
            "data:application/octet-stream;base64,{}",
            base64::engine::general_purpose::STANDARD.encode(&bin)
        );
        root["buffers"] = json!([{"byteLength": bin.len(), "uri": uri}]);
    }
    serde_json::to_vec_pretty(&root).unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::io::{read_mesh, Format};

    fn f32_exact(m: &TriMesh) -> TriMesh {
        let mut m = m.clone();
        for p in m.positions.iter_mut() {
            *p = p.map(|c| c as f32 as f64);
        }
        m
    }

    #[test]
    fn glb_and_gltf_round_trip_with_colours() {
        let mut m = crate::mesh::generate::icosphere(2);
        m.colors = Some(
            (0..m.n_vertices())
                .map(|i| [i as f32 / 200.0, 0.5, 0.25])
                .collect(),
        );
        let o = ReadOptions::default();
        let glb = write_glb_scene(&[&m]);
        assert_eq!(read_mesh(&glb, None, &o).unwrap(), f32_exact(&m));
        let text = write_gltf_json(&[&m]);
        assert_eq!(crate::mesh::io::detect_format(&text), Some(Format::Gltf));
        assert_eq!(read_mesh(&text, None, &o).unwrap(), f32_exact(&m));
    }

    #[test]
    fn scene_concatenates_meshes_in_node_order() {
        let a = crate::mesh::generate::icosphere(1);
        let b = crate::mesh::generate::torus(2.0, 0.5, 8, 6);
        let m = read_mesh(&write_glb_scene(&[&a, &b]), None, &ReadOptions::default()).unwrap();
        assert_eq!(m.n_vertices(), a.n_vertices() + b.n_vertices());
        assert_eq!(m.n_faces(), a.n_faces() + b.n_faces());
        let off = a.n_vertices() as u32;
        assert_eq!(m.faces[a.n_faces()], b.faces[0].map(|i| i + off));
        assert!(m.colors.is_none());
    }

    /// A hand-built glTF: one triangle, a parent node translating and a child node scaling (and
    /// mirroring when `mirror`), non-indexed, with the given primitive mode and buffer URI.
    fn hand_built(mode: u32, uri: &str, mirror: bool) -> Vec<u8> {
        let s = if mirror { -2.0 } else { 2.0 };
        json!({
            "asset": {"version": "2.0"},
            "scene": 0,
            "scenes": [{"nodes": [0]}],
            "nodes": [{"translation": [10.0, 0.0, 0.0], "children": [1]}, {"scale": [s, 2.0, 2.0], "mesh": 0}],
            "meshes": [{"primitives": [{"attributes": {"POSITION": 0}, "mode": mode}]}],
            "accessors": [{"bufferView": 0, "componentType": 5126, "count": 3, "type": "VEC3",
                           "min": [0.0, 0.0, 0.0], "max": [1.0, 1.0, 0.0]}],
            "bufferViews": [{"buffer": 0, "byteLength": 36}],
            "buffers": [{"byteLength": 36, "uri": uri}],
        })
        .to_string()
        .into_bytes()
    }

    fn triangle_uri() -> String {
        let mut b = Vec::new();
        for v in [0f32, 0., 0., 1., 0., 0., 0., 1., 0.] {
            b.extend_from_slice(&v.to_le_bytes());
        }
        format!(
            "data:application/octet-stream;base64,{}",
            base64::engine::general_purpose::STANDARD.encode(b)
        )
    }

    #[test]
    fn hierarchy_transforms_and_mirroring() {
        let o = ReadOptions::default();
        let m = read_mesh(&hand_built(4, &triangle_uri(), false), None, &o).unwrap();
        assert_eq!(
            m.positions,
            vec![[10.0, 0.0, 0.0], [12.0, 0.0, 0.0], [10.0, 2.0, 0.0]]
        );
        assert_eq!(m.faces, vec![[0, 1, 2]]);
        let mirrored = read_mesh(&hand_built(4, &triangle_uri(), true), None, &o).unwrap();
        assert_eq!(mirrored.positions[1], [8.0, 0.0, 0.0]);
        assert_eq!(mirrored.faces, vec![[0, 2, 1]]);
    }

    #[test]
    fn refusals() {
        let o = ReadOptions::default();
        for uri in ["file:///etc/passwd", "../x.bin"] {
            assert_eq!(
                read_mesh(&hand_built(4, uri, false), None, &o),
                Err(MeshError::ExternalUri { uri: uri.into() })
            );
        }
        assert_eq!(
            read_mesh(&hand_built(0, &triangle_uri(), false), None, &o),
            Err(MeshError::UnsupportedPrimitive {
                mode: "POINTS".into()
            })
        );
        assert_eq!(
            read_mesh(
                &hand_built(4, &triangle_uri(), false),
                None,
                &ReadOptions { max_vertices: 2 }
            ),
            Err(MeshError::TooManyVertices { count: 3, limit: 2 })
        );
        let glb = write_glb_scene(&[&crate::mesh::generate::icosphere(1)]);
        for cut in [5, 40, glb.len() - 4] {
            assert!(
                matches!(
                    read_mesh(&glb[..cut], None, &o),
                    Err(MeshError::Truncated { .. })
                ),
                "cut {cut}"
            );
        }
    }

    /// A glTF whose nodes form the given child lists, every node holding the one-triangle mesh.
    fn with_nodes(children: &[Vec<usize>], roots: &[usize]) -> Vec<u8> {
        let nodes: Vec<serde_json::Value> = children
            .iter()
            .map(|c| json!({"mesh": 0, "children": c}))
            .collect();
        json!({
            "asset": {"version": "2.0"},
            "scene": 0,
            "scenes": [{"nodes": roots}],
            "nodes": nodes,
            "meshes": [{"primitives": [{"attributes": {"POSITION": 0}}]}],
            "accessors": [{"bufferView": 0, "componentType": 5126, "count": 3, "type": "VEC3",
                           "min": [0.0, 0.0, 0.0], "max": [1.0, 1.0, 0.0]}],
            "bufferViews": [{"buffer": 0, "byteLength": 36}],
            "buffers": [{"byteLength": 36, "uri": triangle_uri()}],
        })
        .to_string()
        .into_bytes()
    }

    #[test]
    fn node_graphs_that_are_not_trees_are_refused_without_traversal() {
        let o = ReadOptions::default();
        // 61 nodes, each with the next one as both children: 2^60 paths from the root
        let chain: Vec<Vec<usize>> = (0..61)
            .map(|i| if i < 60 { vec![i + 1, i + 1] } else { vec![] })
            .collect();
        let err = read_mesh(&with_nodes(&chain, &[0]), None, &o).unwrap_err();
        assert!(
            matches!(&err, MeshError::Malformed { detail, .. } if detail.contains("not a set of trees")),
            "{err:?}"
        );
        // a diamond: node 3 under both 1 and 2
        let diamond = vec![vec![1, 2], vec![3], vec![3], vec![]];
        assert!(read_mesh(&with_nodes(&diamond, &[0]), None, &o).is_err());
        // a node that is its own child, and a scene that lists a root twice
        assert!(read_mesh(&with_nodes(&[vec![0]], &[0]), None, &o).is_err());
        assert!(read_mesh(&with_nodes(&[vec![]], &[0, 0]), None, &o).is_err());
        // a real tree still reads, one copy of the triangle per node
        let tree = vec![vec![1, 2], vec![], vec![3], vec![]];
        assert_eq!(
            read_mesh(&with_nodes(&tree, &[0]), None, &o)
                .unwrap()
                .n_faces(),
            4
        );
    }
}
