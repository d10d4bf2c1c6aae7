//! UBC PhotoTour export and import: the layout's bytes, its agreement with the version, and
//! export → import → export byte identity (from the pairs table, sampled, and verbatim segments).

use std::collections::BTreeMap;
use std::fs;
use std::path::Path;

use porepatch::convert::ubc::bmp::{decode_sheet, encode_sheet, SHEET_BYTES};
use porepatch::convert::ubc::{
    export_ubc, import_ubc, ExportOptions, ImportOptions, PairOrigin, IMPORT_BUILDER,
};
use porepatch::format::{Split, PATCH_BYTES};
use porepatch::procedural::{write_procedural_version, ProceduralSpec};
use porepatch::{Dataset, Encoding, NoProgress, Store};

const CREATED: &str = "2024-05-06T07:08:09Z";

/// 4 subjects × 40 points × 3 views = 480 patches (2 sheets), test subject s003, 1200 pairs.
fn procedural(dir: &Path) -> Store {
    let store = Store::create(dir, Encoding::Raw).unwrap();
    let spec = ProceduralSpec {
        subjects: 4,
        labels_per_subject: 40,
        views: 3,
        test_every: 4,
        seed: 9,
    };
    write_procedural_version(&store, &spec, "v", &NoProgress).unwrap();
    store
}

fn import_options() -> ImportOptions {
    ImportOptions {
        created: Some(CREATED.into()),
        ..Default::default()
    }
}

/// Every file of a directory, by name.
fn files(dir: &Path) -> BTreeMap<String, Vec<u8>> {
    fs::read_dir(dir)
        .unwrap()
        .map(|e| {
            let e = e.unwrap();
            (
                e.file_name().into_string().unwrap(),
                fs::read(e.path()).unwrap(),
            )
        })
        .collect()
}

fn lines(bytes: &[u8]) -> Vec<Vec<String>> {
    std::str::from_utf8(bytes)
        .unwrap()
        .lines()
        .map(|l| l.split(' ').map(str::to_string).collect())
        .collect()
}

fn sizes(v: &[usize]) -> ExportOptions {
    ExportOptions {
        pair_sizes: Some(v.to_vec()),
        ..Default::default()
    }
}

#[test]
fn export_matches_the_version() {
    let tmp = tempfile::tempdir().unwrap();
    let store = procedural(&tmp.path().join("store"));
    let ds = Dataset::open(&store, "v").unwrap();
    let out = tmp.path().join("ubc").join("liberty");
    let report = export_ubc(&ds, &out, &sizes(&[100, 1000]), &NoProgress).unwrap();
    assert_eq!(
        (report.patches, report.points, report.sheets),
        (480, 160, 2)
    );
    assert!(report.m50.iter().all(|f| f.origin == PairOrigin::Table));
    let f = files(&out);
    let names: Vec<&str> = f.keys().map(String::as_str).collect();
    assert_eq!(
        names,
        [
            "info.txt",
            "interest.txt",
            "m50_1000_1000_0.txt",
            "m50_100_100_0.txt",
            "patches0000.bmp",
            "patches0001.bmp"
        ]
    );
    // Sheets: exact size, cells = patches in dataset order, padding black.
    let mut cells = Vec::new();
    for s in ["patches0000.bmp", "patches0001.bmp"] {
        assert_eq!(f[s].len(), SHEET_BYTES);
        assert_eq!(SHEET_BYTES, 1_049_654);
        cells.extend(decode_sheet(Path::new(s), &f[s]).unwrap());
    }
    for i in 0..480 {
        assert_eq!(
            &cells[i * PATCH_BYTES..(i + 1) * PATCH_BYTES],
            ds.patch(i).unwrap()
        );
    }
    assert!(cells[480 * PATCH_BYTES..].iter().all(|&v| v == 0));
    // info: dense labels, grouped; interest: image id and centre of each patch.
    let info = lines(&f["info.txt"]);
    let interest = lines(&f["interest.txt"]);
    assert_eq!((info.len(), interest.len()), (480, 480));
    for i in 0..480 {
        assert_eq!(info[i], [ds.label_of(i).unwrap().to_string(), "0".into()]);
        let m = ds.meta(i).unwrap();
        assert_eq!(interest[i][0], m.image_id.to_string());
        assert_eq!(interest[i][1].parse::<f32>().unwrap(), m.x);
        assert_eq!(interest[i][2].parse::<f32>().unwrap(), m.y);
        assert_eq!(interest[i][3..], ["0", "1"]);
    }
    // m50 from the pairs table: the first n pairs (the table alternates match / non-match).
    let table = ds.pairs().unwrap();
    for (name, n) in [("m50_100_100_0.txt", 100), ("m50_1000_1000_0.txt", 1000)] {
        let m = lines(&f[name]);
        assert_eq!(m.len(), n);
        for (row, p) in m.iter().zip(&table) {
            let a = p.patch_a as usize;
            let b = p.patch_b as usize;
            let want = [
                a.to_string(),
                ds.label_of(a).unwrap().to_string(),
                "0".into(),
                b.to_string(),
                ds.label_of(b).unwrap().to_string(),
                "0".into(),
            ];
            assert_eq!(row[..], want[..]);
            assert_eq!(row[1] == row[4], p.is_match);
        }
    }
}

