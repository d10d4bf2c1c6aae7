//! The synthetic face generator: determinism, exactness of the written ground truth (sparse
//! model, dense cloud, visibility) checked with an independent PINHOLE projection and file
//! parser, photo-consistency of the renders, and that they show pores.
//!
//! Sizes are tiny so that the debug build stays fast; the checks do not depend on size.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use porepatch::format::Split;
use porepatch::synth::{generate_workspace, SynthFailure, SynthOptions, SynthScene, SynthSummary};
use porepatch::{Error, NoProgress};

// ---------------------------------------------------------------------------------------------
// Independent readers and geometry (deliberately not the crate's).

struct Cam {
    w: usize,
    h: usize,
    k: [f64; 4],
}

struct Img {
    id: u32,
    q: [f64; 4],
    t: [f64; 3],
    cam: u32,
    name: String,
    pts: Vec<([f64; 2], u64)>,
}

struct Pt {
    xyz: [f64; 3],
    err: f64,
    track: Vec<(u32, u32)>,
}

struct Bytes<'a>(&'a [u8], usize);

impl Bytes<'_> {
    fn take<const N: usize>(&mut self) -> [u8; N] {
        let v: [u8; N] = self.0[self.1..self.1 + N].try_into().unwrap();
        self.1 += N;
        v
    }
    fn u32(&mut self) -> u32 {
        u32::from_le_bytes(self.take())
    }
    fn u64(&mut self) -> u64 {
        u64::from_le_bytes(self.take())
    }
    fn f64(&mut self) -> f64 {
        f64::from_le_bytes(self.take())
    }
    fn f32(&mut self) -> f32 {
        f32::from_le_bytes(self.take())
    }
}

fn read_sparse(dir: &Path) -> (BTreeMap<u32, Cam>, Vec<Img>, BTreeMap<u64, Pt>) {
    let data = std::fs::read(dir.join("cameras.bin")).unwrap();
    let mut b = Bytes(&data, 0);
    let mut cams = BTreeMap::new();
    for _ in 0..b.u64() {
        let id = b.u32();
        assert_eq!(i32::from_le_bytes(b.take()), 1, "PINHOLE");
        let (w, h) = (b.u64() as usize, b.u64() as usize);
        let k = [b.f64(), b.f64(), b.f64(), b.f64()];
        cams.insert(id, Cam { w, h, k });
    }
    assert_eq!(b.1, data.len());

    let data = std::fs::read(dir.join("images.bin")).unwrap();
    let mut b = Bytes(&data, 0);
    let mut imgs = Vec::new();
    for _ in 0..b.u64() {
        let id = b.u32();
        let q = [b.f64(), b.f64(), b.f64(), b.f64()];
        let t = [b.f64(), b.f64(), b.f64()];
        let cam = b.u32();
        let end = data[b.1..].iter().position(|&c| c == 0).unwrap();
        let name = String::from_utf8(data[b.1..b.1 + end].to_vec()).unwrap();
        b.1 += end + 1;
        let pts = (0..b.u64())
            .map(|_| ([b.f64(), b.f64()], b.u64()))
            .collect();
        imgs.push(Img {
            id,
            q,
            t,
            cam,
            name,
            pts,
        });
    }
    assert_eq!(b.1, data.len());

    let data = std::fs::read(dir.join("points3D.bin")).unwrap();
    let mut b = Bytes(&data, 0);
    let mut pts = BTreeMap::new();
    for _ in 0..b.u64() {
        let id = b.u64();
        let xyz = [b.f64(), b.f64(), b.f64()];
        let _rgb: [u8; 3] = b.take();
        let err = b.f64();
        let track = (0..b.u64()).map(|_| (b.u32(), b.u32())).collect();
        pts.insert(id, Pt { xyz, err, track });
    }
    assert_eq!(b.1, data.len());
    (cams, imgs, pts)
}

