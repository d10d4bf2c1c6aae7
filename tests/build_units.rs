//! A build split into units (issue 15): any number of units, run in any order, then the
//! reducer, gives the version a one-process build gives, byte for byte; the reducer names what is
//! missing, reads no shard, and trusts no damaged record or absent shard; the assignment depends
//! on the subject ids only; local-labels shards depend on their subject alone.

use std::path::Path;

use porepatch::build::subjects::{read_subjects, SubjectSpec};
use porepatch::build::units::{assigned, assignment, plan, record_name, result_key, Unit};
use porepatch::build::version::{build_unit, build_version, commit_version, BuildOptions};
use porepatch::format::manifest::{LabelLayout, LOCAL_LABELS};
use porepatch::format::Split;
use porepatch::synth::{generate_workspace, SynthOptions};
use porepatch::{Dataset, Error, NoProgress, RefExpect, Store, VersionId};

const CREATED: &str = "2026-01-02T03:04:05Z";

fn synth(dir: &Path, subjects: usize, seed: u64) -> Vec<SubjectSpec> {
    let options = SynthOptions {
        subjects,
        seed,
        width: 200,
        height: 240,
        dense_points: 700,
        test_every: 2,
        fail_every: 5,
        ..Default::default()
    };
    generate_workspace(dir, &options, &NoProgress).unwrap();
    read_subjects(&dir.join("subjects.toml")).unwrap()
}

fn options() -> BuildOptions {
    BuildOptions {
        pairs: 500,
        pair_seed: 3,
        // Small shards: subjects split into several shards.
        shard_bytes: 300 * 4096,
        created: Some(CREATED.into()),
        ..Default::default()
    }
}

fn single(specs: &[SubjectSpec], dir: &Path) -> VersionId {
    let store = Store::create(dir, porepatch::Encoding::Raw).unwrap();
    build_version(&store, specs, &options(), "v", RefExpect::Any, &NoProgress)
        .unwrap()
        .version
}

fn commit(store: &Store, specs: &[SubjectSpec]) -> porepatch::Result<VersionId> {
    commit_version(store, specs, &options(), "v", RefExpect::Any, &NoProgress).map(|r| r.version)
}

fn run(store: &Store, specs: &[SubjectSpec], unit: Unit) {
    build_unit(store, specs, &options(), unit, &NoProgress).unwrap();
}

#[test]
fn units_in_any_number_and_order_give_the_single_build_id() {
    let dir = tempfile::tempdir().unwrap();
    let specs = synth(&dir.path().join("ws"), 6, 21);
    let want = single(&specs, &dir.path().join("single"));
    let manifest = Store::open(dir.path().join("single"))
        .unwrap()
        .manifest(&want)
        .unwrap();
    assert_eq!(manifest.required_features, vec![LOCAL_LABELS.to_string()]);
    assert_eq!(manifest.format, "porepatch/2.2");
    assert!(
        manifest.stats.subjects_failed >= 1,
        "the test covers a failed subject"
    );
    assert!(manifest.shards.len() > manifest.stats.subjects_ok as usize);
    for (n, order) in [
        (1, vec![0]),
        (2, vec![1, 0]),
        (3, vec![2, 0, 1]),
        (5, vec![3, 1, 4, 0, 2]),
    ] {
        let store =
            Store::create(dir.path().join(format!("n{n}")), porepatch::Encoding::Zstd).unwrap();
        // The subject list in another order: the assignment and the result are the same.
        let mut shuffled = specs.clone();
        shuffled.reverse();
        for &i in &order {
            run(
                &store,
                if i % 2 == 0 { &specs } else { &shuffled },
                Unit::new(i, n).unwrap(),
            );
        }
        assert_eq!(commit(&store, &shuffled).unwrap(), want, "{n} units");
        let report = porepatch::load::verify_store(&store, &NoProgress).unwrap();
        assert!(report.problems.is_empty(), "{:?}", report.problems);
    }
}

