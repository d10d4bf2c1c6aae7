//! Bad COLMAP input gives a clear error naming the file, the record and the rule broken;
//! never a panic, never a guess.

mod colmap_common;

use colmap_common::{small_model, Files, STEMS};
use porepatch::colmap::write::{write_binary, write_fused_ply, write_text, DensePoint};
use porepatch::colmap::{
    parse_depth_map, parse_fused_ply, parse_fused_vis, read_binary, read_binary_from_bytes,
    read_fused_vis, read_model, read_text, read_text_from_bytes, Reconstruction,
};
use porepatch::Error;

fn message<T: std::fmt::Debug>(r: porepatch::Result<T>) -> String {
    match r {
        Ok(v) => panic!("expected an error, got {v:?}"),
        Err(e) => e.to_string(),
    }
}

fn assert_has(msg: &str, parts: &[&str]) {
    for p in parts {
        assert!(msg.contains(p), "{msg:?} lacks {p:?}");
    }
}

/// Writes `rec` in both formats and returns both errors.
fn both_errors(rec: &Reconstruction) -> (String, String) {
    let dir = tempfile::tempdir().unwrap();
    write_binary(dir.path(), rec).unwrap();
    write_text(dir.path(), rec).unwrap();
    (
        message(read_binary(dir.path())),
        message(read_text(dir.path())),
    )
}

#[test]
fn missing_files_are_named() {
    for stem in ["cameras", "images", "points3D"] {
        let dir = tempfile::tempdir().unwrap();
        write_binary(dir.path(), &small_model()).unwrap();
        std::fs::remove_file(dir.path().join(format!("{stem}.bin"))).unwrap();
        let err = read_binary(dir.path()).unwrap_err();
        assert!(matches!(&err, Error::Io { path, .. } if path.ends_with(format!("{stem}.bin"))));
        // read_model finds no complete model and lists what is missing.
        assert_has(
            &message(read_model(dir.path())),
            &["missing", &format!("{stem}.bin")],
        );
    }
    let empty = tempfile::tempdir().unwrap();
    assert_has(
        &message(read_model(empty.path())),
        &["cameras.bin", "cameras.txt"],
    );
    assert!(read_model(empty.path().join("nope")).is_err());
}

#[test]
fn rigs_without_frames_and_frames_without_rigs() {
    for (gone, named) in [("frames", "frames.bin"), ("rigs", "rigs.bin")] {
        let dir = tempfile::tempdir().unwrap();
        write_binary(dir.path(), &small_model()).unwrap();
        std::fs::remove_file(dir.path().join(format!("{gone}.bin"))).unwrap();
        assert_has(&message(read_binary(dir.path())), &[named, "missing"]);
    }
}

#[test]
fn binary_truncated_at_every_offset_is_an_error_naming_the_file() {
    let full = Files::of(&small_model(), "bin");
    for (i, stem) in STEMS.iter().enumerate() {
        let len = full.bytes_of(i).len();
        for cut in 0..len {
            let mut files = full.clone();
            files.file_mut(i).unwrap().truncate(cut);
            let msg = message(read_binary_from_bytes(&files.bytes()));
            assert!(
                msg.starts_with(&format!("{stem}.bin: ")),
                "{stem} cut at {cut}: {msg}"
            );
        }
    }
}

#[test]
fn text_truncated_at_every_offset_never_panics() {
    let full = Files::of(&small_model(), "txt");
    for i in 0..STEMS.len() {
        let len = full.bytes_of(i).len();
        for cut in 0..len {
            let mut files = full.clone();
            files.file_mut(i).unwrap().truncate(cut);
            let _ = read_text_from_bytes(&files.bytes());
        }
    }
}

