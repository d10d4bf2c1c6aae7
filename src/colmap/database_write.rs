//! Writing a COLMAP `database.db` (schema of COLMAP/pycolmap 4.2; `shared/reference/
//! dmce-loop.md` §2): cameras, images, keypoints, optional SIFT-compatible descriptors and raw
//! matches, ready for COLMAP's geometric verification and mapping.
//!
//! The database is written to a temporary file beside the target and renamed into place when
//! complete, so an interrupted run leaves no half-written database behind.
//!
//! Conventions (as COLMAP reads them): keypoints are `x y scale orientation` f32 rows with the
//! centre of the top-left pixel at (0.5, 0.5); `pair_id = 2147483647·min(id1, id2) + max`;
//! match rows are (index in the smaller image id, index in the larger); descriptors are u8 rows
//! of type SIFT (0) or absent.

use std::path::{Path, PathBuf};

use rusqlite::{params, Connection};

use super::Camera;
use crate::error::{Error, Result};

/// COLMAP's `kMaxNumImages` (INT32_MAX): the pair-id multiplier and the image-id bound.
pub const MAX_IMAGE_ID: u32 = 2_147_483_647;

/// The pair id of two image ids, as COLMAP computes it (order-independent).
pub fn pair_id(image_id1: u32, image_id2: u32) -> u64 {
    let (lo, hi) = (image_id1.min(image_id2), image_id1.max(image_id2));
    u64::from(MAX_IMAGE_ID) * u64::from(lo) + u64::from(hi)
}

/// `PRAGMA user_version` of pycolmap 4.2.1 (`major·10⁶ + minor·10⁴ + patch·100`).
const USER_VERSION: i64 = 4_020_100;

/// The 4.2 schema (`database_sqlite.cc`, `CreateTables`). Rigs, frames and pose priors stay
/// empty: COLMAP makes one rig per camera and one frame per image when there are none.
const SCHEMA: &str = "
CREATE TABLE cameras (camera_id INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL, model INTEGER NOT NULL,
  width INTEGER NOT NULL, height INTEGER NOT NULL, params BLOB, prior_focal_length INTEGER NOT NULL);
CREATE TABLE images (image_id INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL, name TEXT NOT NULL UNIQUE,
  camera_id INTEGER NOT NULL,
  CONSTRAINT image_id_check CHECK(image_id >= 0 and image_id < 2147483647),
  FOREIGN KEY(camera_id) REFERENCES cameras(camera_id));
CREATE UNIQUE INDEX index_name ON images(name);
CREATE TABLE keypoints (image_id INTEGER PRIMARY KEY NOT NULL, rows INTEGER NOT NULL,
  cols INTEGER NOT NULL, data BLOB, FOREIGN KEY(image_id) REFERENCES images(image_id) ON DELETE CASCADE);
CREATE TABLE descriptors (image_id INTEGER PRIMARY KEY NOT NULL, rows INTEGER NOT NULL,
  cols INTEGER NOT NULL, data BLOB, type INTEGER NOT NULL,
  FOREIGN KEY(image_id) REFERENCES images(image_id) ON DELETE CASCADE);
CREATE TABLE matches (pair_id INTEGER PRIMARY KEY NOT NULL, rows INTEGER NOT NULL,
  cols INTEGER NOT NULL, data BLOB);
CREATE TABLE two_view_geometries (pair_id INTEGER PRIMARY KEY NOT NULL, rows INTEGER NOT NULL,
  cols INTEGER NOT NULL, data BLOB, config INTEGER NOT NULL, F BLOB, E BLOB, H BLOB, qvec BLOB,
  tvec BLOB, camera1 BLOB, camera2 BLOB);
CREATE TABLE rigs (rig_id INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL, ref_sensor_id INTEGER NOT NULL,
  ref_sensor_type INTEGER NOT NULL);
CREATE UNIQUE INDEX rig_ref_sensor_assignment ON rigs(ref_sensor_id, ref_sensor_type);
CREATE TABLE rig_sensors (rig_id INTEGER NOT NULL, sensor_id INTEGER NOT NULL,
  sensor_type INTEGER NOT NULL, sensor_from_rig BLOB,
  FOREIGN KEY(rig_id) REFERENCES rigs(rig_id) ON DELETE CASCADE);
CREATE UNIQUE INDEX rig_sensor_assignment ON rig_sensors(sensor_id, sensor_type);
CREATE TABLE frames (frame_id INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL, rig_id INTEGER NOT NULL,
  FOREIGN KEY(rig_id) REFERENCES rigs(rig_id) ON DELETE CASCADE);
