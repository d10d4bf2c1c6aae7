//! Table bytes (canonical Parquet) decoded as each table kind. Must never panic.
#![no_main]

use libfuzzer_sys::fuzz_target;
use porepatch::format::tables::decode_table;
use porepatch::format::TableKind;

fuzz_target!(|data: &[u8]| {
    for kind in TableKind::ALL {
        if let Ok(t) = decode_table("fuzzed", kind, data, None) {
            let _ = t.subjects();
            let _ = t.cameras();
            let _ = t.points();
            let _ = t.pairs();
        }
    }
});