#[test]
fn unknown_camera_model_is_refused_not_guessed() {
    let full = Files::of(&small_model(), "bin");
    for id in [18i32, 99, -1] {
        let mut files = full.clone();
        // u64 count, then camera 1: u32 camera_id, i32 model.
        files.cameras[12..16].copy_from_slice(&id.to_le_bytes());
        let msg = message(read_binary_from_bytes(&files.bytes()));
        assert_has(
            &msg,
            &[
                "cameras.bin: camera 1: ",
                &format!("unsupported camera model {id}"),
            ],
        );
    }
    let mut files = Files::of(&small_model(), "txt");
    let text = String::from_utf8(files.cameras.clone()).unwrap();
    // A 4.x name is read (its parameter count is known), so a PINHOLE line renamed to
    // SIMPLE_DIVISION (4 parameters either way) parses.
    files.cameras = text.replace("PINHOLE", "SIMPLE_DIVISION").into_bytes();
    assert!(read_text_from_bytes(&files.bytes()).is_ok());
    files.cameras = text.replace("PINHOLE", "EUCM").into_bytes();
    assert_has(
        &message(read_text_from_bytes(&files.bytes())),
        &["cameras.txt: line 4, camera 1: "],
    );
    files.cameras = text.replace("PINHOLE", "PINHOLEX").into_bytes();
    assert_has(
        &message(read_text_from_bytes(&files.bytes())),
        &["unsupported camera model \"PINHOLEX\""],
    );
}

#[test]
fn non_finite_values_are_refused() {
    let mut rec = small_model();
    rec.points3d.get_mut(&11).unwrap().xyz[1] = f64::NAN;
    let (bin, txt) = both_errors(&rec);
    assert_has(&bin, &["points3D.bin: point3D 11: ", "non-finite"]);
    assert_has(&txt, &["points3D.txt: line ", "point3D 11: ", "non-finite"]);

    let mut rec = small_model();
    rec.images.get_mut(&2).unwrap().points2d[1].xy[0] = f64::INFINITY;
    let (bin, txt) = both_errors(&rec);
    assert_has(&bin, &["images.bin: image 2: ", "point2D 1", "non-finite"]);
    assert_has(
        &txt,
        &["images.txt: line ", "image 2: ", "point2D 1", "non-finite"],
    );

    let mut rec = small_model();
    rec.images.get_mut(&1).unwrap().cam_from_world.tvec[2] = f64::NAN;
    assert_has(
        &both_errors(&rec).0,
        &["images.bin: image 1: ", "cam_from_world"],
    );

    let mut rec = small_model();
    rec.images.get_mut(&1).unwrap().cam_from_world.qvec = [0.0; 4];
    assert_has(
        &both_errors(&rec).0,
        &["images.bin: image 1: ", "not a rotation"],
    );

    let mut rec = small_model();
    rec.cameras.get_mut(&2).unwrap().params[4] = f64::NEG_INFINITY;
    let (bin, txt) = both_errors(&rec);
    assert_has(&bin, &["cameras.bin: camera 2: ", "parameter 4"]);
    assert_has(&txt, &["cameras.txt: line ", "camera 2: ", "parameter 4"]);

    let mut rec = small_model();
    rec.frames.get_mut(&1).unwrap().rig_from_world.qvec[0] = f64::NAN;
    assert_has(
        &both_errors(&rec).0,
        &["frames.bin: frame 1: ", "rig_from_world"],
    );
}

#[test]
fn duplicate_ids_are_refused() {
    let full = Files::of(&small_model(), "bin");
    // Camera 1 (PINHOLE): 24 bytes + 4 parameters, right after the count.
    let record = full.cameras[8..8 + 24 + 32].to_vec();
    let mut files = full.clone();
    files.cameras = [2u64.to_le_bytes().to_vec(), record.clone(), record].concat();
    assert_has(
        &message(read_binary_from_bytes(&files.bytes())),
        &["cameras.bin: camera 1: duplicate camera_id"],
    );

    let txt = Files::of(&small_model(), "txt");
    let dup_line = |bytes: &[u8], prefix: &str| {
        let text = String::from_utf8(bytes.to_vec()).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        let at = lines.iter().position(|l| l.starts_with(prefix)).unwrap();
        let mut out: Vec<&str> = lines[..=at].to_vec();
        out.extend(&lines[at..]);
        (out.join("\n") + "\n").into_bytes()
    };
    let mut files = txt.clone();
    files.points3d = dup_line(&txt.points3d, "12 ");
    assert_has(
        &message(read_text_from_bytes(&files.bytes())),
        &["points3D.txt: ", "point3D 12: duplicate"],
    );
    let mut files = txt.clone();
    files.frames = Some(dup_line(txt.frames.as_ref().unwrap(), "2 "));
    assert_has(
        &message(read_text_from_bytes(&files.bytes())),
        &["frames.txt: ", "frame 2: duplicate"],
    );
    // An image line and its points line, twice.
    let mut files = txt.clone();
    let text = String::from_utf8(txt.images.clone()).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    let at = lines.iter().position(|l| l.starts_with("1 ")).unwrap();
    let mut out = lines.clone();
    out.splice(at..at, [lines[at], lines[at + 1]]);
    files.images = (out.join("\n") + "\n").into_bytes();
    assert_has(
        &message(read_text_from_bytes(&files.bytes())),
        &["images.txt: ", "image 1: duplicate image_id"],
    );
}

