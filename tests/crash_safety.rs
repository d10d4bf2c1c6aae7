//! A writer killed with SIGKILL at any point leaves a store that verifies, with its refs as they
//! were; ref updates are compare-and-swap.

mod common;

use std::io::{BufRead, BufReader};
use std::os::unix::process::ExitStatusExt;
use std::process::{Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use common::{hand_made, options, temp_store, write_version, Input};
use porepatch::format::PATCH_BYTES;
use porepatch::writer::{PatchInput, PointInput};
use porepatch::{
    Dataset, Encoding, Error, NoProgress, PairSource, RefExpect, Store, SubjectInput, VersionId,
    VersionWriter,
};

/// Names the store the child writer writes to; the child does nothing without it.
const CHILD_ENV: &str = "POREPATCH_TEST_CRASH_CHILD_STORE";
const CHILD_SUBJECTS: usize = 8;
const CHILD_POINTS: usize = 1024;
const CHILD_VIEWS: usize = 4;
const CHILD_PATCHES: usize = CHILD_SUBJECTS * CHILD_POINTS * CHILD_VIEWS; // 32,768

/// A big, cheap-to-make subject: every patch a constant fill with its index in front.
fn big_subject(s: usize) -> SubjectInput {
    let mut subject = SubjectInput {
        id: format!("big{s:02}"),
        ..Default::default()
    };
    subject
        .pixels
        .reserve(CHILD_POINTS * CHILD_VIEWS * PATCH_BYTES);
    for p in 0..CHILD_POINTS {
        subject.points.push(PointInput {
            point_id: p as u64,
            xyz: [p as f64, s as f64, 1.0],
            normal: [0.0, 0.0, 1.0],
            rgb: [1, 2, 3],
            anchor_dist_px: 1.0,
        });
        for v in 0..CHILD_VIEWS {
            subject.patches.push(PatchInput {
                point_id: p as u64,
                image_id: v as u32,
                x: 1.0,
                y: 2.0,
            });
            let n = subject.pixels.len();
            subject
                .pixels
                .resize(n + PATCH_BYTES, (p * 7 + v + s) as u8);
            let tag = ((s * CHILD_POINTS + p) * CHILD_VIEWS + v) as u64;
            subject.pixels[n..n + 8].copy_from_slice(&tag.to_le_bytes());
        }
    }
    subject
}

/// The child side of `killed_writer_leaves_a_consistent_store`: writes a big version with many
/// small shards and moves `main` from its current value to it. Run only when asked.
#[test]
#[ignore = "child process of killed_writer_leaves_a_consistent_store"]
fn child_writer() {
    let Some(dir) = std::env::var_os(CHILD_ENV) else {
        return;
    };
    let store = Store::open(&dir).expect("child: open store");
    let old = store.read_ref("main").unwrap().expect("child: main exists");
    let mut writer = VersionWriter::new(&store)
        .expect("child: writer")
        .with_shard_bytes(32 * PATCH_BYTES as u64);
    println!("CHILD-ADDING");
    for s in 0..CHILD_SUBJECTS {
        writer.add_subject(big_subject(s)).expect("child: add");
    }
    println!("CHILD-COMMITTING");
    let mut opts = options("child", PairSource::None);
    opts.parents = vec![old];
    let id = writer.commit(opts, &NoProgress).expect("child: commit");
    println!("CHILD-COMMITTED {id}");
    store
        .set_ref("main", &id, RefExpect::Is(old))
        .expect("child: set_ref");
    println!("CHILD-DONE {id}");
}

/// How a child run ended.
struct ChildRun {
    /// Lines the child printed.
    lines: Vec<String>,
    /// Killed by us (SIGKILL) rather than exiting.
    killed: bool,
}

impl ChildRun {
    fn saw(&self, marker: &str) -> bool {
        self.lines.iter().any(|l| l.starts_with(marker))
    }

    fn committed(&self) -> Option<VersionId> {
        self.lines
            .iter()
            .find_map(|l| l.strip_prefix("CHILD-COMMITTED "))
            .map(|id| porepatch::ObjectId::parse(id.trim()).expect("child prints an id"))
    }
}

/// Runs the child writer on `store`; kills it `delay` after it prints `marker` (or never, with
/// `None`).
fn run_child(store: &Store, kill: Option<(&str, Duration)>) -> ChildRun {
    let exe = std::env::current_exe().expect("test binary");
    let mut child = Command::new(exe)
        .args([
            "--exact",
            "child_writer",
            "--nocapture",
            "--include-ignored",
        ])
        .env(CHILD_ENV, store.root())
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("spawn child");
    let stdout = child.stdout.take().expect("piped stdout");
    let (tx, rx) = mpsc::channel::<String>();
    let reader = std::thread::spawn(move || {
        for line in BufReader::new(stdout).lines() {
            let Ok(line) = line else { break };
            if tx.send(line).is_err() {
                break;
            }
        }
    });
    let mut lines = Vec::new();
    if let Some((marker, delay)) = kill {
        let deadline = Instant::now() + Duration::from_secs(120);
        // Wait for the marker (or the end of output, if the child exits first).
        while !lines.iter().any(|l: &String| l.starts_with(marker)) {
            let left = deadline.saturating_duration_since(Instant::now());
            match rx.recv_timeout(left) {
                Ok(line) => lines.push(line),
                Err(mpsc::RecvTimeoutError::Disconnected) => break,
                Err(mpsc::RecvTimeoutError::Timeout) => {
                    let _ = child.kill();
                    panic!("child never printed {marker}: {lines:?}");
                }
            }
        }
        std::thread::sleep(delay);
        // Child::kill sends SIGKILL on unix; an already-exited child is fine.
        let _ = child.kill();
    }
    let status = child.wait().expect("wait for child");
    reader.join().expect("reader thread");
    lines.extend(rx.try_iter());
    let killed = status.signal() == Some(9);
    assert!(
        killed || status.success(),
        "child failed on its own ({status}): {lines:?}"
    );
    if !killed {
        assert!(
            lines.iter().any(|l| l.starts_with("CHILD-DONE")),
            "child exited without finishing (did the filter match?): {lines:?}"
        );
    }
    ChildRun { lines, killed }
}

/// Checks a store after a child run; returns how many objects of an unfinished version gc
/// removed (more than zero: the kill really interrupted the writing of objects).
fn check_after(store: &Store, old: VersionId, old_len: usize, run: &ChildRun) -> u64 {
    let report = store.verify(&NoProgress).expect("verify runs");
    assert!(
        report.is_ok(),
        "store must verify after a kill: {:?}",
        report.problems
    );
    let main = store.read_ref("main").unwrap().expect("main still exists");
    assert_eq!(store.refs().unwrap().len(), 1, "no other ref appeared");
    let ds = Dataset::open(store, "main").expect("main opens");
    if main == old {
        assert_eq!(ds.len(), old_len);
    } else {
        // Only a child that got as far as set_ref may have moved main, and only to its version.
        assert_eq!(
            run.committed(),
            Some(main),
            "main moved to a version the child did not finish: {:?}",
            run.lines
        );
        assert_eq!(ds.len(), CHILD_PATCHES);
        assert_eq!(ds.manifest().parents, vec![old]);
        assert_eq!(
            &ds.patch(CHILD_PATCHES - 1).unwrap()[..8],
            &(CHILD_PATCHES as u64 - 1).to_le_bytes()
        );
        // Put main back for the next run.
        store.set_ref("main", &old, RefExpect::Is(main)).unwrap();
    }
    let objects_before = common::tree(&store.root().join("objects")).len();
    let gc = store.gc().expect("gc after a kill");
    assert!(
        gc.temp_removed >= report.stale_temp_files,
        "{gc:?} vs {report:?}"
    );
    assert!(
        common::tree(&store.root().join("tmp")).is_empty(),
        "gc removes temp files"
    );
    let after = store.verify(&NoProgress).unwrap();
    assert!(after.is_ok(), "{:?}", after.problems);
    assert_eq!(after.stale_temp_files, 0);
    let objects_after = common::tree(&store.root().join("objects")).len();
    assert_eq!(objects_before - objects_after, gc.removed as usize);
    assert_eq!(store.read_ref("main").unwrap(), Some(old));
    assert_eq!(Dataset::open(store, "main").unwrap().len(), old_len);
    gc.removed
}

#[test]
fn killed_writer_leaves_a_consistent_store() {
    let (_dir, store) = temp_store(Encoding::Raw);
    let old = write_version(&store, &hand_made(), options("old", PairSource::None), None);
    store.set_ref("main", &old, RefExpect::Absent).unwrap();
    let old_len = Dataset::open(&store, "main").unwrap().len();
    let old_objects = common::tree(&store.root().join("objects"));

    let ms = Duration::from_millis;
    let mut plan: Vec<(&str, Duration)> = vec![("CHILD-ADDING", ms(5)), ("CHILD-ADDING", ms(50))];
    for d in [0, 5, 50, 150, 400, 900] {
        plan.push(("CHILD-COMMITTING", ms(d)));
    }
    let mut interrupted_commits = 0;
    for (marker, delay) in plan {
        let run = run_child(&store, Some((marker, delay)));
        let removed = check_after(&store, old, old_len, &run);
        eprintln!(
            "kill {delay:?} after {marker}: killed={} committing={} committed={} gc removed {removed}",
            run.killed,
            run.saw("CHILD-COMMITTING"),
            run.saw("CHILD-COMMITTED")
        );
        if run.killed && run.saw("CHILD-COMMITTING") && !run.saw("CHILD-COMMITTED") && removed > 0 {
            interrupted_commits += 1;
        }
        // Everything the old version needs is still there, byte for byte.
        let now = common::tree(&store.root().join("objects"));
        for (path, bytes) in &old_objects {
            assert_eq!(now.get(path), Some(bytes), "old object {path:?}");
        }
    }
    // Whether a kill lands inside a commit depends on the machine's load: reported, never
    // asserted (the enumerated crash points reach every durable step deterministically).
    eprintln!("{interrupted_commits} kills landed inside a commit");

    // Positive control: left alone, the child finishes and moves main.
    let run = run_child(&store, None);
    let child = run.committed().expect("child committed");
    assert_eq!(store.read_ref("main").unwrap(), Some(child));
    let ds = Dataset::open(&store, "main").unwrap();
    assert_eq!(ds.len(), CHILD_PATCHES);
    assert!(ds.num_shards() >= CHILD_PATCHES / 32);
    let report = store.verify(&NoProgress).unwrap();
    assert!(report.is_ok(), "{:?}", report.problems);
    assert_eq!(report.stale_temp_files, 0, "a finished writer cleans up");
}

#[test]
fn dropped_writer_leaves_nothing_staged() {
    let (_dir, store) = temp_store(Encoding::Raw);
    let before = common::tree(store.root());
    {
        let mut w = VersionWriter::new(&store).unwrap();
        common::add_all(&mut w, &hand_made());
        assert!(
            !common::tree(&store.root().join("tmp")).is_empty(),
            "pixels are staged in tmp/"
        );
    }
    let mut after = common::tree(store.root());
    after.remove(std::path::Path::new("lock"));
    let mut before = before;
    before.remove(std::path::Path::new("lock"));
    assert_eq!(before, after);
    assert_eq!(store.verify(&NoProgress).unwrap().stale_temp_files, 0);
}

fn three_versions(store: &Store) -> [VersionId; 3] {
    let inputs: Vec<Input> = hand_made();
    ["o", "a", "b"]
        .map(|label| write_version(store, &inputs, options(label, PairSource::None), None))
}

#[test]
fn set_ref_is_compare_and_swap() {
    let (_dir, store) = temp_store(Encoding::Raw);
    let [o, a, b] = three_versions(&store);
    assert!(o != a && a != b && o != b);
    store.set_ref("main", &o, RefExpect::Absent).unwrap();

    match store.set_ref("main", &a, RefExpect::Is(b)) {
        Err(Error::RefConflict {
            name,
            expected,
            found,
        }) => {
            assert_eq!(name, "main");
            assert_eq!(expected, b.to_hex());
            assert_eq!(found, o.to_hex());
        }
        other => panic!("{other:?}"),
    }
    assert_eq!(
        store.read_ref("main").unwrap(),
        Some(o),
        "unchanged after a conflict"
    );
    assert!(matches!(
        store.set_ref("main", &a, RefExpect::Absent),
        Err(Error::RefConflict { .. })
    ));
    assert_eq!(store.read_ref("main").unwrap(), Some(o));
    // Is(absent ref) conflicts too.
    assert!(matches!(
        store.set_ref("other", &a, RefExpect::Is(o)),
        Err(Error::RefConflict { .. })
    ));
    assert_eq!(store.read_ref("other").unwrap(), None);
    // The matching expectations succeed.
    store.set_ref("main", &a, RefExpect::Is(o)).unwrap();
    assert_eq!(store.read_ref("main").unwrap(), Some(a));
    store.set_ref("main", &b, RefExpect::Any).unwrap();
    assert_eq!(store.read_ref("main").unwrap(), Some(b));
    store.set_ref("other", &a, RefExpect::Absent).unwrap();
    assert_eq!(
        store.refs().unwrap(),
        vec![("main".to_string(), b), ("other".to_string(), a)]
    );
    assert!(store.verify(&NoProgress).unwrap().is_ok());
}

#[test]
fn racing_compare_and_swap_has_exactly_one_winner() {
    let (_dir, store) = temp_store(Encoding::Raw);
    let [o, a, b] = three_versions(&store);
    let c = write_version(&store, &hand_made(), options("c", PairSource::None), None);
    let d = write_version(&store, &hand_made(), options("d", PairSource::None), None);
    let candidates = [a, b, c, d];
    for round in 0..40 {
        store.set_ref("race", &o, RefExpect::Any).unwrap();
        let barrier = std::sync::Barrier::new(candidates.len());
        let results: Vec<porepatch::Result<()>> = std::thread::scope(|scope| {
            let handles: Vec<_> = candidates
                .iter()
                .map(|v| {
                    let (store, barrier) = (&store, &barrier);
                    scope.spawn(move || {
                        // Separate handles, as separate processes would have.
                        let mine = Store::open(store.root()).unwrap();
                        barrier.wait();
                        mine.set_ref("race", v, RefExpect::Is(o))
                    })
                })
                .collect();
            handles.into_iter().map(|h| h.join().unwrap()).collect()
        });
        let winners: Vec<usize> = (0..results.len()).filter(|&i| results[i].is_ok()).collect();
        assert_eq!(winners.len(), 1, "round {round}: {results:?}");
        for (i, r) in results.iter().enumerate() {
            if i != winners[0] {
                assert!(
                    matches!(r, Err(Error::RefConflict { .. })),
                    "round {round}: {r:?}"
                );
            }
        }
        assert_eq!(
            store.read_ref("race").unwrap(),
            Some(candidates[winners[0]])
        );
    }
    let report = store.verify(&NoProgress).unwrap();
    assert!(report.is_ok(), "{:?}", report.problems);
    assert_eq!(report.stale_temp_files, 0);
}

/// Runs `gc` in a loop on another thread while `work` runs; returns gc's results.
fn with_gc_hammering(store: &Store, work: impl FnOnce()) -> Vec<porepatch::Result<()>> {
    let stop = std::sync::atomic::AtomicBool::new(false);
    std::thread::scope(|scope| {
        let gc = scope.spawn(|| {
            let mut results = Vec::new();
            while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                results.push(store.gc().map(drop));
            }
            results
        });
        work();
        stop.store(true, std::sync::atomic::Ordering::Relaxed);
        gc.join().unwrap()
    })
}

