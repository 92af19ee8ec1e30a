//! The allocator of mab's own executables, libmab and the speed benches: mimalloc (v2), with
//! one setting changed. Each of them declares `#[global_allocator]` with [`MiMalloc`] and
//! calls [`tune`] before its work.
//!
//! Why the setting: mimalloc hands memory that was freed back to the system ("purges" it)
//! after 10 ms by default. A training step frees and allocates again, one step later, tens of
//! megabytes of tapes and gradients, so every step faulted them in again and the kernel zeroed
//! them: about 95,000 page faults and 8% of a step in `clear_page` at one thread
//! (bench/speed/README.md, "What changed in the ninth session"). The delay is a trade: memory
//! held longer raises the peak of a long call that frees and allocates a lot. Measured
//! (`torch_compare 2`, 1 thread; hostile.rs `large_one_million_frames`, `mab_repair` spline of
//! 1,000,000 frames, peak growth against its bound of 2,100 MiB):
//!
//! | delay | page faults | training step | repair's peak growth |
//! | --- | ---: | ---: | ---: |
//! | 10 ms (mimalloc's) | 93k-95k | 1,750-1,785 ms | 1,636 MiB |
//! | 200 ms | 30.5k | 1,689-1,708 ms | 1,722 MiB |
//! | 1 s | 3.5k-5.2k | 1,706-1,713 ms | 2,138 MiB (over) |
//!
//! So 200 ms: most of the step's gain for 5% more peak.

// The one unsafe call of this crate: setting an integer option of the C allocator.
#![deny(unsafe_op_in_unsafe_fn)]

use std::ffi::c_long;
use std::sync::Once;

pub use mimalloc::MiMalloc;

/// `mi_option_purge_delay`: its position in mimalloc v2's `mi_option_e` (mimalloc.h; the Rust
/// bindings name only some options).
const PURGE_DELAY: libmimalloc_sys::mi_option_t = 15;

/// Milliseconds freed memory stays with the process before it is purged.
pub const PURGE_DELAY_MS: c_long = 200;

/// Raises mimalloc's purge delay to [`PURGE_DELAY_MS`], once per process. A delay the user set
/// in the environment (`MIMALLOC_PURGE_DELAY`, mimalloc's own variable) is left as it is.
pub fn tune() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        if std::env::var_os("MIMALLOC_PURGE_DELAY").is_none() {
            // SAFETY: mi_option_set stores a number in mimalloc's option table; it reads no
            // pointer, and every value is valid for this option.
            unsafe { libmimalloc_sys::mi_option_set(PURGE_DELAY, PURGE_DELAY_MS) }
        }
    });
}

/// The purge delay mimalloc uses now, in milliseconds.
pub fn purge_delay_ms() -> c_long {
    // SAFETY: mi_option_get reads a number from mimalloc's option table.
    unsafe { libmimalloc_sys::mi_option_get(PURGE_DELAY) }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The option's position is the purge delay's: its documented default (10 ms) before the
    /// call, ours after it.
    #[test]
    fn tune_sets_the_purge_delay() {
        if std::env::var_os("MIMALLOC_PURGE_DELAY").is_some() {
            return;
        }
        assert_eq!(purge_delay_ms(), 10, "mimalloc's default purge delay");
        tune();
        assert_eq!(purge_delay_ms(), PURGE_DELAY_MS);
    }
}
