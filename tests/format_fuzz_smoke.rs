//! A deterministic, stable-Rust fuzz smoke test over every reader of the format and of the
//! layouts it converts: valid bytes (a real version's manifest, shards and tables, refs, the
//! store config, `subjects.toml`, a BMP sheet, `info.txt`/`interest.txt`/m50 files, `.npy` and
//! CSV distance files), mutated from fixed seeds, must give `Ok` or a typed error naming the
//! object or file — never a panic, and never an allocation above [`ALLOCATION_BOUND`]. The
//! cargo-fuzz targets under `fuzz/` drive the same entry points with coverage guidance.
//! Deeper: `POREPATCH_FUZZ_SCALE=100 cargo test --release --test format_fuzz_smoke`.

mod common;
mod fuzz_common;

use std::path::Path;

use common::{hand_made, temp_store, write_ref};
use fuzz_common::{bounded, largest_allocation, mutate, no_panic, scale, Recording, Rng};
use porepatch::build::subjects::read_subjects;
use porepatch::convert::ubc::bmp::{decode_sheet, encode_sheet};
use porepatch::convert::ubc::{export_ubc, import_ubc, ExportOptions, ImportOptions};
use porepatch::eval::distances::{parse_csv, parse_npy};
use porepatch::format::manifest::LabelLayout;
use porepatch::format::shard::{decode_shard, ShardPlace};
use porepatch::format::tables::decode_table;
use porepatch::format::{Manifest, TableKind};
use porepatch::{Dataset, Encoding, Error, NoProgress, PairSource, Store};
use serde_json::Value;

#[global_allocator]
static ALLOCATOR: Recording = Recording;

/// No reader may request more than this in one allocation for these small inputs (the largest
/// legitimate one is a decoded 1 MiB BMP sheet or a test's own buffers).
const ALLOCATION_BOUND: usize = 32 << 20;

fn assert_bounded(what: &str) {
    let largest = largest_allocation();
    assert!(
        largest <= ALLOCATION_BOUND,
        "{what}: an allocation of {largest} bytes (bound {ALLOCATION_BOUND})"
    );
}

/// A raw store holding the hand-made version at `main`.
fn version() -> (tempfile::TempDir, Store, Dataset) {
    let (dir, store) = temp_store(Encoding::Raw);
    write_ref(
        &store,
        "main",
        &hand_made(),
        PairSource::Random { count: 40, seed: 3 },
    );
    let ds = Dataset::open(&store, "main").unwrap();
    (dir, store, ds)
}

fn object(store: &Store, id: &porepatch::ObjectId) -> Vec<u8> {
    std::fs::read(store.object_path(id)).unwrap()
}

#[test]
fn manifests_never_panic() {
    let (_dir, store, ds) = version();
    let good = object(&store, &ds.id());
    let value: Value = serde_json::from_slice(&good).unwrap();
    let mut rng = Rng(0x5eed_1001);
    let mut accepted = 0;
    for it in 0..3_000 * scale() {
        // Byte edits mostly break the canonical form; value edits reach the invariants.
        let bytes = if it % 2 == 0 {
            let mut b = good.clone();
            mutate(&mut rng, &mut b);
            b
        } else {
            let mut v = value.clone();
            edit_value(&mut rng, &mut v);
            porepatch::format::jcs::to_canonical(&v)
                .unwrap_or_else(|_| serde_json::to_vec(&v).unwrap())
        };
        bounded("manifest", it, bytes.len(), || {
            match Manifest::from_json("fuzzed", &bytes) {
                Ok(m) => {
                    accepted += 1;
                    let _ = m.objects();
                }
                Err(
                    e @ (Error::InvalidManifest { .. }
                    | Error::UnsupportedFormat { .. }
                    | Error::UnknownFeature { .. }),
                ) => {
                    assert!(e.to_string().contains("fuzzed"), "{e}")
                }
                Err(e) => panic!("iteration {it}: untyped manifest error {e:?}"),
            }
        });
    }
    assert!(
        accepted > 0,
        "no mutated manifest was accepted: mutations too destructive"
    );
    assert_bounded("manifest");
}