CREATE TABLE frame_data (frame_id INTEGER NOT NULL, data_id INTEGER NOT NULL,
  sensor_id INTEGER NOT NULL, sensor_type INTEGER NOT NULL,
  FOREIGN KEY(frame_id) REFERENCES frames(frame_id) ON DELETE CASCADE);
CREATE UNIQUE INDEX frame_data_assignment ON frame_data(data_id, sensor_type);
CREATE TABLE pose_priors (pose_prior_id INTEGER PRIMARY KEY NOT NULL, corr_data_id INTEGER NOT NULL,
  corr_sensor_id INTEGER NOT NULL, corr_sensor_type INTEGER NOT NULL, position BLOB,
  position_covariance BLOB, gravity BLOB, coordinate_system INTEGER NOT NULL);
CREATE UNIQUE INDEX pose_prior_corr_index ON pose_priors(corr_data_id, corr_sensor_id, corr_sensor_type);
";

/// One image's features for [`write_database`].
#[derive(Clone, Debug, PartialEq)]
pub struct ImageFeatures {
    /// Image id (1 ≤ id < 2³¹ − 1).
    pub image_id: u32,
    /// Its camera's id (must be among the cameras written).
    pub camera_id: u32,
    /// Path relative to the image directory.
    pub name: String,
    /// Keypoints as (x, y, scale, orientation), COLMAP pixel convention.
    pub keypoints: Vec<[f32; 4]>,
    /// SIFT-compatible descriptors, 128 bytes per keypoint, or `None` to omit them.
    pub sift_descriptors: Option<Vec<u8>>,
}

/// Matches of one image pair: rows (keypoint index in `image_id1`, index in `image_id2`).
#[derive(Clone, Debug, PartialEq)]
pub struct PairMatches {
    /// First image.
    pub image_id1: u32,
    /// Second image.
    pub image_id2: u32,
    /// Matched keypoint indices.
    pub matches: Vec<(u32, u32)>,
}

fn db_error(path: &Path, op: &str, source: rusqlite::Error) -> Error {
    Error::Database {
        path: path.to_path_buf(),
        op: op.to_string(),
        source,
    }
}

fn f64_blob(values: &[f64]) -> Vec<u8> {
    values.iter().flat_map(|v| v.to_le_bytes()).collect()
}

/// Writes a new database at `path` with `cameras` (their intrinsics are known:
/// `prior_focal_length = 1`), `images` and `matches`; an existing file is refused unless
/// `overwrite`, and then replaced only once the new database is complete. Ids and indices are checked:
/// image ids in 1..2³¹−1 and unique, cameras known, descriptor lengths 128 per keypoint, match
/// indices inside both images' keypoints, no pair twice.
pub fn write_database(
    path: &Path,
    cameras: &[&Camera],
    images: &[ImageFeatures],
    matches: &[PairMatches],
    overwrite: bool,
) -> Result<()> {
    if path.exists() && !overwrite {
        return Err(Error::input(
            "database",
            path.display(),
            "already exists (remove it, or pass --overwrite)",
        ));
    }
    check_inputs(cameras, images, matches)?;
    let tmp = PathBuf::from(format!("{}.tmp-{}", path.display(), std::process::id()));
    let _ = std::fs::remove_file(&tmp);
    let written = write_all(&tmp, cameras, images, matches);
    if let Err(e) = written {
        let _ = std::fs::remove_file(&tmp);
        return Err(e);
    }
    std::fs::rename(&tmp, path).map_err(|e| Error::io(path, e))
}

fn check_inputs(
    cameras: &[&Camera],
    images: &[ImageFeatures],
    matches: &[PairMatches],
) -> Result<()> {
    let mut keypoints = std::collections::BTreeMap::new();
    for im in images {
        let what = || format!("image {} ({})", im.image_id, im.name);
        if im.image_id == 0 || im.image_id >= MAX_IMAGE_ID {
            return Err(Error::input(
                what(),
                im.image_id,
                "image ids must be in 1..2147483647",
            ));
        }
        if !cameras.iter().any(|c| c.camera_id == im.camera_id) {
            return Err(Error::input(what(), im.camera_id, "camera not written"));
        }
        if let Some(d) = &im.sift_descriptors {
            if Some(d.len()) != im.keypoints.len().checked_mul(128) {
                return Err(Error::input(
                    what(),
                    d.len(),
                    "descriptor bytes must be 128 per keypoint",
                ));
            }
        }
        if keypoints.insert(im.image_id, im.keypoints.len()).is_some() {
            return Err(Error::input(what(), im.image_id, "image id given twice"));
        }
    }
    let mut pairs = std::collections::BTreeSet::new();
    for p in matches {
        let what = || format!("matches of images {} and {}", p.image_id1, p.image_id2);
        let (Some(&n1), Some(&n2)) = (keypoints.get(&p.image_id1), keypoints.get(&p.image_id2))
        else {
            return Err(Error::input(
                what(),
                "unknown image",
                "both images must be written",
            ));
        };
        if p.image_id1 == p.image_id2 || !pairs.insert(pair_id(p.image_id1, p.image_id2)) {
            return Err(Error::input(
                what(),
                "pair",
                "a pair of two images, given once",
            ));
        }
        if let Some(&(i, j)) = p
            .matches
            .iter()
            .find(|&&(i, j)| i as usize >= n1 || j as usize >= n2)
        {
            return Err(Error::input(
                what(),
                format!("({i}, {j})"),
                format!("indices must be below {n1} and {n2}"),
            ));
        }
    }
    Ok(())
}

