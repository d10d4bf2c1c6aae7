#!/usr/bin/env python3
"""A distributed `porepatch build` with Ray tasks over unit indices, then the reducer
(README, "Building on a cluster").

    python tools/cluster/ray_build.py --workspace /shared/ws --store s3://bucket/pp \
        --ref v1 --units 64 [--address auto] [--cpus-per-unit 8] [-- BUILD OPTIONS...]

Every node needs the porepatch binary (PORE_PATCH_BIN or PATH), the workspace at the same path
and the store's credentials in its environment. A unit that exits non-zero or whose worker dies
is retried by Ray (`--retries`; units are idempotent, so a retry after a partial run is safe);
each unit runs with RAYON_NUM_THREADS = its CPUs. `--local` runs the same units in a process
pool on this machine instead (no Ray needed).
"""

import argparse
import os
import subprocess
import sys
from concurrent.futures import ProcessPoolExecutor


def porepatch_bin():
    return os.environ.get("PORE_PATCH_BIN", "porepatch")


def run_unit(workspace, store, unit, units, extra, threads=None):
    """One unit: `porepatch build --unit I --units N`; returns (unit, exit code, output tail)."""
    cmd = [porepatch_bin(), "build", "--workspace", workspace, "--store", store,
           "--unit", str(unit), "--units", str(units), *extra]
    env = dict(os.environ)
    if threads:
        env["RAYON_NUM_THREADS"] = str(threads)
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
    return unit, proc.returncode, (proc.stdout + proc.stderr)[-2000:]


class UnitFailed(RuntimeError):
    """A unit that exited non-zero (raised inside a Ray task, so that Ray retries it)."""


def checked_unit(*job):
    unit, rc, tail = run_unit(*job)
    if rc != 0:
        raise UnitFailed(f"unit {unit} exited {rc}:\n{tail}")
    return unit, rc, tail


def commit(workspace, store, ref, units, extra):
    cmd = [porepatch_bin(), "build", "--workspace", workspace, "--store", store,
           "--ref", ref, "--commit", "--units", str(units), *extra]
    return subprocess.run(cmd).returncode


def run_all(args, extra):
    jobs = [(args.workspace, args.store, i, args.units, extra) for i in range(args.units)]
    if args.local:
        with ProcessPoolExecutor(max_workers=args.local) as pool:
            return list(pool.map(run_unit, *zip(*jobs)))
    import ray  # only needed for a Ray cluster

    ray.init(address=args.address)
    threads = max(1, int(args.cpus_per_unit))
    task = ray.remote(num_cpus=args.cpus_per_unit, max_retries=args.retries,
                      retry_exceptions=[UnitFailed])(checked_unit)
    refs = [task.remote(*job, threads) for job in jobs]
    results = []
    for (_, _, unit, _, _), ref in zip(jobs, refs):
        try:
            results.append(ray.get(ref))
        except Exception as e:  # the unit failed after its retries (or its worker died)
            results.append((unit, 1, str(e)[-2000:]))
    return results


def main(argv=None):
    argv = list(sys.argv[1:] if argv is None else argv)
    extra = []
    if "--" in argv:
        extra = argv[argv.index("--") + 1:]
        argv = argv[: argv.index("--")]
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--workspace", required=True)
    p.add_argument("--store", required=True)
    p.add_argument("--ref", required=True)
    p.add_argument("--units", type=int, required=True)
    p.add_argument("--address", default="auto", help="Ray cluster address (ray.init)")
    p.add_argument("--cpus-per-unit", type=float, default=1)
    p.add_argument("--retries", type=int, default=2)
    p.add_argument("--local", type=int, metavar="PROCESSES",
                   help="run the units in a local process pool instead of Ray")
    args = p.parse_args(argv)
    failed = [(u, rc, tail) for u, rc, tail in run_all(args, extra) if rc != 0]
    for unit, rc, tail in failed:
        print(f"unit {unit} exited {rc}:\n{tail}", file=sys.stderr)
    if failed:
        return 5
    return commit(args.workspace, args.store, args.ref, args.units, extra)


if __name__ == "__main__":
    sys.exit(main())
