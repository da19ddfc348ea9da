//! Repair and validation: weld, drop degenerate/duplicate faces and unreferenced vertices, report
//! warnings, and normalise to unit area. CONTRACT (filled in by the mesh-io work):
//!
//! pub fn repair(mesh: &TriMesh) -> Result<Repaired, MeshError>
//! pub fn normalise(mesh: &TriMesh) -> Result<(TriMesh, Normalisation), MeshError>