/// `(xyz, normal)` of every vertex of a COLMAP `fused.ply`, and the `.vis` lists.
/// Dense points as (position, normal), and each point's visibility list.
type DenseWithVis = (Vec<([f64; 3], [f64; 3])>, Vec<Vec<u32>>);

fn read_dense(dir: &Path) -> DenseWithVis {
    let data = std::fs::read(dir.join("fused.ply")).unwrap();
    let marker = b"end_header\n";
    let at = data
        .windows(marker.len())
        .position(|w| w == marker)
        .unwrap()
        + marker.len();
    let header = std::str::from_utf8(&data[..at]).unwrap();
    assert!(header.contains("format binary_little_endian 1.0"));
    let n: usize = header
        .lines()
        .find_map(|l| l.strip_prefix("element vertex "))
        .unwrap()
        .parse()
        .unwrap();
    assert_eq!(data.len() - at, n * 27);
    let mut b = Bytes(&data, at);
    let mut pts = Vec::with_capacity(n);
    for _ in 0..n {
        let v: Vec<f64> = (0..6).map(|_| f64::from(b.f32())).collect();
        let _rgb: [u8; 3] = b.take();
        pts.push(([v[0], v[1], v[2]], [v[3], v[4], v[5]]));
    }
    let data = std::fs::read(dir.join("fused.ply.vis")).unwrap();
    let mut b = Bytes(&data, 0);
    let vis: Vec<Vec<u32>> = (0..b.u64())
        .map(|_| (0..b.u32()).map(|_| b.u32()).collect())
        .collect();
    assert_eq!(b.1, data.len());
    assert_eq!(vis.len(), n);
    (pts, vis)
}

fn rotation(q: [f64; 4]) -> [[f64; 3]; 3] {
    let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    let [w, x, y, z] = q.map(|v| v / n);
    [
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
    ]
}

fn to_cam(img: &Img, p: [f64; 3]) -> [f64; 3] {
    let r = rotation(img.q);
    [0, 1, 2].map(|i| r[i][0] * p[0] + r[i][1] * p[1] + r[i][2] * p[2] + img.t[i])
}

/// PINHOLE projection, COLMAP convention (pixel (0, 0)'s centre at (0.5, 0.5)).
fn project(cam: &Cam, img: &Img, p: [f64; 3]) -> [f64; 2] {
    let c = to_cam(img, p);
    assert!(c[2] > 0.0);
    [
        cam.k[0] * c[0] / c[2] + cam.k[2],
        cam.k[1] * c[1] / c[2] + cam.k[3],
    ]
}

fn centre(img: &Img) -> [f64; 3] {
    let r = rotation(img.q);
    [0, 1, 2].map(|j| -(r[0][j] * img.t[0] + r[1][j] * img.t[1] + r[2][j] * img.t[2]))
}

fn read_png(path: &Path) -> (usize, usize, Vec<u8>) {
    let decoder = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(path).unwrap()));
    let mut reader = decoder.read_info().unwrap();
    let mut buf = vec![0; reader.output_buffer_size().unwrap()];
    let info = reader.next_frame(&mut buf).unwrap();
    assert_eq!(info.color_type, png::ColorType::Grayscale);
    assert_eq!(info.bit_depth, png::BitDepth::Eight);
    buf.truncate(info.buffer_size());
    (info.width as usize, info.height as usize, buf)
}

/// Bilinear intensity at COLMAP pixel position `(x, y)`.
fn sample(img: &(usize, usize, Vec<u8>), x: f64, y: f64) -> Option<f64> {
    let (w, h, px) = img;
    let (fx, fy) = (x - 0.5, y - 0.5);
    if !(fx >= 0.0 && fy >= 0.0 && fx < (*w - 1) as f64 && fy < (*h - 1) as f64) {
        return None;
    }
    let (ix, iy) = (fx as usize, fy as usize);
    let (tx, ty) = (fx - ix as f64, fy - iy as f64);
    let at = |c: usize, r: usize| f64::from(px[r * w + c]);
    Some(
        (at(ix, iy) * (1.0 - tx) + at(ix + 1, iy) * tx) * (1.0 - ty)
            + (at(ix, iy + 1) * (1.0 - tx) + at(ix + 1, iy + 1) * tx) * ty,
    )
}

