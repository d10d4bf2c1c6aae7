//! The bad-input catalogue: distinct malformed inputs across every reader, each with the exact
//! error kind and the words its message must contain (the file or object, the record or field,
//! the rule). The README lists it with its count; `catalogue_is_large_enough` keeps the count.

mod common;

use std::path::{Path, PathBuf};

use common::{hand_made, temp_store, write_ref};
use porepatch::build::subjects::read_subjects;
use porepatch::convert::ubc::bmp::{decode_sheet, encode_sheet};
use porepatch::convert::ubc::{export_ubc, import_ubc, ExportOptions, ImportOptions};
use porepatch::eval::distances::{parse_csv, parse_npy};
use porepatch::format::jcs::to_canonical;
use porepatch::format::manifest::LabelLayout;
use porepatch::format::shard::{decode_shard, ShardPlace};
use porepatch::format::tables::decode_table;
use porepatch::format::{Manifest, TableKind};
use porepatch::{Dataset, Encoding, Error, NoProgress, PairSource, Store};
use serde_json::{json, Value};

/// A version to break: its store, manifest JSON and the bytes of its first shard and tables.
struct Fixture {
    dir: tempfile::TempDir,
    store: Store,
    manifest: Value,
    shard: Vec<u8>,
    rows: u64,
    labels: u64,
    subjects: Vec<u8>,
    pairs: Vec<u8>,
    ubc: PathBuf,
}

fn fixture() -> Fixture {
    let (dir, store) = temp_store(Encoding::Raw);
    let id = write_ref(
        &store,
        "main",
        &hand_made(),
        PairSource::Random { count: 40, seed: 3 },
    );
    let bytes = std::fs::read(store.object_path(&id)).unwrap();
    let manifest: Value = serde_json::from_slice(&bytes).unwrap();
    let ds = Dataset::open(&store, "main").unwrap();
    let m = ds.manifest();
    let read = |id: &porepatch::ObjectId| std::fs::read(store.object_path(id)).unwrap();
    let ubc = dir.path().join("ubc");
    let options = ExportOptions {
        pair_sizes: Some(vec![20]),
        ..ExportOptions::default()
    };
    export_ubc(&ds, &ubc, &options, &NoProgress).unwrap();
    Fixture {
        shard: read(&m.shards[0].id),
        rows: m.shards[0].rows,
        labels: m.shards[0].labels,
        subjects: read(&m.tables.subjects.id),
        pairs: read(&m.tables.pairs.id),
        manifest,
        store,
        dir,
        ubc,
    }
}

fn kind(e: &Error) -> &'static str {
    match e {
        Error::InvalidManifest { .. } => "InvalidManifest",
        Error::UnsupportedFormat { .. } => "UnsupportedFormat",
        Error::UnknownFeature { .. } => "UnknownFeature",
        Error::InvalidShard { .. } => "InvalidShard",
        Error::InvalidTable { .. } => "InvalidTable",
        Error::Parse { .. } => "Parse",
        Error::InvalidInput { .. } => "InvalidInput",
        Error::InvalidStore { .. } => "InvalidStore",
        Error::InvalidName { .. } => "InvalidName",
        Error::LimitExceeded { .. } => "LimitExceeded",
        _ => "other",
    }
}

/// One catalogue entry: what is broken, how to get the error, its kind and required words.
struct Case {
    name: &'static str,
    run: Box<dyn Fn(&Fixture) -> Error>,
    kind: &'static str,
    words: &'static [&'static str],
}

fn case(
    name: &'static str,
    kind: &'static str,
    words: &'static [&'static str],
    run: impl Fn(&Fixture) -> Error + 'static,
) -> Case {
    Case {
        name,
        run: Box::new(run),
        kind,
        words,
    }
}

fn manifest_err(bytes: &[u8]) -> Error {
    Manifest::from_json("catalogue", bytes).unwrap_err()
}

