//! UBC import and export refuse bad input with errors that name the file and line (or header
//! field), and never leave a partial export behind.

use std::fs;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

mod fuzz_common;

use porepatch::convert::ubc::bmp::encode_sheet;
use porepatch::convert::ubc::{export_ubc, import_ubc, ExportOptions, ImportOptions};
use porepatch::format::{Split, PATCH_BYTES};
use porepatch::procedural::{write_procedural_version, ProceduralSpec};
use porepatch::writer::{PatchInput, PointInput};
use porepatch::{
    CommitOptions, Dataset, Encoding, NoProgress, PairSource, Progress, RefExpect, Store,
    SubjectInput, VersionWriter,
};

#[global_allocator]
static ALLOCATOR: fuzz_common::Recording = fuzz_common::Recording;

/// A procedural store (3 subjects × 40 points × 3 views = 360 patches, 2 sheets) and a valid
/// export of it (`m50_100_100_0.txt` from its pairs table).
fn setup() -> (tempfile::TempDir, Store, PathBuf) {
    let tmp = tempfile::tempdir().unwrap();
    let store = Store::create(tmp.path().join("store"), Encoding::Raw).unwrap();
    let spec = ProceduralSpec {
        subjects: 3,
        labels_per_subject: 40,
        views: 3,
        test_every: 3,
        seed: 3,
    };
    write_procedural_version(&store, &spec, "v", &NoProgress).unwrap();
    let ds = Dataset::open(&store, "v").unwrap();
    let dir = tmp.path().join("liberty");
    let options = ExportOptions {
        pair_sizes: Some(vec![100]),
        ..Default::default()
    };
    export_ubc(&ds, &dir, &options, &NoProgress).unwrap();
    (tmp, store, dir)
}

fn import_err(dir: &Path) -> String {
    let store = Store::create(dir.with_extension("store"), Encoding::Raw).unwrap();
    let options = ImportOptions {
        created: Some("2024-01-01T00:00:00Z".into()),
        ..Default::default()
    };
    let e = import_ubc(dir, &store, "x", &options, &NoProgress).unwrap_err();
    let _ = fs::remove_dir_all(store.root());
    e.to_string()
}

fn assert_names(msg: &str, parts: &[&str]) {
    for p in parts {
        assert!(msg.contains(p), "{p:?} not in error: {msg}");
    }
}

fn edit_lines(path: &Path, f: impl FnOnce(&mut Vec<String>)) {
    let mut lines: Vec<String> = fs::read_to_string(path)
        .unwrap()
        .lines()
        .map(String::from)
        .collect();
    f(&mut lines);
    let text: String = lines.iter().map(|l| format!("{l}\n")).collect();
    fs::write(path, text).unwrap();
}

/// A copy of the valid export to break.
fn copy(dir: &Path, name: &str) -> PathBuf {
    let to = dir.with_file_name(name);
    fs::create_dir_all(&to).unwrap();
    for e in fs::read_dir(dir).unwrap() {
        let e = e.unwrap();
        fs::copy(e.path(), to.join(e.file_name())).unwrap();
    }
    to
}

#[test]
fn bad_sheets() {
    let (_tmp, _store, dir) = setup();
    // 512 wide.
    let d = copy(&dir, "narrow");
    let mut b = fs::read(d.join("patches0001.bmp")).unwrap();
    b[18..22].copy_from_slice(&512i32.to_le_bytes());
    fs::write(d.join("patches0001.bmp"), &b).unwrap();
    assert_names(
        &import_err(&d),
        &["patches0001.bmp", "512×1024", "1024×1024, 8-bit"],
    );
    // 24 bits per pixel.
    let d = copy(&dir, "rgb");
    let mut b = fs::read(d.join("patches0000.bmp")).unwrap();
    b[28..30].copy_from_slice(&24u16.to_le_bytes());
    fs::write(d.join("patches0000.bmp"), &b).unwrap();
    assert_names(&import_err(&d), &["patches0000.bmp", "24 bits per pixel"]);
    // Truncated.
    let d = copy(&dir, "short");
    let b = fs::read(d.join("patches0000.bmp")).unwrap();
    fs::write(d.join("patches0000.bmp"), &b[..600_000]).unwrap();
    assert_names(&import_err(&d), &["patches0000.bmp", "do not fit"]);
    // Not a BMP at all.
    let d = copy(&dir, "png");
    fs::write(d.join("patches0000.bmp"), b"\x89PNG\r\n\x1a\n").unwrap();
    assert_names(&import_err(&d), &["patches0000.bmp", "not a BMP"]);
    // Colour palette.
    let d = copy(&dir, "colour");
    let mut b = fs::read(d.join("patches0000.bmp")).unwrap();
    b[54 + 4 * 17] = 200;
    fs::write(d.join("patches0000.bmp"), &b).unwrap();
    assert_names(
        &import_err(&d),
        &["patches0000.bmp", "palette entry 17", "not grey"],
    );
}

