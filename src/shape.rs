//! The preprocessed shape and its versioned file format.
