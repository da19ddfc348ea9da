//! The processor's vector-register state between faer's dense kernels and this crate's own code.
//!
//! faer 0.24's x86 matrix-product kernels (the `private-gemm-x86` crate: hand-written AVX-512
//! assembly) return without `vzeroupper`, so the upper halves of the vector registers stay dirty on
//! the thread that ran them. Until something clears them, legacy-SSE instructions on that thread
//! (all scalar and SSE2 floating point in a build for the baseline x86_64 target) carry a false
//! dependency on the full register, which slows SHOT several times over on a thread that has just
//! run a faer product or the eigensolver (docs/RESULTS.md, "Numerical checks and speed"). [`upper_halves_dirty`]
//! reads the processor's own record of that state (XINUSE), so a test checks the effect without
//! timing anything.
//!
//! Nothing else measured was slowed (read, repair, simplification, the Laplacian, WKS, the
//! orientation operators and score, heat-method geodesics, and `match` with [`clear_upper`] after
//! every faer product). So SHOT calls [`clear_upper`] at the start of each worker's share of its
//! loop: in `preprocess` SHOT shares the rayon pool with the eigensolver, whose threads then run
//! SHOT's chunks.

/// Zero the upper halves of the vector registers of the calling thread (`vzeroupper`) where the
/// CPU has AVX; nothing elsewhere. About a cycle.
#[inline]
pub fn clear_upper() {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx") {
        // SAFETY: the CPU has AVX, so the instruction exists. It changes no memory, no stack and
        // no flags; it zeroes bits 128 and up of the vector registers, which `clobber_abi("C")`
        // declares (as a call would: the compiler keeps no vector values across it).
        unsafe {
            std::arch::asm!(
                "vzeroupper",
                clobber_abi("C"),
                options(nomem, nostack, preserves_flags)
            );
        }
    }
}

/// Whether the calling thread's vector registers have dirty upper halves (the AVX and ZMM_Hi256
/// state components in use, XINUSE bits 2 and 6, read by `XGETBV` with ECX = 1); None where the CPU
/// cannot tell (no OSXSAVE, or no XGETBV with ECX = 1) or on other architectures. For tests and
/// diagnostics.
pub fn upper_halves_dirty() -> Option<bool> {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::{__cpuid, __cpuid_count};
        let (max_leaf, osxsave) = (__cpuid(0).eax, __cpuid(1).ecx & (1 << 27) != 0);
        if !osxsave || max_leaf < 0xd {
            return None;
        }
        // leaf 0xd exists (max_leaf >= 0xd)
        if __cpuid_count(0xd, 1).eax & (1 << 2) == 0 {
            return None;
        }
        let (lo, _hi): (u32, u32);
        // SAFETY: OSXSAVE is set and XGETBV with ECX = 1 is supported (both checked above); the
        // instruction only reads state into EDX:EAX.
        unsafe {
            std::arch::asm!("xgetbv", in("ecx") 1u32, out("eax") lo, out("edx") _hi,
                options(nomem, nostack, preserves_flags));
        }
        Some(lo & ((1 << 2) | (1 << 6)) != 0)
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        None
    }
}

/// One 200 x 200 f64 faer product on the calling thread (the size that slowed SHOT), for the tests
/// and benchmarks that need the state faer leaves behind. Returns entry (1, 2) of the product of
/// `a_ij = i + 2 j` with itself, so that a caller can check the product ran.
pub fn run_a_faer_product() -> f64 {
    let a = faer::Mat::<f64>::from_fn(200, 200, |i, j| (i + 2 * j) as f64);
    let mut c = faer::Mat::<f64>::zeros(200, 200);
    faer::linalg::matmul::matmul(
        c.as_mut(),
        faer::Accum::Replace,
        a.as_ref(),
        a.as_ref(),
        1.0,
        faer::Par::Seq,
    );
    c[(1, 2)]
}

#[cfg(test)]
mod tests {
    use super::{clear_upper, run_a_faer_product, upper_halves_dirty};

    #[test]
    fn the_product_is_the_product() {
        // sum over l of (1 + 2 l) (l + 4)
        let expected: f64 = (0..200).map(|l| ((1 + 2 * l) * (l + 4)) as f64).sum();
        assert_eq!(run_a_faer_product(), expected);
    }

    /// What the module doc says, observed in the processor's own record instead of in timings: a
    /// faer product of the size that slowed SHOT leaves the upper halves in use, and `clear_upper`
    /// returns them to their initial state.
    #[test]
    fn a_faer_product_leaves_the_upper_halves_dirty_and_clear_upper_cleans_them() {
        if upper_halves_dirty().is_none() || !std::arch::is_x86_feature_detected!("avx") {
            eprintln!("skipped: this CPU does not report the vector state in use");
            return;
        }
        std::hint::black_box(run_a_faer_product());
        let after_product = upper_halves_dirty();
        clear_upper();
        let after_clear = upper_halves_dirty();
        // faer 0.24 leaves them dirty where it runs its AVX-512 kernels; a later faer may not
        if std::arch::is_x86_feature_detected!("avx512f") {
            assert_eq!(after_product, Some(true), "faer's product left them clean");
        }
        assert_eq!(after_clear, Some(false), "clear_upper left them dirty");
    }

    #[test]
    fn clearing_keeps_the_values_of_a_computation_under_way() {
        let xs: Vec<f64> = (0..4096).map(|i| (i as f64 * 0.37).sin()).collect();
        let plain: Vec<f64> = xs.iter().map(|x| x * 1.5 + 0.25).collect();
        let mut cleared = Vec::with_capacity(xs.len());
        for (i, x) in xs.iter().enumerate() {
            if i % 7 == 0 {
                clear_upper();
            }
            cleared.push(x * 1.5 + 0.25);
        }
        assert!(plain
            .iter()
            .zip(&cleared)
            .all(|(a, b)| a.to_bits() == b.to_bits()));
        let sum_plain: f64 = plain.iter().sum();
        clear_upper();
        assert_eq!(sum_plain.to_bits(), cleared.iter().sum::<f64>().to_bits());
    }
}
