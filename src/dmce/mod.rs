//! The Data-Model Co-Evolution loop (the paper's Algorithm 1) around the builder:
//! any descriptor's features and matches into a COLMAP database ([`extract_and_match`]),
//! reconstruction metrics over subjects ([`metrics_table`], the paper's Tables 4 and 6) and the
//! selection rule ([`select`]) that picks the descriptor the next version is built with.
//!
//! ```text
//! candidates ──► COLMAP (features, matching, mapping) ──► recon-metrics ──► select ──► build V(n)
//! ```

mod compare;
mod features;
mod matching;
mod round;
mod select;
mod sparse_cloud;
mod table;

pub use compare::{compare, Comparison};
pub use features::{extract_and_match, FeatureOptions, FeatureReport, StageSeconds};
pub use matching::{match_descriptors, MatchOptions};
pub use round::{
    evaluate_candidates, prepare_next_build, CandidateReport, CandidateSeconds, RoundCandidate,
    RoundOptions, RoundReport,
};
pub use select::{render_selection, select, Candidate, Criterion, Selection, Step};
pub use sparse_cloud::{write_sparse_as_fused, SparseCloud};
pub use table::{
    mean_row, metrics_table, read_metrics_file, render_table, MetricsFile, MetricsRow,
    MetricsTable, SubjectRow,
};
