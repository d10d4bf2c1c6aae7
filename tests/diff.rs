//! `porepatch::diff` end to end on synthetic reconstructions: a version against itself, a mined
//! derivative, a rebuild after one subject's images changed (only it is read), a rebuild with
//! another anchor threshold (persistence by point id, checked independently), a rigidly moved
//! copy of the reconstructions (matched back geometrically), and the push cost against a real
//! dry-run push.

use std::collections::BTreeSet;
use std::path::Path;

use nalgebra::{UnitQuaternion, Vector3};
use porepatch::build::subjects::read_subjects;
use porepatch::build::version::{build_version, BuildOptions};
use porepatch::diff::{diff, DiffOptions, Relation, VersionDiff};
use porepatch::eval::{derive_with_hard_pairs, DeriveOptions};
use porepatch::format::tables::{encode_cameras, encode_points};
use porepatch::format::{ObjectKind, PairRow, TableKind};
use porepatch::store::transfer::{transfer, TransferOptions};
use porepatch::synth::{generate_workspace, SynthOptions};
use porepatch::{Dataset, Encoding, NoProgress, RefExpect, Store, VersionId};

const CREATED: &str = "2026-01-02T03:04:05Z";

fn synth(dir: &Path) {
    let options = SynthOptions {
        subjects: 3,
        seed: 21,
        width: 320,
        height: 400,
        dense_points: 2500,
        test_every: 2,
        ..Default::default()
    };
    generate_workspace(dir, &options, &NoProgress).unwrap();
}

fn build(ws: &Path, store: &Store, name: &str, anchor_px: Option<f64>) -> Dataset {
    let specs = read_subjects(&ws.join("subjects.toml")).unwrap();
    let mut options = BuildOptions {
        pairs: 1500,
        pair_seed: 5,
        created: Some(CREATED.into()),
        ..Default::default()
    };
    if let Some(px) = anchor_px {
        options.pipeline.anchor_threshold_px = px;
    }
    build_version(store, &specs, &options, name, RefExpect::Any, &NoProgress).unwrap();
    Dataset::open(store, name).unwrap()
}

fn run(a: &Dataset, b: &Dataset, options: &DiffOptions) -> VersionDiff {
    diff(a, b, options, &NoProgress).unwrap()
}

/// Shards mapped per subject: which subjects were read.
fn read_subjects_of(ds: &Dataset) -> BTreeSet<String> {
    let shards = &ds.manifest().shards;
    (0..ds.num_shards())
        .filter(|&s| ds.is_mapped(s))
        .map(|s| shards[s].subject.clone())
        .collect()
}

struct Fixture {
    _dir: tempfile::TempDir,
    ws: std::path::PathBuf,
    store: Store,
}

fn fixture() -> Fixture {
    let dir = tempfile::tempdir().unwrap();
    let ws = dir.path().join("ws");
    synth(&ws);
    let store = Store::create(dir.path().join("store"), Encoding::Raw).unwrap();
    Fixture {
        _dir: dir,
        ws,
        store,
    }
}

