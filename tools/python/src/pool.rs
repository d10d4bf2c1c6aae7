//! The thread pool native calls run their parallel work on. rayon's global pool does not
//! survive `fork` (its threads stay in the parent), so a forked child — a PyTorch DataLoader
//! worker — that used it would wait forever. Each process gets its own pool instead
//! ([`porepatch::process::per_process`]).

use std::sync::{Arc, Mutex};

use porepatch::process::{per_process, ProcessSlot};

use pyo3::prelude::*;
use rayon::{ThreadPool, ThreadPoolBuilder};

/// This process's pool (`None` when none could be built).
pub fn pool() -> Option<Arc<ThreadPool>> {
    static POOL: ProcessSlot<ThreadPool> = Mutex::new(None);
    per_process(&POOL, || {
        ThreadPoolBuilder::new()
            .thread_name(|i| format!("porepatch-{i}"))
            .build()
    })
    .ok()
}

/// Runs `f` with the GIL released, its parallel work on this process's pool.
pub fn detach<T: Send>(py: Python<'_>, f: impl FnOnce() -> T + Send) -> T {
    py.detach(|| match pool() {
        Some(pool) => pool.install(f),
        // No pool could be built (no threads left?): run on the caller's thread and rayon's.
        None => f(),
    })
}
