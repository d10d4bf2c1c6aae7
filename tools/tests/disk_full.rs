//! Writes that fail for lack of space (issue 9 §3): a commit and a build against a file size
//! limit (`ulimit -f`, a real EFBIG from the kernel, available everywhere) and against a full
//! 512 KiB tmpfs (a real ENOSPC, where user namespaces allow mounting one). The command exits 3
//! (I/O) saying the write failed for lack of space — never "invalid input" — and the store it
//! was writing still verifies.

mod common;

use std::process::{Command, Output};

use common::{ok, s, stderr, EPOCH};

fn sh(script: &str, args: &[&str]) -> Output {
    Command::new("sh")
        .arg("-c")
        .arg(script)
        .arg(env!("CARGO_BIN_EXE_porepatch"))
        .args(args)
        .env("SOURCE_DATE_EPOCH", EPOCH)
        .output()
        .expect("spawn sh")
}

fn assert_write_failure(o: &Output, words: &[&str], what: &str) {
    let err = stderr(o);
    assert_eq!(
        o.status.code(),
        Some(3),
        "{what}: exit {:?}: {err}",
        o.status
    );
    assert!(words.iter().any(|w| err.contains(w)), "{what}: {err}");
    assert!(
        !err.contains("invalid"),
        "{what}: a full disk reads as bad input: {err}"
    );
}

#[test]
fn a_file_size_limit_fails_commit_and_build_as_io_and_the_store_verifies() {
    let dir = tempfile::tempdir().unwrap();
    let store = dir.path().join("store");
    // 64 KiB per file: the store config and refs fit, a shard does not. SIGXFSZ is ignored so
    // the write returns EFBIG instead of killing the process.
    let limited = "ulimit -f 64; trap '' XFSZ; exec \"$0\" \"$@\"";
    let o = sh(
        limited,
        &[
            "demo",
            "--procedural",
            "--out",
            s(&store),
            "--subjects",
            "2",
            "--labels",
            "60",
            "--views",
            "4",
        ],
    );
    assert_write_failure(&o, &["file size limit", "File too large"], "commit");
    ok(&["verify", s(&store)]);
    let ws = dir.path().join("ws");
    common::small_workspace(&ws);
    let build = [
        "build",
        "--workspace",
        s(&ws),
        "--store",
        s(&store),
        "--ref",
        "b",
    ];
    let o = sh(limited, &build);
    assert_write_failure(&o, &["file size limit", "File too large"], "build");
    ok(&["verify", s(&store)]);
    // Without the limit both complete: the failures were the limit's.
    ok(&build);
    ok(&["verify", s(&store)]);
}

#[test]
fn a_full_tmpfs_fails_commit_and_build_as_disk_full_and_the_store_verifies() {
    if !Command::new("unshare")
        .args(["-rm", "true"])
        .status()
        .is_ok_and(|s| s.success())
    {
        // Mounting needs a user namespace; the file size limit test covers the write failure.
        eprintln!(
            "NOTE: unshare -rm is not permitted here; the tmpfs (ENOSPC) variant did not run"
        );
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let ws = dir.path().join("ws");
    common::small_workspace(&ws);
    let mnt = dir.path().join("mnt");
    std::fs::create_dir(&mnt).unwrap();
    // In a private mount namespace: a 512 KiB tmpfs, a commit and a build into it (each must
    // fail with exit 3), then verify (must pass), all before the namespace and its tmpfs go.
    let script = format!(
        "mount -t tmpfs -o size=512k none {m} || exit 99
         \"$0\" demo --procedural --out {m}/store --subjects 2 --labels 60 --views 4 2>{m}/commit.err; echo \"commit $?\"; cat {m}/commit.err >&2
         \"$0\" build --workspace {ws} --store {m}/store --ref b 2>{m}/build.err; echo \"build $?\"; cat {m}/build.err >&2
         \"$0\" verify {m}/store >/dev/null; echo \"verify $?\"",
        m = s(&mnt),
        ws = s(&ws)
    );
    let o = Command::new("unshare")
        .args(["-rm", "sh", "-c", &script, env!("CARGO_BIN_EXE_porepatch")])
        .env("SOURCE_DATE_EPOCH", EPOCH)
        .output()
        .unwrap();
    if o.status.code() == Some(99) {
        // A user namespace that may not mount tmpfs: same as no namespace (see above).
        eprintln!(
            "NOTE: mounting a tmpfs is not permitted here; the tmpfs (ENOSPC) variant did not run"
        );
        return;
    }
    let out = String::from_utf8_lossy(&o.stdout).into_owned();
    let err = stderr(&o);
    assert!(
        out.contains("commit 3\n") && out.contains("build 3\n"),
        "{out}\n{err}"
    );
    assert!(
        out.contains("verify 0\n"),
        "the store must verify: {out}\n{err}"
    );
    assert_eq!(err.matches("disk full").count(), 2, "{err}");
    assert!(!err.contains("invalid"), "{err}");
}
