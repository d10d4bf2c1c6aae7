//! Text sparse models. Must never panic.
#![no_main]

mod split;

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let s = split::split(data);
    if let Ok(rec) = porepatch::colmap::read_text_from_bytes(&split::model(&s)) {
        let _ = rec.cam_from_world_all();
    }
});
