//! The version manifest (SPEC.md §5): canonical JSON naming every object of a version, its
//! provenance and its Table-2 statistics. The manifest's own object id is the version id.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};
use serde_json::Value;

use super::id::{ObjectId, ObjectKind, TableKind, VersionId};
use crate::error::{Error, Result};

/// The format string this crate writes.
pub const FORMAT: &str = "porepatch/2";
/// The format string of versions that use a 2.1 member (`tables.pairs_hard`).
pub const FORMAT_2_1: &str = "porepatch/2.1";
/// The format string of versions that require a 2.2 feature ([`LOCAL_LABELS`]).
pub const FORMAT_2_2: &str = "porepatch/2.2";
/// Required feature of format 2.2: the `label` column of every shard holds labels relative to
/// the shard's `first_label` (SPEC.md §3.1), so a shard's bytes depend on its subject alone.
pub const LOCAL_LABELS: &str = "local-labels";
/// The major format version this reader understands.
pub const FORMAT_MAJOR: u32 = 2;
/// Required features this reader implements. A manifest listing any other required feature is
/// refused (SPEC.md §5.2). Format 2.2 defines [`LOCAL_LABELS`].
pub const KNOWN_FEATURES: &[&str] = &[LOCAL_LABELS];
/// The patch side length, in pixels, fixed by format 2.
pub const PATCH_SIZE: usize = 64;
/// Bytes per patch (64 × 64 u8, row-major).
pub const PATCH_BYTES: usize = PATCH_SIZE * PATCH_SIZE;

/// A version manifest.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    /// `porepatch/<major>[.<minor>]`.
    pub format: String,
    /// Features a reader must implement to read this version correctly.
    pub required_features: Vec<String>,
    /// Dataset name, e.g. `PorePatch`.
    pub dataset: String,
    /// Human version label, e.g. `v4`.
    pub label: String,
    /// Ids of the versions this one derives from (may be absent from a store).
    pub parents: Vec<VersionId>,
    /// Creation time, RFC 3339 UTC with seconds (`SOURCE_DATE_EPOCH` when set).
    pub created: String,
    /// How the data was made.
    pub provenance: Provenance,
    /// The metadata tables.
    pub tables: Tables,
    /// The patch shards, in dataset order: patch index `i` is row `i - start` of the shard whose
    /// cumulative row range holds `i`.
    pub shards: Vec<ShardRef>,
    /// How `tables.pairs` was made (SPEC.md §4.4).
    pub pair_source: PairProvenance,
    /// Summary statistics (the columns of the paper's Table 2).
    pub stats: Stats,
}

/// Which descriptor generated a version and what it was trained on.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Generator {
    /// Descriptor name, e.g. `PSIFT` or `Pore-AFSRNet-V3`.
    pub name: String,
    /// Architecture, e.g. `handcrafted`, `AFSRNet`.
    pub architecture: String,
    /// BLAKE3 (hex) of the weights file; null for handcrafted descriptors.
    pub weights_blake3: Option<ObjectId>,
    /// The version the descriptor was trained on; null for handcrafted descriptors.
    pub trained_on: Option<VersionId>,
}

/// Source data of a version.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Source {
    /// Source data set, e.g. `NeRSemble`.
    pub dataset: String,
    /// Subject ids drawn from it, sorted.
    pub subjects: Vec<String>,
}

/// The tool that wrote a version and its options.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Builder {
    /// Tool name.
    pub name: String,
    /// Tool version.
    pub version: String,
    /// Every option that influenced the output, by name. Readers decode at most
    /// [`MAX_OPTIONS_BYTES`] of it (SPEC.md §5.3).
    #[serde(deserialize_with = "bounded_options")]
    pub options: BTreeMap<String, Value>,
}

/// The largest `provenance.builder.options` (as canonical JSON) a reader decodes: the options are
/// informative, free-form values, the one part of a manifest decoded into a JSON tree (tens of
/// bytes per byte), so their size is capped (SPEC.md §5.3).
pub const MAX_OPTIONS_BYTES: usize = 1 << 20;

