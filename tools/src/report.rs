//! Human and JSON renderings of versions, logs and verify reports.

use porepatch::format::Manifest;
use porepatch::{Store, VersionId};
use serde_json::{json, Value};

fn thousands(n: u64) -> String {
    let s = n.to_string();
    let mut out = String::new();
    for (i, c) in s.chars().enumerate() {
        if i > 0 && (s.len() - i).is_multiple_of(3) {
            out.push(',');
        }
        out.push(c);
    }
    out
}

/// `info` as text: the paper's Table-2 row, then provenance and objects.
pub fn info_text(store: &Store, id: &VersionId, m: &Manifest) -> String {
    let st = &m.stats;
    let g = &m.provenance.generator;
    let mut out = String::new();
    out += &format!("version   {id}\n");
    out += &format!(
        "store     {} ({} objects)\n",
        store.location(),
        store.encoding().as_str()
    );
    out += &format!(
        "dataset   {} {}  created {}\n",
        m.dataset, m.label, m.created
    );
    let parents: Vec<String> = m.parents.iter().map(|p| p.short()).collect();
    out += &format!(
        "parents   {}\n\n",
        if parents.is_empty() {
            "-".into()
        } else {
            parents.join(", ")
        }
    );
    out += &format!(
        "{:<10} {:<22} {:>10} {:>8} {:>12} {:>13} {:>13} {:>12}\n",
        "Version",
        "Generating descriptor",
        "Successful",
        "Failed",
        "Dense points",
        "Total patches",
        "Train patches",
        "Test patches"
    );
    out += &format!(
        "{:<10} {:<22} {:>10} {:>8} {:>12} {:>13} {:>13} {:>12}\n\n",
        m.label,
        g.name,
        thousands(st.subjects_ok),
        thousands(st.subjects_failed),
        thousands(st.dense_points),
        thousands(st.patches_total),
        thousands(st.patches_train),
        thousands(st.patches_test)
    );
    out += &format!(
        "generator {} ({}), weights {}, trained on {}\n",
        g.name,
        g.architecture,
        g.weights_blake3
            .map(|w| w.to_hex())
            .unwrap_or_else(|| "-".into()),
        g.trained_on
            .map(|t| t.to_hex())
            .unwrap_or_else(|| "-".into())
    );
    let p = &m.provenance;
    out += &format!(
        "keypoints {}, anchor threshold {} px, patch {}x{}\n",
        p.keypoint_detector, p.anchor_threshold_px, p.patch_size, p.patch_size
    );
    out += &format!(
        "source    {} ({} subjects)\n",
        p.source.dataset,
        p.source.subjects.len()
    );
    out += &format!("builder   {} {}\n", p.builder.name, p.builder.version);
    let shard_bytes: u64 = m.shards.iter().map(|s| s.raw_size).sum();
    out += &format!("objects   {} shards ({:.1} MiB), tables: subjects {} rows, cameras {}, points {}, pairs {}\n",
        m.shards.len(), shard_bytes as f64 / (1 << 20) as f64,
        m.tables.subjects.rows, m.tables.cameras.rows, m.tables.points.rows, m.tables.pairs.rows);
    out
}

/// `info --json`: the version id, the store and the full manifest.
pub fn info_json(store: &Store, id: &VersionId, m: &Manifest) -> Value {
    json!({
        "version": id.to_hex(),
        "store": { "root": store.location(), "remote": store.is_remote(), "encoding": store.encoding().as_str() },
        "manifest": m,
    })
}

/// One `log` line.
pub fn log_line(id: &VersionId, m: &Manifest, refs: &[String]) -> String {
    let g = &m.provenance.generator;
    let parents: Vec<String> = m.parents.iter().map(|p| p.short()).collect();
    format!(
        "{}  {:<6} {}  generator {} (trained on {})  parents [{}]{}",
        id.short(),
        m.label,
        m.created,
        g.name,
        g.trained_on
            .map(|t| t.short())
            .unwrap_or_else(|| "-".into()),
        parents.join(", "),
        if refs.is_empty() {
            String::new()
        } else {
            format!("  <- {}", refs.join(", "))
        }
    )
}
