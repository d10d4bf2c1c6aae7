//! The crash-trial harness: runs a command of the binary (built with the `failpoints`
//! feature) crashed before each of its durable steps, or SIGKILLed at a random moment, and
//! checks the store after each crash. The trials themselves: `crash_trials.rs` (local stores)
//! and `remote.rs` (S3 and memory stores).

pub mod remote;

use std::collections::BTreeMap;
use std::os::unix::process::ExitStatusExt;
use std::path::Path;
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

use super::common::EPOCH;
use porepatch::store::GcOptions;
use porepatch::{NoProgress, RefExpect, Store, VersionId};

/// The tests of this file run one at a time: a process spawned by one test's thread briefly
/// holds (between fork and exec) every descriptor of the test process, including the other
/// test's store lock, which would make its `gc` find the store busy.
pub static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// Random-kill trials per command.
pub fn trials() -> u64 {
    std::env::var("POREPATCH_KILL_TRIALS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(3)
}

/// SplitMix64 of `seed`: the kill delay of a trial.
pub fn mix(seed: u64) -> u64 {
    let mut z = seed.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The binary with a fixed clock and one worker thread, so its durable steps come in one order
/// and step n is the same step in every run.
pub fn porepatch(args: &[String]) -> Command {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_porepatch"));
    if let Ok(endpoint) = std::env::var("POREPATCH_TEST_S3_ENDPOINT") {
        cmd.envs([
            ("AWS_ENDPOINT_URL", endpoint.as_str()),
            ("AWS_ALLOW_HTTP", "true"),
            ("AWS_ACCESS_KEY_ID", "testing"),
            ("AWS_SECRET_ACCESS_KEY", "testing"),
            ("AWS_REGION", "us-east-1"),
        ]);
    }
    cmd.args(args)
        .env("SOURCE_DATE_EPOCH", EPOCH)
        .env("RAYON_NUM_THREADS", "1")
        .env_remove("POREPATCH_FAILPOINT")
        .env_remove("POREPATCH_FAILPOINT_LOG");
    cmd
}

pub fn describe(args: &[String], out: &Output) -> String {
    format!(
        "porepatch {args:?} ({}):\n{}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    )
}

/// Runs `porepatch args` to completion (it must succeed) and returns its durable steps, one
/// `N STEP WHAT` line each.
pub fn count_steps(args: &[String]) -> Vec<String> {
    let log = tempfile::NamedTempFile::new().unwrap();
    let out = porepatch(args)
        .env("POREPATCH_FAILPOINT_LOG", log.path())
        .stdout(Stdio::null())
        .output()
        .expect("spawn porepatch");
    assert!(out.status.success(), "{}", describe(args, &out));
    let text = std::fs::read_to_string(log.path()).unwrap();
    text.lines().map(str::to_string).collect()
}

/// Runs `porepatch args` armed to abort before durable step `n`; it must die there.
pub fn run_crashed(args: &[String], n: usize, step: &str) {
    let out = porepatch(args)
        .env("POREPATCH_FAILPOINT", n.to_string())
        .stdout(Stdio::null())
        .output()
        .expect("spawn porepatch");
    let said = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.signal() == Some(6) && said.contains(&format!("failpoint {n}: abort")),
        "step {n} ({step}) was not reached: {}",
        describe(args, &out)
    );
}

/// Runs `porepatch args` and SIGKILLs it after `delay` (if still running). Returns whether the
/// kill landed; a run that ended first must have succeeded.
pub fn run_killed(args: &[String], delay: Duration) -> bool {
    let mut child = porepatch(args)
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
        "failed on its own: {}",
        describe(args, &out)
    );
    killed
}

/// Runs to completion and returns the wall time.
pub fn run_timed(args: &[String]) -> Duration {
    let start = Instant::now();
    let out = porepatch(args)
        .stdout(Stdio::null())
        .output()
        .expect("spawn porepatch");
    assert!(out.status.success(), "{}", describe(args, &out));
    start.elapsed()
}

/// Every file under `dir` with its bytes (empty when `dir` is absent).
pub use super::lib_common::tree as files;

/// The store verifies (objects, every readable version's tables and shards).
pub fn assert_verifies(store: &Store, context: &str) {
    let report = porepatch::load::verify_store(store, &NoProgress).expect("verify runs");
    assert!(
        report.problems.is_empty(),
        "{context}: {:?}",
        report.problems
    );
}

/// After gc: no temp file, nothing unreachable left (a second gc removes nothing). On a
/// remote store: nothing unreachable at all (gc without a grace period would delete nothing).
pub fn assert_no_stray_files(store: &Store, context: &str) {
    if store.is_remote() {
        let mut options = GcOptions::default();
        options.grace = Duration::ZERO;
        options.dry_run = true;
        let report = store.gc_with(&options).expect("gc --dry-run");
        assert_eq!(report.removed, 0, "{context}: unreachable objects left");
        assert_verifies(store, context);
        return;
    }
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
pub struct Subject<'a> {
    pub name: &'a str,
    pub args: Vec<String>,
    pub store: &'a Store,
    /// The ref the command moves (`None`: it moves none).
    pub moves: Option<&'a str>,
    /// Restores the state before the command (ref at its old value, caches cleared).
    pub reset: &'a dyn Fn(),
    /// Extra checks after a crash (`false`) and after the re-run (`true`).
    pub check: &'a dyn Fn(&str, bool),
}

/// The state a trial starts from and must end in.
pub struct Expect {
    pub refs_before: Vec<(String, VersionId)>,
    pub old: Option<VersionId>,
    pub new: Option<VersionId>,
}

/// Checks the store after an interrupted run, re-runs the command and checks the outcome.
pub fn recover(t: &Subject<'_>, want: &Expect, context: &str) {
    assert_verifies(t.store, context);
    for (name, value) in &want.refs_before {
        let now = t.store.read_ref(name).unwrap();
        let allowed = Some(name.as_str()) == t.moves && now == want.new;
        assert!(
            now == Some(*value) || allowed,
            "{context}: ref {name} = {now:?}"
        );
    }
    if let Some(r) = t.moves {
        let now = t.store.read_ref(r).unwrap();
        assert!(
            now == want.old || now == want.new,
            "{context}: ref {r} = {now:?}, old {:?}, new {:?}",
            want.old,
            want.new
        );
    }
    (t.check)(context, false);
    run_timed(&t.args);
    if let Some(r) = t.moves {
        assert_eq!(
            t.store.read_ref(r).unwrap(),
            want.new,
            "{context}: re-run gives another version id"
        );
    }
    (t.check)(context, true);
    assert_no_stray_files(t.store, context);
}

/// How many of `steps` are of each kind, e.g. `fsync 12, rename 12`.
pub fn step_kinds(steps: &[String]) -> String {
    let mut kinds = BTreeMap::<&str, usize>::new();
    for line in steps {
        let kind = line.split(' ').nth(1).unwrap_or("?");
        *kinds.entry(kind).or_default() += 1;
    }
    let parts: Vec<String> = kinds.iter().map(|(k, n)| format!("{k} {n}")).collect();
    parts.join(", ")
}

/// Crashes `t` at each of its durable steps in turn, then at random moments.
pub fn run_trials(t: &Subject<'_>, seed_base: u64) {
    let refs_before = t.store.refs().unwrap();
    let old = t.moves.and_then(|r| t.store.read_ref(r).unwrap());
    (t.reset)();
    let steps = count_steps(&t.args);
    let new = t.moves.and_then(|r| t.store.read_ref(r).unwrap());
    (t.check)("uninterrupted", true);
    let want = Expect {
        refs_before,
        old,
        new,
    };
    assert!(!steps.is_empty(), "{}: no durable step counted", t.name);
    for (i, step) in steps.iter().enumerate() {
        (t.reset)();
        let n = i + 1;
        run_crashed(&t.args, n, step);
        let context = format!("{}: crash before step {step} (of {})", t.name, steps.len());
        recover(t, &want, &context);
    }
    eprintln!(
        "crash points {}: {} ({})",
        t.name,
        steps.len(),
        step_kinds(&steps)
    );

    (t.reset)();
    let duration = run_timed(&t.args);
    let mut killed = 0;
    for i in 0..trials() {
        (t.reset)();
        let seed = seed_base + i;
        let delay = Duration::from_micros(mix(seed) % (duration.as_micros() as u64 + 1));
        let context = format!(
            "{} trial {i} (seed {seed}, kill after {delay:?} of {duration:?})",
            t.name
        );
        killed += u64::from(run_killed(&t.args, delay));
        recover(t, &want, &context);
    }
    // How many kills land mid-run depends on the machine's load: reported, never asserted.
    eprintln!(
        "kill trials {}: {} trials (seeds {seed_base}..{}), {killed} killed mid-run",
        t.name,
        trials(),
        seed_base + trials()
    );
}

/// Trials of a command that moves ref `name`, put back to `old` (and `also_reset` run) before
/// every run.
pub fn ref_trials(
    store: &Store,
    old: VersionId,
    label: &str,
    name: &str,
    args: &[&str],
    seed: u64,
    also_reset: &dyn Fn(),
) {
    set(store, name, old);
    // The run's new objects go too: a re-run must find the store as the first run did, so that
    // it takes the same durable steps.
    let reset = || {
        set(store, name, old);
        also_reset();
        gc_all(store);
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

/// Points ref `name` at `id`, whatever it held.
pub fn set(store: &Store, name: &str, id: VersionId) {
    store.set_ref(name, &id, RefExpect::Any).unwrap();
}

pub fn strings(args: &[&str]) -> Vec<String> {
    args.iter().map(|a| a.to_string()).collect()
}

/// Removes everything unreachable from the store's refs, however recent (remote stores too).
pub fn gc_all(store: &Store) {
    let mut options = GcOptions::default();
    options.grace = Duration::ZERO;
    store.gc_with(&options).expect("gc between trials");
}

/// Crash trials of `clone` (`args`) into the new local store `cloned`, a copy of `src`: after
/// each crash the directory is no store yet, or a store that verifies with some of `src`'s refs;
/// the re-run gives the uninterrupted clone's tree. `also_forget` runs before each run (a cache
/// to empty).
pub fn clone_trials(
    name: &str,
    args: &[String],
    cloned: &Path,
    src: &Store,
    also_forget: &dyn Fn(),
) {
    let forget = || {
        let _ = std::fs::remove_dir_all(cloned);
        also_forget();
    };
    forget();
    let steps = count_steps(args);
    assert_no_stray_files(&Store::open(cloned).unwrap(), "uninterrupted clone");
    let want = files(cloned);
    for (i, step) in steps.iter().enumerate() {
        forget();
        run_crashed(args, i + 1, step);
        let context = format!("{name}: crash before step {step} (of {})", steps.len());
        if cloned.join("porepatch-store.json").exists() {
            let partial = Store::open(cloned).unwrap();
            assert_verifies(&partial, &context);
            for (r, id) in partial.refs().unwrap() {
                assert_eq!(src.read_ref(&r).unwrap(), Some(id), "{context}: {r}");
            }
        }
        run_timed(args);
        assert_no_stray_files(&Store::open(cloned).unwrap(), &context);
        let have = files(cloned);
        assert_eq!(
            have.keys().collect::<Vec<_>>(),
            want.keys().collect::<Vec<_>>(),
            "{context}: another tree"
        );
        assert!(have == want, "{context}: other bytes");
    }
    eprintln!(
        "crash points {name}: {} ({})",
        steps.len(),
        step_kinds(&steps)
    );
}
