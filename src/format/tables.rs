//! The metadata tables of a version (SPEC.md §4), stored as Parquet with zstd.
//!
//! Each table has a fixed Arrow schema; readers look columns up by name and type, so a later
//! minor format may append columns without breaking this reader.

use std::sync::Arc;

use arrow_array::builder::{Float64Builder, ListBuilder};
use arrow_array::cast::AsArray;
use arrow_array::types::{
    ArrowPrimitiveType, Float32Type, Float64Type, Int32Type, UInt32Type, UInt64Type, UInt8Type,
};
use arrow_array::{Array, ArrayRef, BooleanArray, PrimitiveArray, RecordBatch, StringArray};
use arrow_schema::{DataType, Field, Schema};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::arrow::{ArrowWriter, ProjectionMask};
use parquet::basic::{Compression, ZstdLevel};
use parquet::file::properties::WriterProperties;

use super::id::{ObjectKind, TableKind};
use crate::error::{BoxError, Error, Result};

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

fn field(name: &str, dt: DataType) -> Field {
    Field::new(name, dt, false)
}

/// The Arrow schema of a table kind, exactly as written.
pub fn table_schema(kind: TableKind) -> Schema {
    use DataType::*;
    let fields = match kind {
        TableKind::Subjects => vec![
            field("id", Utf8),
            field("status", Utf8),
            Field::new("reason", Utf8, true),
            field("split", Utf8),
            field("n_images", UInt32),
            field("n_points", UInt32),
            field("n_patches", UInt64),
        ],
        TableKind::Cameras => vec![
            field("subject", Utf8),
            field("image_id", UInt32),
            field("name", Utf8),
            field("model_id", Int32),
            field("model_name", Utf8),
            field("width", UInt64),
            field("height", UInt64),
            field("params", List(Arc::new(Field::new("item", Float64, true)))),
            field("qw", Float64),
            field("qx", Float64),
            field("qy", Float64),
            field("qz", Float64),
            field("tx", Float64),
            field("ty", Float64),
            field("tz", Float64),
        ],
        TableKind::Points => vec![
            field("subject", Utf8),
            field("point_id", UInt64),
            field("label", UInt32),
            field("x", Float64),
            field("y", Float64),
            field("z", Float64),
            field("nx", Float32),
            field("ny", Float32),
            field("nz", Float32),
            field("r", UInt8),
            field("g", UInt8),
            field("b", UInt8),
            field("n_views", UInt32),
            field("anchor_dist_px", Float32),
        ],
        TableKind::Pairs | TableKind::PairsHard => vec![
            field("patch_a", UInt32),
            field("patch_b", UInt32),
            field("is_match", Boolean),
        ],
    };
    Schema::new(fields)
}

fn strings<'a>(it: impl Iterator<Item = &'a str>) -> ArrayRef {
    Arc::new(StringArray::from_iter_values(it))
}

fn prim<T: ArrowPrimitiveType>(it: impl Iterator<Item = T::Native>) -> ArrayRef {
    Arc::new(PrimitiveArray::<T>::from_iter_values(it))
}

/// Encodes subject rows.
pub fn subjects_batch(rows: &[SubjectRow]) -> Result<RecordBatch> {
    let status = |r: &SubjectRow| match r.status {
        SubjectStatus::Ok => "ok",
        SubjectStatus::Failed => "failed",
    };
    make_batch(
        TableKind::Subjects,
        vec![
            strings(rows.iter().map(|r| r.id.as_str())),
            strings(rows.iter().map(status)),
            Arc::new(StringArray::from_iter(
                rows.iter().map(|r| r.reason.as_deref()),
            )),
            strings(rows.iter().map(|r| r.split.as_str())),
            prim::<UInt32Type>(rows.iter().map(|r| r.n_images)),
            prim::<UInt32Type>(rows.iter().map(|r| r.n_points)),
            prim::<UInt64Type>(rows.iter().map(|r| r.n_patches)),
        ],
    )
}