/// `provenance.builder.options`, refused beyond [`MAX_OPTIONS_BYTES`] before its tree is built.
fn bounded_options<'de, D: serde::Deserializer<'de>>(
    d: D,
) -> std::result::Result<BTreeMap<String, Value>, D::Error> {
    use serde::de::Error as _;
    let raw = Box::<serde_json::value::RawValue>::deserialize(d)?;
    if raw.get().len() > MAX_OPTIONS_BYTES {
        return Err(D::Error::custom(format!(
            "{} bytes of options, more than the {MAX_OPTIONS_BYTES} a reader decodes (SPEC.md §5.3)",
            raw.get().len()
        )));
    }
    serde_json::from_str(raw.get()).map_err(D::Error::custom)
}

/// Provenance of a version (SPEC.md §5.3).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Provenance {
    /// The generating descriptor.
    pub generator: Generator,
    /// Keypoint detector used on the frontal view.
    pub keypoint_detector: String,
    /// Anchor threshold in pixels (the paper uses 5).
    pub anchor_threshold_px: f64,
    /// Patch side in pixels; 64 in format 2.
    pub patch_size: u32,
    /// Source data.
    pub source: Source,
    /// Builder and options.
    pub builder: Builder,
}

/// A reference to an object: id, kind and raw (uncompressed) size.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct ObjectRef {
    /// Object id.
    pub id: ObjectId,
    /// Object kind.
    pub kind: ObjectKind,
    /// Raw size in bytes; identical in every store.
    pub raw_size: u64,
}

/// A metadata table reference.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct TableRef {
    /// Object id.
    pub id: ObjectId,
    /// Object kind (`table:<name>`).
    pub kind: ObjectKind,
    /// Raw size in bytes.
    pub raw_size: u64,
    /// Number of rows.
    pub rows: u64,
}

/// The four metadata tables.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Tables {
    /// `table:subjects`.
    pub subjects: TableRef,
    /// `table:cameras`.
    pub cameras: TableRef,
    /// `table:points`.
    pub points: TableRef,
    /// `table:pairs`.
    pub pairs: TableRef,
    /// `table:pairs_hard` (format 2.1, optional): mined hard verification pairs. Absent when
    /// the version has none; `null` is refused (SPEC.md §5.3: optional members are never null).
    #[serde(
        default,
        skip_serializing_if = "Option::is_none",
        deserialize_with = "present_table"
    )]
    pub pairs_hard: Option<TableRef>,
}

/// An optional member that is present: a table reference, never `null` (absence is handled by
/// `#[serde(default)]`).
fn present_table<'de, D: serde::Deserializer<'de>>(
    deserializer: D,
) -> std::result::Result<Option<TableRef>, D::Error> {
    TableRef::deserialize(deserializer).map(Some)
}

/// How a version's `table:pairs` was made (SPEC.md §4.4): the one normative record of the
/// generator's count and seed.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "source", rename_all = "lowercase", deny_unknown_fields)]
pub enum PairProvenance {
    /// No pairs (an empty table).
    None,
    /// `count` pairs drawn by SPEC.md §4.4's generator over the test split from `seed`. The
    /// seed is a decimal string: a u64 may exceed JSON's exact integers (2^53).
    Random {
        /// Pairs requested.
        count: u64,
        /// Generator seed, decimal.
        seed: String,
    },
    /// Rows given by the writer (e.g. an import's m50 files; `provenance.builder` says which).
    Explicit,
}

impl Tables {
    /// The reference of one table; `None` for an optional table the version does not have.
    pub fn get(&self, kind: TableKind) -> Option<&TableRef> {
        match kind {
            TableKind::Subjects => Some(&self.subjects),
            TableKind::Cameras => Some(&self.cameras),
            TableKind::Points => Some(&self.points),
            TableKind::Pairs => Some(&self.pairs),
            TableKind::PairsHard => self.pairs_hard.as_ref(),
        }
    }

