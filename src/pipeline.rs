//! The preprocessing pipeline: bytes -> Shape.