#[test]
fn a_version_against_itself_is_empty_and_a_mined_one_differs_only_in_hard_pairs() {
    let f = fixture();
    let v1 = build(&f.ws, &f.store, "v1", None);
    let same = run(
        &v1,
        &Dataset::open(&f.store, "v1").unwrap(),
        &DiffOptions::default(),
    );
    assert!(same.is_empty(), "{}", same.to_text());
    assert_eq!(same.lineage.relation, Relation::Same);
    assert_eq!(same.subjects.identical.len(), 3);
    assert_eq!((same.reads.shards_a, same.reads.shards_b), (0, 0));
    assert_eq!((same.objects.push.objects, same.objects.push.bytes), (0, 0));
    assert_eq!(same.pairs.valid, same.pairs.total);
    assert!(same.counts.table2.iter().all(|r| r.delta == 0));

    // Hard pairs are canonical (SPEC.md §4.5): a < b, sorted, unique.
    let mut pairs: Vec<PairRow> = v1.pairs().unwrap()[..100]
        .iter()
        .map(|p| PairRow {
            patch_a: p.patch_a.min(p.patch_b),
            patch_b: p.patch_a.max(p.patch_b),
            is_match: p.is_match,
        })
        .collect();
    pairs.sort_by_key(|p| (p.patch_a, p.patch_b));
    pairs.dedup_by_key(|p| (p.patch_a, p.patch_b));
    let mined = derive_with_hard_pairs(&f.store, &v1, &pairs, &DeriveOptions::default()).unwrap();
    f.store
        .set_ref("v1-hard", &mined, RefExpect::Absent)
        .unwrap();
    let hard = Dataset::open(&f.store, "v1-hard").unwrap();
    let d = run(&v1, &hard, &DiffOptions::default());
    assert_eq!(d.lineage.relation, Relation::AAncestorOfB);
    assert_eq!(
        d.lineage.path,
        [mined.to_hex(), v1.id().to_hex()],
        "descendant first"
    );
    assert_eq!(d.subjects.identical.len(), 3);
    assert!(d.subjects.changed.is_empty() && d.subjects.added.is_empty());
    let only_b: Vec<(&str, u64)> = d
        .objects
        .by_kind
        .iter()
        .filter(|(_, k)| k.only_b > 0)
        .map(|(n, k)| (n.as_str(), k.only_b))
        .collect();
    assert_eq!(only_b, [("manifest", 1), ("table:pairs_hard", 1)]);
    assert_eq!(d.objects.only_a(), 1, "A's manifest");
    let shared: u64 = d.objects.by_kind.values().map(|k| k.shared).sum();
    assert_eq!(shared as usize, v1.manifest().objects().len());
    // What a push of B sends to a store holding A: the transfer's own dry run.
    let published = Store::create("memory://diff-push", Encoding::Raw).unwrap();
    transfer(
        &f.store,
        &published,
        &["v1".into()],
        &TransferOptions::default(),
        &NoProgress,
    )
    .unwrap();
    let dry = transfer(
        &f.store,
        &published,
        &["v1-hard".into()],
        &TransferOptions::default().dry_run(true),
        &NoProgress,
    )
    .unwrap();
    assert_eq!(
        (d.objects.push.objects, d.objects.push.bytes),
        (dry.objects_sent, dry.bytes_sent)
    );
    assert_eq!(d.objects.push.objects, 2);
    assert_eq!(d.reads.shards_a + d.reads.shards_b, 0, "metadata only");
}

#[test]
fn changing_one_subjects_images_changes_only_that_subject_and_reads_only_it() {
    let f = fixture();
    let v1 = build(&f.ws, &f.store, "v1", None);
    let specs = read_subjects(&f.ws.join("subjects.toml")).unwrap();
    let victim = specs[1].id.clone();
    let images = f.ws.join(&specs[1].workspace).join("images");
    for entry in std::fs::read_dir(&images).unwrap() {
        let path = entry.unwrap().path();
        let mut img = image::open(&path).unwrap().to_luma8();
        for p in img.pixels_mut() {
            p.0[0] = p.0[0].saturating_add(12);
        }
        img.save(&path).unwrap();
    }
    let v2 = build(&f.ws, &f.store, "v2", None);
    let d = run(&v1, &v2, &DiffOptions::default().pixels(true));
    let changed: Vec<&str> = d.subjects.changed.iter().map(|c| c.id.as_str()).collect();
    assert_eq!(changed, [victim.as_str()], "{}", d.to_text());
    assert_eq!(d.subjects.identical.len(), 2);
    let c = &d.subjects.changed[0];
    assert!(c.changes.contains(&"shards".to_string()), "{:?}", c.changes);
    assert_eq!(
        c.points.as_ref().unwrap().method,
        "point_id",
        "the same reconstruction"
    );
    let mad = c.patches.as_ref().unwrap().mean_abs_diff.unwrap();
    assert!(mad.count > 0 && mad.median > 5.0, "{mad:?}");
    // Only the changed subject's shards were read, on both sides.
    let want = BTreeSet::from([victim.clone()]);
    assert_eq!(read_subjects_of(&v1), want);
    assert_eq!(read_subjects_of(&v2), want);
    assert_eq!(
        d.reads.shards_a,
        v1.manifest()
            .shards
            .iter()
            .filter(|s| s.subject == victim)
            .count() as u64
    );
}