    /// The tables present, in manifest order.
    pub fn present(&self) -> impl Iterator<Item = (TableKind, &TableRef)> + '_ {
        TableKind::ALL
            .into_iter()
            .filter_map(|k| self.get(k).map(|t| (k, t)))
    }
}

/// A patch shard reference.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct ShardRef {
    /// Object id.
    pub id: ObjectId,
    /// Always `shard`.
    pub kind: ObjectKind,
    /// Raw size in bytes.
    pub raw_size: u64,
    /// The subject whose patches it holds.
    pub subject: String,
    /// Number of patches (rows).
    pub rows: u64,
    /// The first label in the shard.
    pub first_label: u64,
    /// Number of distinct labels (labels `first_label .. first_label + labels`).
    pub labels: u64,
}

/// Summary statistics: the columns of the paper's Table 2.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Stats {
    /// Subjects with status `ok`.
    pub subjects_ok: u64,
    /// Subjects with status `failed`.
    pub subjects_failed: u64,
    /// Keypoint-anchored dense 3D points (= labels).
    pub dense_points: u64,
    /// All patches.
    pub patches_total: u64,
    /// Patches of `train` subjects.
    pub patches_train: u64,
    /// Patches of `test` subjects.
    pub patches_test: u64,
    /// Patches of `holdout` subjects.
    pub patches_holdout: u64,
}

/// What a shard's `label` column holds (SPEC.md §3.1).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LabelLayout {
    /// Dataset-wide labels (formats 2.0 and 2.1).
    Dataset,
    /// Labels relative to the shard's `first_label` (required feature `local-labels`, 2.2).
    Local,
}

impl Manifest {
    /// How this version's shards store labels.
    pub fn label_layout(&self) -> LabelLayout {
        if self.required_features.iter().any(|f| f == LOCAL_LABELS) {
            LabelLayout::Local
        } else {
            LabelLayout::Dataset
        }
    }

    /// The minor format version (0 for `porepatch/2`).
    pub fn format_minor(&self) -> u32 {
        parse_format(&self.format).map_or(0, |(_, minor)| minor)
    }

    /// Every object the manifest references (tables first, then shards), excluding itself.
    pub fn objects(&self) -> Vec<ObjectRef> {
        let tables = self.tables.present().map(|(_, t)| ObjectRef {
            id: t.id,
            kind: t.kind,
            raw_size: t.raw_size,
        });
        let shards = self.shards.iter().map(|s| ObjectRef {
            id: s.id,
            kind: s.kind,
            raw_size: s.raw_size,
        });
        tables.chain(shards).collect()
    }

    /// The canonical JSON bytes of this manifest (SPEC.md §5.1, RFC 8785): members sorted by key,
    /// no whitespace, ECMAScript number forms; fails on an integer beyond 2^53 - 1.
    pub fn to_canonical_json(&self) -> Result<Vec<u8>> {
        let value = serde_json::to_value(self)
            .map_err(|e| Error::input("manifest", "<unserializable>", e.to_string()))?;
        super::jcs::to_canonical(&value).map_err(|e| Error::input("manifest", "<value>", e))
    }

    /// Parses and validates manifest bytes read from object `id` (SPEC.md §5.2). Memory is
    /// bounded by a small multiple of `bytes.len()` (SPEC.md §7): the canonical form is checked
    /// over the bytes, and the members are decoded into their types, never into a JSON tree
    /// (but for `provenance.builder.options`, at most [`MAX_OPTIONS_BYTES`]).
    pub fn from_json(id: &str, bytes: &[u8]) -> Result<Self> {
        let bad = |reason: String| Error::InvalidManifest {
            id: id.to_string(),
            reason,
        };
        // Format and feature checks come first so that a newer manifest whose other fields no
        // longer match this reader's schema is reported as "newer", not as "malformed".
        let head: Head =
            serde_json::from_slice(bytes).map_err(|e| bad(format!("not valid JSON: {e}")))?;
        check_format(id, &head)?;
        super::jcs::check_canonical(bytes).map_err(&bad)?;
        // serde_path_to_error names the member that is missing or of the wrong type.
        let mut de = serde_json::Deserializer::from_slice(bytes);
        let manifest: Manifest = serde_path_to_error::deserialize(&mut de)
            .map_err(|e| bad(format!("member `{}`: {}", e.path(), e.inner())))?;
        manifest.validate(id)?;
        Ok(manifest)
    }

