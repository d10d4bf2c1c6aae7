//! The metadata tables of a version (SPEC.md §4), stored as canonical Parquet (§4.0).
//!
//! Each table has fixed columns; readers look columns up by name and type, so a later minor
//! format may append columns without breaking this reader.

use super::id::{ObjectKind, TableKind};
use super::parquet::{self, Column, Table};
pub use super::parquet::{ColumnType, Strings, MAX_FOOTER_BYTES, ROW_GROUP_ROWS};
use crate::error::{Error, Result};

/// Whether a subject produced patches.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SubjectStatus {
    /// Reconstructed and extracted.
    Ok,
    /// Missing or unusable reconstruction (the paper's "failed subjects").
    Failed,
}

/// Which split a subject belongs to.
#[derive(
    Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, serde::Serialize, serde::Deserialize,
)]
#[serde(rename_all = "lowercase")]
pub enum Split {
    /// Training subjects.
    Train,
    /// Test subjects (verification pairs are drawn from these).
    Test,
    /// Held out (e.g. the paper's 9 reconstruction-benchmark subjects).
    Holdout,
}

impl Split {
    /// The string stored in the table.
    pub fn as_str(self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::Test => "test",
            Split::Holdout => "holdout",
        }
    }

    /// Parses `train`, `test` or `holdout`.
    pub fn parse(text: &str) -> Option<Self> {
        [Split::Train, Split::Test, Split::Holdout]
            .into_iter()
            .find(|s| s.as_str() == text)
    }
}

/// Checks a subject id (SPEC.md §4.1): 1-64 characters of `A-Z a-z 0-9 . _ -`, not starting
/// with `.`, so an id is always safe as a file name.
pub fn check_subject_id(id: &str) -> Result<()> {
    if super::is_safe_name(id, 64, &['.']) {
        Ok(())
    } else {
        Err(Error::InvalidName {
            what: "subject id",
            value: id.chars().take(100).collect(),
            rule: "1-64 characters of A-Z a-z 0-9 . _ -, not starting with '.'",
        })
    }
}

/// A row of `table:subjects`.
#[derive(Clone, Debug, PartialEq)]
pub struct SubjectRow {
    /// Subject id (SPEC.md §4.1 naming rule).
    pub id: String,
    /// `ok` or `failed`.
    pub status: SubjectStatus,
    /// Why the subject failed; null for `ok`.
    pub reason: Option<String>,
    /// Split.
    pub split: Split,
    /// Registered images (cameras rows).
    pub n_images: u32,
    /// Labels (points rows).
    pub n_points: u32,
    /// Patches (shard rows).
    pub n_patches: u64,
}

/// A row of `table:cameras`: one registered image with its COLMAP camera.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CameraRow {
    /// Subject id.
    pub subject: String,
    /// COLMAP image id.
    pub image_id: u32,
    /// Image file name.
    pub name: String,
    /// COLMAP camera model id (e.g. 1 = PINHOLE).
    pub model_id: i32,
    /// COLMAP camera model name.
    pub model_name: String,
    /// Image width, pixels.
    pub width: u64,
    /// Image height, pixels.
    pub height: u64,
    /// Model parameters in COLMAP order.
    pub params: Vec<f64>,
    /// World-to-camera rotation quaternion (w, x, y, z).
    pub qvec: [f64; 4],
    /// World-to-camera translation.
    pub tvec: [f64; 3],
}

/// A row of `table:points`: one label (keypoint-anchored dense 3D point).
#[derive(Clone, Debug, PartialEq)]
pub struct PointRow {
    /// Subject id.
    pub subject: String,
    /// The point's id in the subject's dense reconstruction.
    pub point_id: u64,
    /// Dense dataset-wide label (= row index).
    pub label: u32,
    /// World position.
    pub xyz: [f64; 3],
    /// Unit surface normal (zeros when unknown).
    pub normal: [f32; 3],
    /// Colour.
    pub rgb: [u8; 3],
    /// Number of patches of this label in the shards (views it was extracted from).
    pub n_views: u32,
    /// Distance in pixels from its frontal projection to the nearest frontal keypoint.
    pub anchor_dist_px: f32,
}

/// A row of `table:pairs`: a verification pair of dataset-wide patch indices.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PairRow {
    /// First patch.
    pub patch_a: u32,
    /// Second patch.
    pub patch_b: u32,
    /// Same 3D point.
    pub is_match: bool,
}

