//! The UBC readers that take bytes: BMP sheets and NumPy/CSV distance files. Must never panic.
#![no_main]

use std::path::Path;

use libfuzzer_sys::fuzz_target;
use porepatch::convert::ubc::bmp::decode_sheet;
use porepatch::eval::distances::{parse_csv, parse_npy};

fuzz_target!(|data: &[u8]| {
    let _ = decode_sheet(Path::new("patches0000.bmp"), data);
    let _ = parse_npy(Path::new("d.npy"), data);
    if let Ok(text) = std::str::from_utf8(data) {
        let _ = parse_csv(Path::new("d.csv"), text);
    }
});