    /// Checks the invariants a reader relies on (SPEC.md §5.4).
    pub fn validate(&self, id: &str) -> Result<()> {
        let bad = |reason: String| Error::InvalidManifest {
            id: id.to_string(),
            reason,
        };
        check_created(&self.created).map_err(&bad)?;
        for (member, value) in [
            ("dataset", &self.dataset),
            ("label", &self.label),
            ("provenance.generator.name", &self.provenance.generator.name),
        ] {
            if value.is_empty() {
                return Err(bad(format!(
                    "{member} is empty: must be a non-empty string"
                )));
            }
        }
        let threshold = self.provenance.anchor_threshold_px;
        if !threshold.is_finite() || threshold < 0.0 {
            return Err(bad(format!(
                "provenance.anchor_threshold_px = {threshold}: must be a finite number >= 0"
            )));
        }
        if self.provenance.patch_size as usize != PATCH_SIZE {
            return Err(bad(format!(
                "provenance.patch_size = {}: format 2 requires {PATCH_SIZE}",
                self.provenance.patch_size
            )));
        }
        for (kind, t) in self.tables.present() {
            if t.kind != ObjectKind::Table(kind) {
                return Err(bad(format!(
                    "tables.{}.kind = {:?}: must be \"{}\"",
                    kind.name(),
                    t.kind.as_str(),
                    ObjectKind::Table(kind)
                )));
            }
        }
        for (kind, t) in self.tables.present() {
            check_u32(&format!("tables.{}.rows", kind.name()), t.rows).map_err(&bad)?;
        }
        if self.tables.pairs_hard.is_some()
            && parse_format(&self.format).is_some_and(|(_, minor)| minor == 0)
        {
            return Err(bad(format!(
                "tables.pairs_hard is a format 2.1 member, but format = {:?}: a version with it must say {FORMAT_2_1:?} (SPEC.md §5.3)",
                self.format
            )));
        }
        if self.label_layout() == LabelLayout::Local && self.format_minor() < 2 {
            return Err(bad(format!(
                "required feature {LOCAL_LABELS:?} is defined by format 2.2, but format = {:?}: a version with it must say {FORMAT_2_2:?} (SPEC.md §5.3)",
                self.format
            )));
        }
        if let Some(f) = self.required_features.windows(2).find(|w| w[0] >= w[1]) {
            return Err(bad(format!(
                "required_features {:?} then {:?}: must be sorted and unique (SPEC.md §5.3)",
                f[0], f[1]
            )));
        }
        let pair_rows = self.tables.pairs.rows;
        let pairs_agree = match &self.pair_source {
            PairProvenance::None => pair_rows == 0,
            // The generator writes no pairs when the test split has fewer than two labels.
            PairProvenance::Random { count, seed } => {
                (pair_rows == *count || pair_rows == 0)
                    && seed.parse::<u64>().is_ok_and(|v| v.to_string() == *seed)
            }
            PairProvenance::Explicit => true,
        };
        if !pairs_agree {
            return Err(bad(format!(
                "pair_source {:?} disagrees with tables.pairs.rows = {pair_rows} (SPEC.md §4.4)",
                self.pair_source
            )));
        }
        let mut next_label = 0u64;
        let mut rows = 0u64;
        let mut previous_subject: Option<&str> = None;
        for (i, s) in self.shards.iter().enumerate() {
            self.check_shard(i, s, next_label, previous_subject)
                .map_err(&bad)?;
            previous_subject = Some(&s.subject);
            // Each term is below 2^32 (check_shard), so the sums cannot wrap; the totals are
            // bounded right after.
            next_label += s.labels;
            rows += s.rows;
            if rows > u64::from(u32::MAX) || next_label > u64::from(u32::MAX) {
                return Err(bad(format!(
                    "shards[..={i}] hold {rows} patches / {next_label} labels: format 2 indexes patches and labels with u32 (at most {})",
                    u32::MAX
                )));
            }
        }
        self.check_stats(rows, next_label).map_err(&bad)
    }

