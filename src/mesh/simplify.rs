//! Quadric edge-collapse simplification (Garland & Heckbert 1997, through meshoptimizer) with a lift map.
