//! Subject result records: what a build unit leaves in the store for the reducer.
//!
//! A record is the [`SubjectPart`] of one subject — its rows, shard ids and the image id of every
//! patch, never pixels — under the name `<key>.result`, where the key hashes everything the
//! result depends on ([`super::units::result_key`]). Bytes, all integers little-endian:
//!
//! ```text
//! "PPRESULT/1\n"                 magic, 11 bytes
//! u32 H                          header length (at most 1 MiB)
//! H bytes                        header, JSON: key, subject, split, failure, cameras_bytes,
//!                                points_bytes, patches, shards [{id, raw_size, rows,
//!                                first_label, labels}] (labels local to the subject), seconds
//! cameras_bytes                  the subject's cameras as a table:cameras (canonical Parquet)
//! points_bytes                   its points as a table:points, labels local (0 .. n)
//! 4 × patches                    u32 image id of every patch, in the subject's patch order
//! 32 bytes                       BLAKE3 of everything before
//! ```
//!
//! Numbers travel as Parquet or integers, so a decoded part equals the one encoded bit for bit.
//! Decoding trusts nothing: the size is bounded, the hash is checked, every length is checked
//! against what is left, and the part passes [`SubjectPart::check`]. A record that fails any
//! check is reported as damaged and treated as absent.

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::format::tables::{decode_table, encode_cameras, encode_points};
use crate::format::{ObjectId, Split, TableKind};
use crate::writer::{PointInput, ShardPart, SubjectPart};

const MAGIC: &[u8; 11] = b"PPRESULT/1\n";
const MAX_HEADER: usize = 1 << 20;
/// The largest record read (a subject of ~4 M patches).
pub const MAX_RECORD_BYTES: u64 = 256 << 20;

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Header {
    key: String,
    subject: String,
    split: Split,
    failure: Option<String>,
    cameras_bytes: u64,
    points_bytes: u64,
    patches: u64,
    shards: Vec<ShardEntry>,
    seconds: f64,
}

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct ShardEntry {
    id: ObjectId,
    raw_size: u64,
    rows: u64,
    first_label: u32,
    labels: u32,
}

/// Encodes the record of `part` under `key`; `seconds` (the time it took) is informative.
pub fn encode(key: &str, part: &SubjectPart, seconds: f64) -> Result<Vec<u8>> {
    let ok = part.failure.is_none();
    let cameras = if ok {
        encode_cameras(&part.cameras)?
    } else {
        Vec::new()
    };
    let points = if ok {
        encode_points(&part.point_rows(0))?
    } else {
        Vec::new()
    };
    let header = Header {
        key: key.to_string(),
        subject: part.id.clone(),
        split: part.split,
        failure: part.failure.clone(),
        cameras_bytes: cameras.len() as u64,
        points_bytes: points.len() as u64,
        patches: part.n_patches(),
        shards: part
            .shards
            .iter()
            .map(|s| ShardEntry {
                id: s.id,
                raw_size: s.raw_size,
                rows: s.rows,
                first_label: s.labels.start,
                labels: s.labels.end - s.labels.start,
            })
            .collect(),
        seconds: if seconds.is_finite() { seconds } else { 0.0 },
    };
    let json = serde_json::to_vec(&header)
        .map_err(|e| Error::input("build record", key, e.to_string()))?;
    // The decoder's bounds, enforced here too: a record it would refuse is never written.
    let total = [
        json.len(),
        cameras.len(),
        points.len(),
        4 * part.patch_images.len(),
        47,
    ]
    .iter()
    .try_fold(0u64, |acc, &n| acc.checked_add(n as u64))
    .unwrap_or(u64::MAX);
    if json.len() > MAX_HEADER || total > MAX_RECORD_BYTES {
        return Err(Error::LimitExceeded {
            what: format!(
                "build record of subject {} (header {} bytes)",
                part.id,
                json.len()
            ),
            value: total,
            limit: MAX_RECORD_BYTES,
        });
    }
    let mut out = Vec::with_capacity(
        MAGIC.len()
            + 4
            + json.len()
            + cameras.len()
            + points.len()
            + 4 * part.patch_images.len()
            + 32,
    );
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&(json.len() as u32).to_le_bytes());
    out.extend_from_slice(&json);
    out.extend_from_slice(&cameras);
    out.extend_from_slice(&points);
    for id in &part.patch_images {
        out.extend_from_slice(&id.to_le_bytes());
    }
    let hash = blake3::hash(&out);
    out.extend_from_slice(hash.as_bytes());
    Ok(out)
}