#[test]
fn round_trip_is_byte_identical() {
    let tmp = tempfile::tempdir().unwrap();
    let store = procedural(&tmp.path().join("store"));
    let ds = Dataset::open(&store, "v").unwrap();
    // Default size 100,000 > 1200 table pairs: sampled. Then several sizes from the table.
    for (k, options) in [ExportOptions::default(), sizes(&[10, 200, 1000])]
        .iter()
        .enumerate()
    {
        let a = tmp.path().join(format!("a{k}/liberty"));
        let r = export_ubc(&ds, &a, options, &NoProgress).unwrap();
        let expect = if k == 0 {
            PairOrigin::Sampled
        } else {
            PairOrigin::Table
        };
        assert!(r.m50.iter().all(|f| f.origin == expect), "{r:?}");
        let store2 = Store::create(tmp.path().join(format!("s{k}")), Encoding::Raw).unwrap();
        let imported = import_ubc(&a, &store2, "liberty", &import_options(), &NoProgress).unwrap();
        assert!(imported.nested);
        let ds2 = Dataset::open(&store2, "liberty").unwrap();
        assert_eq!(ds2.len(), ds.len());
        assert_eq!(ds2.num_labels(), ds.num_labels());
        for i in [0, 1, 2, 200, 479] {
            assert_eq!(ds2.patch(i).unwrap(), ds.patch(i).unwrap());
            assert_eq!(ds2.label_of(i).unwrap(), ds.label_of(i).unwrap());
            let (m1, m2) = (ds.meta(i).unwrap(), ds2.meta(i).unwrap());
            assert_eq!((m1.image_id, m1.x, m1.y), (m2.image_id, m2.x, m2.y));
        }
        let sub = &ds2.subjects()[0];
        assert_eq!((sub.id.as_str(), sub.split), ("liberty", Split::Test));
        let m = ds2.manifest();
        assert_eq!(m.provenance.source.dataset, "UBC PhotoTour/liberty");
        assert_eq!(m.provenance.builder.name, IMPORT_BUILDER);
        assert!(ds2.cameras().unwrap().is_empty());
        // Re-export with default options: the recorded sizes, byte for byte.
        let b = tmp.path().join(format!("b{k}/liberty"));
        export_ubc(&ds2, &b, &ExportOptions::default(), &NoProgress).unwrap();
        assert_eq!(files(&a), files(&b), "export {k}");
        // Importing again gives the same version id (deterministic import).
        let again = import_ubc(&b, &store2, "again", &import_options(), &NoProgress).unwrap();
        assert_eq!(again.version, imported.version);
    }
}

