"""The engine files of tools/cluster (issue 15): shell syntax, the Kubernetes manifest's fields,
the Slurm directives and submission chain, and their environment contract, exercised by running
the files' own commands locally with the engines' variables set. The concurrent S3 runs with
kills are tools/tests/cluster_cli.rs."""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from pp_cli import REPO, require_bin, run_cli

CLUSTER = REPO / "tools" / "cluster"
SCRIPTS = ["unit.sh", "commit.sh", "slurm-submit.sh", "slurm-units.sbatch", "slurm-commit.sbatch"]
BUILD_ARGS = "--pairs 200 --seed 2"


@pytest.mark.parametrize("name", SCRIPTS)
def test_scripts_parse_as_bash(name):
    proc = subprocess.run(["bash", "-n", CLUSTER / name], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr


def k8s_jobs():
    docs = list(yaml.safe_load_all((CLUSTER / "k8s-build.yaml").read_text()))
    return {d["metadata"]["name"]: d for d in docs}


def container(job):
    (c,) = job["spec"]["template"]["spec"]["containers"]
    return c


def env_of(c):
    return {e["name"]: e["value"] for e in c["env"]}


def test_kubernetes_manifest_is_an_indexed_job_and_a_reducer():
    jobs = k8s_jobs()
    units, commit = jobs["porepatch-units"], jobs["porepatch-commit"]
    for job in (units, commit):
        assert job["apiVersion"] == "batch/v1" and job["kind"] == "Job"
        assert job["spec"]["template"]["spec"]["restartPolicy"] == "Never"
        c = container(job)
        assert {"secretRef": {"name": "porepatch-store"}} in c["envFrom"]
    spec = units["spec"]
    assert spec["completionMode"] == "Indexed"
    assert spec["backoffLimitPerIndex"] >= 1
    assert spec["completions"] == int(env_of(container(units))["PP_UNITS"])
    assert container(units)["command"][-1].endswith("/tools/cluster/unit.sh")
    assert container(commit)["command"][-1].endswith("/tools/cluster/commit.sh")
    u, r = env_of(container(units)), env_of(container(commit))
    for name in ("PP_WORKSPACE", "PP_STORE", "PP_UNITS", "PP_BUILD_ARGS"):
        assert u[name] == r[name], f"{name} differs between the units and the reducer"
    assert "PP_REF" in r and int(r["PP_COMMIT_WAIT_SECONDS"]) > 0


def sbatch_directives(name):
    return re.findall(r"^#SBATCH (--[a-z-]+)(?:=(\S+))?", (CLUSTER / name).read_text(), re.M)


def test_slurm_files_declare_their_jobs():
    for name in ("slurm-units.sbatch", "slurm-commit.sbatch"):
        flags = dict(sbatch_directives(name))
        assert {"--job-name", "--time", "--output"} <= set(flags), name
    submit = (CLUSTER / "slurm-submit.sh").read_text()
    assert "--array=" in submit and "--dependency=\"afterok:" in submit


@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    require_bin()
    base = tmp_path_factory.mktemp("cluster")
    ws = base / "ws"
    run_cli("synth", "--out", ws, "--subjects", 4, "--width", 200, "--height", 240,
            "--dense-points", 600, "--test-every", 2)
    single = base / "single"
    env = base_env(ws, single, 1)
    proc = run([env["PORE_PATCH_BIN"], "build", "--workspace", ws, "--store", single, "--ref", "v",
                *BUILD_ARGS.split()], env)
    assert proc.returncode == 0, proc.stderr
    return base, ws, version(single)


def version(store):
    return json.loads(run_cli("info", store, "v", "--json").stdout)["version"]


def base_env(ws, store, units):
    env = {k: v for k, v in os.environ.items()
           if k not in ("PP_UNIT", "SLURM_ARRAY_TASK_ID", "JOB_COMPLETION_INDEX")}
    env.update(PORE_PATCH_BIN=str(Path(os.environ.get("POREPATCH_BIN", REPO / "target/debug/porepatch")).resolve()),
               PP_WORKSPACE=str(ws), PP_STORE=str(store), PP_UNITS=str(units),
               PP_BUILD_ARGS=BUILD_ARGS, SOURCE_DATE_EPOCH="1700000000")
    return env


def run(cmd, env):
    proc = subprocess.run([str(c) for c in cmd], env=env, capture_output=True, text=True)
    return proc


def test_kubernetes_commands_run_with_the_manifest_environment(workspace):
    """Each Job's own command and environment, with JOB_COMPLETION_INDEX per pod as the Indexed
    Job sets it; only the image paths and the store/workspace locations are this machine's."""
    base, ws, want = workspace
    store = base / "k8s-store"
    jobs = k8s_jobs()
    units = int(env_of(container(jobs["porepatch-units"]))["PP_UNITS"])
    local = lambda c: [str(CLUSTER / Path(a).name) if a.startswith("/opt/porepatch") else a for a in c["command"]]
    for index in reversed(range(units)):
        c = container(jobs["porepatch-units"])
        env = base_env(ws, store, units)
        env.update({k: v for k, v in env_of(c).items() if k not in ("PP_WORKSPACE", "PP_STORE", "PP_BUILD_ARGS")})
        env["JOB_COMPLETION_INDEX"] = str(index)
        proc = run(local(c), env)
        assert proc.returncode == 0, proc.stderr
        assert f"unit {index} of {units}" in proc.stdout
    c = container(jobs["porepatch-commit"])
    env = base_env(ws, store, units)
    env.update({k: v for k, v in env_of(c).items() if k not in ("PP_WORKSPACE", "PP_STORE", "PP_BUILD_ARGS")})
    env["PP_REF"] = "v"
    proc = run(local(c), env)
    assert proc.returncode == 0, proc.stderr
    assert version(store) == want


def test_commit_script_exits_5_naming_the_units_to_rerun(workspace):
    base, ws, _ = workspace
    store = base / "partial"
    env = base_env(ws, store, 3)
    env["PP_UNIT"] = "1"
    assert run(["bash", CLUSTER / "unit.sh"], env).returncode == 0
    env = base_env(ws, store, 3)
    env["PP_REF"] = "v"
    proc = run(["bash", CLUSTER / "commit.sh"], env)
    assert proc.returncode == 5, proc.stderr
    assert "re-run units 0,2 of 3" in proc.stderr
    plan = json.loads(run_cli("build", "--workspace", ws, "--store", store, "--plan", "--units", 3,
                              "--json", *BUILD_ARGS.split()).stdout)
    assert plan["units_to_run"] == [0, 2]


def test_unit_script_refuses_without_an_index(workspace):
    base, ws, _ = workspace
    proc = run(["bash", CLUSTER / "unit.sh"], base_env(ws, base / "none", 2))
    assert proc.returncode != 0 and "no unit index" in proc.stderr


FAKE_SBATCH = r'''#!/usr/bin/env python3
"""sbatch stand-in: logs its arguments; runs the batch file now, once per array index, with
the variables Slurm sets (afterok holds because the jobs before it ran to success)."""
import json, os, subprocess, sys
args = sys.argv[1:]
log = os.environ["FAKE_SBATCH_LOG"]
jobs = open(log).read().splitlines() if os.path.exists(log) else []
job = 1000 + len(jobs)
open(log, "a").write(json.dumps(args) + "\n")
script = args[-1]
array = next((a.split("=", 1)[1] for a in args if a.startswith("--array=")), None)
indices = [None]
if array:
    lo, hi = array.split("-") if "-" in array else (array, array)
    indices = range(int(lo), int(hi) + 1)
for i in indices:
    env = dict(os.environ, SLURM_JOB_ID=str(job), SLURM_CPUS_PER_TASK="1")
    if i is not None:
        env["SLURM_ARRAY_TASK_ID"] = str(i)
    if subprocess.run(["bash", script], env=env, stdout=sys.stderr).returncode != 0:
        sys.exit(1)
print(job)
'''


def test_slurm_submission_chains_the_array_and_the_reducer(workspace, tmp_path):
    base, ws, want = workspace
    fake = tmp_path / "sbatch"
    fake.write_text(FAKE_SBATCH)
    fake.chmod(0o755)
    store = base / "slurm-store"
    env = base_env(ws, store, 3)
    env.update(SBATCH=str(fake), FAKE_SBATCH_LOG=str(tmp_path / "log"), PP_REF="v")
    proc = run(["bash", CLUSTER / "slurm-submit.sh"], env)
    assert proc.returncode == 0, proc.stderr
    calls = [json.loads(l) for l in (tmp_path / "log").read_text().splitlines()]
    assert "--array=0-2" in calls[0] and calls[0][-1].endswith("slurm-units.sbatch")
    assert "--dependency=afterok:1000" in calls[1] and calls[1][-1].endswith("slurm-commit.sbatch")
    assert version(store) == want


def test_ray_script_runs_units_and_commits_locally(workspace):
    base, ws, want = workspace
    store = base / "ray-store"
    env = base_env(ws, store, 3)
    proc = run([sys.executable, CLUSTER / "ray_build.py", "--workspace", ws, "--store", store,
                "--ref", "v", "--units", 3, "--local", 2, "--", *BUILD_ARGS.split()], env)
    assert proc.returncode == 0, proc.stderr
    assert version(store) == want