    /// One shard reference: kind, label continuity, counts within u32, subject order.
    fn check_shard(
        &self,
        i: usize,
        s: &ShardRef,
        next_label: u64,
        previous_subject: Option<&str>,
    ) -> std::result::Result<(), String> {
        if s.kind != ObjectKind::Shard {
            return Err(format!(
                "shards[{i}].kind = {:?}: must be \"shard\"",
                s.kind.as_str()
            ));
        }
        check_u32(&format!("shards[{i}].rows"), s.rows)?;
        check_u32(&format!("shards[{i}].labels"), s.labels)?;
        if s.first_label != next_label {
            return Err(format!(
                "shards[{i}].first_label = {}: labels must continue from the previous shard ({next_label})",
                s.first_label
            ));
        }
        if s.labels == 0 || s.rows < s.labels {
            return Err(format!(
                "shards[{i}] has {} rows for {} labels: every shard holds at least one label and every label at least one patch",
                s.rows, s.labels
            ));
        }
        let min_size = s.rows.saturating_mul(PATCH_BYTES as u64);
        if s.raw_size < min_size {
            return Err(format!(
                "shards[{i}].raw_size = {}: {} rows of pixels alone need {min_size} bytes",
                s.raw_size, s.rows
            ));
        }
        if previous_subject.is_some_and(|p| p > s.subject.as_str()) {
            return Err(format!(
                "shards[{i}].subject = {:?}: shards must be ordered by subject id",
                s.subject
            ));
        }
        Ok(())
    }

    /// `stats` against the shard totals (SPEC.md §5.4), with checked sums.
    fn check_stats(&self, rows: u64, labels: u64) -> std::result::Result<(), String> {
        let st = &self.stats;
        if st.patches_total != rows {
            return Err(format!(
                "stats.patches_total = {}: shards hold {rows} rows",
                st.patches_total
            ));
        }
        let split_sum = st
            .patches_train
            .checked_add(st.patches_test)
            .and_then(|v| v.checked_add(st.patches_holdout));
        if split_sum != Some(rows) {
            return Err(format!(
                "stats.patches_train + patches_test + patches_holdout = {} + {} + {}: shards hold {rows} rows",
                st.patches_train, st.patches_test, st.patches_holdout
            ));
        }
        if st.dense_points != labels || self.tables.points.rows != labels {
            return Err(format!(
                "stats.dense_points = {}, tables.points.rows = {}: shards hold {labels} labels",
                st.dense_points, self.tables.points.rows
            ));
        }
        let subjects = st.subjects_ok.checked_add(st.subjects_failed);
        if subjects != Some(self.tables.subjects.rows) {
            return Err(format!(
                "tables.subjects.rows = {}: stats count {} ok + {} failed subjects",
                self.tables.subjects.rows, st.subjects_ok, st.subjects_failed
            ));
        }
        Ok(())
    }
}

