//! The Rust schemas and the published `schema/*.json` files agree exactly; the lock file keeps
//! one version of each codec crate.

mod common;

use std::path::PathBuf;

use common::{hand_made, temp_store, write_ref};
use porepatch::format::shard::SHARD_COLUMNS;
use porepatch::format::tables::table_schema;
use porepatch::format::TableKind;
use porepatch::{Encoding, PairSource};
use serde_json::Value;

fn schema_file(name: &str) -> Value {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("schema")
        .join(name);
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{path:?}: {e}"));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{path:?}: {e}"))
}

/// (name, type, nullable) of every column of a table kind, in order.
fn rust_fields(kind: TableKind) -> Vec<(String, String, bool)> {
    table_schema(kind)
        .iter()
        .map(|(name, ty)| (name.to_string(), ty.name().to_string(), ty.nullable()))
        .collect()
}

fn json_fields(file: &Value) -> Vec<(String, String, bool)> {
    file["fields"]
        .as_array()
        .expect("fields array")
        .iter()
        .map(|f| {
            let keys: Vec<&String> = f.as_object().unwrap().keys().collect();
            assert_eq!(keys, ["name", "nullable", "type"], "field members");
            (
                f["name"].as_str().unwrap().to_string(),
                f["type"].as_str().unwrap().to_string(),
                f["nullable"].as_bool().unwrap(),
            )
        })
        .collect()
}

#[test]
fn shard_schema_matches_file() {
    let file = schema_file("shard.arrow.json");
    assert_eq!(file["format"], "porepatch/2");
    let rust: Vec<(String, String, bool)> = SHARD_COLUMNS
        .iter()
        .map(|(n, t)| (n.to_string(), t.to_string(), false))
        .collect();
    assert_eq!(rust, json_fields(&file));
}

#[test]
fn table_schemas_match_files() {
    for kind in TableKind::ALL {
        let file = schema_file(&format!("{}.arrow.json", kind.name()));
        // Optional tables arrived with format 2.1.
        let since = if TableKind::REQUIRED.contains(&kind) {
            "porepatch/2"
        } else {
            "porepatch/2.1"
        };
        assert_eq!(file["format"], since, "{}", kind.name());
        assert_eq!(
            rust_fields(kind),
            json_fields(&file),
            "table {}",
            kind.name()
        );
    }
}

#[test]
fn schema_files_are_exactly_the_known_set() {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("schema");
    let mut names: Vec<String> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().to_string())
        .filter(|n| n.ends_with(".arrow.json"))
        .collect();
    names.sort();
    let mut want: Vec<String> = TableKind::ALL
        .iter()
        .map(|k| format!("{}.arrow.json", k.name()))
        .chain(["shard.arrow.json".to_string()])
        .collect();
    want.sort();
    assert_eq!(names, want);
}

/// The `required` members of a schema object.
fn required(schema: &Value) -> Vec<String> {
    schema["required"]
        .as_array()
        .expect("required array")
        .iter()
        .map(|v| v.as_str().unwrap().to_string())
        .collect()
}

fn assert_has(object: &Value, schema: &Value, at: &str) {
    let members = object
        .as_object()
        .unwrap_or_else(|| panic!("{at} is not an object"));
    let req = required(schema);
    assert!(!req.is_empty(), "{at}: schema lists required members");
    for name in req {
        assert!(members.contains_key(&name), "{at} lacks required {name:?}");
    }
}

#[test]
fn committed_manifest_has_every_required_member() {
    let (_d, store) = temp_store(Encoding::Raw);
    let id = write_ref(
        &store,
        "main",
        &hand_made(),
        PairSource::Random { count: 10, seed: 1 },
    );
    let bytes = std::fs::read(store.object_path(&id)).unwrap();
    let m: Value = serde_json::from_slice(&bytes).unwrap();
    let s = schema_file("manifest.schema.json");
    let props = &s["properties"];
    let prov = &props["provenance"];
    assert_has(&m, &s, "manifest");
    assert_has(&m["provenance"], prov, "provenance");
    for member in ["generator", "source", "builder"] {
        assert_has(
            &m["provenance"][member],
            &prov["properties"][member],
            &format!("provenance.{member}"),
        );
    }
    assert_has(&m["stats"], &props["stats"], "stats");
    assert_has(&m["tables"], &props["tables"], "tables");
    for t in required(&props["tables"]) {
        assert_has(
            &m["tables"][&t],
            &s["$defs"]["table"],
            &format!("tables.{t}"),
        );
        assert_eq!(m["tables"][&t]["kind"], format!("table:{t}"));
    }
    let shards = m["shards"].as_array().unwrap();
    assert!(!shards.is_empty());
    for (i, shard) in shards.iter().enumerate() {
        assert_has(shard, &props["shards"]["items"], &format!("shards[{i}]"));
        assert_eq!(shard["kind"], "shard");
    }
    // A few of the schema's value rules, checked by hand.
    assert_eq!(m["format"], "porepatch/2");
    assert_eq!(m["provenance"]["patch_size"], 64);
    let created = m["created"].as_str().unwrap();
    assert_eq!(created, common::CREATED);
    assert!(m["provenance"]["generator"]["weights_blake3"].is_null());
    // Canonical JSON: the stored bytes are compact with keys sorted at every level, i.e. what
    // serde_json's sorted map writes back.
    let text = std::str::from_utf8(&bytes).unwrap();
    assert!(text.starts_with("{\"created\":"), "{}", &text[..40]);
    assert_eq!(serde_json::to_string(&m).unwrap(), text);
}

/// One version of each compression crate in the lock file (issue 9 §7): two zstd versions would
/// build libzstd's bindings twice and let the store and tch disagree on the codec.
#[test]
fn lock_file_holds_one_version_of_each_codec_crate() {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("Cargo.lock");
    let lock = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{path:?}: {e}"));
    for krate in ["zstd", "zstd-safe", "zstd-sys"] {
        let line = format!("name = \"{krate}\"");
        let versions = lock.lines().filter(|l| l.trim() == line).count();
        assert_eq!(
            versions, 1,
            "{krate} appears {versions} times in Cargo.lock"
        );
    }
}