/// The fixture's manifest with `edit` applied, canonical (or, past 2^53, as serde_json prints).
fn edited(f: &Fixture, edit: impl Fn(&mut Value)) -> Error {
    let mut m = f.manifest.clone();
    edit(&mut m);
    manifest_err(&to_canonical(&m).unwrap_or_else(|_| serde_json::to_vec(&m).unwrap()))
}

fn canonical_text(f: &Fixture) -> String {
    String::from_utf8(to_canonical(&f.manifest).unwrap()).unwrap()
}

fn shard_err(
    f: &Fixture,
    edit: impl Fn(&mut Vec<u8>),
    rows: u64,
    first: u64,
    labels: u64,
) -> Error {
    let mut b = f.shard.clone();
    edit(&mut b);
    decode_shard(
        "catalogue",
        bytes::Bytes::from(b),
        ShardPlace::new(rows, first, labels, LabelLayout::Dataset),
    )
    .unwrap_err()
}

fn sheet() -> Vec<u8> {
    encode_sheet(&vec![9u8; 256 * 4096]).unwrap()
}

fn bmp_err(edit: impl Fn(&mut Vec<u8>)) -> Error {
    let mut b = sheet();
    edit(&mut b);
    decode_sheet(Path::new("patches0000.bmp"), &b).unwrap_err()
}

fn npy_err(bytes: &[u8]) -> Error {
    parse_npy(Path::new("d.npy"), bytes).unwrap_err()
}

fn csv_err(text: &str) -> Error {
    parse_csv(Path::new("d.csv"), text).unwrap_err()
}

fn subjects_err(f: &Fixture, text: &str) -> Error {
    let path = f.dir.path().join("subjects.toml");
    std::fs::write(&path, text).unwrap();
    read_subjects(&path).unwrap_err()
}

fn ref_err(f: &Fixture, bytes: &[u8]) -> Error {
    let path = f.store.root().join("refs").join("broken");
    std::fs::write(&path, bytes).unwrap();
    let e = f.store.read_ref("broken").unwrap_err();
    std::fs::remove_file(path).unwrap();
    e
}

fn config_err(f: &Fixture, bytes: &[u8]) -> Error {
    let root = f.dir.path().join(format!("cfg{}", bytes.len()));
    std::fs::create_dir_all(root.join("objects")).unwrap();
    std::fs::create_dir_all(root.join("refs")).unwrap();
    std::fs::write(root.join("porepatch-store.json"), bytes).unwrap();
    Store::open(&root).unwrap_err()
}

/// Imports a copy of the fixture's UBC directory with file `name` replaced by `text`.
fn ubc_err(f: &Fixture, name: &str, text: &str) -> Error {
    let dir = f.dir.path().join(format!("ubc-{}", text.len() % 997));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    for entry in std::fs::read_dir(&f.ubc).unwrap() {
        let entry = entry.unwrap();
        std::fs::copy(entry.path(), dir.join(entry.file_name())).unwrap();
    }
    std::fs::write(dir.join(name), text).unwrap();
    let target = Store::create(f.dir.path().join(format!("t{}", text.len())), Encoding::Raw)
        .or_else(|_| Store::open(f.dir.path().join(format!("t{}", text.len()))))
        .unwrap();
    import_ubc(&dir, &target, "x", &ImportOptions::default(), &NoProgress).unwrap_err()
}

fn first_line(f: &Fixture, name: &str) -> (String, String) {
    let text = std::fs::read_to_string(f.ubc.join(name)).unwrap();
    let (first, rest) = text.split_once('\n').unwrap();
    (first.to_string(), rest.to_string())
}

