//! Shared by the fuzz smoke tests: a deterministic mutator of valid inputs, the iteration
//! scale, a panic catcher, and an allocator that records the largest single allocation and, per
//! thread, the bytes live and their peak — so a test can check that no reader sized an
//! allocation from a hostile number, and that a reader's peak memory is bounded by the bytes it
//! was given ([`bounded`], SPEC.md §7).

#![allow(dead_code)]

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicUsize, Ordering};

/// The system allocator, recording the largest allocation requested and each thread's live
/// bytes and peak.
pub struct Recording;

static LARGEST: AtomicUsize = AtomicUsize::new(0);

thread_local! {
    // Const-initialized cells without destructors: using them allocates nothing, so the
    // allocator may touch them. A block freed on another thread than its allocation's makes
    // `LIVE` of either thread off by its size; measurements run single-threaded readers.
    static LIVE: Cell<isize> = const { Cell::new(0) };
    static PEAK: Cell<isize> = const { Cell::new(0) };
}

fn grow(n: usize) {
    let _ = LIVE.try_with(|live| {
        let now = live.get().saturating_add(n as isize);
        live.set(now);
        let _ = PEAK.try_with(|peak| peak.set(peak.get().max(now)));
    });
}

fn shrink(n: usize) {
    let _ = LIVE.try_with(|live| live.set(live.get().saturating_sub(n as isize)));
}

// SAFETY: every call is forwarded unchanged to `System`, which upholds `GlobalAlloc`'s contract;
// the only additions are an atomic maximum and thread-local counters that never allocate.
unsafe impl GlobalAlloc for Recording {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        LARGEST.fetch_max(layout.size(), Ordering::Relaxed);
        grow(layout.size());
        // SAFETY: forwarded with the caller's layout.
        unsafe { System.alloc(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        shrink(layout.size());
        // SAFETY: `ptr` was allocated by `System` with this layout.
        unsafe { System.dealloc(ptr, layout) }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        LARGEST.fetch_max(layout.size(), Ordering::Relaxed);
        grow(layout.size());
        // SAFETY: forwarded with the caller's layout.
        unsafe { System.alloc_zeroed(layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        LARGEST.fetch_max(new_size, Ordering::Relaxed);
        // The peak counts old and new blocks together: a moving realloc holds both at once.
        grow(new_size);
        shrink(layout.size());
        // SAFETY: `ptr` was allocated by `System` with `layout`.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

/// The largest single allocation so far in this test binary.
pub fn largest_allocation() -> usize {
    LARGEST.load(Ordering::Relaxed)
}

/// Runs `f` on this thread and returns its result with the most bytes it held live at once
/// (beyond what was live when it started).
pub fn peak_of<T>(f: impl FnOnce() -> T) -> (T, usize) {
    let start = LIVE.with(Cell::get);
    PEAK.with(|p| p.set(start));
    let out = f();
    let peak = PEAK.with(Cell::get);
    (out, peak.saturating_sub(start).max(0) as usize)
}

/// SPEC.md §7: a reader's peak memory is at most `AMPLIFICATION` times the bytes of its input
/// plus [`BASE_BYTES`].
pub const AMPLIFICATION: usize = 16;
/// The constant of the bound: fixed buffers, error messages, small tables.
pub const BASE_BYTES: usize = 1 << 20;

/// The largest peak-to-input ratio seen per reader (`POREPATCH_PEAK_REPORT=1` prints each new
/// one, for the bad-input catalogue's numbers).
static WORST: std::sync::Mutex<Vec<(String, f64)>> = std::sync::Mutex::new(Vec::new());

/// Runs reader call `f` on `input_len` bytes, as [`no_panic`], and fails the test if its peak
/// memory exceeds the SPEC's bound.
pub fn bounded(what: &str, iteration: usize, input_len: usize, f: impl FnOnce()) {
    let (result, peak) = peak_of(|| catch_unwind(AssertUnwindSafe(f)));
    if result.is_err() {
        panic!("{what}: iteration {iteration} panicked");
    }
    let bound = AMPLIFICATION * input_len + BASE_BYTES;
    assert!(
        peak <= bound,
        "{what}: iteration {iteration}: {peak} bytes live at the peak for {input_len} bytes of input (bound {AMPLIFICATION} × input + {BASE_BYTES})"
    );
    if std::env::var_os("POREPATCH_PEAK_REPORT").is_none() {
        return;
    }
    // The factor this input needs with a constant of 64 KiB (tiny inputs say nothing of it).
    let ratio = peak.saturating_sub(64 << 10) as f64 / input_len.max(1) as f64;
    let mut worst = WORST.lock().unwrap_or_else(|e| e.into_inner());
    let seen = worst.iter_mut().find(|(w, _)| w == what);
    let new = match seen {
        Some(entry) if entry.1 >= ratio => false,
        Some(entry) => {
            entry.1 = ratio;
            true
        }
        None => {
            worst.push((what.to_string(), ratio));
            true
        }
    };
    if new {
        eprintln!("peak memory {what}: {peak} bytes for {input_len} bytes of input ({ratio:.1}× + 64 KiB)");
    }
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