fn write_all(
    path: &Path,
    cameras: &[&Camera],
    images: &[ImageFeatures],
    matches: &[PairMatches],
) -> Result<()> {
    let mut conn = Connection::open(path).map_err(|e| db_error(path, "create", e))?;
    let err = |op: &'static str| move |e| db_error(path, op, e);
    conn.execute_batch(SCHEMA).map_err(err("create tables"))?;
    conn.pragma_update(None, "user_version", USER_VERSION)
        .map_err(err("PRAGMA user_version"))?;
    let tx = conn.transaction().map_err(err("BEGIN"))?;
    for c in cameras {
        let size = |v: u64| {
            i64::try_from(v).map_err(|_| {
                Error::input(
                    format!("camera {}", c.camera_id),
                    v,
                    "size must fit in 63 bits",
                )
            })
        };
        let (width, height) = (size(c.width)?, size(c.height)?);
        tx.execute(
            "INSERT INTO cameras (camera_id, model, width, height, params, prior_focal_length) \
             VALUES (?1, ?2, ?3, ?4, ?5, 1)",
            params![
                c.camera_id,
                c.model.id(),
                width,
                height,
                f64_blob(&c.params)
            ],
        )
        .map_err(err("INSERT INTO cameras"))?;
    }
    for im in images {
        tx.execute(
            "INSERT INTO images (image_id, name, camera_id) VALUES (?1, ?2, ?3)",
            params![im.image_id, im.name, im.camera_id],
        )
        .map_err(err("INSERT INTO images"))?;
        let data: Vec<u8> = im
            .keypoints
            .iter()
            .flat_map(|k| k.iter().flat_map(|v| v.to_le_bytes()))
            .collect();
        tx.execute(
            "INSERT INTO keypoints (image_id, rows, cols, data) VALUES (?1, ?2, 4, ?3)",
            params![im.image_id, im.keypoints.len() as i64, data],
        )
        .map_err(err("INSERT INTO keypoints"))?;
        if let Some(d) = &im.sift_descriptors {
            tx.execute(
                "INSERT INTO descriptors (image_id, rows, cols, data, type) VALUES (?1, ?2, 128, ?3, 0)",
                params![im.image_id, im.keypoints.len() as i64, d],
            )
            .map_err(err("INSERT INTO descriptors"))?;
        }
    }
    for p in matches {
        // Rows are stored (index in the smaller image id, index in the larger).
        let swap = p.image_id1 > p.image_id2;
        let data: Vec<u8> = p
            .matches
            .iter()
            .map(|&(i, j)| if swap { (j, i) } else { (i, j) })
            .flat_map(|(i, j)| i.to_le_bytes().into_iter().chain(j.to_le_bytes()))
            .collect();
        tx.execute(
            "INSERT INTO matches (pair_id, rows, cols, data) VALUES (?1, ?2, 2, ?3)",
            params![
                pair_id(p.image_id1, p.image_id2) as i64,
                p.matches.len() as i64,
                data
            ],
        )
        .map_err(err("INSERT INTO matches"))?;
    }
    tx.commit().map_err(err("COMMIT"))?;
    conn.close().map_err(|(_, e)| db_error(path, "close", e))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pair_ids_follow_colmap() {
        // pycolmap.image_pair_to_pair_id(5, 3) == 6442450946 == 3·2147483647 + 5.
        assert_eq!(pair_id(5, 3), 6_442_450_946);
        assert_eq!(pair_id(3, 5), 6_442_450_946);
        assert_eq!(pair_id(1, 2), 2_147_483_649);
    }
}