/// The columns of a table kind, exactly as written (names and types, in order).
pub fn table_schema(kind: TableKind) -> &'static [(&'static str, ColumnType)] {
    use ColumnType::*;
    match kind {
        TableKind::Subjects => &[
            ("id", Utf8),
            ("status", Utf8),
            ("reason", NullableUtf8),
            ("split", Utf8),
            ("n_images", UInt32),
            ("n_points", UInt32),
            ("n_patches", UInt64),
        ],
        TableKind::Cameras => &[
            ("subject", Utf8),
            ("image_id", UInt32),
            ("name", Utf8),
            ("model_id", Int32),
            ("model_name", Utf8),
            ("width", UInt64),
            ("height", UInt64),
            ("params", ListFloat64),
            ("qw", Float64),
            ("qx", Float64),
            ("qy", Float64),
            ("qz", Float64),
            ("tx", Float64),
            ("ty", Float64),
            ("tz", Float64),
        ],
        TableKind::Points => &[
            ("subject", Utf8),
            ("point_id", UInt64),
            ("label", UInt32),
            ("x", Float64),
            ("y", Float64),
            ("z", Float64),
            ("nx", Float32),
            ("ny", Float32),
            ("nz", Float32),
            ("r", UInt8),
            ("g", UInt8),
            ("b", UInt8),
            ("n_views", UInt32),
            ("anchor_dist_px", Float32),
        ],
        TableKind::Pairs | TableKind::PairsHard => {
            &[("patch_a", UInt32), ("patch_b", UInt32), ("is_match", Bool)]
        }
    }
}

fn strings<'a>(it: impl Iterator<Item = &'a str>) -> Column {
    Column::Utf8(it.collect())
}

/// Encodes `columns` (in `kind`'s schema order) as the canonical Parquet bytes of a table.
fn encode(kind: TableKind, columns: Vec<Column>) -> Result<Vec<u8>> {
    let schema = table_schema(kind);
    debug_assert!(columns
        .iter()
        .map(Column::column_type)
        .eq(schema.iter().map(|c| c.1)));
    let table = Table {
        columns: schema
            .iter()
            .map(|(n, _)| n.to_string())
            .zip(columns)
            .collect(),
    };
    parquet::encode(&table)
        .map_err(|e| Error::encode(ObjectKind::Table(kind).as_str(), "<memory>", e))
}

/// The canonical bytes of `table:subjects`.
pub fn encode_subjects(rows: &[SubjectRow]) -> Result<Vec<u8>> {
    let status = |r: &SubjectRow| match r.status {
        SubjectStatus::Ok => "ok",
        SubjectStatus::Failed => "failed",
    };
    encode(
        TableKind::Subjects,
        vec![
            strings(rows.iter().map(|r| r.id.as_str())),
            strings(rows.iter().map(status)),
            Column::NullableUtf8(rows.iter().map(|r| r.reason.clone()).collect()),
            strings(rows.iter().map(|r| r.split.as_str())),
            Column::UInt32(rows.iter().map(|r| r.n_images).collect()),
            Column::UInt32(rows.iter().map(|r| r.n_points).collect()),
            Column::UInt64(rows.iter().map(|r| r.n_patches).collect()),
        ],
    )
}

/// The canonical bytes of `table:cameras`.
pub fn encode_cameras(rows: &[CameraRow]) -> Result<Vec<u8>> {
    let q = |i: usize| Column::Float64(rows.iter().map(|r| r.qvec[i]).collect());
    let t = |i: usize| Column::Float64(rows.iter().map(|r| r.tvec[i]).collect());
    encode(
        TableKind::Cameras,
        vec![
            strings(rows.iter().map(|r| r.subject.as_str())),
            Column::UInt32(rows.iter().map(|r| r.image_id).collect()),
            strings(rows.iter().map(|r| r.name.as_str())),
            Column::Int32(rows.iter().map(|r| r.model_id).collect()),
            strings(rows.iter().map(|r| r.model_name.as_str())),
            Column::UInt64(rows.iter().map(|r| r.width).collect()),
            Column::UInt64(rows.iter().map(|r| r.height).collect()),
            Column::ListFloat64(rows.iter().map(|r| r.params.clone()).collect()),
            q(0),
            q(1),
            q(2),
            q(3),
            t(0),
            t(1),
            t(2),
        ],
    )
}

