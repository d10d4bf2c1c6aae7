//! End to end: synthetic COLMAP workspaces → `build_version` → a version whose patches show the
//! true surface points (the synthetic ground truth is exact).

use std::path::Path;

use porepatch::build::subjects::read_subjects;
use porepatch::build::version::{build_version, BuildOptions, BuildReport};
use porepatch::format::{CameraRow, PointRow, SubjectStatus};
use porepatch::synth::{generate_workspace, SynthOptions};
use porepatch::{Dataset, NoProgress, RefExpect, Store, VersionId};

const CREATED: &str = "2026-01-02T03:04:05Z";

fn synth(dir: &Path, subjects: usize, fail_every: usize) {
    let options = SynthOptions {
        subjects,
        seed: 11,
        width: 320,
        height: 400,
        dense_points: 3000,
        test_every: 2,
        fail_every,
        ..Default::default()
    };
    generate_workspace(dir, &options, &NoProgress).unwrap();
}

fn options(use_cache: bool) -> BuildOptions {
    BuildOptions {
        pairs: 2000,
        pair_seed: 5,
        use_cache,
        created: Some(CREATED.into()),
        ..Default::default()
    }
}

fn build(ws: &Path, store: &Store, use_cache: bool) -> BuildReport {
    let specs = read_subjects(&ws.join("subjects.toml")).unwrap();
    build_version(
        store,
        &specs,
        &options(use_cache),
        "main",
        RefExpect::Any,
        &NoProgress,
    )
    .unwrap()
}

/// PINHOLE projection written out independently of the library.
fn project(cam: &CameraRow, xyz: [f64; 3]) -> [f64; 2] {
    let [w, x, y, z] = cam.qvec;
    let n = (w * w + x * x + y * y + z * z).sqrt();
    let (w, x, y, z) = (w / n, x / n, y / n, z / n);
    let r = [
        [
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y - w * z),
            2.0 * (x * z + w * y),
        ],
        [
            2.0 * (x * y + w * z),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z - w * x),
        ],
        [
            2.0 * (x * z - w * y),
            2.0 * (y * z + w * x),
            1.0 - 2.0 * (x * x + y * y),
        ],
    ];
    let p: Vec<f64> = (0..3)
        .map(|i| r[i][0] * xyz[0] + r[i][1] * xyz[1] + r[i][2] * xyz[2] + cam.tvec[i])
        .collect();
    assert_eq!(cam.model_name, "PINHOLE");
    let [fx, fy, cx, cy] = [cam.params[0], cam.params[1], cam.params[2], cam.params[3]];
    [fx * p[0] / p[2] + cx, fy * p[1] / p[2] + cy]
}

fn ncc(a: &[u8], b: &[u8]) -> f64 {
    let n = a.len() as f64;
    let ma = a.iter().map(|&v| f64::from(v)).sum::<f64>() / n;
    let mb = b.iter().map(|&v| f64::from(v)).sum::<f64>() / n;
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for (&x, &y) in a.iter().zip(b) {
        let (dx, dy) = (f64::from(x) - ma, f64::from(y) - mb);
        sab += dx * dy;
        saa += dx * dx;
        sbb += dy * dy;
    }
    sab / (saa * sbb).sqrt().max(1e-9)
}

