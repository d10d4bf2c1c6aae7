//! Kill-at-a-random-moment trials (issue 9 §3): every writing command — `demo --procedural`
//! (a commit), `build`, `mine`, `import ubc`, `export ubc`, `gc` — runs in a child process that
//! is SIGKILLed after a random delay (seeded; the seed and delay of each trial are printed).
//! After every kill: the store verifies, every ref holds its old or its new value; re-running
//! the command completes with the same version id (or output tree) as an uninterrupted run; and
//! `gc` then leaves no stray file. `POREPATCH_KILL_TRIALS=N` changes the trials per command.

mod common;

use std::collections::BTreeMap;
use std::os::unix::process::ExitStatusExt;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use common::{ok, s, EPOCH};
use porepatch::{NoProgress, RefExpect, Store, VersionId};

/// The tests of this file run one at a time: a process spawned by one test's thread briefly
/// holds (between fork and exec) every descriptor of the test process, including the other
/// test's store lock, which would make its `gc` find the store busy.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// Trials per command.
fn trials() -> u64 {
    std::env::var("POREPATCH_KILL_TRIALS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(50)
}

/// SplitMix64 of `seed`: the kill delay of a trial.
fn mix(seed: u64) -> u64 {
    let mut z = seed.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Runs `porepatch args` and SIGKILLs it after `delay` (if still running). Returns whether the
/// kill landed; a run that ended first must have succeeded.
fn run_killed(args: &[String], delay: Duration) -> bool {
    let mut child = Command::new(env!("CARGO_BIN_EXE_porepatch"))
        .args(args)
        .env("SOURCE_DATE_EPOCH", EPOCH)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn porepatch");
    let start = Instant::now();
    while start.elapsed() < delay {
        if child.try_wait().expect("poll child").is_some() {
            break;
        }
        std::thread::sleep(Duration::from_millis(2).min(delay));
    }
    let _ = child.kill();
    let out = child.wait_with_output().expect("wait for child");
    let killed = out.status.signal() == Some(9);
    assert!(
        killed || out.status.success(),
        "porepatch {args:?} failed on its own ({}): {}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    killed
}

/// Runs to completion and returns the wall time.
fn run_timed(args: &[String]) -> Duration {
    let start = Instant::now();
    let argv: Vec<&str> = args.iter().map(String::as_str).collect();
    ok(&argv);
    start.elapsed()
}

/// Every file under `dir` with its bytes (empty when `dir` is absent).
fn files(dir: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    let mut out = BTreeMap::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        let Ok(entries) = std::fs::read_dir(&d) else {
            continue;
        };
        for e in entries {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.insert(
                    p.strip_prefix(dir).unwrap().to_path_buf(),
                    std::fs::read(&p).unwrap(),
                );
            }
        }
    }
    out
}

/// The store verifies (objects, every readable version's tables and shards).
fn assert_verifies(store: &Store, context: &str) {
    let report = porepatch::load::verify_store(store, &NoProgress).expect("verify runs");
    assert!(
        report.problems.is_empty(),
        "{context}: {:?}",
        report.problems
    );
}

/// After gc: no temp file, nothing unreachable left (a second gc removes nothing).
fn assert_no_stray_files(store: &Store, context: &str) {
    store.gc().expect("gc");
    let again = store.gc().expect("second gc");
    assert_eq!(
        (again.removed, again.temp_removed),
        (0, 0),
        "{context}: {again:?}"
    );
    assert!(
        files(&store.root().join("tmp")).is_empty(),
        "{context}: tmp/ not empty"
    );
    assert_verifies(store, context);
}

/// One command under trial: its arguments, the ref it moves, and how to reset between trials.
struct Subject<'a> {
    name: &'a str,
    args: Vec<String>,
    store: &'a Store,
    /// The ref the command moves (`None`: it moves none).
    moves: Option<&'a str>,
    /// Restores the state before the command (ref at its old value, caches cleared).
    reset: &'a dyn Fn(),
    /// Extra checks after a kill and after the re-run.
    check: &'a dyn Fn(&str, bool),
}

fn run_trials(t: &Subject<'_>, seed_base: u64) {
    let refs_before = t.store.refs().unwrap();
    let old = t.moves.and_then(|r| t.store.read_ref(r).unwrap());
    // The shorter of two uninterrupted runs: kills land in [0, duration).
    (t.reset)();
    let first = run_timed(&t.args);
    (t.reset)();
    let duration = run_timed(&t.args).min(first);
    let new = t.moves.and_then(|r| t.store.read_ref(r).unwrap());
    (t.check)("uninterrupted", true);
    let (mut killed, mut completed) = (0, 0);
    for i in 0..trials() {
        (t.reset)();
        let seed = seed_base + i;
        let delay_us = mix(seed) % (duration.as_micros() as u64 + 1);
        let delay = Duration::from_micros(delay_us);
        let context = format!(
            "{} trial {i} (seed {seed}, kill after {delay:?} of {duration:?})",
            t.name
        );
        let landed = run_killed(&t.args, delay);
        if landed {
            killed += 1;
        } else {
            completed += 1;
        }
        assert_verifies(t.store, &context);
        for (name, value) in &refs_before {
            let now = t.store.read_ref(name).unwrap();
            let allowed = Some(name.as_str()) == t.moves && now == new;
            assert!(
                now == Some(*value) || allowed,
                "{context}: ref {name} = {now:?}"
            );
        }
        if let Some(r) = t.moves {
            let now = t.store.read_ref(r).unwrap();
            assert!(
                now == old || now == new,
                "{context}: ref {r} = {now:?}, old {old:?}, new {new:?}"
            );
        }
        (t.check)(&context, false);
        run_timed(&t.args);
        if let Some(r) = t.moves {
            assert_eq!(
                t.store.read_ref(r).unwrap(),
                new,
                "{context}: re-run gives another version id"
            );
        }
        (t.check)(&context, true);
        assert_no_stray_files(t.store, &context);
    }
    eprintln!(
        "kill trials {}: {} trials (seeds {seed_base}..{}), {killed} killed mid-run, {completed} finished first; uninterrupted run {duration:?}",
        t.name,
        trials(),
        seed_base + trials()
    );
    assert!(
        killed * 2 >= trials(),
        "{}: only {killed} of {} kills landed mid-run",
        t.name,
        trials()
    );
}