fn patch(img: &(usize, usize, Vec<u8>), c: [f64; 2], r: i32) -> Option<Vec<f64>> {
    let mut out = Vec::new();
    for dy in -r..=r {
        for dx in -r..=r {
            out.push(sample(img, c[0] + f64::from(dx), c[1] + f64::from(dy))?);
        }
    }
    Some(out)
}

/// Normalized cross-correlation (invariant to gain and offset).
fn ncc(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len() as f64;
    let (ma, mb) = (a.iter().sum::<f64>() / n, b.iter().sum::<f64>() / n);
    let (mut ab, mut aa, mut bb) = (0.0, 0.0, 0.0);
    for (x, y) in a.iter().zip(b) {
        ab += (x - ma) * (y - mb);
        aa += (x - ma) * (x - ma);
        bb += (y - mb) * (y - mb);
    }
    ab / (aa * bb).sqrt().max(1e-12)
}

fn files(root: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    let mut out = BTreeMap::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(dir) = stack.pop() {
        for e in std::fs::read_dir(&dir).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.insert(
                    p.strip_prefix(root).unwrap().to_path_buf(),
                    std::fs::read(&p).unwrap(),
                );
            }
        }
    }
    out
}

// ---------------------------------------------------------------------------------------------
// One shared workspace for the geometric and photometric checks.

fn small() -> SynthOptions {
    SynthOptions {
        subjects: 2,
        seed: 11,
        width: 192,
        height: 256,
        cameras: 8,
        dense_points: 1500,
        test_every: 2,
        fail_every: 0,
    }
}

struct Shared {
    _dir: tempfile::TempDir,
    root: PathBuf,
    summary: SynthSummary,
}

fn shared() -> &'static Shared {
    static SHARED: OnceLock<Shared> = OnceLock::new();
    SHARED.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path().join("ws");
        let summary = generate_workspace(&root, &small(), &NoProgress).unwrap();
        Shared {
            _dir: dir,
            root,
            summary,
        }
    })
}

/// Subject 0 of the shared workspace: model, dense cloud and images by name.
struct Subject {
    cams: BTreeMap<u32, Cam>,
    imgs: Vec<Img>,
    pts: BTreeMap<u64, Pt>,
    dense: Vec<([f64; 3], [f64; 3])>,
    vis: Vec<Vec<u32>>,
    pixels: Vec<(usize, usize, Vec<u8>)>,
}

fn subject0() -> &'static Subject {
    static S: OnceLock<Subject> = OnceLock::new();
    S.get_or_init(|| {
        let ws = shared().root.join("s000");
        let (cams, imgs, pts) = read_sparse(&ws.join("sparse/0"));
        let (dense, vis) = read_dense(&ws.join("dense"));
        let pixels = imgs
            .iter()
            .map(|im| read_png(&ws.join("images").join(&im.name)))
            .collect();
        Subject {
            cams,
            imgs,
            pts,
            dense,
            vis,
            pixels,
        }
    })
}

/// Cosine between the normal and the direction to the camera.
fn facing(img: &Img, x: [f64; 3], n: [f64; 3]) -> f64 {
    let c = centre(img);
    let v = [c[0] - x[0], c[1] - x[1], c[2] - x[2]];
    let len = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    (n[0] * v[0] + n[1] * v[1] + n[2] * v[2]) / len
}

// ---------------------------------------------------------------------------------------------

