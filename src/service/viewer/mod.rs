//! The correspondence viewer: one self-contained HTML page that draws source and target side by side,
//! coloured by the map, with orbit controls (`GET /v1/correspondences/{id}/view`, `heatcorr match
//! --view FILE`).
//!
//! Everything is inside the one response: three.js (vendored in `vendor/three`, MIT, unmodified) as
//! `data:` module URLs behind an import map, the geometry as base64 arrays in a JSON block, and the
//! page's own script. The page therefore works offline, from a file, and behind bearer tokens (a
//! browser cannot attach an `Authorization` header to the sub-requests a page makes, so a page that
//! fetched `visualization.glb` or the scripts from the service would fail where tokens are
//! configured). A `Content-Security-Policy` in the page forbids every fetch (`connect-src 'none'`).
//!
//! # Colours
//!
//! The map sends source vertex `i` to target vertex `map[i]`: every source vertex has exactly one
//! image, while a target vertex may be the image of several source vertices or of none. So the
//! colours are defined on the target and pulled back through the map: target vertex `j` is coloured
//! by its position in the target's bounding box (x, y, z -> r, g, b), and source vertex `i` takes the
//! colour of target vertex `map[i]` (`engine::visualization_scene`, the same scene as the GLB route).
//! Pushing source colours forward instead would leave unmatched target vertices without a colour
//! and make shared ones ambiguous. Matching regions share colours; a wrong match shows as a patch of
//! a colour from elsewhere on the target.
//!
//! The page reports its state for tests and scripts: `<body data-status=...>` is `loading`, then
//! `ready` after the first frame is drawn or `error: <message>` on any script error.

use crate::mesh::TriMesh;
use base64::Engine as _;
use std::sync::OnceLock;

const THREE: &str = include_str!("vendor/three/three.module.min.js");
const ORBIT_CONTROLS: &str = include_str!("vendor/three/OrbitControls.js");

/// The three.js version vendored in `vendor/three`.
pub const THREE_VERSION: &str = "r170 (npm three@0.170.0)";

/// The page's own script (an ES module; `three` and `three/addons/` resolve through the import map).
const PAGE_SCRIPT: &str = r#"
import * as THREE from 'three';
import { OrbitControls } from 'three/addons/controls/OrbitControls.js';

const fromBase64 = (text, Type) => {
  const bin = atob(text);
  const bytes = new Uint8Array(bin.length);
  for (let i = 0; i < bin.length; i++) bytes[i] = bin.charCodeAt(i);
  return new Type(bytes.buffer);
};

const data = JSON.parse(document.getElementById('heatcorr-data').textContent);
const scene = new THREE.Scene();
scene.background = new THREE.Color(0x202428);
const box = new THREE.Box3();
for (const m of data.meshes) {
  const g = new THREE.BufferGeometry();
  g.setAttribute('position', new THREE.BufferAttribute(fromBase64(m.positions, Float32Array), 3));
  g.setAttribute('color', new THREE.BufferAttribute(fromBase64(m.colors, Float32Array), 3));
  g.setIndex(new THREE.BufferAttribute(fromBase64(m.indices, Uint32Array), 1));
  g.computeVertexNormals();
  g.computeBoundingBox();
  box.union(g.boundingBox);
  const material = new THREE.MeshLambertMaterial({ vertexColors: true, side: THREE.DoubleSide });
  const mesh = new THREE.Mesh(g, material);
  mesh.name = m.name;
  scene.add(mesh);
}
if (box.isEmpty()) throw new Error('no geometry');

const renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
renderer.setPixelRatio(window.devicePixelRatio);
renderer.setSize(window.innerWidth, window.innerHeight);
document.getElementById('view').appendChild(renderer.domElement);

const camera = new THREE.PerspectiveCamera(35, window.innerWidth / window.innerHeight, 1e-3, 1e3);
scene.add(new THREE.AmbientLight(0xffffff, 1.1));
const light = new THREE.DirectionalLight(0xffffff, 1.8);
light.position.set(0.3, 0.5, 1);
camera.add(light);
scene.add(camera);

const centre = box.getCenter(new THREE.Vector3());
const size = box.getSize(new THREE.Vector3());
const frame = () => {
  camera.aspect = window.innerWidth / window.innerHeight;
  const vfov = THREE.MathUtils.degToRad(camera.fov);
  const hfov = 2 * Math.atan(Math.tan(vfov / 2) * camera.aspect);
  const far = Math.max(size.y / 2 / Math.tan(vfov / 2), size.x / 2 / Math.tan(hfov / 2));
  const distance = 1.1 * far + size.z / 2;
  camera.near = distance / 100;
  camera.far = distance * 100;
  camera.position.set(centre.x, centre.y, centre.z + distance);
  camera.updateProjectionMatrix();
};
frame();

const controls = new OrbitControls(camera, renderer.domElement);
controls.target.copy(centre);
controls.update();
const render = () => renderer.render(scene, camera);
controls.addEventListener('change', render);
window.addEventListener('resize', () => {
  renderer.setSize(window.innerWidth, window.innerHeight);
  camera.aspect = window.innerWidth / window.innerHeight;
  camera.updateProjectionMatrix();
  render();
});
render();
requestAnimationFrame(() => {
  if (!document.body.dataset.status.startsWith('error')) document.body.dataset.status = 'ready';
});
"#;

/// Reports script errors into the page (a classic script, so it runs before the modules load).
const ERROR_SCRIPT: &str = r#"
const report = (what) => {
  const message = 'error: ' + String(what && what.message ? what.message : what);
  document.body.dataset.status = message;
  document.getElementById('status').textContent = message;
};
window.addEventListener('error', (e) => report(e.error || e.message || 'a script failed to load'), true);
window.addEventListener('unhandledrejection', (e) => report(e.reason));
"#;

