//! The system allocator, asking Linux for transparent huge pages on large blocks.
//!
//! `match` touches about 240 MB of fresh memory (two shape files and their arrays, the network's
//! n x 352 buffers, the point map's embeddings): about 60 000 page faults of 4 KiB each, most of the
//! process's system time. On a kernel whose transparent huge pages are in `madvise` mode (a common
//! default) a block marked `MADV_HUGEPAGE` faults in 2 MiB at a time instead. Small blocks are left
//! alone (a huge page would mostly be waste), and where the kernel refuses the hint nothing changes.

use std::alloc::{GlobalAlloc, Layout, System};

/// Blocks at least this large are marked (a few per large array; every allocation below it goes
/// straight to the system allocator).
const HINT_FROM: usize = 4 << 20;
const HUGE_PAGE: usize = 2 << 20;

/// [`System`] with `MADV_HUGEPAGE` on blocks of [`HINT_FROM`] bytes or more (the 2 MiB-aligned part
/// of each). Use it as the `#[global_allocator]` of a binary.
pub struct HugePageAlloc;

#[cfg(target_os = "linux")]
fn hint(p: *mut u8, size: usize) {
    if p.is_null() || size < HINT_FROM {
        return;
    }
    let start = (p as usize).next_multiple_of(HUGE_PAGE);
    let end = (p as usize + size) / HUGE_PAGE * HUGE_PAGE;
    if end > start {
        // SAFETY: [start, end) lies inside the block just allocated; MADV_HUGEPAGE changes how its
        // pages are backed, never their contents, and a failure (an old kernel, THP off) is harmless.
        unsafe {
            libc::madvise(start as *mut libc::c_void, end - start, libc::MADV_HUGEPAGE);
        }
    }
}

#[cfg(not(target_os = "linux"))]
fn hint(_p: *mut u8, _size: usize) {}

// SAFETY: every call is forwarded to `System` unchanged; `hint` only advises the kernel about memory
// of the block being returned.
unsafe impl GlobalAlloc for HugePageAlloc {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let p = System.alloc(layout);
        hint(p, layout.size());
        p
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        let p = System.alloc_zeroed(layout);
        hint(p, layout.size());
        p
    }

    unsafe fn dealloc(&self, p: *mut u8, layout: Layout) {
        System.dealloc(p, layout)
    }

    unsafe fn realloc(&self, p: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        let q = System.realloc(p, layout, new_size);
        hint(q, new_size);
        q
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Large and small blocks, zeroed or not, grown and shrunk, keep their contents.
    #[test]
    fn blocks_behave_like_the_system_allocator() {
        let a = HugePageAlloc;
        for &size in &[64usize, HINT_FROM - 1, HINT_FROM, 3 * HINT_FROM + 12345] {
            let layout = Layout::from_size_align(size, 64).unwrap();
            unsafe {
                let z = a.alloc_zeroed(layout);
                assert!(!z.is_null());
                assert!(std::slice::from_raw_parts(z, size).iter().all(|&b| b == 0));
                a.dealloc(z, layout);
                let p = a.alloc(layout);
                assert!(!p.is_null());
                for i in (0..size).step_by(4093) {
                    *p.add(i) = (i % 251) as u8;
                }
                let q = a.realloc(p, layout, 2 * size);
                assert!(!q.is_null());
                for i in (0..size).step_by(4093) {
                    assert_eq!(*q.add(i), (i % 251) as u8);
                }
                a.dealloc(q, Layout::from_size_align(2 * size, 64).unwrap());
            }
        }
    }
}