#[test]
fn missing_files() {
    let (_tmp, _store, dir) = setup();
    for name in ["info.txt", "interest.txt"] {
        let d = copy(&dir, &format!("no-{name}"));
        fs::remove_file(d.join(name)).unwrap();
        assert_names(&import_err(&d), &[name, "No such file"]);
    }
    let d = copy(&dir, "no-sheets");
    fs::remove_file(d.join("patches0000.bmp")).unwrap();
    fs::remove_file(d.join("patches0001.bmp")).unwrap();
    assert_names(&import_err(&d), &["patches0000.bmp", "missing"]);
    let d = copy(&dir, "gap");
    fs::remove_file(d.join("patches0000.bmp")).unwrap();
    assert_names(
        &import_err(&d),
        &["patches0001.bmp", "expected patches0000.bmp"],
    );
    let e = import_err(&dir.with_file_name("does-not-exist"));
    assert_names(&e, &["does-not-exist", "No such file"]);
}

#[test]
fn bad_info_and_interest() {
    let (_tmp, _store, dir) = setup();
    // Fewer info lines than the sheets' patches (360 patches in 2 sheets; 200 lines need 1).
    let d = copy(&dir, "few-info");
    edit_lines(&d.join("info.txt"), |l| l.truncate(200));
    assert_names(
        &import_err(&d),
        &["info.txt", "line 201", "fewer than the patches"],
    );
    // Fewer info lines, same sheet count: interest.txt has extra lines.
    let d = copy(&dir, "few-info-2");
    edit_lines(&d.join("info.txt"), |l| l.truncate(300));
    assert_names(&import_err(&d), &["interest.txt", "line 301", "extra"]);
    // More info lines than two sheets hold.
    let d = copy(&dir, "many-info");
    edit_lines(&d.join("info.txt"), |l| {
        l.extend((0..200).map(|_| "0 0".into()))
    });
    assert_names(&import_err(&d), &["info.txt", "line 513", "hold only 512"]);
    let d = copy(&dir, "bad-info");
    edit_lines(&d.join("info.txt"), |l| l[41] = "x 0".into());
    assert_names(&import_err(&d), &["info.txt", "line 42", "\"x 0\""]);
    let d = copy(&dir, "few-interest");
    edit_lines(&d.join("interest.txt"), |l| l.truncate(359));
    assert_names(&import_err(&d), &["interest.txt", "line 360", "missing"]);
    let d = copy(&dir, "bad-interest");
    edit_lines(&d.join("interest.txt"), |l| l[9] = "3 nan 4 0 1".into());
    assert_names(&import_err(&d), &["interest.txt", "line 10", "finite"]);
}

/// Many info lines over empty sheet files: refused by the sheets' sizes before the patches'
/// buffer (1 GiB here) is allocated.
#[test]
fn empty_sheets_do_not_size_the_import() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path().join("bomb");
    fs::create_dir(&d).unwrap();
    let n = 256 * 1024;
    fs::write(d.join("info.txt"), "0 0\n".repeat(n)).unwrap();
    fs::write(d.join("interest.txt"), "0 1 1 0 1\n".repeat(n)).unwrap();
    for s in 0..n / 256 {
        fs::write(d.join(format!("patches{s:04}.bmp")), b"").unwrap();
    }
    let input = fs::metadata(d.join("info.txt")).unwrap().len()
        + fs::metadata(d.join("interest.txt")).unwrap().len();
    let (said, peak) = fuzz_common::peak_of(|| import_err(&d));
    assert_names(&said, &["patches0000.bmp", "not a BMP file (0 bytes"]);
    let bound = fuzz_common::AMPLIFICATION * input as usize + fuzz_common::BASE_BYTES;
    assert!(
        peak <= bound,
        "{peak} bytes at the peak for {input} bytes of input"
    );
}

