//! Binary sparse models: parse, then use the result as a caller would. Must never panic.
#![no_main]

mod split;

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let s = split::split(data);
    if let Ok(rec) = porepatch::colmap::read_binary_from_bytes(&split::model(&s)) {
        let _ = rec.cam_from_world_all();
        for p in rec.points3d.values() {
            for t in &p.track {
                let _ = rec.project(t.image_id, p.xyz);
            }
        }
    }
});
