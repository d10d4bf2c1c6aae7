//! Per-stage time accounting for builds (summed over threads, so stages run in parallel can add
//! up to more than the wall time).

use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

/// A stage of the build.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Stage {
    /// Reading models, point clouds, visibility and depth maps.
    Read,
    /// Decoding images.
    Decode,
    /// Keypoint detection on the frontal image.
    Detect,
    /// Projecting points and testing visibility.
    Project,
    /// Patch extraction.
    Extract,
    /// Staging subjects and writing shards, tables and the manifest.
    Write,
    /// Hashing inputs for the subject cache, reading and writing cache entries.
    Cache,
}

impl Stage {
    /// All stages, in pipeline order.
    pub const ALL: [Stage; 7] = [
        Stage::Read,
        Stage::Decode,
        Stage::Detect,
        Stage::Project,
        Stage::Extract,
        Stage::Write,
        Stage::Cache,
    ];

    /// Lower-case name.
    pub fn name(self) -> &'static str {
        match self {
            Stage::Read => "read",
            Stage::Decode => "decode",
            Stage::Detect => "detect",
            Stage::Project => "project",
            Stage::Extract => "extract",
            Stage::Write => "write",
            Stage::Cache => "cache",
        }
    }
}

/// Thread-safe stage timers.
#[derive(Debug, Default)]
pub struct Timings {
    nanos: [AtomicU64; 7],
}

impl Timings {
    /// Runs `f`, adding its duration to `stage`.
    pub fn time<T>(&self, stage: Stage, f: impl FnOnce() -> T) -> T {
        let start = Instant::now();
        let out = f();
        self.add(stage, start.elapsed());
        out
    }

    /// Adds a duration to a stage.
    pub fn add(&self, stage: Stage, d: Duration) {
        let i = Stage::ALL.iter().position(|s| *s == stage).unwrap_or(0);
        self.nanos[i].fetch_add(
            d.as_nanos().min(u128::from(u64::MAX)) as u64,
            Ordering::Relaxed,
        );
    }

    /// Total time of a stage.
    pub fn get(&self, stage: Stage) -> Duration {
        let i = Stage::ALL.iter().position(|s| *s == stage).unwrap_or(0);
        Duration::from_nanos(self.nanos[i].load(Ordering::Relaxed))
    }
}