#[test]
fn workspace_layout_and_subject_list() {
    let s = shared();
    assert_eq!(s.summary.subjects.len(), 2);
    for (i, sub) in s.summary.subjects.iter().enumerate() {
        assert_eq!(sub.id, format!("s{i:03}"));
        assert_eq!(sub.frontal, "cam_04.png", "middle of 8 cameras");
        assert!(!sub.failed && sub.failure.is_none());
        assert_eq!(sub.dense_points, 1500);
        for name in (1..=8).map(|k| format!("images/cam_{k:02}.png")) {
            assert!(sub.workspace.join(name).is_file());
        }
        for f in ["cameras", "images", "points3D"] {
            assert!(sub.workspace.join(format!("sparse/0/{f}.bin")).is_file());
            assert!(sub.workspace.join(format!("sparse/0/{f}.txt")).is_file());
        }
    }
    assert_eq!(s.summary.subjects[0].split, Split::Train);
    assert_eq!(s.summary.subjects[1].split, Split::Test);

    let text = std::fs::read_to_string(s.root.join("subjects.toml")).unwrap();
    let list: toml::Table = toml::from_str(&text).unwrap();
    let subjects = list["subject"].as_array().unwrap();
    assert_eq!(subjects.len(), 2);
    assert_eq!(subjects[1]["id"].as_str(), Some("s001"));
    assert_eq!(subjects[1]["workspace"].as_str(), Some("s001"));
    assert_eq!(subjects[1]["frontal"].as_str(), Some("cam_04.png"));
    assert_eq!(subjects[1]["split"].as_str(), Some("test"));
    // The builder's own reader accepts it.
    let specs = porepatch::build::subjects::read_subjects(&s.root.join("subjects.toml")).unwrap();
    assert_eq!(specs.len(), 2);
    assert_eq!(specs[0].workspace, s.root.join("s000"));
}

#[test]
fn sparse_model_is_exact() {
    let s = subject0();
    assert_eq!(s.imgs.len(), 8);
    assert!(
        (200..=4000).contains(&s.pts.len()),
        "{} points",
        s.pts.len()
    );
    let by_id: BTreeMap<u32, &Img> = s.imgs.iter().map(|im| (im.id, im)).collect();
    let mut observations = 0;
    for (k, im) in s.imgs.iter().enumerate() {
        assert_eq!(im.id as usize, k + 1);
        assert_eq!(im.name, format!("cam_{:02}.png", k + 1));
        let cam = &s.cams[&im.cam];
        assert_eq!((cam.w, cam.h), (192, 256));
        for (idx, (xy, id)) in im.pts.iter().enumerate() {
            assert!(xy[0] >= 0.0 && xy[1] >= 0.0 && xy[0] < cam.w as f64 && xy[1] < cam.h as f64);
            if *id == u64::MAX {
                continue;
            }
            observations += 1;
            let p = &s.pts[id];
            let [x, y] = project(cam, im, p.xyz);
            assert!(
                (x - xy[0]).abs() < 1e-8 && (y - xy[1]).abs() < 1e-8,
                "{} {id}: {xy:?} vs {x} {y}",
                im.name
            );
            assert!(
                p.track.contains(&(im.id, idx as u32)),
                "2D point not in the track"
            );
        }
    }
    let mut track_total = 0;
    for (id, p) in &s.pts {
        assert_eq!(p.err, 0.0);
        assert!(p.track.len() >= 2);
        track_total += p.track.len();
        for &(image, idx) in &p.track {
            assert_eq!(
                by_id[&image].pts[idx as usize].1, *id,
                "track element points back"
            );
        }
    }
    assert_eq!(track_total, observations);

    // The text model says exactly the same as the binary one (crate readers, both forms).
    let dir = shared().root.join("s000/sparse/0");
    let bin = porepatch::colmap::read_binary(&dir).unwrap();
    let txt = porepatch::colmap::read_text(&dir).unwrap();
    assert_eq!(bin, txt);
}

