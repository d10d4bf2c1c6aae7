//! COLMAP's `database.db` (SQLite; schema as in `shared/reference/dmce-loop.md` §2): the
//! statistics the ETH benchmark reads from it after geometric verification.
//!
//! A database is a file someone else wrote: it is opened read-only, every value read is
//! checked (`rows` must be a non-negative count; sums are checked), and SQLite's own errors —
//! a corrupt file, a missing table — come back naming the file and the query.

use std::path::{Path, PathBuf};

use rusqlite::{Connection, OpenFlags};
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// What geometric verification left in a database (the ETH benchmark's columns).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct DatabaseStats {
    /// Rows of `images` (ETH's "# Images").
    pub images: u64,
    /// `two_view_geometries` rows with at least one inlier (ETH's "# Inlier Pairs"; pycolmap's
    /// `num_verified_image_pairs` also counts the empty ones).
    pub inlier_pairs: u64,
    /// Their inlier matches, `sum(rows)` (ETH's "# Inlier Matches").
    pub inlier_matches: u64,
}

fn db_error(path: &Path, op: &str, source: rusqlite::Error) -> Error {
    Error::Database {
        path: path.to_path_buf(),
        op: op.to_string(),
        source,
    }
}

/// Opens a database read-only (no WAL or journal is created beside it).
pub(crate) fn open_read_only(path: &Path) -> Result<Connection> {
    if !path.is_file() {
        return Err(Error::io(
            path,
            std::io::Error::new(std::io::ErrorKind::NotFound, "database not found"),
        ));
    }
    Connection::open_with_flags(
        path,
        OpenFlags::SQLITE_OPEN_READ_ONLY | OpenFlags::SQLITE_OPEN_NO_MUTEX,
    )
    .map_err(|e| db_error(path, "open", e))
}

/// Reads [`DatabaseStats`] from a COLMAP database.
pub fn read_database_stats(path: &Path) -> Result<DatabaseStats> {
    let conn = open_read_only(path)?;
    let images_query = "SELECT count(*) FROM images";
    let images: i64 = conn
        .query_row(images_query, [], |r| r.get(0))
        .map_err(|e| db_error(path, images_query, e))?;
    let pairs_query = "SELECT pair_id, rows FROM two_view_geometries WHERE rows > 0";
    let mut statement = conn
        .prepare(pairs_query)
        .map_err(|e| db_error(path, pairs_query, e))?;
    let mut rows = statement
        .query([])
        .map_err(|e| db_error(path, pairs_query, e))?;
    let (mut inlier_pairs, mut inlier_matches) = (0u64, 0u64);
    while let Some(row) = rows.next().map_err(|e| db_error(path, pairs_query, e))? {
        let pair_id: i64 = row.get(0).map_err(|e| db_error(path, pairs_query, e))?;
        let count: i64 = row.get(1).map_err(|e| db_error(path, pairs_query, e))?;
        // `rows > 0` in the query: the count is positive, so the conversion cannot fail.
        let count = u64::try_from(count).map_err(|_| bad_rows(path, pair_id, count))?;
        inlier_pairs += 1;
        inlier_matches = inlier_matches
            .checked_add(count)
            .ok_or_else(|| bad_rows(path, pair_id, count))?;
    }
    Ok(DatabaseStats {
        images: u64::try_from(images).unwrap_or(0),
        inlier_pairs,
        inlier_matches,
    })
}

fn bad_rows(path: &Path, pair_id: i64, rows: impl std::fmt::Display) -> Error {
    Error::parse(
        PathBuf::from(path),
        format_args!("two_view_geometries pair_id {pair_id}"),
        format_args!("rows = {rows}: the inlier counts do not sum in 64 bits"),
    )
}