#[test]
fn broken_references_are_refused() {
    let mut rec = small_model();
    rec.points3d.get_mut(&10).unwrap().track[1].image_id = 99;
    let (bin, txt) = both_errors(&rec);
    assert_has(
        &bin,
        &["points3D.bin: point3D 10: track element 1: image_id 99 not in images.bin"],
    );
    assert_has(
        &txt,
        &["points3D.txt: point3D 10: track element 1: image_id 99 not in images.txt"],
    );

    let mut rec = small_model();
    rec.points3d.get_mut(&10).unwrap().track[0].point2d_idx = 50;
    assert_has(
        &both_errors(&rec).0,
        &["point3D 10: track element 0: point2D_idx 50 out of range"],
    );

    let mut rec = small_model();
    rec.images.get_mut(&1).unwrap().points2d[4].point3d_id = Some(777);
    assert_has(
        &both_errors(&rec).0,
        &["images.bin: image 1: point2D 4: point3D_id 777 not in points3D.bin"],
    );

    // A 2D point that names a real 3D point whose track does not list it.
    let mut rec = small_model();
    rec.images.get_mut(&1).unwrap().points2d[4].point3d_id = Some(10);
    assert_has(
        &both_errors(&rec).0,
        &[
            "images.bin: image 1: point2D 4: names point3D 10",
            "does not list",
        ],
    );

    // A track element whose 2D point names another 3D point.
    let mut rec = small_model();
    rec.images.get_mut(&3).unwrap().points2d[0].point3d_id = Some(11);
    assert_has(
        &both_errors(&rec).0,
        &["points3D.bin: point3D 10: ", "names point3D 11"],
    );

    let mut rec = small_model();
    rec.images.get_mut(&2).unwrap().camera_id = 9;
    assert_has(
        &both_errors(&rec).0,
        &["images.bin: image 2: camera_id 9 not in cameras.bin"],
    );

    let mut rec = small_model();
    rec.frames.get_mut(&2).unwrap().rig_id = 9;
    assert_has(
        &both_errors(&rec).0,
        &["frames.bin: frame 2: rig_id 9 not in rigs.bin"],
    );

    let mut rec = small_model();
    rec.frames.remove(&2);
    let (bin, txt) = both_errors(&rec);
    assert_has(
        &bin,
        &["images.bin: image 3: not in any frame of frames.bin"],
    );
    assert_has(
        &txt,
        &["images.txt: image 3: not in any frame of frames.txt"],
    );

    let mut rec = small_model();
    rec.rigs.get_mut(&1).unwrap().sensors[0].1 = None;
    assert_has(
        &both_errors(&rec).0,
        &["rigs.bin: rig 1: ", "no sensor_from_rig pose", "image 2"],
    );

    let mut rec = small_model();
    rec.frames.get_mut(&1).unwrap().data[1].0.id = 3;
    assert_has(
        &both_errors(&rec).0,
        &["frames.bin: frame 1: ", "not in rig 1"],
    );
}

#[test]
fn wrong_parameter_count_in_text() {
    let mut files = Files::of(&small_model(), "txt");
    let text = String::from_utf8(files.cameras.clone()).unwrap();
    files.cameras = text.replace(" 0.03\n", "\n").into_bytes();
    assert_has(
        &message(read_text_from_bytes(&files.bytes())),
        &[
            "cameras.txt: line ",
            "camera 3: ",
            "SIMPLE_RADIAL takes 4 parameters, found 3",
        ],
    );
    let mut files = Files::of(&small_model(), "txt");
    let text = String::from_utf8(files.points3d.clone()).unwrap();
    files.points3d = text.replacen(" 3 0\n", " 3\n", 1).into_bytes();
    assert_has(
        &message(read_text_from_bytes(&files.bytes())),
        &["points3D.txt: line ", "POINT2D_IDX"],
    );
}