#[test]
fn dense_points_project_into_their_views() {
    let s = subject0();
    assert_eq!(s.dense.len(), 1500);
    let mut views = 0;
    for ((x, n), vis) in s.dense.iter().zip(&s.vis) {
        let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
        assert!((len - 1.0).abs() < 1e-6);
        assert!(vis.len() >= 2 && vis.windows(2).all(|w| w[0] < w[1]));
        for &k in vis {
            let im = &s.imgs[k as usize];
            let cam = &s.cams[&im.cam];
            let [u, v] = project(cam, im, *x);
            assert!(u >= 0.0 && v >= 0.0 && u < cam.w as f64 && v < cam.h as f64);
            assert!(facing(im, *x, *n) > 0.0, "listed view must face the point");
            // The rendered scene is not background there.
            assert!(sample(&s.pixels[k as usize], u.max(1.0), v.max(1.0)).unwrap_or(255.0) > 14.0);
        }
        views += vis.len();
    }
    // The frontal camera sees most points; the average point is seen by several cameras.
    let frontal = s.vis.iter().filter(|v| v.contains(&3)).count();
    assert!(frontal > s.dense.len() / 2, "frontal sees {frontal}");
    assert!(views as f64 / s.dense.len() as f64 > 3.0);
}

/// Pairs of adjacent cameras that both see a dense point well (no more than ~50° off-axis).
fn good_pairs(s: &Subject) -> Vec<(usize, usize, usize)> {
    let mut out = Vec::new();
    for (i, ((x, n), vis)) in s.dense.iter().zip(&s.vis).enumerate() {
        for w in vis.windows(2) {
            let (a, b) = (w[0] as usize, w[1] as usize);
            if b == a + 1 && facing(&s.imgs[a], *x, *n) > 0.65 && facing(&s.imgs[b], *x, *n) > 0.65
            {
                out.push((i, a, b));
            }
        }
    }
    out
}

#[test]
fn intensity_is_photo_consistent_across_views() {
    let s = subject0();
    let pairs = good_pairs(s);
    assert!(pairs.len() > 1000, "{} pairs", pairs.len());
    let mut diffs = Vec::new();
    let (mut same, mut other) = (Vec::new(), Vec::new());
    for (k, &(i, a, b)) in pairs.iter().enumerate() {
        let pa = project(&s.cams[&s.imgs[a].cam], &s.imgs[a], s.dense[i].0);
        let pb = project(&s.cams[&s.imgs[b].cam], &s.imgs[b], s.dense[i].0);
        let (Some(va), Some(vb)) = (
            sample(&s.pixels[a], pa[0], pa[1]),
            sample(&s.pixels[b], pb[0], pb[1]),
        ) else {
            continue;
        };
        diffs.push((va - vb).abs());
        same.push((va, vb));
        // A different point seen by camera b, for contrast.
        let (j, _, c) = pairs[(k * 7919 + 13) % pairs.len()];
        let pc = project(&s.cams[&s.imgs[c].cam], &s.imgs[c], s.dense[j].0);
        if let Some(vc) = sample(&s.pixels[c], pc[0], pc[1]) {
            other.push((va, vc));
        }
    }
    diffs.sort_by(f64::total_cmp);
    let median = diffs[diffs.len() / 2];
    let p90 = diffs[diffs.len() * 9 / 10];
    let corr = |v: &[(f64, f64)]| {
        let (a, b): (Vec<f64>, Vec<f64>) = v.iter().copied().unzip();
        ncc(&a, &b)
    };
    let (cs, co) = (corr(&same), corr(&other));
    eprintln!(
        "photo-consistency: median |Δ| {median:.2}, p90 {p90:.2}, corr same {cs:.3}, other {co:.3}"
    );
    assert!(median < 8.0 && p90 < 20.0, "median {median} p90 {p90}");
    assert!(cs > 0.9 && cs > co + 0.3, "same {cs} other {co}");
}

