//! Per-vertex shape descriptors: SHOT (the network's input).