#[test]
fn another_anchor_threshold_persists_points_by_id_as_counted_independently() {
    let f = fixture();
    let v1 = build(&f.ws, &f.store, "v1", None);
    let v3 = build(&f.ws, &f.store, "v3", Some(2.0));
    let d = run(&v1, &v3, &DiffOptions::default());
    let change = d
        .lineage
        .options
        .iter()
        .find(|c| c.path == "provenance.anchor_threshold_px")
        .expect("the threshold is an option change");
    assert_eq!(change.b, Some(serde_json::json!(2.0)));
    let (pa, pb) = (v1.points().unwrap(), v3.points().unwrap());
    let mut total = (0, 0, 0);
    for c in &d.subjects.changed {
        let ids = |rows: &[porepatch::format::PointRow]| -> BTreeSet<u64> {
            rows.iter()
                .filter(|p| p.subject == c.id)
                .map(|p| p.point_id)
                .collect()
        };
        let (a, b) = (ids(&pa), ids(&pb));
        let p = c.points.as_ref().unwrap();
        assert_eq!(p.method, "point_id");
        let want = (
            a.intersection(&b).count() as u64,
            b.difference(&a).count() as u64,
            a.difference(&b).count() as u64,
        );
        assert_eq!((p.persisted, p.new, p.lost), want, "{}", c.id);
        assert_eq!(p.displacement.max, 0.0, "the same dense points");
        let patches = c.patches.as_ref().unwrap();
        assert!(patches.compared > 0);
        assert!(
            patches.centre_displacement_px.max < 1e-3,
            "{:?}",
            patches.centre_displacement_px
        );
        total = (total.0 + want.0, total.1 + want.1, total.2 + want.2);
    }
    assert!(total.2 > 0, "a tighter threshold keeps fewer points");
    assert_eq!((d.points.persisted, d.points.new, d.points.lost), total);
    assert_eq!(d.pairs.lost_subject, 0);
    assert_eq!(
        d.pairs.total,
        d.pairs.valid + d.pairs.lost_point + d.pairs.lost_view + d.pairs.changed_match
    );
}

/// A copy of `ds` with every subject's cameras and points moved by `x ↦ s·R·x + t` (the
/// images, hence the shards, unchanged: projections are invariant).
fn moved_copy(
    store: &Store,
    ds: &Dataset,
    s: f64,
    r: UnitQuaternion<f64>,
    t: Vector3<f64>,
) -> VersionId {
    let rm = r.to_rotation_matrix().into_inner();
    let mut cameras = ds.cameras().unwrap();
    for c in &mut cameras {
        let rc = porepatch::diff::camera_rotation(c);
        let r2 = rc * rm.transpose();
        let t2 = s * Vector3::from(c.tvec) - r2 * t;
        let q = UnitQuaternion::from_matrix(&r2);
        c.qvec = [q.w, q.i, q.j, q.k];
        c.tvec = [t2.x, t2.y, t2.z];
    }
    let mut points = ds.points().unwrap();
    for p in &mut points {
        let x = s * (rm * Vector3::from(p.xyz)) + t;
        p.xyz = [x.x, x.y, x.z];
    }
    let mut m = ds.manifest().clone();
    for (kind, bytes) in [
        (TableKind::Cameras, encode_cameras(&cameras).unwrap()),
        (TableKind::Points, encode_points(&points).unwrap()),
    ] {
        let obj = store.put(ObjectKind::Table(kind), &bytes).unwrap();
        let table = match kind {
            TableKind::Cameras => &mut m.tables.cameras,
            _ => &mut m.tables.points,
        };
        table.id = obj.id;
        table.raw_size = obj.raw_size;
    }
    m.parents = vec![ds.id()];
    store.put_manifest(&m).unwrap()
}

#[test]
fn a_rigidly_moved_copy_is_matched_back_geometrically() {
    let f = fixture();
    let v1 = build(&f.ws, &f.store, "v1", None);
    let r = UnitQuaternion::from_euler_angles(0.4, -0.2, 1.3);
    let id = moved_copy(&f.store, &v1, 1.7, r, Vector3::new(3.0, -1.0, 0.5));
    f.store.set_ref("moved", &id, RefExpect::Absent).unwrap();
    let moved = Dataset::open(&f.store, "moved").unwrap();
    let d = run(&v1, &moved, &DiffOptions::default());
    assert_eq!(d.subjects.changed.len(), 3);
    for c in &d.subjects.changed {
        assert_eq!(c.changes, ["cameras", "points"]);
        let p = c.points.as_ref().unwrap();
        assert_eq!(p.method, "geometric");
        assert_eq!(
            (p.new, p.lost),
            (0, 0),
            "{}: every point matched back",
            c.id
        );
        let tr = p.transform.as_ref().unwrap();
        assert!(
            (tr.scale - 1.0 / 1.7).abs() < 1e-9 && tr.rms_residual < 1e-9,
            "{tr:?}"
        );
        assert!(p.displacement.max < 1e-9 && p.displacement_px.max < 1e-6);
        assert!(c.patches.as_ref().unwrap().identical_shards);
    }
    assert_eq!(d.points.methods.get("geometric"), Some(&3));
    assert_eq!(
        d.reads.shards_a + d.reads.shards_b,
        0,
        "the same shard objects are not read"
    );
    assert_eq!(d.pairs.valid, d.pairs.total);
    let md = d.to_markdown();
    assert!(
        md.contains("| Total patches |") && md.contains("| `"),
        "{md}"
    );
}
