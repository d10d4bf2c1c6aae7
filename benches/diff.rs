//! `diff` of two versions of PorePatch V4's size — 257 subjects, 16 cameras each, 1.1 M points,
//! 9.9 M patches — made of metadata alone (tables and manifests; the shard objects are never
//! written, so a diff that read one would fail): B is A with every subject's reconstruction
//! moved by a similarity and its points jittered, so every subject is matched geometrically
//! (Umeyama + mutual nearest neighbours over all 1.1 M points). Against a baseline in the same
//! run: opening both versions and decoding their points and cameras tables (what any diff must
//! read). `POREPATCH_BENCH_SUBJECTS` scales it (default 257; 16 when run as a test). After
//! criterion's groups it prints the medians of 3 alternated runs of each and diff/read_tables.
//!
//! ```text
//! cargo bench --bench diff
//! ```

use std::hint::black_box;
use std::time::{Duration, Instant};

use criterion::{criterion_group, criterion_main, Criterion};
use nalgebra::{UnitQuaternion, Vector3};

use porepatch::diff::{camera_rotation, diff, DiffOptions};
use porepatch::format::manifest::{ShardRef, TableRef};
use porepatch::format::shard::shard_size;
use porepatch::format::tables::{encode_cameras, encode_pairs, encode_points, encode_subjects};
use porepatch::format::{
    CameraRow, Manifest, ObjectId, ObjectKind, PairRow, PointRow, Split, SubjectRow, SubjectStatus,
    TableKind,
};
use porepatch::procedural::{write_procedural_version, ProceduralSpec};
use porepatch::rng::SplitMix64;
use porepatch::{Dataset, Encoding, NoProgress, RefExpect, Store};

const CAMERAS: u32 = 16;
const POINTS: u32 = 4300;
const VIEWS: u32 = 9;

