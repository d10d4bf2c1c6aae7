//! The small inputs no other target reads: a keypoints file (`--target-keypoints`) and a stream
//! state (`stream-order --from`, the loaders' resume), the input's first byte picking which.
//! Must never panic.
#![no_main]

use std::path::PathBuf;
use std::sync::OnceLock;

use libfuzzer_sys::fuzz_target;

/// A scratch file path, one per process.
fn scratch() -> &'static PathBuf {
    static FILE: OnceLock<PathBuf> = OnceLock::new();
    FILE.get_or_init(|| std::env::temp_dir().join(format!("porepatch-fuzz-kp-{}", std::process::id())))
}

fuzz_target!(|data: &[u8]| {
    let Some((&which, rest)) = data.split_first() else {
        return;
    };
    if which % 2 == 0 {
        std::fs::write(scratch(), rest).unwrap();
        let _ = porepatch::build::detect::read_keypoints_file(scratch());
    } else if let Ok(text) = std::str::from_utf8(rest) {
        let _ = porepatch::stream::StreamState::from_json(text);
    }
});