#[test]
fn hostile_counts_fail_fast_without_allocating() {
    let full = Files::of(&small_model(), "bin");
    for (i, stem) in STEMS.iter().enumerate() {
        let mut files = full.clone();
        files.file_mut(i).unwrap()[..8].copy_from_slice(&u64::MAX.to_le_bytes());
        let msg = message(read_binary_from_bytes(&files.bytes()));
        assert_has(&msg, &[&format!("{stem}.bin: header: "), "cannot fit"]);
    }
    // images.bin: image 3 is first (record order 3, 1, 2); its points2D count follows the
    // name "solo 0002.jpg\0".
    let mut files = full.clone();
    let at = 8 + 4 + 56 + 4 + "solo 0002.jpg".len() + 1;
    files.images[at..at + 8].copy_from_slice(&(u64::MAX / 2).to_le_bytes());
    assert_has(
        &message(read_binary_from_bytes(&files.bytes())),
        &["images.bin: image 3: points2D count", "cannot fit"],
    );
}

#[test]
fn bad_names_and_trailing_bytes() {
    let full = Files::of(&small_model(), "bin");
    let mut files = full.clone();
    let at = 8 + 4 + 56 + 4;
    files.images[at] = 0xff;
    assert_has(
        &message(read_binary_from_bytes(&files.bytes())),
        &["images.bin: image 3: name", "UTF-8"],
    );
    let mut files = full.clone();
    files.points3d.push(0);
    assert_has(
        &message(read_binary_from_bytes(&files.bytes())),
        &["points3D.bin: end of file: 1 trailing bytes"],
    );
}

fn ply_header(props: &[&str], n: usize) -> String {
    let mut h = format!("ply\nformat ascii 1.0\nelement vertex {n}\n");
    for p in props {
        h += &format!("property float {p}\n");
    }
    h + "end_header\n"
}

#[test]
fn ply_errors() {
    for missing in ["x", "y", "z"] {
        let props: Vec<&str> = ["x", "y", "z"]
            .into_iter()
            .filter(|p| *p != missing)
            .collect();
        let text = ply_header(&props, 1) + "1 2\n";
        let msg = message(parse_fused_ply("fused.ply", text.as_bytes()));
        assert_has(
            &msg,
            &["fused.ply: header: ", &format!("no property {missing}")],
        );
    }
    let partial_normal = ply_header(&["x", "y", "z", "nx"], 1) + "1 2 3 4\n";
    assert_has(
        &message(parse_fused_ply("fused.ply", partial_normal.as_bytes())),
        &["no property ny"],
    );
    let short = ply_header(&["x", "y", "z"], 2) + "1 2 3\n4 5\n";
    assert_has(
        &message(parse_fused_ply("fused.ply", short.as_bytes())),
        &["fused.ply: vertex 1: z", "truncated"],
    );
    let nan = ply_header(&["x", "y", "z"], 1) + "1 nan 3\n";
    assert_has(
        &message(parse_fused_ply("fused.ply", nan.as_bytes())),
        &["fused.ply: vertex 0: ", "non-finite"],
    );
    let float_colour = "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n\
                        property float z\nproperty float red\nproperty float green\nproperty float blue\nend_header\n";
    assert_has(
        &message(parse_fused_ply("fused.ply", float_colour.as_bytes())),
        &["red has type float"],
    );
    assert_has(
        &message(parse_fused_ply("fused.ply", b"PLY\n")),
        &["not a PLY file"],
    );
    assert_has(
        &message(parse_fused_ply("fused.ply", b"ply\nformat ascii 1.0\n")),
        &["no end_header"],
    );
    let no_vertex = "ply\nformat ascii 1.0\nelement face 0\nend_header\n";
    assert_has(
        &message(parse_fused_ply("fused.ply", no_vertex.as_bytes())),
        &["no vertex element"],
    );
    let bad_type = "ply\nformat ascii 1.0\nelement vertex 1\nproperty float128 x\nend_header\n";
    assert_has(
        &message(parse_fused_ply("fused.ply", bad_type.as_bytes())),
        &["unknown property type \"float128\""],
    );
    // Elements of empty records are skipped without looping over their (huge) count.
    let empty = "ply\nformat ascii 1.0\nelement junk 18446744073709551615\nelement vertex 1\n\
                 property float x\nproperty float y\nproperty float z\nend_header\n1 2 3\n";
    assert_eq!(
        parse_fused_ply("fused.ply", empty.as_bytes())
            .unwrap()
            .len(),
        1
    );
    // A binary file whose vertex count exceeds its bytes fails before allocating.
    let huge = "ply\nformat binary_little_endian 1.0\nelement vertex 1000000000000000\nproperty float x\nproperty float y\nproperty float z\nend_header\n";
    assert_has(
        &message(parse_fused_ply("fused.ply", huge.as_bytes())),
        &["truncated"],
    );
    // Truncated binary, at every offset of the body.
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("fused.ply");
    let pts: Vec<DensePoint> = (0..3)
        .map(|i| DensePoint {
            xyz: [i as f32; 3],
            normal: [0.0, 0.0, 1.0],
            rgb: [1, 2, 3],
        })
        .collect();
    write_fused_ply(&path, &pts).unwrap();
    let bytes = std::fs::read(&path).unwrap();
    for cut in 0..bytes.len() {
        assert!(
            parse_fused_ply("fused.ply", &bytes[..cut]).is_err(),
            "cut at {cut}"
        );
    }
}