#[test]
fn synthetic_subjects_build_into_a_correct_version() {
    let dir = tempfile::tempdir().unwrap();
    let ws = dir.path().join("ws");
    synth(&ws, 3, 3);
    let store = Store::create(dir.path().join("store"), porepatch::Encoding::Raw).unwrap();
    let report = build(&ws, &store, true);
    assert_eq!(report.failed.len(), 1, "{:?}", report.failed);
    assert!(!report.failed[0].1.is_empty());

    let ds = Dataset::open(&store, "main").unwrap();
    let m = ds.manifest();
    assert_eq!((m.stats.subjects_ok, m.stats.subjects_failed), (2, 1));
    assert_eq!(m.provenance.generator.name, "PSIFT");
    assert_eq!(m.provenance.anchor_threshold_px, 5.0);
    assert!(ds.len() > 500, "only {} patches", ds.len());
    let failed: Vec<_> = ds
        .subjects()
        .iter()
        .filter(|s| s.status == SubjectStatus::Failed)
        .collect();
    assert_eq!(failed.len(), 1);
    assert!(failed[0].reason.as_deref().is_some_and(|r| !r.is_empty()));

    // Every patch centre is the projection of its point into its image; every label has
    // patches from at least two distinct images; anchors are within the threshold.
    let cameras = ds.cameras().unwrap();
    let points: Vec<PointRow> = ds.points().unwrap();
    for (label, point) in points.iter().enumerate() {
        assert!(point.anchor_dist_px <= 5.0 + 1e-4);
        let patches = ds.patches_of(label as u32).unwrap();
        let mut images: Vec<u32> = Vec::new();
        for p in patches {
            let meta = ds.meta(p as usize).unwrap();
            assert_eq!(meta.point_id, point.point_id);
            let cam = cameras
                .iter()
                .find(|c| c.subject == point.subject && c.image_id == meta.image_id)
                .unwrap();
            let [x, y] = project(cam, point.xyz);
            assert!((f64::from(meta.x) - x).abs() < 1e-3 && (f64::from(meta.y) - y).abs() < 1e-3);
            images.push(meta.image_id);
        }
        images.dedup();
        assert!(images.len() >= 2, "label {label} seen in {images:?}");
    }

    // Ground truth: matching pairs show the same skin, non-matching pairs do not.
    let pairs = ds.pairs().unwrap();
    assert_eq!(pairs.len(), 2000);
    let (mut pos, mut neg) = (Vec::new(), Vec::new());
    for p in &pairs {
        let a = ds.patch(p.patch_a as usize).unwrap();
        let b = ds.patch(p.patch_b as usize).unwrap();
        let r = ncc(&a[..], &b[..]);
        if p.is_match {
            pos.push(r)
        } else {
            neg.push(r)
        }
    }
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    assert!(mean(&pos) > 0.5, "positives mean NCC {}", mean(&pos));
    assert!(mean(&neg) < 0.25, "negatives mean NCC {}", mean(&neg));
    assert!(store.verify(&NoProgress).unwrap().is_ok());
}

fn version_with(
    ws: &Path,
    store_dir: &Path,
    threads: usize,
    use_cache: bool,
) -> (VersionId, BuildReport) {
    let store = Store::open_or_create(store_dir).unwrap();
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap();
    let report = pool.install(|| build(ws, &store, use_cache));
    (report.version, report)
}

#[test]
fn builds_are_deterministic_and_resume_from_the_cache() {
    let dir = tempfile::tempdir().unwrap();
    let ws = dir.path().join("ws");
    synth(&ws, 2, 0);
    let (first, r1) = version_with(&ws, &dir.path().join("a"), 2, true);
    assert_eq!((r1.computed, r1.cached), (2, 0));
    // Unchanged inputs: every subject comes from the cache, same version.
    let (again, r2) = version_with(&ws, &dir.path().join("a"), 2, true);
    assert_eq!((r2.computed, r2.cached), (0, 2));
    assert_eq!(first, again);
    // One thread, no cache, another store: byte-identical version.
    let (single, r3) = version_with(&ws, &dir.path().join("b"), 1, false);
    assert_eq!((r3.computed, r3.cached), (2, 0));
    assert_eq!(first, single);
    // A changed input invalidates that subject's cache entry only.
    let subjects = read_subjects(&ws.join("subjects.toml")).unwrap();
    let image = subjects[0].workspace.join("images").join("cam_01.png");
    let bytes = std::fs::read(&image).unwrap();
    std::fs::write(&image, [bytes.as_slice(), b"trailing"].concat()).unwrap();
    let (_, r4) = version_with(&ws, &dir.path().join("a"), 2, true);
    assert_eq!((r4.computed, r4.cached), (1, 1));
}

