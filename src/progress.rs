//! Progress reporting for long operations, kept independent of any terminal library: the CLI
//! adapts it to indicatif, tests and libraries pass [`NoProgress`].

/// Receives progress of a long operation (verify, commit, gc).
pub trait Progress: Sync {
    /// A new stage begins with `total` units of work (bytes or items, as named).
    fn stage(&self, name: &str, total: u64);
    /// `done` more units of the current stage are finished.
    fn advance(&self, done: u64);
}

/// Ignores progress.
#[derive(Debug, Default, Clone, Copy)]
pub struct NoProgress;

impl Progress for NoProgress {
    fn stage(&self, _name: &str, _total: u64) {}
    fn advance(&self, _done: u64) {}
}
