//! The resume state: a small JSON value naming the version, the order's options, the epoch and
//! the samples of that epoch the training loop has consumed, over all ranks.

use serde::{Deserialize, Serialize};

use super::StreamOptions;
use crate::error::{Error, Result};
use crate::format::VersionId;

/// The `format` member of every state this version writes and reads.
pub const STATE_FORMAT: &str = "porepatch-stream/1";

/// Largest state accepted (a state is about 250 bytes).
const MAX_STATE_BYTES: usize = 4096;

/// Where a stream is: resume from it with [`super::StreamLoader::resume`] or
/// [`super::EpochPlan::new`] (`start = samples_seen`).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StreamState {
    /// Always [`STATE_FORMAT`].
    pub format: String,
    /// The version streamed (64 hex digits).
    pub version: String,
    /// The options that fix the order.
    pub options: StreamOptions,
    /// The epoch in progress.
    pub epoch: u64,
    /// Positions of the epoch's global order consumed by the training loop, all ranks together
    /// (a prefix: ranks consume in lockstep).
    pub samples_seen: u64,
}

impl StreamState {
    /// The state at the start of `epoch`.
    pub fn start(version: VersionId, options: StreamOptions, epoch: u64) -> Self {
        StreamState {
            format: STATE_FORMAT.into(),
            version: version.to_hex(),
            options,
            epoch,
            samples_seen: 0,
        }
    }

    /// The state as one line of JSON.
    pub fn to_json(&self) -> String {
        // Invariant: every member is a string, a number, a bool or null.
        serde_json::to_string(self).expect("a stream state serializes")
    }

    /// Parses a state (at most 4 KiB; unknown members and other formats are refused).
    pub fn from_json(text: &str) -> Result<Self> {
        if text.len() > MAX_STATE_BYTES {
            return Err(Error::LimitExceeded {
                what: "stream state".into(),
                value: text.len() as u64,
                limit: MAX_STATE_BYTES as u64,
            });
        }
        let state: StreamState = serde_json::from_str(text)
            .map_err(|e| Error::input("stream state", e, "must be a porepatch-stream/1 JSON"))?;
        if state.format != STATE_FORMAT {
            return Err(Error::input(
                "stream state format",
                format!("{:?}", state.format),
                format!("this version reads {STATE_FORMAT:?}"),
            ));
        }
        state.options.check()?;
        Ok(state)
    }

    /// Refuses a state that belongs to another version or other options, naming what differs.
    pub fn check(&self, version: &VersionId, options: &StreamOptions) -> Result<()> {
        let mut differ: Vec<String> = self.version_difference(version).into_iter().collect();
        differ.extend(self.options.differences(options));
        self.refuse_if(differ)
    }

    /// Refuses a state that belongs to another version (its own options then fix the order).
    pub fn check_version(&self, version: &VersionId) -> Result<()> {
        self.refuse_if(self.version_difference(version).into_iter().collect())
    }

    fn version_difference(&self, version: &VersionId) -> Option<String> {
        let hex = version.to_hex();
        (self.version != hex).then(|| format!("version: state {}, stream {hex}", self.version))
    }

    fn refuse_if(&self, differ: Vec<String>) -> Result<()> {
        if differ.is_empty() {
            Ok(())
        } else {
            Err(Error::input(
                "stream state",
                format!("epoch {} at sample {}", self.epoch, self.samples_seen),
                format!(
                    "was saved by another stream and cannot resume this one: {}",
                    differ.join("; ")
                ),
            ))
        }
    }
}
