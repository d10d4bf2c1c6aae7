//! Shared by the fuzz smoke tests: a deterministic mutator of valid inputs, the iteration
//! scale, a panic catcher, and an allocator that records the largest single allocation so a
//! test can check no reader sized an allocation from a hostile number.

#![allow(dead_code)]

use std::alloc::{GlobalAlloc, Layout, System};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicUsize, Ordering};

/// The system allocator, recording the largest allocation requested.
pub struct Recording;

static LARGEST: AtomicUsize = AtomicUsize::new(0);

// SAFETY: every call is forwarded unchanged to `System`, which upholds `GlobalAlloc`'s contract;
// the only addition is an atomic maximum.
unsafe impl GlobalAlloc for Recording {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        LARGEST.fetch_max(layout.size(), Ordering::Relaxed);
        // SAFETY: forwarded with the caller's layout.
        unsafe { System.alloc(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: `ptr` was allocated by `System` with this layout.
        unsafe { System.dealloc(ptr, layout) }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        LARGEST.fetch_max(layout.size(), Ordering::Relaxed);
        // SAFETY: forwarded with the caller's layout.
        unsafe { System.alloc_zeroed(layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        LARGEST.fetch_max(new_size, Ordering::Relaxed);
        // SAFETY: `ptr` was allocated by `System` with `layout`.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

/// The largest single allocation so far in this test binary.
pub fn largest_allocation() -> usize {
    LARGEST.load(Ordering::Relaxed)
}

/// SplitMix64: small, fast, deterministic.
pub struct Rng(pub u64);

impl Rng {
    pub fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    pub fn below(&mut self, n: usize) -> usize {
        if n == 0 {
            0
        } else {
            (self.next() % n as u64) as usize
        }
    }
}

const INTERESTING: [u64; 9] = [
    0,
    1,
    2,
    0x7f,
    0xff,
    0xffff_ffff,
    1 << 32,
    u64::MAX,
    u64::MAX / 2,
];

/// One to four random edits: bit flips, interesting bytes and integers, insertions, deletions,
/// truncation.
pub fn mutate(rng: &mut Rng, bytes: &mut Vec<u8>) {
    for _ in 0..1 + rng.below(4) {
        let len = bytes.len();
        match rng.below(7) {
            0 | 1 => {
                if len > 0 {
                    let i = rng.below(len);
                    bytes[i] ^= 1 << rng.below(8);
                }
            }
            2 => {
                if len > 0 {
                    let i = rng.below(len);
                    bytes[i] = [0u8, 0xff, 0x7f, 0x80, b'\n', b' ', b'-', b'#'][rng.below(8)];
                }
            }
            3 => {
                let i = rng.below(len + 1);
                let n = 1 + rng.below(8);
                let insert: Vec<u8> = (0..n).map(|_| rng.next() as u8).collect();
                bytes.splice(i..i, insert);
            }
            4 => {
                if len > 0 {
                    let i = rng.below(len);
                    let n = (1 + rng.below(16)).min(len - i);
                    bytes.drain(i..i + n);
                }
            }
            5 => {
                let cut = rng.below(len + 1);
                bytes.truncate(cut);
            }
            _ => {
                if len >= 8 {
                    let i = rng.below(len - 7);
                    let v = INTERESTING[rng.below(INTERESTING.len())];
                    let b = if rng.below(2) == 0 {
                        v.to_le_bytes()
                    } else {
                        (v as u32 as u64).to_le_bytes()
                    };
                    let n = if rng.below(2) == 0 { 8 } else { 4 };
                    bytes[i..i + n].copy_from_slice(&b[..n]);
                }
            }
        }
    }
}

/// Iterations scale: `POREPATCH_FUZZ_SCALE=100 cargo test --release --test colmap_fuzz_smoke`
/// for a deeper local run; CI runs the default (1) in well under a few seconds.
pub fn scale() -> usize {
    std::env::var("POREPATCH_FUZZ_SCALE")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(1)
}

/// Runs `f` and fails the test with the iteration and seed if it panics.
pub fn no_panic(what: &str, iteration: usize, f: impl FnOnce()) {
    if catch_unwind(AssertUnwindSafe(f)).is_err() {
        panic!("{what}: iteration {iteration} panicked");
    }
}