fn catalogue() -> Vec<Case> {
    vec![
        // --- manifests (SPEC.md §5)
        case(
            "manifest: not JSON",
            "InvalidManifest",
            &["catalogue", "not valid JSON"],
            |_| manifest_err(b"{not json"),
        ),
        case(
            "manifest: whitespace",
            "InvalidManifest",
            &["not canonical JSON", "byte"],
            |f| manifest_err(canonical_text(f).replacen(':', ": ", 1).as_bytes()),
        ),
        case(
            "manifest: \\/ escape",
            "InvalidManifest",
            &["not canonical JSON"],
            |f| {
                manifest_err(
                    canonical_text(f)
                        .replacen("porepatch/2", "porepatch\\/2", 1)
                        .as_bytes(),
                )
            },
        ),
        case(
            "manifest: 5.0 for 5",
            "InvalidManifest",
            &["not canonical JSON"],
            |f| {
                manifest_err(
                    canonical_text(f)
                        .replacen(
                            "\"anchor_threshold_px\":5",
                            "\"anchor_threshold_px\":5.0",
                            1,
                        )
                        .as_bytes(),
                )
            },
        ),
        case(
            "manifest: trailing newline",
            "InvalidManifest",
            &["not canonical JSON"],
            |f| manifest_err(format!("{}\n", canonical_text(f)).as_bytes()),
        ),
        case(
            "manifest: integer past 2^53",
            "InvalidManifest",
            &["tables.points.raw_size", "2^53 - 1", "1152921504606846976"],
            |f| edited(f, |m| m["tables"]["points"]["raw_size"] = json!(1u64 << 60)),
        ),
        case(
            "manifest: newer major",
            "UnsupportedFormat",
            &["porepatch/3", "newer"],
            |f| edited(f, |m| m["format"] = json!("porepatch/3")),
        ),
        case(
            "manifest: older major",
            "UnsupportedFormat",
            &["porepatch/1", "older"],
            |f| edited(f, |m| m["format"] = json!("porepatch/1")),
        ),
        case(
            "manifest: foreign format",
            "InvalidManifest",
            &["format", "porepatch/"],
            |f| edited(f, |m| m["format"] = json!("other/2")),
        ),
        case(
            "manifest: unknown feature",
            "UnknownFeature",
            &["x-new"],
            |f| edited(f, |m| m["required_features"] = json!(["x-new"])),
        ),
        case(
            "manifest: patch size",
            "InvalidManifest",
            &["patch_size", "64"],
            |f| edited(f, |m| m["provenance"]["patch_size"] = json!(32)),
        ),
        case(
            "manifest: label gap",
            "InvalidManifest",
            &["first_label"],
            |f| edited(f, |m| m["shards"][1]["first_label"] = json!(0)),
        ),
        case(
            "manifest: wrong kind",
            "InvalidManifest",
            &["tables.points.kind"],
            |f| edited(f, |m| m["tables"]["points"]["kind"] = json!("table:pairs")),
        ),
        case(
            "manifest: patches_total",
            "InvalidManifest",
            &["patches_total"],
            |f| edited(f, |m| m["stats"]["patches_total"] = json!(1)),
        ),
        case(
            "manifest: shard without labels",
            "InvalidManifest",
            &["shards[0]", "labels"],
            |f| edited(f, |m| m["shards"][0]["labels"] = json!(0)),
        ),
        case(
            "manifest: shard raw_size",
            "InvalidManifest",
            &["shards[0]", "raw_size"],
            |f| edited(f, |m| m["shards"][0]["raw_size"] = json!(100)),
        ),
        case(
            "manifest: missing member",
            "InvalidManifest",
            &["created"],
            |f| {
                edited(f, |m| {
                    m.as_object_mut().unwrap().remove("created");
                })
            },
        ),
        case(
            "manifest: created format",
            "InvalidManifest",
            &["created", "yesterday"],
            |f| edited(f, |m| m["created"] = json!("yesterday")),
        ),
        case(
            "manifest: 2.1 member under 2",
            "InvalidManifest",
            &["pairs_hard", "porepatch/2.1"],
            |f| {
                edited(f, |m| {
                    m["tables"]["pairs_hard"] = m["tables"]["pairs"].clone();
                    m["tables"]["pairs_hard"]["kind"] = json!("table:pairs_hard");
                })
            },
        ),
        case(
            "manifest: optional member null",
            "InvalidManifest",
            &["tables.pairs_hard", "null"],
            |f| {
                edited(f, |m| {
                    m["format"] = json!("porepatch/2.1");
                    m["tables"]["pairs_hard"] = Value::Null;
                })
            },
        ),
        case(
            "manifest: integer past 2^53 written as digits",
            "InvalidManifest",
            &["100000000000000000000", "2^53 - 1", "anchor_threshold_px"],
            |f| {
                let text = canonical_text(f).replacen(
                    "\"anchor_threshold_px\":5",
                    "\"anchor_threshold_px\":100000000000000000000",
                    1,
                );
                manifest_err(text.as_bytes())
            },
        ),
        case(
            "manifest: rows past u32",
            "InvalidManifest",
            &["shards[0].rows", "u32"],
            |f| edited(f, |m| m["shards"][0]["rows"] = json!(1u64 << 33)),
        ),
        case(
            "manifest: id not hex",
            "InvalidManifest",
            &["member `shards[0].id`"],
            |f| edited(f, |m| m["shards"][0]["id"] = json!("../../etc/passwd")),
        ),
        case(
            "manifest: pair_source count",
            "InvalidManifest",
            &["pair_source", "tables.pairs.rows", "§4.4"],
            |f| edited(f, |m| m["pair_source"]["count"] = json!(41)),
        ),
        case(
            "manifest: pair_source seed",
            "InvalidManifest",
            &["member `pair_source`"],
            |f| edited(f, |m| m["pair_source"]["seed"] = json!(3)),
        ),
        // --- shards (SPEC.md §3)
        case(
            "shard: truncated",
            "InvalidShard",
            &["catalogue", "bytes", "rows"],
            |f| {
                shard_err(
                    f,
                    |b| {
                        b.pop();
                    },
                    f.rows,
                    0,
                    f.labels,
                )
            },
        ),
        case(
            "shard: schema byte",
            "InvalidShard",
            &["byte 100", "template"],
            |f| shard_err(f, |b| b[100] ^= 1, f.rows, 0, f.labels),
        ),
        case(
            "shard: footer byte",
            "InvalidShard",
            &["footer", "template"],
            |f| {
                shard_err(
                    f,
                    |b| {
                        let n = b.len();
                        b[n - 30] ^= 1
                    },
                    f.rows,
                    0,
                    f.labels,
                )
            },
        ),
        case(
            "shard: padding",
            "InvalidShard",
            &["padding", "not zero"],
            |f| shard_err(f, |b| b[896 + f.rows as usize * 4] = 1, f.rows, 0, f.labels),
        ),
        case(
            "shard: label range",
            "InvalidShard",
            &["row 0", "label", "outside"],
            |f| shard_err(f, |_| {}, f.rows, 1, f.labels),
        ),
        case("shard: unsorted", "InvalidShard", &["sorted"], |f| {
            shard_err(
                f,
                |b| b[896..900].copy_from_slice(&(f.labels as u32 - 1).to_le_bytes()),
                f.rows,
                0,
                f.labels,
            )
        }),
        case(
            "shard: NaN centre",
            "InvalidShard",
            &["row 0", "not finite"],
            |f| {
                shard_err(
                    f,
                    |b| {
                        // x starts after the padded label, point_id and image_id columns.
                        let padded = |w: usize| (f.rows as usize * w).div_ceil(64) * 64;
                        let at = 896 + padded(4) + padded(8) + padded(4);
                        b[at..at + 4].copy_from_slice(&f32::NAN.to_le_bytes())
                    },
                    f.rows,
                    0,
                    f.labels,
                )
            },
        ),
        case(
            "shard: label count",
            "InvalidShard",
            &["distinct labels", "declares"],
            |f| shard_err(f, |_| {}, f.rows, 0, f.labels + 1),
        ),
        case(
            "shard: row count",
            "InvalidShard",
            &["bytes", "a shard of"],
            |f| shard_err(f, |_| {}, f.rows + 1, 0, f.labels),
        ),
        // --- tables (SPEC.md §4)
        case(
            "table: truncated",
            "InvalidTable",
            &["catalogue", "PAR1"],
            |f| {
                decode_table(
                    "catalogue",
                    TableKind::Pairs,
                    &f.pairs[..f.pairs.len() - 1],
                    None,
                )
                .err()
                .unwrap()
            },
        ),
        case(
            "table: footer length",
            "InvalidTable",
            &["footer length"],
            |f| {
                let mut b = f.pairs.clone();
                let n = b.len();
                b[n - 8..n - 4].copy_from_slice(&u32::MAX.to_le_bytes());
                decode_table("catalogue", TableKind::Pairs, &b, None)
                    .err()
                    .unwrap()
            },
        ),
        case(
            "table: another writer",
            "InvalidTable",
            &["canonical table layout", "byte"],
            |f| {
                let mut b = f.pairs.clone();
                let at = b.windows(9).position(|w| w == b"porepatch").unwrap();
                b[at] = b'P';
                decode_table("catalogue", TableKind::Pairs, &b, None)
                    .err()
                    .unwrap()
            },
        ),
        case(
            "table: wrong table",
            "InvalidTable",
            &["table:points", "missing column"],
            |f| {
                decode_table("catalogue", TableKind::Points, &f.subjects, None)
                    .err()
                    .unwrap()
            },
        ),
        case(
            "table: pairs as cameras",
            "InvalidTable",
            &["missing column \"subject\""],
            |f| {
                decode_table("catalogue", TableKind::Cameras, &f.pairs, None)
                    .err()
                    .unwrap()
            },
        ),
        // --- BMP sheets
        case("bmp: magic", "Parse", &["patches0000.bmp"], |_| {
            bmp_err(|b| b[0] = b'X')
        }),
        case("bmp: truncated", "Parse", &["patches0000.bmp"], |_| {
            bmp_err(|b| b.truncate(2000))
        }),
        case("bmp: width", "Parse", &["patches0000.bmp", "512"], |_| {
            bmp_err(|b| b[18..22].copy_from_slice(&512i32.to_le_bytes()))
        }),
        case(
            "bmp: bit depth",
            "Parse",
            &["patches0000.bmp", "24"],
            |_| bmp_err(|b| b[28..30].copy_from_slice(&24u16.to_le_bytes())),
        ),
        // --- distance files (SPEC.md §8.6)
        case("npy: magic", "Parse", &["d.npy", "magic"], |_| {
            npy_err(b"NOTNUMPY..")
        }),
        case("npy: shape", "Parse", &["d.npy", "shape"], |_| {
            npy_err(&common::npy("<f4", false, "(20, 3)", &[0.0; 60]))
        }),
        case("npy: dtype", "Parse", &["d.npy", "<i4"], |_| {
            npy_err(&common::npy("<i4", false, "(20, 2)", &[0.0; 40]))
        }),
        case("npy: short data", "Parse", &["d.npy"], |_| {
            npy_err(&common::npy("<f4", false, "(20, 2)", &[0.0; 39]))
        }),
        case("csv: header", "Parse", &["d.csv", "line 1"], |_| {
            csv_err("dist,match\n1,0\n")
        }),
        case("csv: is_match", "Parse", &["d.csv", "line 2"], |_| {
            csv_err("distance,is_match\n1.5,2\n")
        }),
        case("csv: distance", "Parse", &["d.csv", "line 3"], |_| {
            csv_err("distance,is_match\n1.5,1\nabc,0\n")
        }),
        // --- subjects.toml
        case(
            "subjects.toml: unknown key",
            "Parse",
            &["subjects.toml", "colour"],
            |f| {
                subjects_err(
                    f,
                    "[[subject]]\nid = \"a\"\nworkspace = \"a\"\ncolour = 1\n",
                )
            },
        ),
        case(
            "subjects.toml: bad id",
            "Parse",
            &["subjects.toml", "subject 1", "../x", "1-64 characters"],
            |f| subjects_err(f, "[[subject]]\nid = \"../x\"\nworkspace = \"a\"\n"),
        ),
        case(
            "subjects.toml: split",
            "Parse",
            &["subjects.toml", "dev", "train|test|holdout"],
            |f| {
                subjects_err(
                    f,
                    "[[subject]]\nid = \"a\"\nworkspace = \"a\"\nsplit = \"dev\"\n",
                )
            },
        ),
        // --- refs and the store config (SPEC.md §2.2, §2.5)
        case("ref: no newline", "InvalidStore", &["broken"], |f| {
            ref_err(
                f,
                f.manifest["shards"][0]["id"].as_str().unwrap().as_bytes(),
            )
        }),
        case("ref: upper case", "InvalidStore", &["broken"], |f| {
            ref_err(
                f,
                format!(
                    "{}\n",
                    f.manifest["shards"][0]["id"]
                        .as_str()
                        .unwrap()
                        .to_uppercase()
                )
                .as_bytes(),
            )
        }),
        case(
            "store config: whitespace",
            "InvalidStore",
            &["porepatch-store.json"],
            |f| {
                config_err(
                    f,
                    b"{\"encoding\": \"raw\",\"format\":\"porepatch-store/1\"}\n",
                )
            },
        ),
        case(
            "store config: encoding",
            "InvalidStore",
            &["porepatch-store.json", "lz4"],
            |f| {
                config_err(
                    f,
                    b"{\"encoding\":\"lz4\",\"format\":\"porepatch-store/1\"}\n",
                )
            },
        ),
        // --- UBC PhotoTour directories
        case(
            "info.txt: point id",
            "Parse",
            &["info.txt", "line 1"],
            |f| {
                let (_, rest) = first_line(f, "info.txt");
                ubc_err(f, "info.txt", &format!("x 0\n{rest}"))
            },
        ),
        case(
            "interest.txt: missing line",
            "Parse",
            &["interest.txt", "missing"],
            |f| {
                let (_, rest) = first_line(f, "interest.txt");
                ubc_err(f, "interest.txt", &rest)
            },
        ),
        case(
            "m50: patch out of range",
            "Parse",
            &["m50_20_20_0.txt", "line 1", "out of range"],
            |f| {
                let (_, rest) = first_line(f, "m50_20_20_0.txt");
                ubc_err(f, "m50_20_20_0.txt", &format!("99999 0 0 0 0 0\n{rest}"))
            },
        ),
        case(
            "m50: point id",
            "Parse",
            &["m50_20_20_0.txt", "line 1", "point id"],
            |f| {
                let (first, rest) = first_line(f, "m50_20_20_0.txt");
                let mut c: Vec<String> = first.split(' ').map(str::to_string).collect();
                c[1] = "99999".into();
                ubc_err(f, "m50_20_20_0.txt", &format!("{}\n{rest}", c.join(" ")))
            },
        ),
    ]
}

#[test]
fn every_catalogued_input_gives_its_error() {
    let f = fixture();
    let mut failures = Vec::new();
    for c in catalogue() {
        let e = (c.run)(&f);
        let text = e.to_string();
        let missing: Vec<&str> = c
            .words
            .iter()
            .copied()
            .filter(|w| !text.contains(w))
            .collect();
        if kind(&e) != c.kind || !missing.is_empty() {
            failures.push(format!(
                "{}: got {} {text:?}; want {} with {missing:?}",
                c.name,
                kind(&e),
                c.kind
            ));
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

#[test]
fn catalogue_is_large_enough() {
    let cases = catalogue();
    let mut names: Vec<&str> = cases.iter().map(|c| c.name).collect();
    names.sort_unstable();
    names.dedup();
    assert_eq!(names.len(), cases.len(), "entries have distinct names");
    eprintln!("bad-input catalogue: {} entries", cases.len());
    assert!(cases.len() >= 40, "{} entries", cases.len());
}