/// Sets a random member (found by walking objects and arrays) to an interesting value.
fn edit_value(rng: &mut Rng, v: &mut Value) {
    let descend = rng.below(3) > 0;
    match v {
        Value::Object(map) if !map.is_empty() && descend => {
            let k = map.keys().nth(rng.below(map.len())).cloned().unwrap();
            return edit_value(rng, map.get_mut(&k).unwrap());
        }
        Value::Array(items) if !items.is_empty() && descend => {
            let i = rng.below(items.len());
            return edit_value(rng, &mut items[i]);
        }
        _ => {}
    }
    *v = match rng.below(9) {
        0 => Value::from(0),
        1 => Value::from(u32::MAX),
        2 => Value::from(1u64 << 32),
        3 => Value::from((1u64 << 53) - 1),
        4 => Value::from(-1),
        5 => Value::from(0.5),
        6 => Value::from("porepatch/2.9"),
        7 => Value::Null,
        _ => Value::from(u64::MAX),
    };
}

#[test]
fn shards_never_panic() {
    let (_dir, store, ds) = version();
    let m = ds.manifest().clone();
    let shards: Vec<(Vec<u8>, u64, u64, u64)> = m
        .shards
        .iter()
        .map(|s| (object(&store, &s.id), s.rows, s.first_label, s.labels))
        .collect();
    let mut rng = Rng(0x5eed_1002);
    let mut accepted = 0;
    for it in 0..4_000 * scale() {
        let (good, mut rows, mut first, mut labels) = shards[rng.below(shards.len())].clone();
        let mut bytes = good;
        mutate(&mut rng, &mut bytes);
        match rng.below(8) {
            0 => rows = rows.wrapping_add(1),
            1 => first = [u64::MAX, u64::from(u32::MAX), 1 << 40][rng.below(3)],
            2 => labels = labels.wrapping_sub(1),
            _ => {}
        }
        // Both layouts read the same bytes (a Dataset-layout shard read as local-labels is
        // refused unless it starts at label 0): neither may panic.
        let layout = if rng.below(2) == 0 {
            LabelLayout::Dataset
        } else {
            LabelLayout::Local
        };
        bounded("shard", it, bytes.len(), || {
            match decode_shard(
                "fuzzed",
                bytes::Bytes::from(bytes),
                ShardPlace::new(rows, first, labels, layout),
            ) {
                Ok(c) => {
                    accepted += 1;
                    for r in 0..c.len() {
                        let _ = (c.meta_of(r), c.pixels_of(r)[0]);
                    }
                }
                Err(Error::InvalidShard { id, .. }) => assert_eq!(id, "fuzzed"),
                Err(e) => panic!("iteration {it}: untyped shard error {e:?}"),
            }
        });
    }
    // Flips inside pixel or coordinate values leave a valid shard.
    assert!(accepted > 0, "no mutated shard was accepted");
    assert_bounded("shard");
}

#[test]
fn tables_never_panic() {
    let (_dir, store, ds) = version();
    let m = ds.manifest().clone();
    let tables: Vec<(TableKind, Vec<u8>)> = m
        .tables
        .present()
        .map(|(kind, t)| (kind, object(&store, &t.id)))
        .collect();
    let mut rng = Rng(0x5eed_1003);
    let mut accepted = 0;
    for it in 0..4_000 * scale() {
        let (kind, good) = &tables[rng.below(tables.len())];
        let mut bytes = good.clone();
        mutate(&mut rng, &mut bytes);
        bounded("table", it, bytes.len(), || {
            match decode_table("fuzzed", *kind, &bytes, None) {
                Ok(t) => {
                    accepted += 1;
                    let _ = match kind {
                        TableKind::Subjects => t.subjects().map(|r| r.len()),
                        TableKind::Cameras => t.cameras().map(|r| r.len()),
                        TableKind::Points => t.points().map(|r| r.len()),
                        _ => t.pairs().map(|r| r.len()),
                    };
                }
                Err(Error::InvalidTable { id, .. }) => assert_eq!(id, "fuzzed"),
                Err(e) => panic!("iteration {it}: untyped table error {e:?}"),
            }
        });
    }
    assert!(accepted > 0, "no mutated table was accepted");
    assert_bounded("table");
}