/// `(major, minor)` of a `porepatch/<major>[.<minor>]` format string (minor 0 when absent),
/// both plain decimal digits (no sign, no spaces, as SPEC.md §5.2 writes them); `None` for any
/// other string.
fn parse_format(format: &str) -> Option<(u32, u32)> {
    let decimal = |t: &str| -> Option<u32> {
        (!t.is_empty() && t.bytes().all(|b| b.is_ascii_digit()))
            .then(|| t.parse().ok())
            .flatten()
    };
    let version = format.strip_prefix("porepatch/")?;
    match version.split_once('.') {
        None => Some((decimal(version)?, 0)),
        Some((major, minor)) => Some((decimal(major)?, decimal(minor)?)),
    }
}

/// A count that format 2 stores in u32 (patches, labels, table rows).
fn check_u32(member: &str, value: u64) -> std::result::Result<(), String> {
    if value > u64::from(u32::MAX) {
        Err(format!(
            "{member} = {value}: format 2 counts fit in u32 (at most {})",
            u32::MAX
        ))
    } else {
        Ok(())
    }
}

/// Checks `created` is `YYYY-MM-DDTHH:MM:SSZ` (SPEC.md §5.3) and a real date and time.
fn check_created(created: &str) -> std::result::Result<(), String> {
    let shape_ok = created.len() == 20
        && created.bytes().enumerate().all(|(i, b)| match i {
            4 | 7 => b == b'-',
            10 => b == b'T',
            13 | 16 => b == b':',
            19 => b == b'Z',
            _ => b.is_ascii_digit(),
        });
    if shape_ok && humantime::parse_rfc3339(created).is_ok() {
        Ok(())
    } else {
        Err(format!(
            "created = {created:?}: must be a UTC time YYYY-MM-DDTHH:MM:SSZ"
        ))
    }
}

/// The members a reader checks before anything else (SPEC.md §5.2), read without decoding the
/// rest: other members are skipped, and each required feature is checked as it is read.
#[derive(Deserialize)]
struct Head {
    format: Option<FormatString>,
    #[serde(default)]
    required_features: Features,
}

/// `format`, or what stands there when it is not a string.
enum FormatString {
    Text(String),
    NotAString,
}

impl<'de> Deserialize<'de> for FormatString {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        struct Visit;
        impl<'de> serde::de::Visitor<'de> for Visit {
            type Value = FormatString;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("a format string")
            }
            fn visit_str<E>(self, s: &str) -> std::result::Result<FormatString, E> {
                Ok(FormatString::Text(s.to_string()))
            }
            fn visit_map<A: serde::de::MapAccess<'de>>(
                self,
                mut map: A,
            ) -> std::result::Result<FormatString, A::Error> {
                while map
                    .next_entry::<serde::de::IgnoredAny, serde::de::IgnoredAny>()?
                    .is_some()
                {}
                Ok(FormatString::NotAString)
            }
            fn visit_seq<A: serde::de::SeqAccess<'de>>(
                self,
                mut seq: A,
            ) -> std::result::Result<FormatString, A::Error> {
                while seq.next_element::<serde::de::IgnoredAny>()?.is_some() {}
                Ok(FormatString::NotAString)
            }
            fn visit_bool<E>(self, _: bool) -> std::result::Result<FormatString, E> {
                Ok(FormatString::NotAString)
            }
            fn visit_i64<E>(self, _: i64) -> std::result::Result<FormatString, E> {
                Ok(FormatString::NotAString)
            }
            fn visit_u64<E>(self, _: u64) -> std::result::Result<FormatString, E> {
                Ok(FormatString::NotAString)
            }
            fn visit_f64<E>(self, _: f64) -> std::result::Result<FormatString, E> {
                Ok(FormatString::NotAString)
            }
            fn visit_unit<E>(self) -> std::result::Result<FormatString, E> {
                Ok(FormatString::NotAString)
            }
        }
        d.deserialize_any(Visit)
    }
}

/// The first required feature this reader does not know, if any (the others are not kept).
#[derive(Default)]
struct Features {
    unknown: Option<String>,
}

