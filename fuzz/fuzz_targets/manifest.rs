//! Manifest bytes: canonical-form check, format checks and every invariant. Must never panic.
#![no_main]

use libfuzzer_sys::fuzz_target;
use porepatch::format::Manifest;

fuzz_target!(|data: &[u8]| {
    if let Ok(m) = Manifest::from_json("fuzzed", data) {
        let _ = m.objects();
    }
});