/// A decoded record: the part and the seconds it took.
#[derive(Debug)]
pub struct Decoded {
    /// The subject's part.
    pub part: SubjectPart,
    /// Build time recorded by the unit that made it.
    pub seconds: f64,
}

/// Decodes record bytes read from `name`, which must be the record of subject `subject` under
/// `key`; any damage or mismatch is an error naming the record and the rule.
pub fn decode(name: &str, bytes: &[u8], key: &str, subject: &str) -> Result<Decoded> {
    decode_inner(bytes, key, subject).map_err(|reason| Error::InvalidInput {
        what: format!("build record {name}"),
        value: format!("{} bytes", bytes.len()),
        rule: reason,
    })
}

fn decode_inner(bytes: &[u8], key: &str, subject: &str) -> std::result::Result<Decoded, String> {
    if bytes.len() as u64 > MAX_RECORD_BYTES {
        return Err(format!("larger than {MAX_RECORD_BYTES} bytes"));
    }
    let body_len = bytes.len().checked_sub(32).ok_or("shorter than its hash")?;
    let (body, hash) = bytes.split_at(body_len);
    if blake3::hash(body).as_bytes() != hash {
        return Err("its BLAKE3 does not match (torn or damaged)".into());
    }
    let rest = body.strip_prefix(MAGIC).ok_or("not a PPRESULT/1 record")?;
    let (len, rest) = take(rest, 4)?;
    let header_len = u32::from_le_bytes(len.try_into().map_err(|_| "header length")?) as usize;
    if header_len > MAX_HEADER {
        return Err(format!(
            "header of {header_len} bytes, at most {MAX_HEADER}"
        ));
    }
    let (json, rest) = take(rest, header_len)?;
    let h: Header = serde_json::from_slice(json).map_err(|e| format!("header: {e}"))?;
    if h.key != key || h.subject != subject {
        return Err(format!(
            "it is the record of subject {:?} under key {}, expected {subject:?} under {key}",
            h.subject, h.key
        ));
    }
    let (cameras, rest) = take(rest, to_usize(h.cameras_bytes)?)?;
    let (points, rest) = take(rest, to_usize(h.points_bytes)?)?;
    let image_bytes = to_usize(h.patches)?
        .checked_mul(4)
        .ok_or("patch count overflows")?;
    if rest.len() != image_bytes {
        return Err(format!(
            "{} bytes of patch image ids, {} patches need {image_bytes}",
            rest.len(),
            h.patches
        ));
    }
    let mut part = SubjectPart::failed(subject, h.split, "");
    part.failure = h.failure;
    if part.failure.is_none() {
        part.cameras = decode_table(key, TableKind::Cameras, cameras, None)
            .and_then(|t| t.cameras())
            .map_err(|e| format!("cameras: {e}"))?;
        let rows = decode_table(key, TableKind::Points, points, None)
            .and_then(|t| t.points())
            .map_err(|e| format!("points: {e}"))?;
        for (i, p) in rows.iter().enumerate() {
            if p.label as usize != i || p.subject != subject {
                return Err(format!(
                    "points row {i}: label {} of subject {:?}",
                    p.label, p.subject
                ));
            }
        }
        part.n_views = rows.iter().map(|p| p.n_views).collect();
        part.points = rows
            .into_iter()
            .map(|p| PointInput {
                point_id: p.point_id,
                xyz: p.xyz,
                normal: p.normal,
                rgb: p.rgb,
                anchor_dist_px: p.anchor_dist_px,
            })
            .collect();
        part.patch_images = rest
            .chunks_exact(4)
            .map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        part.shards = h
            .shards
            .iter()
            .map(|s| {
                let end = s
                    .first_label
                    .checked_add(s.labels)
                    .ok_or("shard labels overflow")?;
                Ok(ShardPart {
                    id: s.id,
                    raw_size: s.raw_size,
                    rows: s.rows,
                    labels: s.first_label..end,
                })
            })
            .collect::<std::result::Result<_, String>>()?;
    } else if !(cameras.is_empty() && points.is_empty() && rest.is_empty() && h.shards.is_empty()) {
        return Err("a failed subject's record holds no rows".into());
    }
    part.check()?;
    Ok(Decoded {
        part,
        seconds: h.seconds,
    })
}

fn take(bytes: &[u8], n: usize) -> std::result::Result<(&[u8], &[u8]), String> {
    if n > bytes.len() {
        return Err(format!("{n} bytes declared, {} left", bytes.len()));
    }
    Ok(bytes.split_at(n))
}