fn subjects_wanted() -> usize {
    let test_mode = !std::env::args().any(|a| a == "--bench");
    std::env::var("POREPATCH_BENCH_SUBJECTS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(if test_mode { 16 } else { 257 })
}

/// Cameras on a ring around the origin, looking at it (PINHOLE).
fn cameras(subject: &str) -> Vec<CameraRow> {
    (0..CAMERAS)
        .map(|i| {
            let a = f64::from(i) / f64::from(CAMERAS) * 2.4 - 1.2;
            // Camera at (3 sin a, 0, 3 cos a) looking at the origin: R rotates by −a about y.
            let r = UnitQuaternion::from_euler_angles(0.0, -a, 0.0);
            let centre = Vector3::new(3.0 * a.sin(), 0.0, -3.0 * a.cos());
            let t = -(r * centre);
            CameraRow {
                subject: subject.into(),
                image_id: i + 1,
                name: format!("cam_{:02}.png", i + 1),
                model_id: 1,
                model_name: "PINHOLE".into(),
                width: 2200,
                height: 3208,
                params: vec![7000.0, 7000.0, 1100.0, 1604.0],
                qvec: [r.w, r.i, r.j, r.k],
                tvec: [t.x, t.y, t.z],
            }
        })
        .collect()
}

fn points(subject: &str, first_label: u32, rng: &mut SplitMix64) -> Vec<PointRow> {
    let side = (f64::from(POINTS)).sqrt().ceil() as u32;
    (0..POINTS)
        .map(|k| {
            let (u, v) = (f64::from(k % side), f64::from(k / side));
            let jitter = (rng.next_u64() % 1000) as f64 * 1e-7;
            let (x, y) = (u * 2e-4 - 6e-3 + jitter, v * 2e-4 - 6e-3);
            PointRow {
                subject: subject.into(),
                point_id: u64::from(k) * 3 + 1,
                label: first_label + k,
                xyz: [x, y, 0.2 * (x * x + y * y).sqrt()],
                normal: [0.0, 0.0, -1.0],
                rgb: [200, 150, 130],
                n_views: VIEWS,
                anchor_dist_px: 1.0,
            }
        })
        .collect()
}

fn put_table(store: &Store, kind: TableKind, bytes: Vec<u8>, rows: usize) -> TableRef {
    let obj = store.put(ObjectKind::Table(kind), &bytes).expect("table");
    TableRef {
        id: obj.id,
        kind: obj.kind,
        raw_size: obj.raw_size,
        rows: rows as u64,
    }
}

/// Stores the cameras and points tables of `m`.
fn put_geometry(store: &Store, m: &mut Manifest, cams: &[CameraRow], pts: &[PointRow]) {
    m.tables.cameras = put_table(
        store,
        TableKind::Cameras,
        encode_cameras(cams).expect("cameras"),
        cams.len(),
    );
    m.tables.points = put_table(
        store,
        TableKind::Points,
        encode_points(pts).expect("points"),
        pts.len(),
    );
}

/// Version A (tables, manifest, ref "a"), shards declared but never written.
fn version_a(store: &Store, template: &Manifest, n: usize) -> (Vec<CameraRow>, Vec<PointRow>) {
    let mut rng = SplitMix64::new(4);
    let (mut subjects, mut cams, mut pts, mut shards) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let mut stats = template.stats.clone();
    stats.patches_train = 0;
    stats.patches_test = 0;
    stats.patches_holdout = 0;
    for s in 0..n {
        let id = format!("s{s:03}");
        let split = if s % 5 == 4 {
            Split::Test
        } else {
            Split::Train
        };
        let first = (s as u32) * POINTS;
        let rows = u64::from(POINTS * VIEWS);
        subjects.push(SubjectRow {
            id: id.clone(),
            status: SubjectStatus::Ok,
            reason: None,
            split,
            n_images: CAMERAS,
            n_points: POINTS,
            n_patches: rows,
        });
        cams.extend(cameras(&id));
        pts.extend(points(&id, first, &mut rng));
        shards.push(ShardRef {
            id: ObjectId::of(format!("never written: {id}").as_bytes()),
            kind: ObjectKind::Shard,
            raw_size: shard_size(rows).expect("shard size"),
            subject: id,
            rows,
            first_label: u64::from(first),
            labels: u64::from(POINTS),
        });
        match split {
            Split::Test => stats.patches_test += rows,
            _ => stats.patches_train += rows,
        }
    }
    // Pairs over the test subjects: a match (two views of a point) then a non-match.
    let test: Vec<u32> = (0..n as u32).filter(|s| s % 5 == 4).collect();
    let pairs: Vec<PairRow> = (0..100_000u32)
        .filter(|_| !test.is_empty())
        .map(|i| {
            let s = test[(i as usize / 2) % test.len()];
            let point = (i * 7919) % POINTS;
            let patch_a = (s * POINTS + point) * VIEWS;
            if i % 2 == 0 {
                PairRow {
                    patch_a,
                    patch_b: patch_a + 1 + i % (VIEWS - 1),
                    is_match: true,
                }
            } else {
                // Another point of the same subject: 1 + i % 50 points on, wrapping.
                let other = (point + 1 + i % 50) % POINTS;
                PairRow {
                    patch_a,
                    patch_b: (s * POINTS + other) * VIEWS,
                    is_match: false,
                }
            }
        })
        .collect();
    stats.subjects_ok = n as u64;
    stats.subjects_failed = 0;
    stats.dense_points = pts.len() as u64;
    stats.patches_total = stats.patches_train + stats.patches_test;
    let mut m = template.clone();
    m.label = "a".into();
    m.parents = Vec::new();
    m.tables.subjects = put_table(
        store,
        TableKind::Subjects,
        encode_subjects(&subjects).expect("subjects"),
        subjects.len(),
    );
    put_geometry(store, &mut m, &cams, &pts);
    m.tables.pairs = put_table(
        store,
        TableKind::Pairs,
        encode_pairs(TableKind::Pairs, &pairs).expect("pairs"),
        pairs.len(),
    );
    m.tables.pairs_hard = None;
    m.pair_source = porepatch::format::manifest::PairProvenance::Explicit;
    m.shards = shards;
    m.stats = stats;
    let id = store.put_manifest(&m).expect("manifest a");
    store.set_ref("a", &id, RefExpect::Any).expect("ref a");
    (cams, pts)
}

/// Version B: A's reconstruction moved by a similarity, points jittered by ~1 % of their spacing.
fn version_b(store: &Store, mut cams: Vec<CameraRow>, mut pts: Vec<PointRow>) {
    let a = Dataset::open(store, "a").expect("open a");
    let (s, r, t) = (
        1.3,
        UnitQuaternion::from_euler_angles(0.2, 0.5, -0.4),
        Vector3::new(0.1, -0.3, 2.0),
    );
    let rm = r.to_rotation_matrix().into_inner();
    for c in &mut cams {
        let r2 = camera_rotation(c) * rm.transpose();
        let t2 = s * Vector3::from(c.tvec) - r2 * t;
        let q = UnitQuaternion::from_matrix(&r2);
        c.qvec = [q.w, q.i, q.j, q.k];
        c.tvec = [t2.x, t2.y, t2.z];
    }
    let mut rng = SplitMix64::new(8);
    for p in &mut pts {
        let jitter = (rng.next_u64() % 1000) as f64 * 2e-9;
        let x = s * (rm * (Vector3::from(p.xyz) + Vector3::new(jitter, 0.0, 0.0))) + t;
        p.xyz = [x.x, x.y, x.z];
    }
    let mut m = a.manifest().clone();
    m.label = "b".into();
    m.parents = vec![a.id()];
    put_geometry(store, &mut m, &cams, &pts);
    let id = store.put_manifest(&m).expect("manifest b");
    store.set_ref("b", &id, RefExpect::Any).expect("ref b");
}

fn bench(c: &mut Criterion) {
    let dir = tempfile::tempdir().expect("tempdir");
    let store = Store::create(dir.path(), Encoding::Raw).expect("store");
    let spec = ProceduralSpec {
        subjects: 1,
        labels_per_subject: 4,
        views: 2,
        test_every: 0,
        seed: 1,
    };
    write_procedural_version(&store, &spec, "template", &NoProgress).expect("template");
    let template = store
        .manifest(&store.resolve("template").expect("ref"))
        .expect("manifest");
    let n = subjects_wanted();
    let made = Instant::now();
    let (cams, pts) = version_a(&store, &template, n);
    version_b(&store, cams, pts);
    eprintln!(
        "{n} subjects, {} points: versions made in {:.1} s",
        n as u32 * POINTS,
        made.elapsed().as_secs_f64()
    );
    let open = || {
        (
            Dataset::open(&store, "a").expect("a"),
            Dataset::open(&store, "b").expect("b"),
        )
    };
    let mut g = c.benchmark_group("diff_v4");
    g.sample_size(10)
        .warm_up_time(Duration::from_millis(500))
        .measurement_time(Duration::from_secs(45));
    g.bench_function("read_tables", |bch| {
        bch.iter(|| {
            let (a, b) = open();
            black_box((
                a.points().expect("pa").len(),
                b.points().expect("pb").len(),
                a.cameras().expect("ca").len(),
                b.cameras().expect("cb").len(),
            ))
        })
    });
    g.bench_function("diff", |bch| {
        bch.iter(|| {
            let (a, b) = open();
            let d = diff(&a, &b, &DiffOptions::default(), &NoProgress).expect("diff");
            assert_eq!(d.points.methods.get("geometric"), Some(&(n as u64)));
            assert_eq!(d.reads.shards_a + d.reads.shards_b, 0);
            black_box(d.points.persisted)
        })
    });
    g.finish();
    // Alternated runs: a ratio that a shared machine's drift does not bias.
    let (mut read, mut full) = (Vec::new(), Vec::new());
    let mut last = None;
    for _ in 0..3 {
        let t = Instant::now();
        let (a, b) = open();
        black_box((
            a.points().expect("pa"),
            b.points().expect("pb"),
            a.cameras().expect("ca"),
            b.cameras().expect("cb"),
        ));
        read.push(t.elapsed().as_secs_f64());
        let t = Instant::now();
        let (a, b) = open();
        last = Some(diff(&a, &b, &DiffOptions::default(), &NoProgress).expect("diff"));
        full.push(t.elapsed().as_secs_f64());
    }
    let median = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let (r, d) = (median(&mut read), median(&mut full));
    eprintln!(
        "alternated medians: read_tables {r:.2} s, diff {d:.2} s: diff/read_tables {:.2}",
        d / r
    );
    let d = last.expect("ran");
    eprintln!(
        "persisted {} of {} points; new {}, lost {}; moved median {:.3e}; pairs valid {} of {}",
        d.points.persisted,
        d.points.persisted + d.points.lost,
        d.points.new,
        d.points.lost,
        d.points.displacement.median,
        d.pairs.valid,
        d.pairs.total
    );
}

criterion_group!(benches, bench);
criterion_main!(benches);
