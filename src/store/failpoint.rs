//! Crash points for tests: every durable step a writer takes (temp-file create, fsync, rename,
//! directory fsync, removal, ref compare-and-swap, remote put, conditional put and delete) passes
//! through [`hit`]. Without the `failpoints` feature (the default) `hit` is an empty inline
//! function. With it, the process counts its steps and, when told to, stops at the Nth:
//!
//! - `POREPATCH_FAILPOINT=N` aborts the process just before step N (1-based). Before a file's
//!   fsync the file is first cut to half its length: a torn temp write.
//! - `POREPATCH_FAILPOINT=error:N` makes step N fail with an I/O error instead (the in-process
//!   form of a crash, for `memory://` stores, whose contents die with the process).
//! - `POREPATCH_FAILPOINT_LOG=FILE` appends one line per step: `N STEP WHAT`.
//!
//! Tests run a command once with the log to count its K steps, then K times with
//! `POREPATCH_FAILPOINT=1..=K`, and check the store after each crash (tools/tests/crash_trials.rs).
//! `arm` and `steps` (with the feature) set and read the same from inside a process.

/// A durable step: the operations whose order makes a writer crash-safe.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[non_exhaustive]
pub enum Step {
    /// A temp file is created (its bytes are written next).
    TempCreate,
    /// A written file is flushed to disk.
    Fsync,
    /// A complete file is renamed into place.
    Rename,
    /// A directory's entry list is flushed.
    DirFsync,
    /// A file or directory is removed (gc, replaced outputs).
    Remove,
    /// A ref is compared and swapped (under the store's lock, or conditionally on a remote).
    RefSwap,
    /// An object is put to a remote store.
    RemotePut,
    /// An object is put to a remote store only if absent or unchanged.
    RemoteCondPut,
    /// An object is deleted from a remote store.
    RemoteDelete,
}

impl Step {
    /// The step's name in the log.
    pub fn as_str(self) -> &'static str {
        match self {
            Step::TempCreate => "temp-create",
            Step::Fsync => "fsync",
            Step::Rename => "rename",
            Step::DirFsync => "dir-fsync",
            Step::Remove => "remove",
            Step::RefSwap => "ref-swap",
            Step::RemotePut => "remote-put",
            Step::RemoteCondPut => "remote-cond-put",
            Step::RemoteDelete => "remote-delete",
        }
    }
}

/// What happens at the armed step.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Armed {
    /// The process aborts just before step N.
    Abort(u64),
    /// Step N fails with an I/O error.
    Error(u64),
}

/// Passes durable step `step` on `what` (a path or key). Fails only when the `failpoints` feature
/// armed this step with [`Armed::Error`]; never returns when armed with [`Armed::Abort`].
#[cfg(not(feature = "failpoints"))]
#[inline(always)]
pub fn hit(_step: Step, _what: &dyn std::fmt::Display) -> std::io::Result<()> {
    Ok(())
}

/// [`hit`] before a file's fsync: an abort there first cuts the file to half its length.
#[cfg(not(feature = "failpoints"))]
#[inline(always)]
pub fn hit_fsync(_file: &std::fs::File, _what: &dyn std::fmt::Display) -> std::io::Result<()> {
    Ok(())
}

#[cfg(feature = "failpoints")]
pub use armed::{arm, hit, hit_fsync, steps};

#[cfg(feature = "failpoints")]
mod armed {
    use super::{Armed, Step};
    use std::fmt::Display;
    use std::io::{self, Write};
    use std::sync::Mutex;

    struct State {
        count: u64,
        armed: Option<Armed>,
        log: Option<std::fs::File>,
    }

    static STATE: Mutex<Option<State>> = Mutex::new(None);

    fn from_env() -> State {
        let armed = std::env::var("POREPATCH_FAILPOINT").ok().map(|v| {
            let parse = |n: &str| {
                n.parse::<u64>()
                    .expect("POREPATCH_FAILPOINT: a step number")
            };
            match v.strip_prefix("error:") {
                Some(n) => Armed::Error(parse(n)),
                None => Armed::Abort(parse(&v)),
            }
        });
        let log = std::env::var_os("POREPATCH_FAILPOINT_LOG").map(|p| {
            std::fs::OpenOptions::new()
                .create(true)
                .append(true)
                .open(&p)
                .expect("POREPATCH_FAILPOINT_LOG: an appendable file")
        });
        State {
            count: 0,
            armed,
            log,
        }
    }

    fn with_state<T>(f: impl FnOnce(&mut State) -> T) -> T {
        // A panic elsewhere while holding the lock leaves the counts usable.
        let mut guard = STATE.lock().unwrap_or_else(|e| e.into_inner());
        f(guard.get_or_insert_with(from_env))
    }

    /// Arms (or with `None` disarms) a step of this process and restarts the count at 0.
    pub fn arm(armed: Option<Armed>) {
        with_state(|s| {
            s.count = 0;
            s.armed = armed;
        })
    }

    /// The durable steps this process has passed since it started or was last armed.
    pub fn steps() -> u64 {
        with_state(|s| s.count)
    }

    /// What the armed step does, if this is it.
    fn pass(step: Step, what: &dyn Display) -> Option<Armed> {
        with_state(|s| {
            s.count += 1;
            let n = s.count;
            if let Some(log) = s.log.as_mut() {
                let _ = writeln!(log, "{n} {} {what}", step.as_str());
            }
            s.armed
                .filter(|a| matches!(a, Armed::Abort(k) | Armed::Error(k) if *k == n))
        })
    }

    fn trip(armed: Armed, step: Step, what: &dyn Display) -> io::Result<()> {
        match armed {
            Armed::Abort(n) => {
                eprintln!("failpoint {n}: abort before {} {what}", step.as_str());
                std::process::abort()
            }
            Armed::Error(n) => Err(io::Error::other(format!(
                "failpoint {n}: injected failure of {} {what}",
                step.as_str()
            ))),
        }
    }

    /// Counts durable step `step` on `what`; aborts or fails if it is the armed one.
    pub fn hit(step: Step, what: &dyn Display) -> io::Result<()> {
        match pass(step, what) {
            Some(armed) => trip(armed, step, what),
            None => Ok(()),
        }
    }

    /// [`hit`] for the fsync of `file`: an abort first cuts the file to half its length, as a
    /// crash in the middle of writing it would.
    pub fn hit_fsync(file: &std::fs::File, what: &dyn Display) -> io::Result<()> {
        match pass(Step::Fsync, what) {
            Some(armed @ Armed::Abort(_)) => {
                if let Ok(meta) = file.metadata() {
                    let _ = file.set_len(meta.len() / 2);
                }
                trip(armed, Step::Fsync, what)
            }
            Some(armed) => trip(armed, Step::Fsync, what),
            None => Ok(()),
        }
    }
}