#[test]
fn adjacent_views_of_a_point_correlate_and_other_points_do_not() {
    let s = subject0();
    let pairs = good_pairs(s);
    let (mut pos, mut neg) = (Vec::new(), Vec::new());
    for (k, &(i, a, b)) in pairs.iter().enumerate().step_by(3) {
        let pa = project(&s.cams[&s.imgs[a].cam], &s.imgs[a], s.dense[i].0);
        let pb = project(&s.cams[&s.imgs[b].cam], &s.imgs[b], s.dense[i].0);
        let (Some(ta), Some(tb)) = (patch(&s.pixels[a], pa, 5), patch(&s.pixels[b], pb, 5)) else {
            continue;
        };
        pos.push(ncc(&ta, &tb));
        let (j, _, c) = pairs[(k * 104_729 + 17) % pairs.len()];
        let x = s.dense[j].0;
        let far = (x[0] - s.dense[i].0[0]).hypot(x[1] - s.dense[i].0[1]) > 0.01;
        let pc = project(&s.cams[&s.imgs[c].cam], &s.imgs[c], x);
        if let (true, Some(tc)) = (far, patch(&s.pixels[c], pc, 5)) {
            neg.push(ncc(&ta, &tc));
        }
    }
    assert!(
        pos.len() > 300 && neg.len() > 300,
        "{} {}",
        pos.len(),
        neg.len()
    );
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let high = pos.iter().filter(|&&v| v > 0.7).count() as f64 / pos.len() as f64;
    let (mp, mn) = (mean(&pos), mean(&neg));
    let abs_neg = neg.iter().map(|v| v.abs()).sum::<f64>() / neg.len() as f64;
    eprintln!(
        "NCC: positives mean {mp:.3} ({:.1}% > 0.7), negatives mean {mn:.3}, |neg| {abs_neg:.3}",
        100.0 * high
    );
    assert!(
        mp > 0.8 && high > 0.9,
        "positives mean {mp}, {high} above 0.7"
    );
    assert!(
        mn.abs() < 0.1 && abs_neg < 0.3,
        "negatives mean {mn}, |neg| {abs_neg}"
    );
}

#[test]
fn frontal_image_shows_pores() {
    let s = subject0();
    let (w, h, px) = &s.pixels[3];
    let at = |c: usize, r: usize| i32::from(px[r * w + c]);
    // Background corners are dark.
    assert!(at(0, 0) < 40 && at(w - 1, 0) < 40 || at(0, h - 1) < 40);
    let (mut skin, mut minima) = (0usize, 0usize);
    for r in 4..h - 4 {
        for c in 4..w - 4 {
            let v = at(c, r);
            // Skin only: the whole 9×9 neighbourhood is lit.
            if (0..81).any(|k| at(c + k % 9 - 4, r + k / 9 - 4) < 50) {
                continue;
            }
            skin += 1;
            let strict = (0..9)
                .filter(|&k| k != 4)
                .all(|k| at(c + k % 3 - 1, r + k / 3 - 1) > v);
            let mean = (0..81)
                .map(|k| at(c + k % 9 - 4, r + k / 9 - 4))
                .sum::<i32>()
                / 81;
            if strict && v < mean - 10 {
                minima += 1;
            }
        }
    }
    let density = minima as f64 / skin as f64;
    eprintln!(
        "frontal: {skin} skin pixels, {minima} dark minima ({:.2} per 100 px)",
        100.0 * density
    );
    assert!(skin > w * h / 3);
    // Pores every few pixels, not noise everywhere: 0.4–8 distinct dark minima per 100 px.
    assert!((0.004..0.08).contains(&density), "density {density}");
}