#[test]
fn build_records_never_panic() {
    // A real record of each hand-made subject; each mutation gets its hash made right again, so
    // the checks behind the hash (lengths, header, tables, the part's consistency) are reached.
    let (_dir, store) = temp_store(Encoding::Raw);
    let records: Vec<(String, Vec<u8>)> = hand_made()
        .into_iter()
        .filter_map(|input| match input {
            common::Input::Ok(s) => Some(s),
            common::Input::Failed { .. } => None,
        })
        .map(|s| {
            let id = s.id.clone();
            let part = porepatch::writer::write_subject(&store, s, 4 * 4096).unwrap();
            (
                id,
                porepatch::build::record::encode("k", &part, 1.0).unwrap(),
            )
        })
        .collect();
    let mut rng = Rng(0x5eed_1009);
    let mut accepted = 0;
    for it in 0..3_000 * scale() {
        let (id, good) = &records[rng.below(records.len())];
        let mut bytes = good[..good.len() - 32].to_vec();
        mutate(&mut rng, &mut bytes);
        let hash = blake3::hash(&bytes);
        bytes.extend_from_slice(hash.as_bytes());
        bounded(
            "build record",
            it,
            bytes.len(),
            || match porepatch::build::record::decode("fuzzed", &bytes, "k", id) {
                Ok(d) => {
                    accepted += 1;
                    assert!(d.part.check().is_ok(), "iteration {it}");
                }
                Err(Error::InvalidInput { what, .. }) => assert!(what.contains("fuzzed")),
                Err(e) => panic!("iteration {it}: untyped record error {e:?}"),
            },
        );
    }
    // Flips inside coordinate values or pixel-free numbers leave a valid record.
    assert!(accepted > 0, "no mutated record was accepted");
    assert_bounded("build record");
}

#[test]
fn refs_and_store_configs_never_panic() {
    let (_dir, store, _ds) = version();
    let root = store.root().to_path_buf();
    let good_ref = std::fs::read(root.join("refs/main")).unwrap();
    let good_config = std::fs::read(root.join("porepatch-store.json")).unwrap();
    let mut rng = Rng(0x5eed_1004);
    for it in 0..400 * scale() {
        let mut r = good_ref.clone();
        mutate(&mut rng, &mut r);
        std::fs::write(root.join("refs/main"), &r).unwrap();
        bounded("ref", it, r.len(), || {
            if let Err(e) = store.read_ref("main") {
                assert!(e.to_string().contains("main"), "{e}");
            }
        });
        let mut c = good_config.clone();
        mutate(&mut rng, &mut c);
        std::fs::write(root.join("porepatch-store.json"), &c).unwrap();
        bounded("store config", it, c.len(), || {
            if let Err(e) = Store::open(&root) {
                assert!(e.to_string().contains("porepatch-store.json"), "{e}");
            }
        });
    }
    assert_bounded("refs and store config");
}

#[test]
fn subject_lists_never_panic() {
    let dir = tempfile::tempdir().unwrap();
    let good = b"[[subject]]\nid = \"s000\"\nworkspace = \"s000\"\nfrontal = \"cam_08.png\"\nsplit = \"test\"\n\n[[subject]]\nid = \"s001\"\nworkspace = \"w/s001\"\nkeypoints = \"kp.txt\"\n";
    let path = dir.path().join("subjects.toml");
    std::fs::write(&path, good).unwrap();
    assert_eq!(read_subjects(&path).unwrap().len(), 2);
    let mut rng = Rng(0x5eed_1005);
    for it in 0..2_000 * scale() {
        let mut bytes = good.to_vec();
        mutate(&mut rng, &mut bytes);
        std::fs::write(&path, &bytes).unwrap();
        bounded("subjects.toml", it, bytes.len(), || {
            if let Err(e) = read_subjects(&path) {
                assert!(e.to_string().contains("subjects.toml"), "{e}");
            }
        });
    }
    assert_bounded("subjects.toml");
}

#[test]
fn bmp_sheets_never_panic() {
    let cells: Vec<u8> = (0..256 * 4096).map(|i| (i * 7 % 251) as u8).collect();
    let good = encode_sheet(&cells).unwrap();
    let path = Path::new("patches0000.bmp");
    assert_eq!(decode_sheet(path, &good).unwrap(), cells);
    let mut rng = Rng(0x5eed_1006);
    for it in 0..1_500 * scale() {
        // Edit the headers and palette (the first 1078 bytes) more often than the pixels.
        let split = if rng.below(4) == 0 { good.len() } else { 1078 };
        let mut head = good[..split].to_vec();
        mutate(&mut rng, &mut head);
        let bytes = [&head[..], &good[split..]].concat();
        bounded("bmp", it, bytes.len(), || {
            if let Err(e) = decode_sheet(path, &bytes) {
                assert!(e.to_string().contains("patches0000.bmp"), "{e}");
            }
        });
    }
    assert_bounded("bmp");
}

