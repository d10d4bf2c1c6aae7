//! # porepatch
//!
//! Reference implementation of the PorePatch dataset format: millions of 64×64 grayscale patches
//! of facial skin at pore scale, each tied to a 3D point of a multi-view reconstruction.
//!
//! Data flows through the modules in this order:
//!
//! ```text
//! colmap ──► build ──► writer::VersionWriter ──► store::Store ──► load::Dataset ──► gather / views
//! (sparse,   (Construct-  stage, order, shard     objects + refs   mmap + CSR index
//!  dense)     PatchDataset) tables, manifest      (format::*)            │
//!                                                                         ▼
//!   sample (point batches, hardest / geometric negatives) · describe (raw, SIFT, PSIFT, .pt)
//!   eval (FPR95, AUC, AP, mining → pairs_hard) · convert (UBC PhotoTour) · tensor (feature tch)
//!   diff (two versions: lineage, Table 2, subjects, objects, persisted points, pairs)
//!   dmce (reconstruction metrics over subjects, the paper's selection rule)
//! ```
//!
//! ```no_run
//! use porepatch::{Dataset, Normalize, Store};
//!
//! let store = Store::open("demo-store")?; // or "s3://bucket/prefix": read through a local cache
//! let ds = Dataset::open(&store, "demo")?;
//! let label = ds.label_of(0)?;
//! let views: Vec<u32> = ds.patches_of(label)?.collect(); // one contiguous index range
//! let first: &[u8; 4096] = ds.patch(views[0] as usize)?; // zero-copy from the mmap
//! let mut batch = vec![0f32; views.len() * 32 * 32];
//! ds.gather_f32(&views, 32, Normalize::PerPatch, &mut batch)?;
//! # let _ = first;
//! # Ok::<(), porepatch::Error>(())
//! ```
//!
//! The public API, by layer (lowest first; each module imports only from those above it here):
//!
//! | module | what users reach for |
//! |---|---|
//! | [`format`](mod@format) | [`Manifest`], [`ObjectId`]/[`VersionId`], shard ([`format::shard`]) and table ([`format::tables`]) codecs, [`format::jcs`] canonical JSON |
//! | [`store`] | [`Store`] (objects, refs, `verify`, `gc`) on a directory or a URL (`s3://`, `gs://`, `az://`, `http(s)://`, `memory://`) with [`StoreOptions`] and its verified [`store::Cache`]; [`store::transfer`] (push, pull, clone); [`Encoding`], [`RefExpect`] |
//! | [`writer`] | [`VersionWriter`], [`CommitOptions`], [`PairSource`], [`SubjectInput`]; per subject: [`writer::write_subject`] → [`writer::SubjectPart`] → [`writer::assemble_version`] |
//! | [`load`] | [`Dataset`], [`OpenOptions`]/[`Residency`], [`View`], [`Normalize`], [`load::verify_store`] |
//! | [`sample`], [`describe`], [`eval`] | batch samplers; descriptors; FPR95/AUC/AP, mining, [`eval::derive_with_hard_pairs`] |
//! | [`convert`] | UBC PhotoTour export/import |
//! | [`diff`] | [`diff::diff`] of two versions into a [`diff::VersionDiff`] (JSON, text, Markdown) |
//! | [`colmap`], [`build`], [`synth`], [`procedural`] | the producing side: COLMAP I/O and ETH metrics ([`colmap::recon_metrics`]), ConstructPatchDataset ([`build::version::build_version`]; across machines: [`build::units`] and the reducer [`build::version::commit_version`]), synthetic faces |
//! | [`dmce`] | the Data-Model Co-Evolution loop: [`dmce::metrics_table`], [`dmce::select`] |
//!
//! The on-disk format is specified normatively in `SPEC.md` (format `porepatch/2`, 2.1 and 2.2
//! with `local-labels` shards, whose bytes depend on their subject alone: byte-exact
//! shards, canonical Parquet tables and RFC 8785 manifests, so every writer produces the same
//! version id for the same content).

#![warn(missing_docs)]

pub mod build;
pub mod colmap;
pub mod convert;
pub mod describe;
pub mod diff;
pub mod dmce;
pub mod error;
pub mod eval;
pub mod format;
pub mod load;
pub mod procedural;
pub mod process;
pub mod progress;
pub mod rng;
pub mod sample;
pub mod store;
pub mod stream;
pub mod synth;
#[cfg(feature = "tch")]
pub mod tensor;
pub mod writer;

pub use error::{Error, Result};
pub use format::{Manifest, ObjectId, VersionId};
pub use load::{Dataset, Normalize, OpenOptions, Residency, View};
pub use progress::{NoProgress, Progress};
pub use store::{Encoding, RefExpect, Store, StoreOptions};
pub use writer::{CommitOptions, PairSource, SubjectInput, VersionWriter};

/// The README's Rust examples, compiled as doctests so they stay true.
#[cfg(doctest)]
#[doc = include_str!("../README.md")]
pub struct ReadmeDoctests;