#[test]
fn bad_pairs() {
    let (_tmp, _store, dir) = setup();
    let m50 = "m50_100_100_0.txt";
    let d = copy(&dir, "out-of-range");
    edit_lines(&d.join(m50), |l| l[6] = "5 1 0 360 2 0".into());
    assert_names(
        &import_err(&d),
        &[m50, "line 7", "patch 360 out of range", "360 patches"],
    );
    let d = copy(&dir, "mismatch");
    let info = fs::read_to_string(d.join("info.txt")).unwrap();
    let point_of_12: u64 = info
        .lines()
        .nth(12)
        .unwrap()
        .split(' ')
        .next()
        .unwrap()
        .parse()
        .unwrap();
    edit_lines(&d.join(m50), |l| {
        l[3] = format!("12 {} 0 13 0 0", point_of_12 + 1)
    });
    assert_names(
        &import_err(&d),
        &[m50, "line 4", "patch 12 has point id", "info.txt line 13"],
    );
    let d = copy(&dir, "short-line");
    edit_lines(&d.join(m50), |l| l[0] = "1 2 3".into());
    assert_names(&import_err(&d), &[m50, "line 1"]);
    let d = copy(&dir, "bad-name");
    fs::write(d.join("m50_big_0.txt"), "").unwrap();
    assert_names(&import_err(&d), &["m50_big_0.txt", "m50_<n>_<n>_0.txt"]);
}

/// Panics on the second `advance`, i.e. after some sheets are written.
struct Crash(AtomicU64);

impl Progress for Crash {
    fn stage(&self, _: &str, _: u64) {}
    fn advance(&self, _: u64) {
        if self.0.fetch_add(1, Ordering::SeqCst) >= 1 {
            panic!("simulated crash mid-export");
        }
    }
}

/// Names in `parent` other than `keep`.
fn leftovers(parent: &Path, keep: &[&str]) -> Vec<String> {
    fs::read_dir(parent)
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .filter(|n| !keep.contains(&n.as_str()))
        .collect()
}

#[test]
fn export_is_atomic() {
    let (tmp, store, _dir) = setup();
    let ds = Dataset::open(&store, "v").unwrap();
    let parent = tmp.path().join("exports");
    fs::create_dir(&parent).unwrap();
    let out = parent.join("liberty");
    // A crash after the first sheet: no DIR, no temp directory.
    let crashed = catch_unwind(AssertUnwindSafe(|| {
        export_ubc(
            &ds,
            &out,
            &ExportOptions::default(),
            &Crash(AtomicU64::new(0)),
        )
    }));
    assert!(crashed.is_err());
    assert!(!out.exists());
    assert_eq!(leftovers(&parent, &[]), Vec::<String>::new());
    // A crash while replacing an existing export (--force) keeps the old one intact.
    fs::create_dir(&out).unwrap();
    fs::write(out.join("old.txt"), "old").unwrap();
    let options = ExportOptions {
        force: true,
        ..Default::default()
    };
    let crashed = catch_unwind(AssertUnwindSafe(|| {
        export_ubc(&ds, &out, &options, &Crash(AtomicU64::new(0)))
    }));
    assert!(crashed.is_err());
    assert_eq!(leftovers(&out, &[]), ["old.txt"]);
    assert_eq!(leftovers(&parent, &["liberty"]), Vec::<String>::new());
    // Without --force a non-empty DIR is refused; with it, replaced.
    let e = export_ubc(&ds, &out, &ExportOptions::default(), &NoProgress).unwrap_err();
    assert!(e.to_string().contains("--force"), "{e}");
    export_ubc(&ds, &out, &options, &NoProgress).unwrap();
    assert!(!out.join("old.txt").exists() && out.join("info.txt").exists());
    assert_eq!(leftovers(&parent, &["liberty"]), Vec::<String>::new());
    // An empty existing DIR is fine.
    let empty = parent.join("empty");
    fs::create_dir(&empty).unwrap();
    export_ubc(&ds, &empty, &ExportOptions::default(), &NoProgress).unwrap();
    // An unwritable target: the parent is a file.
    let e = export_ubc(
        &ds,
        &parent.join("empty/info.txt/x"),
        &ExportOptions::default(),
        &NoProgress,
    )
    .unwrap_err();
    assert!(e.to_string().contains("info.txt"), "{e}");
}

