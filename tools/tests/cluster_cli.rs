//! The scale-out protocol as real concurrent processes (issue 15): N = 1, 2, 3 and 5 build
//! units started in parallel, in shuffled order, against moto's S3 server on loopback, through
//! the engine scripts of `tools/cluster` with each engine's index variable (Slurm's
//! `SLURM_ARRAY_TASK_ID` through the sbatch file, Kubernetes' `JOB_COMPLETION_INDEX`, `PP_UNIT`);
//! some are SIGKILLed mid-run and re-run. The reducer (`commit.sh`) must refuse while a subject
//! lacks a result (exit 5) and then commit the single-process build's version id.

mod common;
#[path = "../../tests/remote_common/mod.rs"]
mod remote_common;

use std::os::unix::process::ExitStatusExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

use common::{ok, s, EPOCH};
use serde_json::Value;

fn cluster_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("cluster")
}

/// How a unit learns its index: the engine whose variable sets it.
#[derive(Clone, Copy, Debug)]
enum Engine {
    Slurm,
    Kubernetes,
    Plain,
}

struct Env<'a> {
    workspace: &'a Path,
    url: String,
    units: usize,
    /// Parent of each process's own cache directory (one per unit, as on separate machines).
    caches: &'a Path,
}

impl Env<'_> {
    fn command(&self, script: &str, cache: &str) -> Command {
        let mut c = Command::new("bash");
        c.arg(cluster_dir().join(script))
            .env("PORE_PATCH_BIN", env!("CARGO_BIN_EXE_porepatch"))
            .env("PP_WORKSPACE", self.workspace)
            .env("PP_STORE", &self.url)
            .env("PP_UNITS", self.units.to_string())
            .env("PP_BUILD_ARGS", "--pairs 300 --seed 4")
            .env("SOURCE_DATE_EPOCH", EPOCH)
            .env("XDG_CACHE_HOME", self.caches.join(cache))
            .env("RAYON_NUM_THREADS", "1")
            .env_remove("PP_UNIT")
            .env_remove("SLURM_ARRAY_TASK_ID")
            .env_remove("JOB_COMPLETION_INDEX")
            .stdout(Stdio::piped())
            .stderr(Stdio::piped());
        for (k, v) in remote_common::aws_env() {
            c.env(k, v);
        }
        c
    }

    fn unit(&self, index: usize, engine: Engine) -> Child {
        let (script, var) = match engine {
            Engine::Slurm => ("slurm-units.sbatch", "SLURM_ARRAY_TASK_ID"),
            Engine::Kubernetes => ("unit.sh", "JOB_COMPLETION_INDEX"),
            Engine::Plain => ("unit.sh", "PP_UNIT"),
        };
        self.command(script, &format!("unit{index}"))
            .env(var, index.to_string())
            .spawn()
            .expect("spawn a unit")
    }

    fn commit(&self) -> Output {
        self.command("commit.sh", "reducer")
            .env("PP_REF", "v")
            .output()
            .expect("run commit.sh")
    }
}

