//! Spectral geometry: the Laplace-Beltrami operator (cotangent and robust), its eigenbasis, heat kernels.