#[test]
fn vis_errors() {
    let mut bytes = 3u64.to_le_bytes().to_vec();
    for n in [1u32, 0, 2] {
        bytes.extend_from_slice(&n.to_le_bytes());
        for k in 0..n {
            bytes.extend_from_slice(&k.to_le_bytes());
        }
    }
    assert_eq!(
        parse_fused_vis("fused.ply.vis", &bytes, 3).unwrap(),
        vec![vec![0], vec![], vec![0, 1]]
    );
    assert_has(
        &message(parse_fused_vis("fused.ply.vis", &bytes, 4)),
        &["fused.ply.vis: header: point count 3 differs from the 4 vertices"],
    );
    for cut in 0..bytes.len() {
        assert!(parse_fused_vis("fused.ply.vis", &bytes[..cut], 3).is_err());
    }
    let mut long = bytes.clone();
    long.push(9);
    assert_has(
        &message(parse_fused_vis("fused.ply.vis", &long, 3)),
        &["trailing"],
    );
    let mut hostile = 1u64.to_le_bytes().to_vec();
    hostile.extend_from_slice(&u32::MAX.to_le_bytes());
    assert_has(
        &message(parse_fused_vis("fused.ply.vis", &hostile, 1)),
        &["point 0: visible image count", "cannot fit"],
    );
    let dir = tempfile::tempdir().unwrap();
    assert!(matches!(
        read_fused_vis(dir.path().join("none.vis"), 0),
        Err(Error::Io { .. })
    ));
}

#[test]
fn depth_map_errors() {
    let body = |n: usize| vec![0u8; 4 * n];
    let with = |header: &str, n: usize| [header.as_bytes().to_vec(), body(n)].concat();
    assert!(parse_depth_map("d.bin", &with("2&3&1&", 6)).is_ok());
    assert!(parse_depth_map("d.bin", &with(" 2& 3& 1&", 6)).is_ok());
    for (header, n, part) in [
        ("abc", 0, "expected the width"),
        ("2&3&1", 6, "expected '&' after the channels"),
        ("2,3,1,", 6, "expected '&' after the width"),
        ("2&&1&", 6, "expected the height"),
        ("0&3&1&", 0, "width is 0"),
        ("2&3&-1&", 6, "expected the channels"),
        ("99999999999999999999999&1&1&", 0, "width"),
        ("4294967296&4294967296&4294967296&", 0, "overflows"),
    ] {
        let msg = message(parse_depth_map("d.bin", &with(header, n)));
        assert_has(&msg, &["d.bin: header: ", part]);
    }
    assert_has(
        &message(parse_depth_map("d.bin", &with("2&3&1&", 5))),
        &["d.bin: data: ", "truncated"],
    );
    assert_has(
        &message(parse_depth_map("d.bin", &with("2&3&1&", 7))),
        &["trailing bytes"],
    );
    assert_has(
        &message(parse_depth_map("d.bin", b"")),
        &["d.bin: header: "],
    );
}