/// Encodes camera rows.
pub fn cameras_batch(rows: &[CameraRow]) -> Result<RecordBatch> {
    let mut params = ListBuilder::new(Float64Builder::new());
    for r in rows {
        params.values().append_slice(&r.params);
        params.append(true);
    }
    let q = |i: usize| prim::<Float64Type>(rows.iter().map(move |r| r.qvec[i]));
    let t = |i: usize| prim::<Float64Type>(rows.iter().map(move |r| r.tvec[i]));
    make_batch(
        TableKind::Cameras,
        vec![
            strings(rows.iter().map(|r| r.subject.as_str())),
            prim::<UInt32Type>(rows.iter().map(|r| r.image_id)),
            strings(rows.iter().map(|r| r.name.as_str())),
            prim::<Int32Type>(rows.iter().map(|r| r.model_id)),
            strings(rows.iter().map(|r| r.model_name.as_str())),
            prim::<UInt64Type>(rows.iter().map(|r| r.width)),
            prim::<UInt64Type>(rows.iter().map(|r| r.height)),
            Arc::new(params.finish()),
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

/// Encodes point rows.
pub fn points_batch(rows: &[PointRow]) -> Result<RecordBatch> {
    let xyz = |i: usize| prim::<Float64Type>(rows.iter().map(move |r| r.xyz[i]));
    let n = |i: usize| prim::<Float32Type>(rows.iter().map(move |r| r.normal[i]));
    let c = |i: usize| prim::<UInt8Type>(rows.iter().map(move |r| r.rgb[i]));
    make_batch(
        TableKind::Points,
        vec![
            strings(rows.iter().map(|r| r.subject.as_str())),
            prim::<UInt64Type>(rows.iter().map(|r| r.point_id)),
            prim::<UInt32Type>(rows.iter().map(|r| r.label)),
            xyz(0),
            xyz(1),
            xyz(2),
            n(0),
            n(1),
            n(2),
            c(0),
            c(1),
            c(2),
            prim::<UInt32Type>(rows.iter().map(|r| r.n_views)),
            prim::<Float32Type>(rows.iter().map(|r| r.anchor_dist_px)),
        ],
    )
}

/// Encodes pair rows as `table:pairs`.
pub fn pairs_batch(rows: &[PairRow]) -> Result<RecordBatch> {
    pairs_batch_as(TableKind::Pairs, rows)
}

/// Encodes pair rows as `kind` (`Pairs` or `PairsHard`, which share one schema).
pub fn pairs_batch_as(kind: TableKind, rows: &[PairRow]) -> Result<RecordBatch> {
    make_batch(
        kind,
        vec![
            prim::<UInt32Type>(rows.iter().map(|r| r.patch_a)),
            prim::<UInt32Type>(rows.iter().map(|r| r.patch_b)),
            Arc::new(BooleanArray::from_iter(
                rows.iter().map(|r| Some(r.is_match)),
            )),
        ],
    )
}

fn make_batch(kind: TableKind, columns: Vec<ArrayRef>) -> Result<RecordBatch> {
    RecordBatch::try_new(Arc::new(table_schema(kind)), columns)
        .map_err(|e| Error::encode(ObjectKind::Table(kind).as_str(), "<memory>", e))
}

/// Writes a batch as a Parquet file with the format's fixed writer settings (zstd level 3, one
/// row group per 1 Mi rows, `created_by = "porepatch"`), so equal rows give equal bytes.
pub fn write_parquet(kind: TableKind, batch: &RecordBatch) -> Result<Vec<u8>> {
    let err = |e: parquet::errors::ParquetError| {
        Error::encode(ObjectKind::Table(kind).as_str(), "<memory>", e)
    };
    // Invariant: 3 is inside zstd's level range.
    let level = ZstdLevel::try_new(3).expect("zstd level 3 is valid");
    let props = WriterProperties::builder()
        .set_compression(Compression::ZSTD(level))
        .set_created_by("porepatch".to_string())
        .set_max_row_group_row_count(Some(1 << 20))
        .build();
    let mut out = Vec::new();
    let mut writer = ArrowWriter::try_new(&mut out, batch.schema(), Some(props)).map_err(err)?;
    writer.write(batch).map_err(err)?;
    writer.close().map_err(err)?;
    Ok(out)
}

/// The columns of a Parquet table read back, concatenated across row groups.
pub struct TableData {
    id: String,
    kind: TableKind,
    batches: Vec<RecordBatch>,
    rows: usize,
}

/// Reads the named columns (all when `columns` is `None`) of a table object's bytes.
pub fn read_parquet(
    id: &str,
    kind: TableKind,
    bytes: Vec<u8>,
    columns: Option<&[&str]>,
) -> Result<TableData> {
    let bad = |reason: String| Error::table(id, ObjectKind::Table(kind).as_str(), reason);
    let broken = |what: &str, e: BoxError| decode_error(id, kind, what, e);
    let builder = ParquetRecordBatchReaderBuilder::try_new(bytes::Bytes::from(bytes))
        .map_err(|e| broken("not a readable Parquet file", e.into()))?;
    let mut builder = builder;
    if let Some(names) = columns {
        let schema = builder.schema().clone();
        let mut roots = Vec::new();
        for name in names {
            let idx = schema
                .index_of(name)
                .map_err(|_| bad(format!("missing column {name:?}")))?;
            roots.push(idx);
        }
        let mask = ProjectionMask::roots(builder.parquet_schema(), roots);
        builder = builder.with_projection(mask);
    }
    let reader = builder
        .with_batch_size(64 * 1024)
        .build()
        .map_err(|e| broken("reader", e.into()))?;
    let mut batches = Vec::new();
    let mut rows = 0;
    for batch in reader {
        let batch = batch.map_err(|e| broken("decoding", e.into()))?;
        rows += batch.num_rows();
        batches.push(batch);
    }
    Ok(TableData {
        id: id.to_string(),
        kind,
        batches,
        rows,
    })
}

/// A table whose bytes did not decode; the decoder's error stays the source.
fn decode_error(id: &str, kind: TableKind, what: &str, e: BoxError) -> Error {
    Error::InvalidTable {
        id: id.to_string(),
        kind: ObjectKind::Table(kind).as_str().to_string(),
        reason: format!("{what}: {e}"),
        source: Some(e),
    }
}

impl TableData {
    /// Number of rows.
    pub fn rows(&self) -> usize {
        self.rows
    }

    fn bad(&self, reason: String) -> Error {
        Error::table(&self.id, ObjectKind::Table(self.kind).as_str(), reason)
    }

    fn column(&self, batch: &RecordBatch, name: &str, dt: &DataType) -> Result<ArrayRef> {
        let col = batch
            .column_by_name(name)
            .ok_or_else(|| self.bad(format!("missing column {name:?}")))?;
        if col.data_type() != dt {
            return Err(self.bad(format!(
                "column {name:?} has type {}, expected {dt}",
                col.data_type()
            )));
        }
        Ok(col.clone())
    }

    /// A non-null primitive column.
    pub fn primitive<T: ArrowPrimitiveType>(&self, name: &str) -> Result<Vec<T::Native>> {
        let mut out = Vec::with_capacity(self.rows);
        for batch in &self.batches {
            let col = self.column(batch, name, &T::DATA_TYPE)?;
            let arr = col.as_primitive::<T>();
            if arr.null_count() > 0 {
                return Err(self.bad(format!("column {name:?} has nulls")));
            }
            out.extend_from_slice(arr.values());
        }
        Ok(out)
    }

    /// A string column; nulls allowed only when `nullable`.
    pub fn strings(&self, name: &str, nullable: bool) -> Result<Vec<Option<String>>> {
        let mut out = Vec::with_capacity(self.rows);
        for batch in &self.batches {
            let col = self.column(batch, name, &DataType::Utf8)?;
            let arr = col.as_string::<i32>();
            if !nullable && arr.null_count() > 0 {
                return Err(self.bad(format!("column {name:?} has nulls")));
            }
            out.extend(arr.iter().map(|v| v.map(str::to_string)));
        }
        Ok(out)
    }

    fn required_strings(&self, name: &str) -> Result<Vec<String>> {
        Ok(self.strings(name, false)?.into_iter().flatten().collect())
    }

    /// A boolean column.
    pub fn booleans(&self, name: &str) -> Result<Vec<bool>> {
        let mut out = Vec::with_capacity(self.rows);
        for batch in &self.batches {
            let col = self.column(batch, name, &DataType::Boolean)?;
            let arr = col.as_boolean();
            if arr.null_count() > 0 {
                return Err(self.bad(format!("column {name:?} has nulls")));
            }
            out.extend(arr.values().iter());
        }
        Ok(out)
    }

    /// A list-of-f64 column.
    pub fn f64_lists(&self, name: &str) -> Result<Vec<Vec<f64>>> {
        let dt = DataType::List(Arc::new(Field::new("item", DataType::Float64, true)));
        let mut out = Vec::with_capacity(self.rows);
        for batch in &self.batches {
            let col = self.column(batch, name, &dt)?;
            let list = col.as_list::<i32>();
            for i in 0..list.len() {
                let values = list.value(i);
                let values = values.as_primitive::<Float64Type>();
                if list.is_null(i) || values.null_count() > 0 {
                    return Err(self.bad(format!("column {name:?} row {i} has nulls")));
                }
                out.push(values.values().to_vec());
            }
        }
        Ok(out)
    }

    /// Decodes `table:subjects`.
    pub fn subjects(&self) -> Result<Vec<SubjectRow>> {
        let ids = self.required_strings("id")?;
        let status = self.required_strings("status")?;
        let reason = self.strings("reason", true)?;
        let split = self.required_strings("split")?;
        let n_images = self.primitive::<UInt32Type>("n_images")?;
        let n_points = self.primitive::<UInt32Type>("n_points")?;
        let n_patches = self.primitive::<UInt64Type>("n_patches")?;
        let mut out = Vec::with_capacity(ids.len());
        for (i, id) in ids.into_iter().enumerate() {
            let status = match status[i].as_str() {
                "ok" => SubjectStatus::Ok,
                "failed" => SubjectStatus::Failed,
                other => {
                    return Err(self.bad(format!("row {i}: status {other:?} is not ok|failed")))
                }
            };
            let split = Split::parse(&split[i]).ok_or_else(|| {
                self.bad(format!(
                    "row {i}: split {:?} is not train|test|holdout",
                    split[i]
                ))
            })?;
            out.push(SubjectRow {
                id,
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
        let subject = self.required_strings("subject")?;
        let image_id = self.primitive::<UInt32Type>("image_id")?;
        let name = self.required_strings("name")?;
        let model_id = self.primitive::<Int32Type>("model_id")?;
        let model_name = self.required_strings("model_name")?;
        let width = self.primitive::<UInt64Type>("width")?;
        let height = self.primitive::<UInt64Type>("height")?;
        let params = self.f64_lists("params")?;
        let f = |n: &str| self.primitive::<Float64Type>(n);
        let (qw, qx, qy, qz) = (f("qw")?, f("qx")?, f("qy")?, f("qz")?);
        let (tx, ty, tz) = (f("tx")?, f("ty")?, f("tz")?);
        Ok((0..subject.len())
            .map(|i| CameraRow {
                subject: subject[i].clone(),
                image_id: image_id[i],
                name: name[i].clone(),
                model_id: model_id[i],
                model_name: model_name[i].clone(),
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
        let subject = self.required_strings("subject")?;
        let point_id = self.primitive::<UInt64Type>("point_id")?;
        let label = self.primitive::<UInt32Type>("label")?;
        let f64s = |n: &str| self.primitive::<Float64Type>(n);
        let f32s = |n: &str| self.primitive::<Float32Type>(n);
        let u8s = |n: &str| self.primitive::<UInt8Type>(n);
        let (x, y, z) = (f64s("x")?, f64s("y")?, f64s("z")?);
        let (nx, ny, nz) = (f32s("nx")?, f32s("ny")?, f32s("nz")?);
        let (r, g, b) = (u8s("r")?, u8s("g")?, u8s("b")?);
        let n_views = self.primitive::<UInt32Type>("n_views")?;
        let anchor = f32s("anchor_dist_px")?;
        Ok((0..subject.len())
            .map(|i| PointRow {
                subject: subject[i].clone(),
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
        let a = self.primitive::<UInt32Type>("patch_a")?;
        let b = self.primitive::<UInt32Type>("patch_b")?;
        let m = self.booleans("is_match")?;
        Ok((0..a.len())
            .map(|i| PairRow {
                patch_a: a[i],
                patch_b: b[i],
                is_match: m[i],
            })
            .collect())
    }
}