/// The canonical bytes of `table:points`.
pub fn encode_points(rows: &[PointRow]) -> Result<Vec<u8>> {
    let xyz = |i: usize| Column::Float64(rows.iter().map(|r| r.xyz[i]).collect());
    let n = |i: usize| Column::Float32(rows.iter().map(|r| r.normal[i]).collect());
    let c = |i: usize| Column::UInt8(rows.iter().map(|r| r.rgb[i]).collect());
    encode(
        TableKind::Points,
        vec![
            strings(rows.iter().map(|r| r.subject.as_str())),
            Column::UInt64(rows.iter().map(|r| r.point_id).collect()),
            Column::UInt32(rows.iter().map(|r| r.label).collect()),
            xyz(0),
            xyz(1),
            xyz(2),
            n(0),
            n(1),
            n(2),
            c(0),
            c(1),
            c(2),
            Column::UInt32(rows.iter().map(|r| r.n_views).collect()),
            Column::Float32(rows.iter().map(|r| r.anchor_dist_px).collect()),
        ],
    )
}

/// The canonical bytes of pair rows as `kind` (`Pairs` or `PairsHard`, which share a schema).
pub fn encode_pairs(kind: TableKind, rows: &[PairRow]) -> Result<Vec<u8>> {
    encode(
        kind,
        vec![
            Column::UInt32(rows.iter().map(|r| r.patch_a).collect()),
            Column::UInt32(rows.iter().map(|r| r.patch_b).collect()),
            Column::Bool(rows.iter().map(|r| r.is_match).collect()),
        ],
    )
}

/// A decoded table object.
pub struct TableData {
    id: String,
    kind: TableKind,
    table: Table,
}

/// Decodes the bytes of table object `id` of `kind` (SPEC.md §4.0): canonical Parquet whose
/// schema starts with `kind`'s columns, in order, with their types (a later minor format may
/// append columns after them: those are checked for the canonical layout but not decoded).
/// `rows`, when given (the manifest's `rows`), must equal the table's rows; it is checked
/// before any page is decoded. Memory is bounded by a small multiple of `bytes.len()`
/// (SPEC.md §7).
pub fn decode_table(
    id: &str,
    kind: TableKind,
    bytes: &[u8],
    rows: Option<u64>,
) -> Result<TableData> {
    let expected = parquet::Expected {
        columns: table_schema(kind),
        rows,
    };
    let table = parquet::decode(bytes, &expected)
        .map_err(|reason| Error::table(id, ObjectKind::Table(kind).as_str(), reason))?;
    let data = TableData {
        id: id.to_string(),
        kind,
        table,
    };
    for (name, ty) in table_schema(kind) {
        data.column(name, *ty)?;
    }
    Ok(data)
}

impl TableData {
    /// Number of rows.
    pub fn rows(&self) -> usize {
        self.table.rows()
    }

    fn bad(&self, reason: String) -> Error {
        Error::table(&self.id, ObjectKind::Table(self.kind).as_str(), reason)
    }

    fn column(&self, name: &str, ty: ColumnType) -> Result<&Column> {
        let (_, col) = self
            .table
            .columns
            .iter()
            .find(|(n, _)| n == name)
            .ok_or_else(|| self.bad(format!("missing column {name:?}")))?;
        if col.column_type() != ty {
            return Err(self.bad(format!(
                "column {name:?} has type {}{}, expected {}{}",
                col.column_type().name(),
                if col.column_type().nullable() {
                    " (nullable)"
                } else {
                    ""
                },
                ty.name(),
                if ty.nullable() { " (nullable)" } else { "" },
            )));
        }
        Ok(col)
    }
}

/// Typed column getters: `$name(column)` borrows a column of `$ty` (an error names the table,
/// the column and both types when it is missing or of another type).
macro_rules! getters {
    ($($name:ident: $ty:ident => $out:ty;)*) => {
        impl TableData {
            $(
                #[doc = concat!("A `", stringify!($ty), "` column.")]
                pub fn $name(&self, name: &str) -> Result<&$out> {
                    match self.column(name, ColumnType::$ty)? {
                        Column::$ty(v) => Ok(v),
                        _ => unreachable!("column() checked the type"),
                    }
                }
            )*
        }
    };
}

