//! A build unit's result record (`build-cache/<key>.result`) as the reducer reads it. Must never
//! panic; whatever decodes passes `SubjectPart::check`.
#![no_main]

use libfuzzer_sys::fuzz_target;
use porepatch::build::record::decode;

fuzz_target!(|data: &[u8]| {
    if let Ok(d) = decode("fuzzed", data, "k", "s1") {
        assert!(d.part.check().is_ok());
    }
});