impl<'de> Deserialize<'de> for Features {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        struct Visit;
        impl<'de> serde::de::Visitor<'de> for Visit {
            type Value = Features;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("an array of feature names")
            }
            fn visit_seq<A: serde::de::SeqAccess<'de>>(
                self,
                mut seq: A,
            ) -> std::result::Result<Features, A::Error> {
                let mut out = Features::default();
                while let Some(name) = seq.next_element::<FeatureName>()? {
                    if out.unknown.is_none() && !KNOWN_FEATURES.contains(&name.0.as_str()) {
                        out.unknown = Some(name.0);
                    }
                }
                Ok(out)
            }
            // Not an array: the typed decoding names the member and its type.
            fn visit_map<A: serde::de::MapAccess<'de>>(
                self,
                mut map: A,
            ) -> std::result::Result<Features, A::Error> {
                while map
                    .next_entry::<serde::de::IgnoredAny, serde::de::IgnoredAny>()?
                    .is_some()
                {}
                Ok(Features::default())
            }
            fn visit_str<E>(self, _: &str) -> std::result::Result<Features, E> {
                Ok(Features::default())
            }
            fn visit_bool<E>(self, _: bool) -> std::result::Result<Features, E> {
                Ok(Features::default())
            }
            fn visit_u64<E>(self, _: u64) -> std::result::Result<Features, E> {
                Ok(Features::default())
            }
            fn visit_i64<E>(self, _: i64) -> std::result::Result<Features, E> {
                Ok(Features::default())
            }
            fn visit_f64<E>(self, _: f64) -> std::result::Result<Features, E> {
                Ok(Features::default())
            }
            fn visit_unit<E>(self) -> std::result::Result<Features, E> {
                Ok(Features::default())
            }
        }
        d.deserialize_any(Visit)
    }
}

/// One element of `required_features`: its text (bounded), or `<non-string>`.
struct FeatureName(String);

impl<'de> Deserialize<'de> for FeatureName {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        Ok(FeatureName(match FormatString::deserialize(d)? {
            FormatString::Text(t) => t,
            FormatString::NotAString => "<non-string>".into(),
        }))
    }
}

/// Refuses newer major formats and unknown required features before anything else is read.
fn check_format(id: &str, head: &Head) -> Result<()> {
    let bad = |reason: String| Error::InvalidManifest {
        id: id.to_string(),
        reason,
    };
    let format = match &head.format {
        Some(FormatString::Text(t)) => t.as_str(),
        _ => return Err(bad("missing string field \"format\"".into())),
    };
    if !format.starts_with("porepatch/") {
        return Err(bad(format!(
            "format = {format:?}: must start with \"porepatch/\""
        )));
    }
    let (major, _) = parse_format(format).ok_or_else(|| {
        bad(format!(
            "format = {format:?}: must be porepatch/<major>[.<minor>]"
        ))
    })?;
    if major != FORMAT_MAJOR {
        return Err(Error::UnsupportedFormat {
            id: id.to_string(),
            found: format.to_string(),
        });
    }
    if let Some(name) = &head.required_features.unknown {
        return Err(Error::UnknownFeature {
            id: id.to_string(),
            feature: name.clone(),
            known: if KNOWN_FEATURES.is_empty() {
                "none".into()
            } else {
                KNOWN_FEATURES.join(", ")
            },
        });
    }
    Ok(())
}

/// The creation timestamp to record: `SOURCE_DATE_EPOCH` when set (reproducible builds), else
/// the current time, as RFC 3339 UTC with seconds.
pub fn created_now() -> Result<String> {
    let secs = match std::env::var("SOURCE_DATE_EPOCH") {
        Ok(text) => text.trim().parse::<u64>().map_err(|_| {
            Error::input(
                "SOURCE_DATE_EPOCH",
                &text,
                "must be a non-negative integer (seconds since 1970)",
            )
        })?,
        Err(_) => std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_secs())
            .unwrap_or(0),
    };
    let time = std::time::UNIX_EPOCH + std::time::Duration::from_secs(secs);
    Ok(humantime::format_rfc3339_seconds(time).to_string())
}
