//! Geometric negatives: the per-subject k-d tree against brute force (proptest, with duplicate
//! positions and ties), on a real points table, hard negative patches, and input errors.

use porepatch::format::PointRow;
use porepatch::procedural::{write_procedural_version, ProceduralSpec};
use porepatch::rng::SplitMix64;
use porepatch::sample::GeometricNegatives;
use porepatch::{Dataset, Encoding, NoProgress, Store};
use proptest::prelude::*;

fn row(subject: &str, label: u32, xyz: [f64; 3]) -> PointRow {
    PointRow {
        subject: subject.into(),
        point_id: u64::from(label) * 3 + 1,
        label,
        xyz,
        normal: [0.0, 0.0, -1.0],
        rgb: [1, 2, 3],
        n_views: 2,
        anchor_dist_px: 0.0,
    }
}

fn d2(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    let (x, y, z) = (a[0] - b[0], a[1] - b[1], a[2] - b[2]);
    x * x + y * y + z * z
}

/// Same-subject points other than `label`, sorted by (d², label).
fn brute(points: &[PointRow], label: u32) -> Vec<(f64, u32)> {
    let me = points.iter().find(|p| p.label == label).unwrap();
    let mut out: Vec<(f64, u32)> = points
        .iter()
        .filter(|p| p.subject == me.subject && p.label != label)
        .map(|p| (d2(&me.xyz, &p.xyz), p.label))
        .collect();
    out.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    out
}

fn points_strategy() -> impl Strategy<Value = Vec<PointRow>> {
    (1usize..400, any::<u64>(), any::<bool>()).prop_map(|(n, seed, coarse)| {
        let mut rng = SplitMix64::new(seed);
        // Labels: a shuffled, sparse set (not row numbers).
        (0..n)
            .map(|i| {
                let subject = ["a", "b", "c"][rng.below(3) as usize];
                let mut c = || {
                    if coarse {
                        rng.below(5) as f64 * 0.25
                    } else {
                        (rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
                    }
                };
                let xyz = [c(), c(), c() * 0.1];
                row(subject, (i as u32) * 7 + 3, xyz)
            })
            .collect()
    })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(96))]
    #[test]
    fn tree_matches_brute_force(
        points in points_strategy(),
        pick in any::<u64>(),
        radius in 0.0f64..1.5,
        k in 0usize..25,
    ) {
        let geo = GeometricNegatives::new(&points).unwrap();
        prop_assert_eq!(geo.len(), points.len());
        for q in 0..4u64 {
            let label = points[((pick.wrapping_add(q * 977)) % points.len() as u64) as usize].label;
            let all = brute(&points, label);
            let within: Vec<u32> = all
                .iter()
                .filter(|(d, _)| *d <= radius * radius)
                .map(|&(_, l)| l)
                .collect();
            prop_assert_eq!(geo.within(label, radius).unwrap(), within);
            let nearest: Vec<u32> = all.iter().take(k).map(|&(_, l)| l).collect();
            prop_assert_eq!(geo.nearest(label, k).unwrap(), nearest);
        }
    }
}

#[test]
fn exact_boundary_and_duplicates() {
    // Points on a line at integer spacing, two of them at the same place.
    let mut points: Vec<PointRow> = (0..40u32)
        .map(|i| row("s", i, [f64::from(i), 0.0, 0.0]))
        .collect();
    points.push(row("s", 100, [5.0, 0.0, 0.0]));
    points.push(row("t", 200, [5.0, 0.0, 0.0])); // other subject: never returned
    let geo = GeometricNegatives::new(&points).unwrap();
    // Radius exactly 2: d² = 4 ≤ 4 is included.
    assert_eq!(geo.within(5, 2.0).unwrap(), vec![100, 4, 6, 3, 7]);
    assert_eq!(geo.within(100, 0.0).unwrap(), vec![5]);
    assert_eq!(geo.nearest(5, 3).unwrap(), vec![100, 4, 6]);
    assert_eq!(geo.nearest(200, 5).unwrap(), Vec::<u32>::new());
    assert_eq!(geo.subject_of(200), Some("t"));
    let d = geo.within_distances(5, 1.0).unwrap();
    assert_eq!(d, vec![(100, 0.0), (4, 1.0), (6, 1.0)]);
}