#[test]
fn stale_torchvision_cache() {
    let (tmp, store, _dir) = setup();
    let ds = Dataset::open(&store, "v").unwrap();
    let out = tmp.path().join("root").join("liberty");
    fs::create_dir_all(out.parent().unwrap()).unwrap();
    let cache = tmp.path().join("root").join("liberty.pt");
    fs::write(&cache, "stale").unwrap();
    let e = export_ubc(&ds, &out, &ExportOptions::default(), &NoProgress).unwrap_err();
    assert!(e.to_string().contains("liberty.pt") && e.to_string().contains("--remove-stale-cache"));
    assert!(!out.exists() && cache.exists());
    let options = ExportOptions {
        remove_stale_cache: true,
        ..Default::default()
    };
    let r = export_ubc(&ds, &out, &options, &NoProgress).unwrap();
    assert_eq!(r.removed_cache.as_deref(), Some(cache.as_path()));
    assert!(!cache.exists() && out.join("info.txt").exists());
}

#[test]
fn export_refusals_leave_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let store = Store::create(tmp.path().join("store"), Encoding::Raw).unwrap();
    // One patch per point: no matching pair can be drawn.
    let mut w = VersionWriter::new(&store).unwrap();
    let points = (0..3)
        .map(|i| PointInput {
            point_id: i,
            xyz: [0.0; 3],
            normal: [0.0; 3],
            rgb: [0; 3],
            anchor_dist_px: 0.0,
        })
        .collect();
    let patches = (0..3)
        .map(|i| PatchInput {
            point_id: i,
            image_id: 1,
            x: 40.0,
            y: 40.0,
        })
        .collect();
    w.add_subject(SubjectInput {
        id: "a".into(),
        split: Some(Split::Train),
        points,
        patches,
        pixels: vec![7; 3 * PATCH_BYTES],
        ..Default::default()
    })
    .unwrap();
    let options = CommitOptions {
        dataset: "d".into(),
        label: "l".into(),
        parents: vec![],
        provenance: porepatch::procedural::procedural_provenance(&ProceduralSpec::default()),
        pairs: PairSource::None,
        created: Some("2024-01-01T00:00:00Z".into()),
    };
    w.commit_to_ref(options, "one", RefExpect::Any, &NoProgress)
        .unwrap();
    let ds = Dataset::open(&store, "one").unwrap();
    let parent = tmp.path().join("out");
    let e = export_ubc(
        &ds,
        &parent.join("x"),
        &ExportOptions::default(),
        &NoProgress,
    )
    .unwrap_err();
    assert!(e.to_string().contains("cannot draw"), "{e}");
    assert_eq!(leftovers(&parent, &[]), Vec::<String>::new());
    let test_only = ExportOptions {
        split: Some(Split::Test),
        ..Default::default()
    };
    let e = export_ubc(&ds, &parent.join("x"), &test_only, &NoProgress).unwrap_err();
    assert!(e.to_string().contains("no patches"), "{e}");
    let tiny = ExportOptions {
        pair_sizes: Some(vec![1]),
        ..Default::default()
    };
    let e = export_ubc(&ds, &parent.join("x"), &tiny, &NoProgress).unwrap_err();
    assert!(e.to_string().contains("at least 2"), "{e}");
    assert!(!parent.join("x").exists());
    // Sanity: the sheet encoder refuses more than 256 patches.
    assert!(encode_sheet(&vec![0; 257 * PATCH_BYTES]).is_err());
}
