//! Per-process resources that a `fork` must not share: a thread pool or an async runtime
//! whose threads stayed in the parent. A forked child (a PyTorch DataLoader worker) that used
//! the parent's would wait forever; [`per_process`] gives each process its own.

use std::sync::{Arc, Mutex};

/// A slot for one per-process value: the pid that made it and the value.
pub type ProcessSlot<T> = Mutex<Option<(u32, Arc<T>)>>;

/// The value in `slot` if this process made it, else a new one from `make` (stored for the
/// next call). A value inherited through `fork` is leaked, not dropped: dropping a pool or a
/// runtime waits for its threads, which the child does not have.
pub fn per_process<T, E>(
    slot: &ProcessSlot<T>,
    make: impl FnOnce() -> Result<T, E>,
) -> Result<Arc<T>, E> {
    // A poisoned lock only means a thread panicked while making the value: make it again.
    let mut guard = slot.lock().unwrap_or_else(|p| p.into_inner());
    let pid = std::process::id();
    match guard.take() {
        Some((owner, value)) if owner == pid => {
            *guard = Some((owner, Arc::clone(&value)));
            return Ok(value);
        }
        Some(inherited) => std::mem::forget(inherited),
        None => {}
    }
    let value = Arc::new(make()?);
    *guard = Some((pid, Arc::clone(&value)));
    Ok(value)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_value_per_process_and_failures_are_retried() {
        static SLOT: ProcessSlot<u32> = Mutex::new(None);
        assert_eq!(per_process(&SLOT, || Err::<u32, &str>("no")), Err("no"));
        let first = per_process(&SLOT, || Ok::<_, ()>(7)).unwrap();
        let again = per_process(&SLOT, || Ok::<_, ()>(8)).unwrap();
        assert!(Arc::ptr_eq(&first, &again), "made once in this process");
        // A value another process made (as after fork) is replaced, not reused.
        *SLOT.lock().unwrap() = Some((std::process::id().wrapping_add(1), Arc::new(9)));
        assert_eq!(*per_process(&SLOT, || Ok::<_, ()>(10)).unwrap(), 10);
    }
}