#[test]
fn scene_helpers_match_the_files() {
    let scene = SynthScene::new(&small(), 0).unwrap();
    let s = subject0();
    let view = scene.render(3).unwrap();
    assert_eq!(
        view.pixels, s.pixels[3].2,
        "render() gives exactly the written PNG"
    );
    let cam = &scene.cameras()[3];
    assert_eq!(cam.cam_from_world.qvec, s.imgs[3].q);
    let mut checked = 0;
    for (i, (x, n)) in s.dense.iter().enumerate().take(300) {
        let [u, v] = scene.surface_point_to_pixel(3, *x).unwrap();
        let [pu, pv] = project(&s.cams[&4], &s.imgs[3], *x);
        assert!((u - pu).abs() < 1e-9 && (v - pv).abs() < 1e-9);
        let seen = scene.visible(3, &view, *x, *n);
        assert_eq!(seen, s.vis[i].contains(&3));
        if seen && facing(&s.imgs[3], *x, *n) > 0.5 {
            // The depth map holds the point's camera depth at its pixel (within the slope of a
            // half-pixel offset).
            let d = f64::from(view.depth[(v as usize) * view.width as usize + u as usize]);
            assert!((d - to_cam(&s.imgs[3], *x)[2]).abs() < 2e-3);
            checked += 1;
        }
        // The true surface passes through the (f32-rounded) dense point.
        let p = scene.surface_point(x[0], x[1]).unwrap();
        assert!((p.xyz[2] - x[2]).abs() < 1e-6);
        assert!((p.normal[0] - n[0]).abs() < 1e-5 && (p.normal[2] - n[2]).abs() < 1e-5);
        assert!((0.0..1.0).contains(&scene.albedo(p.xyz)));
    }
    assert!(checked > 100);
    assert!(scene.render(8).is_err());
}

fn tiny(seed: u64) -> SynthOptions {
    SynthOptions {
        subjects: 2,
        seed,
        width: 96,
        height: 128,
        cameras: 4,
        dense_points: 300,
        test_every: 0,
        fail_every: 2,
    }
}

fn generate_in_pool(threads: usize, out: &Path, options: &SynthOptions) -> SynthSummary {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap();
    pool.install(|| generate_workspace(out, options, &NoProgress))
        .unwrap()
}

#[test]
fn output_is_deterministic_and_thread_independent() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b, c) = (
        dir.path().join("a"),
        dir.path().join("b"),
        dir.path().join("c"),
    );
    let sa = generate_in_pool(1, &a, &tiny(5));
    let sb = generate_in_pool(2, &b, &tiny(5));
    assert_eq!(sa.subjects.len(), sb.subjects.len());
    let (fa, fb) = (files(&a), files(&b));
    assert!(fa.len() > 10);
    assert_eq!(fa.keys().collect::<Vec<_>>(), fb.keys().collect::<Vec<_>>());
    for (name, bytes) in &fa {
        assert!(
            bytes == &fb[name],
            "{} differs between 1 and 2 threads",
            name.display()
        );
    }
    // Another seed gives other images.
    generate_in_pool(2, &c, &tiny(6));
    let fc = files(&c);
    let name = Path::new("s000/images/cam_01.png");
    assert_ne!(fa[name], fc[name]);
}