#[test]
fn split_export_remaps_pairs() {
    let tmp = tempfile::tempdir().unwrap();
    let store = procedural(&tmp.path().join("store"));
    let ds = Dataset::open(&store, "v").unwrap();
    let view = ds.test();
    let out = tmp.path().join("test");
    let options = ExportOptions {
        split: Some(Split::Test),
        ..sizes(&[400])
    };
    let r = export_ubc(&ds, &out, &options, &NoProgress).unwrap();
    assert_eq!((r.patches, r.points, r.sheets), (120, 40, 1));
    assert_eq!(r.m50[0].origin, PairOrigin::Table);
    let m = lines(&fs::read(out.join("m50_400_400_0.txt")).unwrap());
    let table = ds.pairs().unwrap();
    for (row, p) in m.iter().zip(&table) {
        let a: usize = row[0].parse().unwrap();
        let b: usize = row[3].parse().unwrap();
        assert_eq!(view.global(a).unwrap(), p.patch_a);
        assert_eq!(view.global(b).unwrap(), p.patch_b);
        let first_label = ds.label_of(view.global(0).unwrap() as usize).unwrap();
        assert_eq!(
            row[1],
            (ds.label_of(p.patch_a as usize).unwrap() - first_label).to_string()
        );
    }
    // The train split holds none of the table's pairs: sampled, half matching, valid ids.
    let out = tmp.path().join("train");
    let options = ExportOptions {
        split: Some(Split::Train),
        ..sizes(&[501])
    };
    let r = export_ubc(&ds, &out, &options, &NoProgress).unwrap();
    assert_eq!(r.m50[0].origin, PairOrigin::Sampled);
    let info = lines(&fs::read(out.join("info.txt")).unwrap());
    let m = lines(&fs::read(out.join("m50_501_501_0.txt")).unwrap());
    assert_eq!(m.len(), 501);
    assert_eq!(m.iter().filter(|r| r[1] == r[4]).count(), 251);
    for row in &m {
        let (a, b): (usize, usize) = (row[0].parse().unwrap(), row[3].parse().unwrap());
        assert_ne!(a, b);
        assert_eq!(
            (info[a][0].as_str(), info[b][0].as_str()),
            (&*row[1], &*row[4])
        );
    }
}

/// Writes a hand-made UBC directory: `cells` patches (cell i filled with value i), the given
/// info point ids, image ids, and m50 files.
fn hand_made(dir: &Path, points: &[u64], images: &[u32], m50: &[(&str, &str)]) {
    fs::create_dir_all(dir).unwrap();
    let n = points.len();
    let cells: Vec<u8> = (0..n).flat_map(|i| [i as u8 + 1; PATCH_BYTES]).collect();
    fs::write(dir.join("patches0000.bmp"), encode_sheet(&cells).unwrap()).unwrap();
    let info: String = points.iter().map(|p| format!("{p} 0\n")).collect();
    fs::write(dir.join("info.txt"), info).unwrap();
    let interest: String = images
        .iter()
        .enumerate()
        .map(|(i, im)| format!("{im} {}.25 {} 0.5 2.0\n", 100 + i, 200 + i))
        .collect();
    fs::write(dir.join("interest.txt"), interest).unwrap();
    for (name, text) in m50 {
        fs::write(dir.join(name), text).unwrap();
    }
}

#[test]
fn import_reorders_by_point_and_image_and_remaps_pairs() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("ubc");
    // Patches (file order): point 7 img 5, point 3 img 2, point 7 img 1, point 3 img 1, point 9 img 4, 9 img 3.
    let points = [7, 3, 7, 3, 9, 9];
    let images = [5, 2, 1, 1, 4, 3];
    hand_made(
        &dir,
        &points,
        &images,
        &[(
            "m50_4_4_0.txt",
            "0 7 0 2 7 0\n1 3 0 4 9 0\n4 9 0 5 9 0\n3 3 0 0 7 0\n",
        )],
    );
    let store = Store::create(tmp.path().join("s"), Encoding::Raw).unwrap();
    let r = import_ubc(&dir, &store, "x", &import_options(), &NoProgress).unwrap();
    assert_eq!((r.patches, r.points, r.pairs), (6, 3, 4));
    let ds = Dataset::open(&store, "x").unwrap();
    // Canonical order: (3,img1)=file3, (3,img2)=file1, (7,img1)=file2, (7,img5)=file0, (9,3)=5, (9,4)=4.
    let file_of = [3usize, 1, 2, 0, 5, 4];
    for (k, &f) in file_of.iter().enumerate() {
        assert_eq!(ds.patch(k).unwrap()[0], f as u8 + 1, "patch {k}");
        let m = ds.meta(k).unwrap();
        assert_eq!((m.point_id, m.image_id), (points[f], images[f]));
        assert_eq!(m.x, (100 + f) as f32 + 0.25);
    }
    let pairs: Vec<(u32, u32, bool)> = ds
        .pairs()
        .unwrap()
        .iter()
        .map(|p| (p.patch_a, p.patch_b, p.is_match))
        .collect();
    assert_eq!(
        pairs,
        [(3, 2, true), (1, 5, false), (5, 4, true), (0, 3, false)]
    );
    let labels: Vec<u32> = (0..6).map(|i| ds.label_of(i).unwrap()).collect();
    assert_eq!(labels, [0, 0, 1, 1, 2, 2]);
}

