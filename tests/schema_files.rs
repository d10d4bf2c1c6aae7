//! The Rust schemas and the published `schema/*.json` files agree exactly.

mod common;

use std::path::PathBuf;

use arrow_schema::{DataType, Field, Schema};
use common::{hand_made, temp_store, write_ref};
use porepatch::format::shard::shard_schema;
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

/// The json type name of an Arrow type, as the schema files spell it.
fn type_name(dt: &DataType) -> String {
    match dt {
        DataType::UInt8 => "uint8".into(),
        DataType::UInt32 => "uint32".into(),
        DataType::UInt64 => "uint64".into(),
        DataType::Int32 => "int32".into(),
        DataType::Float32 => "float32".into(),
        DataType::Float64 => "float64".into(),
        DataType::Utf8 => "utf8".into(),
        DataType::Boolean => "bool".into(),
        DataType::FixedSizeBinary(n) => format!("fixed_size_binary[{n}]"),
        DataType::List(item) => format!("list<{}>", type_name(item.data_type())),
        other => panic!("no json name for {other:?}"),
    }
}

/// (name, type, nullable) of every field, in order.
fn rust_fields(schema: &Schema) -> Vec<(String, String, bool)> {
    schema
        .fields()
        .iter()
        .map(|f: &std::sync::Arc<Field>| {
            (f.name().clone(), type_name(f.data_type()), f.is_nullable())
        })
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
    assert_eq!(file["format"], "porepatch/1");
    let schema = shard_schema();
    assert_eq!(rust_fields(&schema), json_fields(&file));
    assert!(schema.metadata().is_empty(), "shard schema has no metadata");
    assert!(schema.fields().iter().all(|f| f.metadata().is_empty()));
}

#[test]
fn table_schemas_match_files() {
    for kind in TableKind::ALL {
        let file = schema_file(&format!("{}.arrow.json", kind.name()));
        // Optional tables arrived with format 1.1.
        let since = if TableKind::REQUIRED.contains(&kind) {
            "porepatch/1"
        } else {
            "porepatch/1.1"
        };
        assert_eq!(file["format"], since, "{}", kind.name());
        assert_eq!(
            rust_fields(&table_schema(kind)),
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
    assert_eq!(m["format"], "porepatch/1");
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
