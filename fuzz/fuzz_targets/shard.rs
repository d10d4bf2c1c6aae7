//! Shard bytes with manifest values taken from the input's first 24 bytes (the label layout
//! from the lowest bit of the first). Must never panic.
#![no_main]

use libfuzzer_sys::fuzz_target;
use porepatch::format::manifest::LabelLayout;
use porepatch::format::shard::{decode_shard, ShardPlace};

fuzz_target!(|data: &[u8]| {
    if data.len() < 24 {
        return;
    }
    let word = |i: usize| u64::from_le_bytes(data[i * 8..i * 8 + 8].try_into().unwrap());
    // Small row counts keep the template comparison meaningful.
    let (rows, first, labels) = (word(0) % 64, word(1), word(2) % 64);
    let layout = if word(0) & 64 == 0 {
        LabelLayout::Dataset
    } else {
        LabelLayout::Local
    };
    let place = ShardPlace::new(rows, first, labels, layout);
    if let Ok(c) = decode_shard("fuzzed", bytes::Bytes::copy_from_slice(&data[24..]), place) {
        for r in 0..c.len() {
            let _ = (c.meta_of(r), c.pixels_of(r)[0], c.label(r));
        }
    }
});
