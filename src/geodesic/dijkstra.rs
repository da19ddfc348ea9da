//! Shortest paths along mesh edges (Dijkstra), for comparison with the heat method only.

use super::GeodesicError;
use crate::geometry::{norm, sub};
use std::collections::BinaryHeap;

#[derive(PartialEq)]
struct HeapItem(f64, usize);
impl Eq for HeapItem {}
impl PartialOrd for HeapItem {
    fn partial_cmp(&self, o: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for HeapItem {
    fn cmp(&self, o: &Self) -> std::cmp::Ordering {
        o.0.total_cmp(&self.0).then(o.1.cmp(&self.1)) // min-heap on distance
    }
}

/// Shortest paths along mesh edges (Dijkstra), for comparison only: it overestimates geodesic
/// distance (paths are restricted to edges; on regular meshes by several percent). Unreachable
/// vertices get +infinity.
pub fn dijkstra_edge_distances(
    positions: &[[f64; 3]],
    faces: &[[u32; 3]],
    source: usize,
) -> Result<Vec<f64>, GeodesicError> {
    dijkstra_edge_distances_from(positions, faces, &[source])
}

/// Edge-path distance from the nearest of `sources` to every vertex (Dijkstra started from all of
/// them at once; +infinity where unreachable).
pub fn dijkstra_edge_distances_from(
    positions: &[[f64; 3]],
    faces: &[[u32; 3]],
    sources: &[usize],
) -> Result<Vec<f64>, GeodesicError> {
    let n = positions.len();
    if let Some(v) = positions
        .iter()
        .position(|p| p.iter().any(|c| !c.is_finite()))
    {
        return Err(GeodesicError::InvalidMesh {
            what: format!("vertex {v} has a non-finite coordinate"),
        });
    }
    if faces.iter().any(|f| f.iter().any(|&i| i as usize >= n)) {
        return Err(GeodesicError::InvalidMesh {
            what: "a face has an out-of-range vertex index".into(),
        });
    }
    if let Some(&s) = sources.iter().find(|&&s| s >= n) {
        return Err(GeodesicError::SourceOutOfRange { index: s, len: n });
    }
    let mut adj: Vec<Vec<(usize, f64)>> = vec![Vec::new(); n];
    for f in faces {
        for e in 0..3 {
            let (a, b) = (f[e] as usize, f[(e + 1) % 3] as usize);
            let l = norm(sub(positions[a], positions[b]));
            adj[a].push((b, l));
            adj[b].push((a, l));
        }
    }
    let mut d = vec![f64::INFINITY; n];
    let mut heap = BinaryHeap::new();
    for &s in sources {
        d[s] = 0.0;
        heap.push(HeapItem(0.0, s));
    }
    while let Some(HeapItem(dv, v)) = heap.pop() {
        if dv > d[v] {
            continue;
        }
        for &(w, l) in &adj[v] {
            let nd = dv + l;
            if nd < d[w] {
                d[w] = nd;
                heap.push(HeapItem(nd, w));
            }
        }
    }
    Ok(d)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dijkstra_on_a_grid_follows_edges() {
        // 5 x 5 unit grid, each square split along its diagonal (i, j) - (i+1, j+1)
        let m = 5;
        let pos: Vec<[f64; 3]> = (0..m * m)
            .map(|v| [(v % m) as f64, (v / m) as f64, 0.0])
            .collect();
        let mut faces = Vec::new();
        for j in 0..m - 1 {
            for i in 0..m - 1 {
                let v = (j * m + i) as u32;
                let m = m as u32;
                faces.push([v, v + 1, v + m + 1]);
                faces.push([v, v + m + 1, v + m]);
            }
        }
        let d = dijkstra_edge_distances(&pos, &faces, 0).unwrap();
        assert_eq!(d[0], 0.0);
        assert!((d[4] - 4.0).abs() < 1e-12); // along the x axis: exact
        assert!((d[24] - 4.0 * 2f64.sqrt()).abs() < 1e-12); // along the split diagonals: exact
        assert!((d[2 * m + 4] - (2.0 * 2f64.sqrt() + 2.0)).abs() < 1e-12); // (4, 2): overestimates sqrt(20)
        assert!(d[2 * m + 4] > 20f64.sqrt() * 1.05);
        assert!(dijkstra_edge_distances(&pos, &faces, 25).is_err());
        // a vertex in no face is unreachable
        let mut pos2 = pos.clone();
        pos2.push([9.0, 9.0, 0.0]);
        assert_eq!(
            dijkstra_edge_distances(&pos2, &faces, 0).unwrap()[25],
            f64::INFINITY
        );
    }
}