#[test]
fn ubc_text_files_never_panic() {
    // A small export: one sheet, info.txt, interest.txt and an m50 file.
    let (dir, _store, ds) = version();
    let ubc = dir.path().join("ubc");
    let options = ExportOptions {
        pair_sizes: Some(vec![20]),
        ..ExportOptions::default()
    };
    export_ubc(&ds, &ubc, &options, &NoProgress).unwrap();
    let names = ["info.txt", "interest.txt", "m50_20_20_0.txt"];
    let good: Vec<Vec<u8>> = names
        .iter()
        .map(|n| std::fs::read(ubc.join(n)).unwrap())
        .collect();
    let target = Store::create(dir.path().join("imports"), Encoding::Raw).unwrap();
    let mut rng = Rng(0x5eed_1007);
    let mut accepted = 0;
    for it in 0..300 * scale() {
        let which = rng.below(names.len());
        let mut bytes = good[which].clone();
        mutate(&mut rng, &mut bytes);
        std::fs::write(ubc.join(names[which]), &bytes).unwrap();
        no_panic(names[which], it, || {
            match import_ubc(&ubc, &target, "x", &ImportOptions::default(), &NoProgress) {
                Ok(_) => accepted += 1,
                Err(e) => assert!(
                    e.to_string().contains(names[which]) || e.to_string().contains("m50_"),
                    "{}: {e}",
                    names[which]
                ),
            }
        });
        std::fs::write(ubc.join(names[which]), &good[which]).unwrap();
    }
    assert!(accepted > 0, "no mutated UBC file was accepted");
    assert_bounded("ubc text files");
}

#[test]
fn distance_files_never_panic() {
    let mut csv = b"distance,is_match\n".to_vec();
    for i in 0..20 {
        csv.extend_from_slice(format!("{}.25,{}\n", i, i % 2).as_bytes());
    }
    let values: Vec<f64> = (0..20)
        .flat_map(|i| [f64::from(i), f64::from(i % 2)])
        .collect();
    let npy = common::npy("<f4", false, "(20, 2)", &values);
    let (csv_path, npy_path) = (Path::new("d.csv"), Path::new("d.npy"));
    assert_eq!(parse_npy(npy_path, &npy).unwrap().0.len(), 20);
    assert_eq!(
        parse_csv(csv_path, std::str::from_utf8(&csv).unwrap())
            .unwrap()
            .0
            .len(),
        20
    );
    let mut rng = Rng(0x5eed_1008);
    for it in 0..4_000 * scale() {
        let mut n = npy.clone();
        mutate(&mut rng, &mut n);
        bounded("npy", it, n.len(), || {
            if let Err(e) = parse_npy(npy_path, &n) {
                assert!(e.to_string().contains("d.npy"), "{e}");
            }
        });
        let mut c = csv.clone();
        mutate(&mut rng, &mut c);
        let text = String::from_utf8_lossy(&c).into_owned();
        bounded("csv", it, text.len(), || {
            if let Err(e) = parse_csv(csv_path, &text) {
                assert!(e.to_string().contains("d.csv"), "{e}");
            }
        });
    }
    assert_bounded("distance files");
}

/// Inputs written to make a reader hold as much as it can per byte read: the peak stays within
/// SPEC.md §7's bound. Each is a few MB, so that the factor, not the constant, decides.
#[test]
fn crafted_inputs_stay_within_the_memory_bound() {
    const N: usize = 1 << 20;
    let dir = tempfile::tempdir().unwrap();
    let commas = format!("distance,is_match\n{}\n", ",".repeat(2 * N));
    bounded("csv: one line of commas", 0, commas.len(), || {
        let _ = parse_csv(Path::new("d.csv"), &commas);
    });
    let header_commas = format!("{}\n", ",".repeat(2 * N));
    bounded("csv: a header of commas", 0, header_commas.len(), || {
        let _ = parse_csv(Path::new("d.csv"), &header_commas);
    });
    let rows = "0.5,1\n".repeat(N / 2);
    let csv = format!("distance,is_match\n{rows}");
    bounded("csv: many short rows", 0, csv.len(), || {
        let _ = parse_csv(Path::new("d.csv"), &csv);
    });
    let keypoints = dir.path().join("kp.txt");
    std::fs::write(&keypoints, format!("1 2 3 4{}\n", " 5".repeat(N))).unwrap();
    bounded("keypoints: one line of fields", 0, 2 * N, || {
        let _ = porepatch::build::detect::read_keypoints_file(&keypoints);
    });
    let short = dir.path().join("short.txt");
    std::fs::write(&short, "1 2\n".repeat(N / 2)).unwrap();
    bounded("keypoints: many short lines", 0, 2 * N, || {
        let _ = porepatch::build::detect::read_keypoints_file(&short);
    });
}
