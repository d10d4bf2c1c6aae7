//! `porepatch stream-order`: the epoch as each consumer gets it, from a separate process each
//! time: deterministic, the same samples whatever the topology (up to the stated tail), and
//! `--from STATE` prints exactly the rest of the epoch.

use std::collections::{BTreeSet, HashSet};
use std::path::Path;

use crate::common::{fails, ok, procedural_demo, s};

fn demo(dir: &Path) -> std::path::PathBuf {
    procedural_demo(dir, 7, 30, 4)
}

/// (position, index, rank, worker) lines.
fn order(store: &Path, extra: &[&str]) -> Vec<[u64; 4]> {
    let mut args = vec!["stream-order", s(store), "demo"];
    args.extend_from_slice(extra);
    ok(&args)
        .lines()
        .map(|l| {
            let v: Vec<u64> = l.split_whitespace().map(|w| w.parse().unwrap()).collect();
            [v[0], v[1], v[2], v[3]]
        })
        .collect()
}

#[test]
fn the_epoch_is_the_same_in_every_process_and_for_every_topology() {
    let dir = tempfile::tempdir().unwrap();
    let store = demo(dir.path());
    let base = ["--seed", "11", "--epoch", "2", "--block-shards", "2"];
    let one = order(&store, &[&base[..], &["--batch-size", "1"]].concat());
    assert_eq!(one.len(), 7 * 30 * 4, "one consumer, batch 1: every sample");
    assert_eq!(
        one,
        order(&store, &[&base[..], &["--batch-size", "1"]].concat())
    );
    let indices: Vec<u64> = one.iter().map(|l| l[1]).collect();
    assert_eq!(indices.iter().collect::<BTreeSet<_>>().len(), indices.len());
    let other_epoch = order(
        &store,
        &["--seed", "11", "--epoch", "3", "--block-shards", "2"],
    );
    assert_ne!(one, other_epoch);
    for w in ["1", "2", "3", "4", "8"] {
        for k in ["1", "2", "3"] {
            let got = order(
                &store,
                &[
                    &base[..],
                    &["--world-size", w, "--workers", k, "--batch-size", "5"],
                ]
                .concat(),
            );
            let (w, k): (u64, u64) = (w.parse().unwrap(), k.parse().unwrap());
            // A prefix of the same global order, with each line's rank and worker per step 6.
            let per_step = w * 5;
            assert_eq!(got.len() as u64, one.len() as u64 / per_step * per_step);
            for l in &got {
                assert_eq!(
                    l[1], one[l[0] as usize][1],
                    "position {} (W={w}, K={k})",
                    l[0]
                );
                let step = l[0] / per_step;
                assert_eq!(l[2], l[0] % per_step / 5, "rank");
                assert_eq!(l[3], step % k, "worker");
            }
            let distinct: HashSet<u64> = got.iter().map(|l| l[1]).collect();
            assert_eq!(distinct.len(), got.len());
        }
    }
    // Pad: every sample, whatever the topology.
    let padded = order(
        &store,
        &[
            &base[..],
            &["--world-size", "3", "--batch-size", "7", "--tail", "pad"],
        ]
        .concat(),
    );
    let distinct: HashSet<u64> = padded.iter().map(|l| l[1]).collect();
    assert_eq!(distinct.len(), 7 * 30 * 4);
}

#[test]
fn from_a_state_prints_the_rest_and_refuses_other_options() {
    let dir = tempfile::tempdir().unwrap();
    let store = demo(dir.path());
    let topo = ["--world-size", "2", "--workers", "2", "--batch-size", "8"];
    let full = order(
        &store,
        &[&["--seed", "5", "--epoch", "1"][..], &topo[..]].concat(),
    );
    let info: serde_json::Value =
        serde_json::from_str(&ok(&["info", s(&store), "demo", "--json"])).unwrap();
    let version = info["version"].as_str().unwrap().to_string();
    let options = r#"{"seed":5,"partitions":1,"block_shards":4,"chunk":1,"tail":"drop","shuffle":true,"split":null}"#;
    let state = format!(
        r#"{{"format":"porepatch-stream/1","version":"{version}","options":{options},"epoch":1,"samples_seen":48}}"#
    );
    let path = dir.path().join("state.json");
    std::fs::write(&path, &state).unwrap();
    let rest = order(&store, &[&["--from", s(&path)][..], &topo[..]].concat());
    let strip = |v: &[[u64; 4]]| v.iter().map(|l| [l[0], l[1], l[2]]).collect::<Vec<_>>();
    assert_eq!(strip(&rest), strip(&full[48..]));
    // Inline JSON works the same; flags that contradict the state are refused by name.
    assert_eq!(
        rest,
        order(&store, &[&["--from", &state][..], &topo[..]].concat())
    );
    let err = fails(
        2,
        &[
            "stream-order",
            s(&store),
            "demo",
            "--from",
            s(&path),
            "--block-shards",
            "3",
        ],
    );
    assert!(err.contains("block_shards: state 4, stream 3"), "{err}");
    // A state file is read only up to its size limit.
    let big = dir.path().join("big.json");
    std::fs::write(&big, format!("{state}{}", " ".repeat(1 << 20))).unwrap();
    let err = fails(2, &["stream-order", s(&store), "demo", "--from", s(&big)]);
    assert!(err.contains("4096"), "{err}");
    let other = state.replace(&version, &"0".repeat(64));
    let err = fails(2, &["stream-order", s(&store), "demo", "--from", &other]);
    assert!(err.contains("version: state"), "{err}");
}