const STYLE: &str = "html,body{margin:0;height:100%;overflow:hidden;background:#202428;\
color:#e8e8e8;font:13px system-ui,sans-serif}#view{position:absolute;inset:0}\
#info{position:absolute;left:8px;top:6px;right:8px;pointer-events:none;text-shadow:0 0 3px #000}\
#status:empty{display:none}#status{color:#ff8080}";

/// The import map, with three.js and OrbitControls as base64 `data:` URLs (built once).
fn import_map() -> &'static str {
    static MAP: OnceLock<String> = OnceLock::new();
    MAP.get_or_init(|| {
        let url = |js: &str| {
            format!(
                "data:text/javascript;base64,{}",
                base64::engine::general_purpose::STANDARD.encode(js)
            )
        };
        serde_json::json!({
            "imports": {
                "three": url(THREE),
                "three/addons/controls/OrbitControls.js": url(ORBIT_CONTROLS),
            }
        })
        .to_string()
    })
}

fn base64_f32(values: impl Iterator<Item = f32>) -> String {
    let bytes: Vec<u8> = values.flat_map(f32::to_le_bytes).collect();
    base64::engine::general_purpose::STANDARD.encode(bytes)
}

/// One mesh of the page's data block: name, counts and little-endian base64 arrays.
fn mesh_json(name: &str, m: &TriMesh) -> serde_json::Value {
    let positions = base64_f32(m.positions.iter().flatten().map(|&c| c as f32));
    let colours = match &m.colors {
        Some(c) => base64_f32(c.iter().flatten().copied()),
        None => base64_f32(std::iter::repeat_n(0.8, 3 * m.n_vertices())),
    };
    let indices: Vec<u8> = m
        .faces
        .iter()
        .flatten()
        .flat_map(|i| i.to_le_bytes())
        .collect();
    serde_json::json!({
        "name": name,
        "vertices": m.n_vertices(),
        "faces": m.faces.len(),
        "positions": positions,
        "colors": colours,
        "indices": base64::engine::general_purpose::STANDARD.encode(indices),
    })
}

/// Text for HTML element content and attribute values.
fn escape_html(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

/// The page for a scene of source and target as [`crate::service::engine::visualization_scene`]
/// builds it (target already placed beside the source, colours set). `title` names the pair.
pub fn page(source: &TriMesh, target: &TriMesh, title: &str) -> String {
    let data = serde_json::json!({
        "meshes": [mesh_json("source", source), mesh_json("target", target)],
    });
    // `<` only occurs inside JSON strings, where `\u003c` means the same: no `</script>` can end the
    // block early
    let data = data.to_string().replace('<', "\\u003c");
    let title = escape_html(title);
    format!(
        r#"<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<meta http-equiv="Content-Security-Policy" content="{csp}">
<meta name="generator" content="heatcorr {version}, three.js {three}">
<title>{title}</title>
<style>{STYLE}</style>
<script type="importmap">{map}</script>
</head>
<body data-status="loading">
<div id="view"></div>
<div id="info"><b>source</b> (left) &rarr; <b>target</b> (right): {title}<br>
each target vertex is coloured by its position (x, y, z &rarr; r, g, b); each source vertex takes the
colour of the target vertex it is matched to. Drag to orbit, scroll to zoom, right-drag to pan.
<div id="status"></div></div>
<script>{ERROR_SCRIPT}</script>
<script type="application/json" id="heatcorr-data">{data}</script>
<script type="module">{PAGE_SCRIPT}</script>
</body>
</html>
"#,
        csp = CONTENT_SECURITY_POLICY,
        version = env!("CARGO_PKG_VERSION"),
        three = THREE_VERSION,
        map = import_map(),
    )
}

/// What the page may do: run its own inline scripts and `data:` modules, nothing it would fetch.
pub const CONTENT_SECURITY_POLICY: &str = "default-src 'none'; script-src 'unsafe-inline' data:; \
     style-src 'unsafe-inline'; img-src data: blob:; connect-src 'none'; base-uri 'none'; \
     form-action 'none'";

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn page_inlines_scripts_and_geometry() {
        let mut a = crate::mesh::generate::icosphere(1);
        a.colors = Some(vec![[0.25, 0.5, 1.0]; a.n_vertices()]);
        let html = page(&a, &a, "a </script> & b");
        assert!(html.contains(r#"<body data-status="loading">"#));
        assert!(html.contains("a &lt;/script&gt; &amp; b"));
        // only the page's own four script elements end, none inside the data or the import map
        assert_eq!(html.matches("</script>").count(), 4);
        let start = html.find(r#"id="heatcorr-data">"#).unwrap() + r#"id="heatcorr-data">"#.len();
        let end = start + html[start..].find("</script>").unwrap();
        let data: serde_json::Value = serde_json::from_str(&html[start..end]).unwrap();
        let m = &data["meshes"][0];
        assert_eq!(m["vertices"], a.n_vertices());
        assert_eq!(m["faces"], a.faces.len());
        let colours = base64::engine::general_purpose::STANDARD
            .decode(m["colors"].as_str().unwrap())
            .unwrap();
        assert_eq!(colours.len(), 12 * a.n_vertices());
        assert_eq!(&colours[..4], &0.25f32.to_le_bytes());
        // nothing is loaded from elsewhere
        assert!(!html.contains(" src="));
        assert!(html.contains("connect-src 'none'"));
    }
}