fn ok_or_busy(r: &porepatch::Result<()>) -> bool {
    matches!(r, Ok(()) | Err(Error::StoreBusy { .. }))
}

#[test]
fn set_ref_concurrent_with_gc() {
    // Ref updates write their temp file in tmp/, which gc empties: neither may make the other
    // fail with a vanished file. Each either succeeds or reports StoreBusy.
    let (_dir, store) = temp_store(Encoding::Raw);
    let [o, a, _] = three_versions(&store);
    store.set_ref("main", &o, RefExpect::Any).unwrap();
    // Both versions stay reachable through their own refs, so gc may never remove either; a
    // set_ref may then only fail by contention, never by a vanished temp file or manifest.
    store.set_ref("keep-o", &o, RefExpect::Any).unwrap();
    store.set_ref("keep-a", &a, RefExpect::Any).unwrap();
    let mut bad = Vec::new();
    let gc = with_gc_hammering(&store, || {
        for k in 0..200 {
            let v = if k % 2 == 0 { a } else { o };
            let r = store.set_ref("main", &v, RefExpect::Any);
            if !ok_or_busy(&r) {
                bad.push(format!("set_ref #{k}: {}", r.unwrap_err()));
            }
        }
    });
    let gc_bad: Vec<String> = gc
        .iter()
        .filter(|r| !ok_or_busy(r))
        .map(|r| format!("gc: {}", r.as_ref().unwrap_err()))
        .collect();
    assert!(
        bad.is_empty() && gc_bad.is_empty(),
        "{} of 200 set_ref and {} of {} gc calls failed, e.g. {:?} {:?}",
        bad.len(),
        gc_bad.len(),
        gc.len(),
        bad.first(),
        gc_bad.first()
    );
    let report = store.verify(&NoProgress).unwrap();
    assert!(report.is_ok(), "{:?}", report.problems);
}

#[test]
fn zstd_materialization_concurrent_with_gc() {
    // A reader of a zstd store materializes shards into cache/ via tmp/; a concurrent gc must not
    // make the read fail (gc only removes unreachable or damaged data).
    let mut failures = Vec::new();
    for round in 0..10 {
        let (_dir, store) = temp_store(Encoding::Zstd);
        write_version(&store, &hand_made(), options("v", PairSource::None), None);
        let id = write_version(&store, &hand_made(), options("v", PairSource::None), None);
        store.set_ref("main", &id, RefExpect::Any).unwrap();
        let gc = with_gc_hammering(&store, || {
            let ds = Dataset::open(&store, "main").unwrap();
            for i in 0..ds.len() {
                if let Err(e) = ds.patch(i) {
                    failures.push(format!("round {round} patch {i}: {e}"));
                    break;
                }
            }
        });
        failures.extend(
            gc.iter()
                .filter(|r| !ok_or_busy(r))
                .map(|r| format!("round {round} gc: {}", r.as_ref().unwrap_err())),
        );
    }
    assert!(
        failures.is_empty(),
        "{} failures: {:?}",
        failures.len(),
        &failures[..failures.len().min(5)]
    );
}