#[test]
fn failing_subjects_are_broken_in_every_way_and_stale_files_go() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("ws");
    let mut options = tiny(3);
    options.subjects = 3;
    options.cameras = 2;
    options.fail_every = 0;
    generate_workspace(&out, &options, &NoProgress).unwrap();
    assert!(out.join("s000/sparse/0/images.bin").is_file());

    options.fail_every = 1;
    let summary = generate_workspace(&out, &options, &NoProgress).unwrap();
    let kinds: Vec<_> = summary.subjects.iter().map(|s| s.failure).collect();
    assert_eq!(
        kinds,
        [
            Some(SynthFailure::MissingSparse),
            Some(SynthFailure::TruncatedSparse),
            Some(SynthFailure::MissingDense)
        ]
    );
    assert!(summary.subjects.iter().all(|s| s.failed));
    assert!(
        !out.join("s000/sparse").exists(),
        "stale sparse model removed"
    );
    assert!(out.join("s000/dense/fused.ply").is_file());
    assert!(porepatch::colmap::read_model(out.join("s001/sparse/0")).is_err());
    assert!(!out.join("s001/sparse/0/images.txt").exists());
    assert!(!out.join("s002/dense").exists() && summary.subjects[2].dense_points == 0);
    assert!(porepatch::colmap::read_model(out.join("s002/sparse/0")).is_ok());
    for s in &summary.subjects {
        assert!(s.workspace.join("images/cam_01.png").is_file());
    }
    // Subjects are still listed, so that a builder records them as failed.
    let text = std::fs::read_to_string(out.join("subjects.toml")).unwrap();
    assert_eq!(text.matches("[[subject]]").count(), 3);
}

#[test]
fn odd_options_are_rejected_before_anything_is_written() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("never");
    let base = tiny(1);
    let bad = [
        SynthOptions {
            subjects: 0,
            ..base.clone()
        },
        SynthOptions {
            subjects: 10_001,
            ..base.clone()
        },
        SynthOptions {
            width: 0,
            ..base.clone()
        },
        SynthOptions {
            height: 31,
            ..base.clone()
        },
        SynthOptions {
            width: 4097,
            ..base.clone()
        },
        SynthOptions {
            cameras: 1,
            ..base.clone()
        },
        SynthOptions {
            cameras: 65,
            ..base.clone()
        },
        SynthOptions {
            dense_points: 0,
            ..base.clone()
        },
        SynthOptions {
            dense_points: usize::MAX,
            ..base.clone()
        },
    ];
    for options in bad {
        let err = generate_workspace(&out, &options, &NoProgress).unwrap_err();
        assert!(
            matches!(err, Error::InvalidInput { .. }),
            "{options:?}: {err}"
        );
        assert!(SynthScene::new(&options, 0).is_err());
    }
    assert!(!out.exists());
    // A file where the output directory should be is an I/O error, not a panic.
    std::fs::write(&out, b"x").unwrap();
    assert!(matches!(
        generate_workspace(&out, &base, &NoProgress),
        Err(Error::Io { .. })
    ));
    // Extreme but valid: the smallest images, two cameras, one dense point.
    let minimal = SynthOptions {
        width: 32,
        height: 32,
        cameras: 2,
        dense_points: 1,
        subjects: 1,
        ..base
    };
    let summary = generate_workspace(&dir.path().join("min"), &minimal, &NoProgress).unwrap();
    assert!(summary.subjects[0].dense_points <= 1);
}

#[test]
fn default_options_are_the_documented_rig() {
    let d = SynthOptions::default();
    assert_eq!((d.width, d.height, d.cameras), (480, 640, 16));
    assert!(d.validate().is_ok());
    let scene = SynthScene::new(&SynthOptions { subjects: 1, ..d }, 0).unwrap();
    let cams = scene.cameras();
    assert_eq!(cams[7].name, "cam_08.png");
    // Yaw spans about ±40° around the face; distances 0.6–1 m.
    let yaw = |k: usize| {
        let c = cams[k].center();
        c[0].atan2(-c[2]).to_degrees()
    };
    assert!((yaw(0) + 40.0).abs() < 2.0 && (yaw(15) - 40.0).abs() < 2.0 && yaw(7).abs() < 4.0);
    for cam in cams {
        let c = cam.center();
        let dist = (c[0] * c[0] + c[1] * c[1] + c[2] * c[2]).sqrt();
        assert!((0.6..1.0).contains(&dist));
        let [fx, fy, cx, cy] = cam.params;
        assert!(
            fx > 1000.0
                && (fx - fy).abs() < 0.01 * fx
                && (cx - 240.0).abs() < 10.0
                && (cy - 320.0).abs() < 10.0
        );
    }
}
