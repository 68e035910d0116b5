//! Scratch buffers a thread keeps between kernel calls, in memory backed by huge pages where
//! the kernel allows it.

use std::cell::RefCell;

/// Largest scratch buffer a thread keeps (32 MiB: the padded input of the DPT layers up to
/// 148 x 148, which most of its convolutions run at). The few larger ones (296 x 296 and
/// 518 x 518) are allocated per call: keeping a 140 MB buffer raised the 2-frame VGGT-1B
/// peak RSS from 6100 to 6299 MiB, past the 6.5 GB goal.
const RETAIN_MAX_FLOATS: usize = 8 << 20;

/// `f` on `len` floats of the thread's `key` buffer (grown as needed, contents arbitrary), or
/// on a fresh buffer if this thread is already using it (a nested call).
pub(super) fn with_scratch<R>(
    key: &'static std::thread::LocalKey<RefCell<Vec<f32>>>,
    len: usize,
    f: impl FnOnce(&mut [f32]) -> R,
) -> R {
    if len > RETAIN_MAX_FLOATS {
        return f(&mut huge_vec(len));
    }
    key.with(|cell| match cell.try_borrow_mut() {
        Ok(mut buf) => {
            if buf.len() < len {
                // Free the old buffer before the larger one is allocated.
                *buf = Vec::new();
                *buf = huge_vec(len);
            }
            f(&mut buf[..len])
        }
        Err(_) => f(&mut vec![0f32; len]),
    })
}

/// `len` zeros in memory the kernel is asked to back with transparent huge pages (where THP is
/// in `madvise` mode): the microkernel reads 64 channel planes at once, one 4 KiB page each,
/// more than the L1 TLB holds.
fn huge_vec(len: usize) -> Vec<f32> {
    let mut v: Vec<f32> = Vec::with_capacity(len);
    #[cfg(target_os = "linux")]
    {
        const HUGE: usize = 2 << 20;
        let start = v.as_ptr() as usize;
        let (lo, hi) = (start.div_ceil(HUGE) * HUGE, (start + len * 4) / HUGE * HUGE);
        if hi > lo {
            // SAFETY: [lo, hi) lies inside the Vec's allocation; MADV_HUGEPAGE only changes
            // how the kernel backs it. A failure (THP off) leaves ordinary pages.
            unsafe {
                libc::madvise(lo as *mut libc::c_void, hi - lo, libc::MADV_HUGEPAGE);
            }
        }
    }
    v.resize(len, 0.0);
    v
}
