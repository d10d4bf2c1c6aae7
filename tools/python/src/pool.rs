//! The thread pool native calls run their parallel work on. rayon's global pool does not
//! survive `fork` (its threads stay in the parent), so a forked child — a PyTorch DataLoader
//! worker — that used it would wait forever. Each process gets its own pool instead; a child's
//! inherited one is leaked, as dropping it would wait for threads the child does not have.

use std::sync::{Arc, Mutex};

use pyo3::prelude::*;
use rayon::{ThreadPool, ThreadPoolBuilder};

fn pool() -> Option<Arc<ThreadPool>> {
    static POOL: Mutex<Option<(u32, Arc<ThreadPool>)>> = Mutex::new(None);
    // A poisoned lock only means a thread panicked while building the pool: build again.
    let mut guard = POOL.lock().unwrap_or_else(|p| p.into_inner());
    let pid = std::process::id();
    match guard.take() {
        Some((owner, pool)) if owner == pid => {
            *guard = Some((owner, Arc::clone(&pool)));
            return Some(pool);
        }
        Some(stale) => std::mem::forget(stale),
        None => {}
    }
    let pool = Arc::new(
        ThreadPoolBuilder::new()
            .thread_name(|i| format!("porepatch-{i}"))
            .build()
            .ok()?,
    );
    *guard = Some((pid, Arc::clone(&pool)));
    Some(pool)
}

/// Runs `f` with the GIL released, its parallel work on this process's pool.
pub fn detach<T: Send>(py: Python<'_>, f: impl FnOnce() -> T + Send) -> T {
    py.detach(|| match pool() {
        Some(pool) => pool.install(f),
        // No pool could be built (no threads left?): run on the caller's thread and rayon's.
        None => f(),
    })
}