fn text(o: &Output) -> String {
    format!(
        "{:?}\nstdout:\n{}\nstderr:\n{}",
        o.status,
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

/// Waits for `child`, SIGKILLing it at `kill_at` if it is still running; true when killed.
fn finish(mut child: Child, kill_at: Option<Duration>) -> (bool, Output) {
    let start = Instant::now();
    if let Some(at) = kill_at {
        while start.elapsed() < at && child.try_wait().expect("poll").is_none() {
            std::thread::sleep(Duration::from_millis(5));
        }
        let _ = child.kill();
    }
    let out = child.wait_with_output().expect("wait for a unit");
    (out.status.signal() == Some(9), out)
}

/// Units, their start order, and which are killed at which moment (ms after the start).
type Case = (usize, &'static [usize], &'static [(usize, u64)]);

fn version_of(url: &str, caches: &Path) -> String {
    let mut c = Command::new(env!("CARGO_BIN_EXE_porepatch"));
    c.args([
        "info",
        url,
        "v",
        "--json",
        "--cache-dir",
        s(&caches.join("info")),
    ]);
    for (k, v) in remote_common::aws_env() {
        c.env(k, v);
    }
    let o = c.output().unwrap();
    assert!(o.status.success(), "{}", text(&o));
    let info: Value = serde_json::from_slice(&o.stdout).unwrap();
    info["version"].as_str().unwrap().to_string()
}

#[test]
fn units_on_s3_in_parallel_killed_and_rerun_commit_the_single_build_id() {
    let dir = tempfile::tempdir().unwrap();
    let ws = dir.path().join("ws");
    ok(&[
        "synth",
        "--out",
        s(&ws),
        "--subjects",
        "7",
        "--width",
        "240",
        "--height",
        "300",
        "--dense-points",
        "1200",
        "--test-every",
        "2",
        "--fail-every",
        "6",
    ]);
    let single = dir.path().join("single");
    ok(&[
        "build",
        "--workspace",
        s(&ws),
        "--store",
        s(&single),
        "--ref",
        "v",
        "--pairs",
        "300",
        "--seed",
        "4",
    ]);
    let want = {
        let info = ok(&["info", s(&single), "v", "--json"]);
        let v: Value = serde_json::from_str(&info).unwrap();
        v["version"].as_str().unwrap().to_string()
    };
    let engines = [Engine::Slurm, Engine::Kubernetes, Engine::Plain];
    let mut refused = 0;
    // (units, start order, units killed and at which moment)
    let cases: [Case; 4] = [
        (1, &[0], &[]),
        (2, &[1, 0], &[(0, 350)]),
        (3, &[2, 0, 1], &[(2, 150)]),
        (5, &[3, 1, 4, 0, 2], &[(4, 100), (1, 600)]),
    ];
    for (n, order, kills) in cases {
        let caches = dir.path().join(format!("caches{n}"));
        let env = Env {
            workspace: &ws,
            url: format!("s3://{}/pp", remote_common::new_bucket("units")),
            units: n,
            caches: &caches,
        };
        // All units at once, in shuffled order.
        let children: Vec<(usize, Child)> = order
            .iter()
            .map(|&i| (i, env.unit(i, engines[i % 3])))
            .collect();
        let mut killed = Vec::new();
        for (i, child) in children {
            let kill_at = kills
                .iter()
                .find(|k| k.0 == i)
                .map(|k| Duration::from_millis(k.1));
            let (was_killed, out) = finish(child, kill_at);
            if was_killed {
                killed.push(i);
            } else {
                assert!(out.status.success(), "unit {i} of {n}: {}", text(&out));
            }
        }
        if !killed.is_empty() {
            let out = env.commit();
            match out.status.code() {
                // The killed unit's subjects have no result yet: named, with the units to re-run.
                Some(5) => {
                    refused += 1;
                    let err = String::from_utf8_lossy(&out.stderr);
                    assert!(
                        err.contains("without a result") && err.contains("re-run units"),
                        "{err}"
                    );
                }
                // Killed after its last record: the build was already complete.
                Some(0) => assert_eq!(version_of(&env.url, &caches), want),
                _ => panic!("commit after a kill: {}", text(&out)),
            }
            for &i in &killed {
                let (_, out) = finish(env.unit(i, engines[(i + 1) % 3]), None);
                assert!(out.status.success(), "re-run of unit {i}: {}", text(&out));
            }
        }
        // A unit that already finished does nothing.
        let (_, again) = finish(env.unit(0, Engine::Plain), None);
        let said = String::from_utf8_lossy(&again.stdout);
        assert!(said.contains("(0 computed"), "{said}");
        let out = env.commit();
        assert!(out.status.success(), "commit of {n} units: {}", text(&out));
        assert_eq!(version_of(&env.url, &caches), want, "{n} units");
    }
    assert!(
        refused >= 1,
        "no kill landed before its unit finished: make the units longer"
    );
}
