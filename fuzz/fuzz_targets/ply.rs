//! fused.ply (binary and ASCII), fused.ply.vis and depth maps. Must never panic.
#![no_main]

use libfuzzer_sys::fuzz_target;
use porepatch::colmap::{parse_depth_map, parse_fused_ply, parse_fused_vis};

fuzz_target!(|data: &[u8]| {
    let points = parse_fused_ply("fused.ply", data)
        .map(|p| p.len())
        .unwrap_or(0);
    let _ = parse_fused_vis("fused.ply.vis", data, points);
    let _ = parse_depth_map("depth.bin", data);
});