#[test]
fn bad_inputs_are_typed_errors() {
    let good = vec![row("s", 1, [0.0; 3]), row("s", 2, [1.0, 0.0, 0.0])];
    let geo = GeometricNegatives::new(&good).unwrap();
    let e = geo.within(9, 1.0).unwrap_err().to_string();
    assert!(e.contains("label = 9"), "{e}");
    assert!(geo.nearest(9, 1).is_err());
    let e = geo.within(1, -1.0).unwrap_err().to_string();
    assert!(e.contains("radius = -1"), "{e}");
    assert!(geo.within(1, f64::NAN).is_err());
    let dup = vec![row("s", 1, [0.0; 3]), row("t", 1, [0.0; 3])];
    let e = GeometricNegatives::new(&dup).unwrap_err().to_string();
    assert!(e.contains("unique"), "{e}");
    let nan = vec![row("s", 1, [0.0, f64::NAN, 0.0])];
    let e = GeometricNegatives::new(&nan).unwrap_err().to_string();
    assert!(e.contains("finite"), "{e}");
}

#[test]
fn real_points_table_and_negative_patches() {
    let dir = tempfile::tempdir().unwrap();
    let store = Store::create(dir.path().join("store"), Encoding::Raw).unwrap();
    let spec = ProceduralSpec {
        subjects: 2,
        labels_per_subject: 300,
        views: 3,
        test_every: 0,
        seed: 4,
    };
    write_procedural_version(&store, &spec, "p", &NoProgress).unwrap();
    let ds = Dataset::open(&store, "p").unwrap();
    let points = ds.points().unwrap();
    assert_eq!(points.len(), 600);
    let geo = GeometricNegatives::new(&points).unwrap();
    // Procedural points lie on a 1e-3 grid, 97 per row, the same grid in every subject.
    let label = 100u32; // subject 0, grid (3, 1): 8 neighbours within 1.5e-3
    let near = geo.within(label, 1.5e-3).unwrap();
    assert_eq!(near.len(), 8, "{near:?}");
    let mut axis_aligned = near[..4].to_vec();
    axis_aligned.sort();
    assert_eq!(
        axis_aligned,
        vec![3, 99, 101, 197],
        "the 4 axis neighbours come first"
    );
    let me = &points[label as usize];
    for &n in &near {
        let p = &points[n as usize];
        assert_eq!(p.subject, me.subject);
        assert!(d2(&p.xyz, &me.xyz) <= 1.5e-3 * 1.5e-3);
    }
    for l in (0..600u32).step_by(37) {
        let want: Vec<u32> = brute(&points, l)
            .into_iter()
            .filter(|(d, _)| *d <= 2.5e-3 * 2.5e-3)
            .map(|(_, x)| x)
            .collect();
        assert_eq!(geo.within(l, 2.5e-3).unwrap(), want, "label {l}");
    }
    let mut rng = SplitMix64::new(1);
    let mut seen = std::collections::BTreeSet::new();
    for _ in 0..200 {
        let patch = geo
            .negative_patch(&ds, label, 1.5e-3, &mut rng)
            .unwrap()
            .expect("label 100 has neighbours");
        let l = ds.label_of(patch as usize).unwrap();
        assert!(near.contains(&l));
        seen.insert(patch);
    }
    assert!(
        seen.len() > 12,
        "random choice covers many patches: {}",
        seen.len()
    );
    let first = ds.patches_of(label).unwrap().start;
    let n = geo
        .negative_for_patch(&ds, first, 1.5e-3, &mut rng)
        .unwrap();
    assert!(near.contains(&ds.label_of(n.unwrap() as usize).unwrap()));
    assert_eq!(
        geo.negative_patch(&ds, label, 1e-4, &mut rng).unwrap(),
        None
    );
}