#[test]
fn the_reducer_names_missing_subjects_and_distrusts_damage() {
    let dir = tempfile::tempdir().unwrap();
    let specs = synth(&dir.path().join("ws"), 5, 8);
    let want = single(&specs, &dir.path().join("single"));
    let store = Store::create(dir.path().join("units"), porepatch::Encoding::Raw).unwrap();
    let n = 3;
    run(&store, &specs, Unit::new(0, n).unwrap());
    run(&store, &specs, Unit::new(2, n).unwrap());
    let of_unit_1: Vec<String> = assigned(&specs, Unit::new(1, n).unwrap())
        .iter()
        .map(|s| s.id.clone())
        .collect();
    let missing = |e: Error| match e {
        Error::Incomplete { missing, .. } => missing,
        other => panic!("expected Incomplete, got {other}"),
    };
    let m = missing(commit(&store, &specs).unwrap_err());
    assert_eq!(
        m.iter().map(|(id, _)| id.clone()).collect::<Vec<_>>(),
        of_unit_1
    );
    assert!(store.read_ref("v").unwrap().is_none(), "no ref moves");
    let p = plan(
        &store,
        &specs,
        &options().pipeline,
        options().shard_bytes,
        n,
    )
    .unwrap();
    assert_eq!(p.units_to_run, vec![1]);
    run(&store, &specs, Unit::new(1, n).unwrap());
    assert!(plan(
        &store,
        &specs,
        &options().pipeline,
        options().shard_bytes,
        n
    )
    .unwrap()
    .units_to_run
    .is_empty());

    // A damaged record (one flipped byte) is not trusted, and a re-run replaces it.
    let ok_subject = specs
        .iter()
        .find(|s| s.split == Split::Test && s.id != "s004")
        .unwrap();
    let key = result_key(ok_subject, &options().pipeline, options().shard_bytes).unwrap();
    let path = store.root().join("build-cache").join(record_name(&key));
    let mut bytes = std::fs::read(&path).unwrap();
    let middle = bytes.len() / 2;
    bytes[middle] ^= 0x10;
    std::fs::write(&path, &bytes).unwrap();
    let m = missing(commit(&store, &specs).unwrap_err());
    assert_eq!(m.len(), 1);
    assert_eq!(m[0].0, ok_subject.id);
    assert!(m[0].1.contains("damaged"), "{}", m[0].1);
    let unit = assignment(&specs, n)
        .into_iter()
        .find(|(id, _)| *id == ok_subject.id)
        .unwrap()
        .1;
    run(&store, &specs, Unit::new(unit, n).unwrap());
    assert_eq!(commit(&store, &specs).unwrap(), want);

    // A shard removed after its unit ran (as a local gc would before the commit) is noticed.
    let ds = Dataset::open(&store, "v").unwrap();
    let shard = ds.manifest().shards.last().unwrap().clone();
    std::fs::remove_file(store.object_path(&shard.id)).unwrap();
    let m = missing(commit(&store, &specs).unwrap_err());
    assert!(m
        .iter()
        .any(|(id, why)| *id == shard.subject && why.contains("not in the store")));
    let unit = assignment(&specs, n)
        .into_iter()
        .find(|(id, _)| *id == shard.subject)
        .unwrap()
        .1;
    run(&store, &specs, Unit::new(unit, n).unwrap());
    assert_eq!(commit(&store, &specs).unwrap(), want);
}

#[test]
fn a_changed_subject_keeps_every_other_subjects_shards() {
    // Local labels: a shard's bytes depend on its subject alone, so rebuilding with one subject
    // changed (here: dropped) leaves every other subject's shard ids as they were, although
    // the labels after it moved.
    let dir = tempfile::tempdir().unwrap();
    let specs = synth(&dir.path().join("ws"), 4, 5);
    let store = Store::create(dir.path().join("s"), porepatch::Encoding::Raw).unwrap();
    let all = build_version(&store, &specs, &options(), "a", RefExpect::Any, &NoProgress)
        .unwrap()
        .version;
    let without_first: Vec<SubjectSpec> = specs[1..].to_vec();
    let rest = build_version(
        &store,
        &without_first,
        &options(),
        "b",
        RefExpect::Any,
        &NoProgress,
    )
    .unwrap();
    assert_eq!(rest.computed, 0, "every subject's result is reused");
    let a = store.manifest(&all).unwrap();
    let b = store.manifest(&rest.version).unwrap();
    let of = |m: &porepatch::format::Manifest, subject: &str| -> Vec<_> {
        m.shards
            .iter()
            .filter(|s| s.subject == subject)
            .map(|s| (s.id, s.first_label))
            .collect()
    };
    let first = &specs[0].id;
    assert!(!of(&a, first).is_empty(), "the dropped subject had shards");
    for spec in &without_first {
        let (sa, sb) = (of(&a, &spec.id), of(&b, &spec.id));
        assert_eq!(
            sa.iter().map(|s| s.0).collect::<Vec<_>>(),
            sb.iter().map(|s| s.0).collect::<Vec<_>>(),
            "{}",
            spec.id
        );
        if !sa.is_empty() {
            assert!(
                sa[0].1 > sb[0].1,
                "labels moved down, the shard did not change"
            );
        }
    }
    // Both read back with dataset-wide labels equal to the points table's.
    for v in [all, rest.version] {
        let ds = Dataset::open(&store, &v.to_hex()).unwrap();
        assert_eq!(ds.manifest().label_layout(), LabelLayout::Local);
        for i in (0..ds.len()).step_by(97) {
            assert_eq!(ds.meta(i).unwrap().label, ds.label_of(i).unwrap());
        }
    }
}

#[test]
fn the_assignment_is_round_robin_over_sorted_ids() {
    let dir = tempfile::tempdir().unwrap();
    let mut specs = synth(&dir.path().join("ws"), 7, 2);
    specs.reverse();
    let a = assignment(&specs, 3);
    let ids: Vec<&str> = a.iter().map(|(id, _)| id.as_str()).collect();
    assert_eq!(
        ids,
        ["s000", "s001", "s002", "s003", "s004", "s005", "s006"]
    );
    assert_eq!(
        a.iter().map(|(_, u)| *u).collect::<Vec<_>>(),
        [0, 1, 2, 0, 1, 2, 0]
    );
    let mine: Vec<&str> = assigned(&specs, Unit::new(1, 3).unwrap())
        .iter()
        .map(|s| s.id.as_str())
        .collect();
    assert_eq!(mine, ["s001", "s004"]);
    assert!(Unit::new(3, 3).is_err() && Unit::new(0, 0).is_err());
}
