//! Reads a COLMAP sparse model and prints it as JSON, with this crate's projection of every
//! track element's 3D point. Used by `tests/python/test_colmap_pycolmap.py` to cross-check the
//! reader and the camera models against pycolmap.
//!
//! Usage: `colmap_dump MODEL_DIR [auto|bin|txt]`. On a read error, prints it to stderr and
//! exits with status 2.

use porepatch::colmap::{self, Pose, Reconstruction, SensorId};
use serde_json::{json, Value};

fn pose(p: &Pose) -> Value {
    json!({ "qvec": p.qvec, "tvec": p.tvec })
}

fn sensor(s: &SensorId) -> Value {
    json!([s.sensor_type, s.id])
}

fn dump(rec: &Reconstruction) -> porepatch::Result<Value> {
    let poses = rec.cam_from_world_all()?;
    let cameras: Vec<Value> = rec
        .cameras
        .values()
        .map(|c| {
            json!({
                "camera_id": c.camera_id,
                "model": c.model.name(),
                "model_id": c.model.id(),
                "width": c.width,
                "height": c.height,
                "params": c.params,
            })
        })
        .collect();
    let images: Vec<Value> = rec
        .images
        .values()
        .map(|im| {
            let points: Vec<Value> = im
                .points2d
                .iter()
                .map(|p| json!([p.xy[0], p.xy[1], p.point3d_id]))
                .collect();
            json!({
                "image_id": im.image_id,
                "camera_id": im.camera_id,
                "name": im.name,
                "stored_cam_from_world": pose(&im.cam_from_world),
                "cam_from_world": poses.get(&im.image_id).map(pose),
                "points2D": points,
            })
        })
        .collect();
    let points: Vec<Value> = rec
        .points3d
        .values()
        .map(|p| {
            let track: Vec<Value> = p
                .track
                .iter()
                .map(|t| json!([t.image_id, t.point2d_idx]))
                .collect();
            json!({
                "point3D_id": p.point3d_id,
                "xyz": p.xyz,
                "rgb": p.rgb,
                "error": p.error,
                "track": track,
            })
        })
        .collect();
    let rigs: Vec<Value> = rec
        .rigs
        .values()
        .map(|r| {
            let sensors: Vec<Value> = r
                .sensors
                .iter()
                .map(|(s, p)| json!({ "sensor": sensor(s), "sensor_from_rig": p.as_ref().map(pose) }))
                .collect();
            json!({ "rig_id": r.rig_id, "ref_sensor": r.ref_sensor.as_ref().map(sensor), "sensors": sensors })
        })
        .collect();
    let frames: Vec<Value> = rec
        .frames
        .values()
        .map(|f| {
            let data: Vec<Value> = f
                .data
                .iter()
                .map(|(s, d)| json!([s.sensor_type, s.id, d]))
                .collect();
            json!({
                "frame_id": f.frame_id,
                "rig_id": f.rig_id,
                "rig_from_world": pose(&f.rig_from_world),
                "data": data,
            })
        })
        .collect();
    let mut projections = Vec::new();
    for p in rec.points3d.values() {
        for t in &p.track {
            let xy = match (poses.get(&t.image_id), rec.images.get(&t.image_id)) {
                (Some(pose), Some(im)) => rec
                    .cameras
                    .get(&im.camera_id)
                    .and_then(|c| c.project(pose.apply(p.xyz))),
                _ => None,
            };
            projections.push(json!({
                "point3D_id": p.point3d_id,
                "image_id": t.image_id,
                "point2D_idx": t.point2d_idx,
                "xy": xy,
            }));
        }
    }
    Ok(json!({
        "cameras": cameras,
        "images": images,
        "image_order": rec.image_order,
        "points3D": points,
        "rigs": rigs,
        "frames": frames,
        "projections": projections,
    }))
}

fn main() {
    let mut args = std::env::args().skip(1);
    let Some(dir) = args.next() else {
        eprintln!("usage: colmap_dump MODEL_DIR [auto|bin|txt]");
        std::process::exit(64);
    };
    let result = match args.next().as_deref() {
        None | Some("auto") => colmap::read_model(&dir),
        Some("bin") => colmap::read_binary(&dir),
        Some("txt") => colmap::read_text(&dir),
        Some(other) => {
            eprintln!("unknown format {other:?}: expected auto, bin or txt");
            std::process::exit(64);
        }
    };
    match result.and_then(|rec| dump(&rec)) {
        Ok(value) => {
            use std::io::Write;
            if writeln!(std::io::stdout().lock(), "{value}").is_err() {
                std::process::exit(1);
            }
        }
        Err(e) => {
            eprintln!("{e}");
            std::process::exit(2);
        }
    }
}
