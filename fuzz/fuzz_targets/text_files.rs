//! The readers that take a file: subjects.toml, refs, the store config and a UBC directory's
//! info.txt / interest.txt / m50 file (the input's first byte picks which). Must never panic.
#![no_main]

use std::path::PathBuf;
use std::sync::OnceLock;

use libfuzzer_sys::fuzz_target;
use porepatch::build::subjects::read_subjects;
use porepatch::convert::ubc::{import_ubc, ImportOptions};
use porepatch::{Encoding, NoProgress, Store};

/// A scratch directory with a store and a one-sheet UBC directory (made once per process).
fn scratch() -> &'static PathBuf {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = std::env::temp_dir().join(format!("porepatch-fuzz-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        Store::create(dir.join("store"), Encoding::Raw).unwrap();
        let ubc = dir.join("ubc");
        std::fs::create_dir_all(&ubc).unwrap();
        let cells = vec![7u8; 256 * 4096];
        let sheet = porepatch::convert::ubc::bmp::encode_sheet(&cells).unwrap();
        std::fs::write(ubc.join("patches0000.bmp"), sheet).unwrap();
        std::fs::write(ubc.join("info.txt"), "0 0\n0 0\n1 0\n1 0\n").unwrap();
        std::fs::write(
            ubc.join("interest.txt"),
            "1 2 3 0 1\n2 2 3 0 1\n1 4 5 0 1\n2 4 5 0 1\n",
        )
        .unwrap();
        std::fs::write(ubc.join("m50_2_2_0.txt"), "0 0 0 1 0 0\n0 0 0 2 1 0\n").unwrap();
        dir
    })
}

fuzz_target!(|data: &[u8]| {
    let Some((&which, rest)) = data.split_first() else {
        return;
    };
    let dir = scratch();
    let store_root = dir.join("store");
    match which % 6 {
        0 => {
            let path = dir.join("subjects.toml");
            std::fs::write(&path, rest).unwrap();
            let _ = read_subjects(&path);
        }
        1 => {
            std::fs::write(store_root.join("refs").join("main"), rest).unwrap();
            if let Ok(store) = Store::open(&store_root) {
                let _ = store.read_ref("main");
            }
        }
        2 => {
            let config = store_root.join("porepatch-store.json");
            let good = std::fs::read(&config).unwrap();
            std::fs::write(&config, rest).unwrap();
            let _ = Store::open(&store_root);
            std::fs::write(&config, good).unwrap();
        }
        k => {
            let name = ["info.txt", "interest.txt", "m50_2_2_0.txt"][usize::from(k - 3)];
            let path = dir.join("ubc").join(name);
            let good = std::fs::read(&path).unwrap();
            std::fs::write(&path, rest).unwrap();
            if let Ok(store) = Store::open(&store_root) {
                let _ = import_ubc(
                    &dir.join("ubc"),
                    &store,
                    "x",
                    &ImportOptions::default(),
                    &NoProgress,
                );
            }
            std::fs::write(&path, good).unwrap();
        }
    }
});