#[test]
fn broken_inputs_become_failed_subjects_with_reasons() {
    let dir = tempfile::tempdir().unwrap();
    let ws = dir.path().join("ws");
    synth(&ws, 4, 0);
    let subjects = read_subjects(&ws.join("subjects.toml")).unwrap();
    // s000: an image file missing; s001: a truncated images.bin; s002: an image whose size
    // differs from its camera; s003 stays good.
    std::fs::remove_file(subjects[0].workspace.join("images").join("cam_03.png")).unwrap();
    let images_bin = subjects[1]
        .workspace
        .join("sparse")
        .join("0")
        .join("images.bin");
    let bytes = std::fs::read(&images_bin).unwrap();
    std::fs::write(&images_bin, &bytes[..bytes.len() / 2]).unwrap();
    let small =
        std::fs::File::create(subjects[2].workspace.join("images").join("cam_05.png")).unwrap();
    let mut encoder = png::Encoder::new(small, 10, 12);
    encoder.set_color(png::ColorType::Grayscale);
    encoder
        .write_header()
        .unwrap()
        .write_image_data(&[128u8; 120])
        .unwrap();

    let store = Store::create(dir.path().join("store"), porepatch::Encoding::Raw).unwrap();
    let report = build(&ws, &store, false);
    let reasons: Vec<&(String, String)> = report.failed.iter().collect();
    assert_eq!(reasons.len(), 3, "{reasons:?}");
    assert!(
        reasons[0].1.contains("cam_03.png") && reasons[0].1.contains("missing"),
        "{}",
        reasons[0].1
    );
    assert!(reasons[1].1.contains("images.bin"), "{}", reasons[1].1);
    assert!(
        reasons[2].1.contains("cam_05.png") && reasons[2].1.contains("10x12"),
        "{}",
        reasons[2].1
    );
    let ds = Dataset::open(&store, "main").unwrap();
    assert_eq!(
        (
            ds.manifest().stats.subjects_ok,
            ds.manifest().stats.subjects_failed
        ),
        (1, 3)
    );
    let failed: Vec<_> = ds
        .subjects()
        .iter()
        .filter_map(|s| s.reason.clone())
        .collect();
    assert_eq!(failed.len(), 3);
}

fn positive_ncc(ds: &Dataset) -> f64 {
    let pairs = ds.pairs().unwrap();
    let pos: Vec<f64> = pairs
        .iter()
        .filter(|p| p.is_match)
        .map(|p| {
            ncc(
                &ds.patch(p.patch_a as usize).unwrap()[..],
                &ds.patch(p.patch_b as usize).unwrap()[..],
            )
        })
        .collect();
    pos.iter().sum::<f64>() / pos.len() as f64
}

#[test]
fn frontal_view_is_chosen_by_the_mean_normal() {
    let dir = tempfile::tempdir().unwrap();
    let ws = dir.path().join("ws");
    synth(&ws, 1, 0);
    let spec = &read_subjects(&ws.join("subjects.toml")).unwrap()[0];
    let rec = porepatch::colmap::read_model(spec.workspace.join("sparse").join("0")).unwrap();
    let ply =
        porepatch::colmap::read_fused_ply(spec.workspace.join("dense").join("fused.ply")).unwrap();
    let chosen =
        porepatch::build::pipeline::frontal_by_normals(&rec, ply.iter().filter_map(|p| p.normal))
            .unwrap()
            .unwrap();
    // The synthetic rig's frontal camera is the middle of the arc.
    assert_eq!(rec.images[&chosen].name, spec.frontal.clone().unwrap());
    // Normals that cancel out choose nothing.
    let none = porepatch::build::pipeline::frontal_by_normals(
        &rec,
        [[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]].into_iter(),
    );
    assert_eq!(none.unwrap(), None);
}