getters! {
    utf8s: Utf8 => Strings;
    nullable_utf8s: NullableUtf8 => [Option<String>];
    bools: Bool => [bool];
    u8s: UInt8 => [u8];
    u32s: UInt32 => [u32];
    i32s: Int32 => [i32];
    u64s: UInt64 => [u64];
    f32s: Float32 => [f32];
    f64s: Float64 => [f64];
    f64_lists: ListFloat64 => [Vec<f64>];
}

impl TableData {
    /// Decodes `table:subjects`.
    pub fn subjects(&self) -> Result<Vec<SubjectRow>> {
        let ids = self.utf8s("id")?;
        let status = self.utf8s("status")?;
        let reason = self.nullable_utf8s("reason")?;
        let split = self.utf8s("split")?;
        let n_images = self.u32s("n_images")?;
        let n_points = self.u32s("n_points")?;
        let n_patches = self.u64s("n_patches")?;
        let mut out = Vec::with_capacity(ids.len());
        for (i, id) in ids.iter().enumerate() {
            let status = match &status[i] {
                "ok" => SubjectStatus::Ok,
                "failed" => SubjectStatus::Failed,
                other => {
                    return Err(self.bad(format!("row {i}: status {other:?} is not ok|failed")))
                }
            };
            let split = Split::parse(&split[i]).ok_or_else(|| {
                self.bad(format!(
                    "row {i}: split {:?} is not train|test|holdout",
                    &split[i]
                ))
            })?;
            out.push(SubjectRow {
                id: id.to_string(),
                status,
                reason: reason[i].clone(),
                split,
                n_images: n_images[i],
                n_points: n_points[i],
                n_patches: n_patches[i],
            });
        }
        Ok(out)
    }

    /// Decodes `table:cameras`.
    pub fn cameras(&self) -> Result<Vec<CameraRow>> {
        let subject = self.utf8s("subject")?;
        let image_id = self.u32s("image_id")?;
        let name = self.utf8s("name")?;
        let model_id = self.i32s("model_id")?;
        let model_name = self.utf8s("model_name")?;
        let width = self.u64s("width")?;
        let height = self.u64s("height")?;
        let params = self.f64_lists("params")?;
        let f = |n: &str| self.f64s(n);
        let (qw, qx, qy, qz) = (f("qw")?, f("qx")?, f("qy")?, f("qz")?);
        let (tx, ty, tz) = (f("tx")?, f("ty")?, f("tz")?);
        Ok((0..subject.len())
            .map(|i| CameraRow {
                subject: subject[i].to_string(),
                image_id: image_id[i],
                name: name[i].to_string(),
                model_id: model_id[i],
                model_name: model_name[i].to_string(),
                width: width[i],
                height: height[i],
                params: params[i].clone(),
                qvec: [qw[i], qx[i], qy[i], qz[i]],
                tvec: [tx[i], ty[i], tz[i]],
            })
            .collect())
    }

    /// Decodes `table:points`.
    pub fn points(&self) -> Result<Vec<PointRow>> {
        let subject = self.utf8s("subject")?;
        let point_id = self.u64s("point_id")?;
        let label = self.u32s("label")?;
        let f64s = |n: &str| self.f64s(n);
        let f32s = |n: &str| self.f32s(n);
        let u8s = |n: &str| self.u8s(n);
        let (x, y, z) = (f64s("x")?, f64s("y")?, f64s("z")?);
        let (nx, ny, nz) = (f32s("nx")?, f32s("ny")?, f32s("nz")?);
        let (r, g, b) = (u8s("r")?, u8s("g")?, u8s("b")?);
        let n_views = self.u32s("n_views")?;
        let anchor = f32s("anchor_dist_px")?;
        Ok((0..subject.len())
            .map(|i| PointRow {
                subject: subject[i].to_string(),
                point_id: point_id[i],
                label: label[i],
                xyz: [x[i], y[i], z[i]],
                normal: [nx[i], ny[i], nz[i]],
                rgb: [r[i], g[i], b[i]],
                n_views: n_views[i],
                anchor_dist_px: anchor[i],
            })
            .collect())
    }

    /// Decodes `table:pairs` or `table:pairs_hard`.
    pub fn pairs(&self) -> Result<Vec<PairRow>> {
        let a = self.u32s("patch_a")?;
        let b = self.u32s("patch_b")?;
        let m = self.bools("is_match")?;
        Ok((0..a.len())
            .map(|i| PairRow {
                patch_a: a[i],
                patch_b: b[i],
                is_match: m[i],
            })
            .collect())
    }
}