/// Trials of a command that moves ref `name`, put back to `old` (and `also_reset` run) before
/// every run.
fn ref_trials(
    store: &Store,
    old: VersionId,
    label: &str,
    name: &str,
    args: &[&str],
    seed: u64,
    also_reset: &dyn Fn(),
) {
    set(store, name, old);
    let reset = || {
        set(store, name, old);
        also_reset();
    };
    run_trials(
        &Subject {
            name: label,
            args: strings(args),
            store,
            moves: Some(name),
            reset: &reset,
            check: &|_, _| {},
        },
        seed,
    );
}

fn strings(args: &[&str]) -> Vec<String> {
    args.iter().map(|a| a.to_string()).collect()
}

/// A store with a procedural version at `p` (the old value of every moved ref) and a UBC export
/// of it; returns (temp dir, store path).
fn setup() -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let store = dir.path().join("store");
    ok(&[
        "demo",
        "--procedural",
        "--out",
        s(&store),
        "--ref",
        "p",
        "--subjects",
        "3",
        "--labels",
        "120",
        "--views",
        "4",
        "--seed",
        "2",
    ]);
    (dir, store)
}

fn set(store: &Store, name: &str, id: VersionId) {
    store.set_ref(name, &id, RefExpect::Any).unwrap();
}

#[test]
fn killed_commits_builds_and_mines_recover() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let (dir, path) = setup();
    let store = Store::open(&path).unwrap();
    let p = store.read_ref("p").unwrap().unwrap();
    // A commit: a procedural version written over ref `c` (old value: p).
    let commit = [
        "demo",
        "--procedural",
        "--out",
        s(&path),
        "--ref",
        "c",
        "--subjects",
        "3",
        "--labels",
        "150",
        "--views",
        "4",
    ];
    ref_trials(
        &store,
        p,
        "commit (demo --procedural)",
        "c",
        &commit,
        9_000,
        &|| {},
    );

    // A build of one small synthetic subject over ref `b`, with its cache cleared each time.
    let ws = dir.path().join("ws");
    common::small_workspace(&ws);
    let clear_cache = || {
        let _ = std::fs::remove_dir_all(path.join("build-cache"));
    };
    let build = [
        "build",
        "--workspace",
        s(&ws),
        "--store",
        s(&path),
        "--ref",
        "b",
    ];
    ref_trials(&store, p, "build", "b", &build, 10_000, &clear_cache);

    // Mining the train split of `p` into ref `m`.
    let mine = [
        "mine",
        s(&path),
        "p",
        "--descriptor",
        "raw",
        "--split",
        "train",
        "--ref",
        "m",
    ];
    ref_trials(&store, p, "mine", "m", &mine, 11_000, &|| {});
}

#[test]
fn killed_imports_exports_and_gcs_recover() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let (dir, path) = setup();
    let store = Store::open(&path).unwrap();
    let p = store.read_ref("p").unwrap().unwrap();

    // Export: the output directory is complete (old or new) or absent, never partial; after a
    // re-run it is exactly the uninterrupted export and nothing else is left beside it.
    let parent = dir.path().join("exports");
    let out = parent.join("ubc");
    let export = [
        "export",
        "ubc",
        s(&path),
        "p",
        "--out",
        s(&out),
        "--pairs",
        "200",
        "--force",
    ];
    ok(&export);
    let want = files(&out);
    let reset_e = || {};
    let check_e = |context: &str, finished: bool| {
        let have = files(&out);
        assert!(
            have.is_empty() || have == want,
            "{context}: a partial export at {out:?}"
        );
        if finished {
            assert_eq!(have, want, "{context}");
            let names: Vec<_> = std::fs::read_dir(&parent)
                .unwrap()
                .map(|e| e.unwrap().file_name())
                .collect();
            assert_eq!(names, ["ubc"], "{context}: stray entries beside the export");
        }
    };
    run_trials(
        &Subject {
            name: "export ubc",
            args: strings(&export),
            store: &store,
            moves: None,
            reset: &reset_e,
            check: &check_e,
        },
        12_000,
    );

    // Import of that export over ref `u` (old value: p).
    let import = ["import", "ubc", s(&out), "--store", s(&path), "--ref", "u"];
    ref_trials(&store, p, "import ubc", "u", &import, 13_000, &|| {});

    // gc with garbage: a version committed at ref `g`, then `g` moved back to p.
    let garbage = || {
        ok(&[
            "demo",
            "--procedural",
            "--out",
            s(&path),
            "--ref",
            "g",
            "--subjects",
            "2",
            "--labels",
            "300",
            "--views",
            "4",
            "--seed",
            "5",
        ]);
        set(&store, "g", p);
    };
    let check_gc = |context: &str, finished: bool| {
        if finished {
            let left = store.gc().unwrap();
            assert_eq!(left.removed, 0, "{context}: the re-run gc left garbage");
        }
    };
    run_trials(
        &Subject {
            name: "gc",
            args: strings(&["gc", s(&path)]),
            store: &store,
            moves: None,
            reset: &garbage,
            check: &check_gc,
        },
        14_000,
    );
}