fn to_usize(v: u64) -> std::result::Result<usize, String> {
    usize::try_from(v).map_err(|_| format!("{v} does not fit in memory"))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::format::CameraRow;

    fn part() -> SubjectPart {
        let camera = CameraRow {
            subject: "s1".into(),
            image_id: 3,
            name: "cam.png".into(),
            model_id: 1,
            model_name: "PINHOLE".into(),
            width: 64,
            height: 48,
            params: vec![50.0, 50.0, 32.0, 24.0],
            qvec: [1.0, 0.0, 0.0, 0.0],
            tvec: [0.1, -0.2, 3.0],
        };
        let point = |id: u64| PointInput {
            point_id: id,
            xyz: [0.1 * id as f64, 1.0 / 3.0, -2.5],
            normal: [0.0, 0.6, 0.8],
            rgb: [1, 2, 3],
            anchor_dist_px: 0.1 + id as f32,
        };
        let rows = 3u64;
        SubjectPart {
            id: "s1".into(),
            split: Split::Test,
            failure: None,
            cameras: vec![camera],
            points: vec![point(4), point(9)],
            n_views: vec![2, 1],
            patch_images: vec![3, 3, 3],
            shards: vec![ShardPart {
                id: ObjectId::of(b"shard"),
                raw_size: crate::format::shard::shard_size(rows).unwrap(),
                rows,
                labels: 0..2,
            }],
        }
    }

    /// A record with its header replaced by `edit(header)` and the hash made right again: the
    /// checks after the hash must catch the lie.
    fn forged(edit: impl Fn(&mut serde_json::Value)) -> Vec<u8> {
        let bytes = encode("k", &part(), 1.0).unwrap();
        let len = u32::from_le_bytes(bytes[11..15].try_into().unwrap()) as usize;
        let mut header: serde_json::Value = serde_json::from_slice(&bytes[15..15 + len]).unwrap();
        edit(&mut header);
        let json = serde_json::to_vec(&header).unwrap();
        let mut out = bytes[..11].to_vec();
        out.extend_from_slice(&(json.len() as u32).to_le_bytes());
        out.extend_from_slice(&json);
        out.extend_from_slice(&bytes[15 + len..bytes.len() - 32]);
        let hash = blake3::hash(&out);
        out.extend_from_slice(hash.as_bytes());
        out
    }

    #[test]
    fn a_record_decodes_to_the_part_it_encodes_bit_for_bit() {
        let bytes = encode("k", &part(), 2.5).unwrap();
        let d = decode("r", &bytes, "k", "s1").unwrap();
        assert_eq!(d.part, part());
        assert_eq!(d.seconds, 2.5);
        let failed = SubjectPart::failed("s2", Split::Holdout, "no model");
        let bytes = encode("k2", &failed, 0.0).unwrap();
        assert_eq!(decode("r", &bytes, "k2", "s2").unwrap().part, failed);
    }

    #[test]
    fn damaged_mismatched_and_forged_records_are_refused() {
        let good = encode("k", &part(), 1.0).unwrap();
        for at in [0, 12, 20, good.len() / 2, good.len() - 40, good.len() - 1] {
            let mut bad = good.clone();
            bad[at] ^= 1;
            assert!(decode("r", &bad, "k", "s1").is_err(), "flip at {at}");
        }
        assert!(decode("r", &good[..good.len() - 1], "k", "s1").is_err());
        assert!(decode("r", &good, "other-key", "s1").is_err());
        assert!(decode("r", &good, "k", "s2").is_err());
        let lies: [(&str, serde_json::Value); 7] = [
            ("patches", (1u64 << 40).into()),
            ("patches", 4.into()),
            ("cameras_bytes", u64::MAX.into()),
            ("points_bytes", 1.into()),
            ("failure", "said failed".into()),
            ("shards", serde_json::json!([])),
            ("split", "train".into()),
        ];
        for (field, value) in lies {
            let bytes = forged(|h| h[field] = value.clone());
            let result = decode("r", &bytes, "k", "s1");
            // A different split decodes (the caller compares it with the list); nothing else may.
            if field == "split" {
                assert_eq!(result.unwrap().part.split, Split::Train);
            } else {
                let e = result.unwrap_err().to_string();
                assert!(e.contains("build record r"), "{field}: {e}");
            }
        }
        let shard = |rows: u64, labels: u32| {
            forged(move |h| {
                h["shards"][0]["rows"] = rows.into();
                h["shards"][0]["labels"] = labels.into();
            })
        };
        for bytes in [shard(2, 2), shard(3, 1), shard(3, u32::MAX)] {
            assert!(decode("r", &bytes, "k", "s1").is_err());
        }
    }
}
