//! The CLI's exit codes (README, "Exit codes"): one table for every command.

use porepatch::Error;

/// A check ran and failed: `verify` found a problem (including an unusable store config).
pub const CHECK_FAILED: u8 = 1;
/// Bad usage or bad input: arguments, input files, or store data that breaks a rule of the
/// format (a corrupt or forged object, a missing ref). Clap's usage errors also exit 2.
pub const BAD_INPUT: u8 = 2;
/// The environment failed: an I/O error such as a full disk or a permission denied, a remote
/// store that did not answer (after retries), or a helper program that failed.
pub const IO_ERROR: u8 = 3;
/// Another writer got there first (a compare-and-swap ref conflict) or holds the store lock:
/// worth retrying.
pub const CONFLICT: u8 = 4;
/// A build's reducer (`build --commit`) found subjects without a result: run their units (the
/// message names them) and commit again.
pub const INCOMPLETE: u8 = 5;
/// stdout was closed early (`porepatch … | head`): 128 + SIGPIPE, as Unix tools do.
pub const BROKEN_PIPE: u8 = 141;

/// The exit code of a failed command.
pub fn of(e: &Error) -> u8 {
    match e {
        Error::Io { .. } | Error::Remote { .. } | Error::Subprocess { .. } => IO_ERROR,
        Error::RefConflict { .. } | Error::StoreBusy { .. } => CONFLICT,
        Error::Incomplete { .. } => INCOMPLETE,
        _ => BAD_INPUT,
    }
}