#[test]
fn non_nested_m50_files_are_kept_verbatim() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("ubc");
    let points = [0, 0, 1, 1, 2, 2];
    let images = [1, 2, 1, 2, 1, 2];
    // The 2-pair file is not a selection of the 4-pair one; a 7th column is tolerated on read.
    let m50 = [
        ("m50_2_2_0.txt", "4 2 0 5 2 0\n0 0 0 5 2 0\n"),
        (
            "m50_4_4_0.txt",
            "0 0 0 1 0 0 9\n0 0 0 2 1 0 9\n2 1 0 3 1 0 9\n1 0 0 4 2 0 9\n",
        ),
    ];
    hand_made(&dir, &points, &images, &m50);
    let store = Store::create(tmp.path().join("s"), Encoding::Raw).unwrap();
    let r = import_ubc(&dir, &store, "x", &import_options(), &NoProgress).unwrap();
    assert!(!r.nested);
    assert_eq!(r.pairs, 6);
    let ds = Dataset::open(&store, "x").unwrap();
    let out = tmp.path().join("out");
    let e = export_ubc(&ds, &out, &ExportOptions::default(), &NoProgress).unwrap();
    assert!(e.m50.iter().all(|f| f.origin == PairOrigin::Recorded));
    let f = files(&out);
    assert_eq!(f["m50_2_2_0.txt"], m50[0].1.as_bytes());
    // Written in the export's 6-column form.
    assert_eq!(
        std::str::from_utf8(&f["m50_4_4_0.txt"]).unwrap(),
        "0 0 0 1 0 0\n0 0 0 2 1 0\n2 1 0 3 1 0\n1 0 0 4 2 0\n"
    );
    // Sheets and info as given; interest centres exact (orientation and scale are not kept).
    assert_eq!(
        f["patches0000.bmp"],
        fs::read(dir.join("patches0000.bmp")).unwrap()
    );
    assert_eq!(f["info.txt"], fs::read(dir.join("info.txt")).unwrap());
    assert!(std::str::from_utf8(&f["interest.txt"])
        .unwrap()
        .starts_with("1 100.25 200 0 1\n2 101.25 201 0 1\n"));
}

/// An imported directory is an ordinary version: samplers, mining and evaluation run on it.
#[test]
fn samplers_mining_and_eval_run_on_an_imported_version() {
    use porepatch::describe;
    use porepatch::eval::mine::{mine_hard_pairs, MineOptions};
    use porepatch::eval::{evaluate_dataset, EvalOptions, PairSet};
    use porepatch::sample::{PointBatchSampler, SamplerConfig, SamplerMode};
    let tmp = tempfile::tempdir().unwrap();
    let store = procedural(&tmp.path().join("store"));
    let ds = Dataset::open(&store, "v").unwrap();
    let dir = tmp.path().join("ubc/liberty");
    export_ubc(&ds, &dir, &sizes(&[1000]), &NoProgress).unwrap();
    let store2 = Store::create(tmp.path().join("s2"), Encoding::Raw).unwrap();
    import_ubc(&dir, &store2, "liberty", &import_options(), &NoProgress).unwrap();
    let imported = Dataset::open(&store2, "liberty").unwrap();
    for mode in [SamplerMode::HardNet, SamplerMode::HyNet] {
        let config = SamplerConfig {
            labels_per_batch: 32,
            mode,
            seed: 3,
            ..Default::default()
        };
        let sampler = PointBatchSampler::new(&imported.all(), config).unwrap();
        assert!(sampler.batches_per_epoch() > 0);
        let batch = sampler.batch(0, 0).unwrap();
        let mut labels = batch.labels.clone();
        labels.sort_unstable();
        labels.dedup();
        assert_eq!(labels.len(), 32, "distinct points in a batch");
        for (j, &i) in batch.indices.iter().enumerate() {
            assert_eq!(imported.label_of(i as usize).unwrap(), batch.labels[j % 32]);
        }
    }
    let raw = describe::open("raw", &Default::default()).unwrap();
    let options = EvalOptions {
        bootstrap: 0,
        ..Default::default()
    };
    let report = evaluate_dataset(
        &imported,
        raw.as_ref(),
        PairSet::Random,
        &options,
        &NoProgress,
    )
    .unwrap();
    assert_eq!(report.metrics.pairs, 1000);
    let mined = mine_hard_pairs(
        &imported,
        raw.as_ref(),
        &MineOptions::default(),
        &NoProgress,
    )
    .unwrap();
    assert!(mined.pairs.iter().any(|p| !p.is_match));
}