/// Without `.vis`, visibility comes from depth maps when the workspace has them, else from
/// geometry (in frame and facing the camera); keypoints may come from a file; the frontal view
/// may be left to the builder.
#[test]
fn depth_maps_geometry_and_keypoint_files_replace_missing_inputs() {
    let dir = tempfile::tempdir().unwrap();
    let ws = dir.path().join("ws");
    synth(&ws, 2, 0);
    let specs = read_subjects(&ws.join("subjects.toml")).unwrap();
    for spec in &specs {
        std::fs::remove_file(spec.workspace.join("dense").join("fused.ply.vis")).unwrap();
    }
    // s000 gets depth maps rendered from the true surface (COLMAP's W&H&C& + f32 planes).
    let options = SynthOptions {
        subjects: 2,
        seed: 11,
        width: 320,
        height: 400,
        dense_points: 3000,
        test_every: 2,
        ..Default::default()
    };
    let scene = porepatch::synth::SynthScene::new(&options, 0).unwrap();
    let depth_dir = specs[0]
        .workspace
        .join("dense")
        .join("stereo")
        .join("depth_maps");
    std::fs::create_dir_all(&depth_dir).unwrap();
    for (i, cam) in scene.cameras().iter().enumerate() {
        let view = scene.render(i).unwrap();
        let mut bytes = format!("{}&{}&1&", view.width, view.height).into_bytes();
        for d in &view.depth {
            bytes.extend_from_slice(&(if d.is_finite() { *d } else { 0.0 }).to_le_bytes());
        }
        std::fs::write(depth_dir.join(format!("{}.geometric.bin", cam.name)), bytes).unwrap();
    }
    // s001 (geometric visibility) gets a keypoints file; the list names no frontal images.
    let frontal = specs[1]
        .workspace
        .join("images")
        .join(specs[1].frontal.clone().unwrap());
    let img = porepatch::build::image::GrayImage::load_png(&frontal).unwrap();
    let keypoints = porepatch::build::detect::detect_dog(&img, &Default::default());
    let text: String = keypoints
        .iter()
        .map(|k| format!("{} {} {} {}\n", k.x, k.y, k.scale, k.response))
        .collect();
    std::fs::write(ws.join("kp.txt"), format!("# x y scale response\n{text}")).unwrap();
    let list = std::fs::read_to_string(ws.join("subjects.toml")).unwrap();
    let list = list.replace("id = \"s001\"", "id = \"s001\"\nkeypoints = \"kp.txt\"");
    let list: String = list
        .lines()
        .filter(|l| !(l.starts_with("frontal") && list.contains("s001")))
        .map(|l| format!("{l}\n"))
        .collect();
    std::fs::write(ws.join("subjects.toml"), list).unwrap();

    let store = Store::create(dir.path().join("store"), porepatch::Encoding::Raw).unwrap();
    let report = build(&ws, &store, false);
    assert!(report.failed.is_empty(), "{:?}", report.failed);
    let ds = Dataset::open(&store, "main").unwrap();
    assert!(ds
        .manifest()
        .provenance
        .keypoint_detector
        .starts_with("keypoints files (1 subjects)"));
    for id in ["s000", "s001"] {
        assert!(ds.subject(id).unwrap().len() > 200, "{id}");
    }
    // s001 is the test subject: its pairs still show matching skin.
    assert!(positive_ncc(&ds) > 0.4, "{}", positive_ncc(&ds));
}

#[test]
fn image_names_that_leave_the_image_directory_fail_the_subject() {
    let dir = tempfile::tempdir().unwrap();
    let ws = dir.path().join("ws");
    synth(&ws, 1, 0);
    let subjects = read_subjects(&ws.join("subjects.toml")).unwrap();
    let model = subjects[0].workspace.join("sparse").join("0");
    // A file outside images/ that the hostile name points at: it must never be read.
    std::fs::copy(
        subjects[0].workspace.join("images").join("cam_01.png"),
        subjects[0].workspace.join("outside.png"),
    )
    .unwrap();
    let mut rec = porepatch::colmap::read_model(&model).unwrap();
    let first = *rec.images.keys().next().unwrap();
    rec.images.get_mut(&first).unwrap().name = "../outside.png".into();
    for ext in ["bin", "txt"] {
        for f in ["cameras", "images", "points3D"] {
            let _ = std::fs::remove_file(model.join(format!("{f}.{ext}")));
        }
    }
    porepatch::colmap::write::write_binary(&model, &rec).unwrap();
    let store = Store::create(dir.path().join("store"), porepatch::Encoding::Raw).unwrap();
    let report = build(&ws, &store, false);
    assert_eq!(report.failed.len(), 1, "{:?}", report.failed);
    let reason = &report.failed[0].1;
    assert!(
        reason.contains("../outside.png") && reason.contains("relative path inside"),
        "{reason}"
    );
}
