#!/usr/bin/env python3
"""Patches/s and mmap/ram ratios from the criterion results of `cargo bench --bench loader`
(and of `--bench remote`: push/pull raw bytes/s against a plain object_store copy, and
first-epoch patches/s through a cold cache against the warm local store).

Reads target/criterion/<group>/<mmap|ram>/new/{estimates,benchmark}.json and prints, per
group: mmap patches/s, ram patches/s and mmap/ram; for the `open` group, labels/s of
`Dataset::open` and of its baseline (`read`: the same objects read and hashed) and open/read. Time per iteration is criterion's slope
estimate (what its `thrpt:` line uses), or the mean where there is no slope (flat sampling).

    python3 tools/bench-ratios.py [--dir target/criterion] [--stat slope|mean|median]
        [--target 0.8] [--json]

Python 3 standard library only. Exits 0 whenever it could print a table (a ratio under the
target is flagged, not fatal); 1 when no results were found.
"""

import argparse
import json
import os
import sys

GROUPS = ["single", "gather_u8", "gather_f32_32", "to_f32_32", "sequential", "open", "push", "pull",
          "first_epoch", "stream_f32", "stream_ram", "stream_remote"]
FUNCTIONS = ("mmap", "ram")
# Groups whose two functions are named otherwise: (measured, baseline).
PAIRS = {
    "open": ("open", "read"),
    # The fast f32 conversion against the formula written out, one thread.
    "to_f32_32": ("fast", "reference"),
    # `cargo bench --bench remote`: raw bytes/s (push, pull) and patches/s (first_epoch).
    "push": ("porepatch", "object_store"),
    "pull": ("porepatch", "object_store"),
    "first_epoch": ("remote", "local"),
    # `cargo bench --bench stream`: patches/s of one streamed epoch against random access.
    "stream_f32": ("stream", "gather"),
    "stream_ram": ("stream", "ram"),
    "stream_remote": ("cold", "warm"),
}
# The targets apply to the batch gathers and to streaming against random access (0.9).
TARGETED = {"gather_u8", "gather_f32_32", "stream_f32"}


def default_dir():
    target = os.environ.get("CARGO_TARGET_DIR")
    if not target:
        here = os.path.dirname(os.path.abspath(__file__))
        target = os.path.join(os.path.dirname(here), "target")
    return os.path.join(target, "criterion")


def load(path):
    with open(path, encoding="utf-8") as f:
        return json.load(f)


def per_second(bench_dir, stat):
    """(patches/s, ns/iteration, patches/iteration), or None when the files are missing."""
    new = os.path.join(bench_dir, "new")
    try:
        estimates = load(os.path.join(new, "estimates.json"))
        bench = load(os.path.join(new, "benchmark.json"))
    except (OSError, ValueError):
        return None
    chosen = stat if estimates.get(stat) else None
    if chosen is None:
        chosen = "slope" if estimates.get("slope") else "mean"
    ns = estimates[chosen]["point_estimate"]
    throughput = bench.get("throughput") or {}
    elements = throughput.get("Elements") or throughput.get("Bytes")
    if elements is None:
        # Bytes or absent: fall back to one element per iteration.
        elements = 1
    if ns <= 0:
        return None
    return elements / (ns * 1e-9), ns, elements


def fmt_rate(v):
    if v is None:
        return "-"
    if v >= 1e9:
        return "%.2f G" % (v / 1e9)
    if v >= 1e6:
        return "%.2f M" % (v / 1e6)
    if v >= 1e3:
        return "%.1f k" % (v / 1e3)
    return "%.1f" % v


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dir", default=default_dir(), help="criterion output directory")
    ap.add_argument("--stat", default="slope", choices=["slope", "mean", "median"])
    ap.add_argument("--target", type=float, default=0.8, help="mmap/ram target for the gathers")
    ap.add_argument("--json", action="store_true", help="print JSON instead of a table")
    args = ap.parse_args()

    groups = list(GROUPS)
    if os.path.isdir(args.dir):
        for name in sorted(os.listdir(args.dir)):
            if name not in groups and all(
                os.path.isdir(os.path.join(args.dir, name, f)) for f in FUNCTIONS
            ):
                groups.append(name)

    rows = []
    for g in groups:
        names = PAIRS.get(g, FUNCTIONS)
        r = {f: per_second(os.path.join(args.dir, g, n), args.stat)
             for f, n in zip(FUNCTIONS, names)}
        if r["mmap"] is None and r["ram"] is None:
            continue
        mmap = r["mmap"][0] if r["mmap"] else None
        ram = r["ram"][0] if r["ram"] else None
        ratio = mmap / ram if mmap and ram else None
        elements = (r["mmap"] or r["ram"])[2]
        rows.append(
            {
                "group": g,
                "patches_per_iter": elements,
                "mmap_patches_per_s": mmap,
                "ram_patches_per_s": ram,
                "ratio": ratio,
                "mmap_ns_per_iter": r["mmap"][1] if r["mmap"] else None,
                "ram_ns_per_iter": r["ram"][1] if r["ram"] else None,
            }
        )
    if not rows:
        print("no loader results under %s (run `cargo bench --bench loader`)" % args.dir,
              file=sys.stderr)
        return 1

    if args.json:
        print(json.dumps(rows, indent=2))
        return 0

    print("%-15s %16s %16s %11s" % ("group", "mmap patches/s", "ram patches/s", "mmap/ram"))
    for row in rows:
        ratio = row["ratio"]
        note = ""
        if ratio is not None and row["group"] in TARGETED:
            note = "  ok (>= %.2f)" % args.target if ratio >= args.target else \
                "  BELOW %.2f" % args.target
        print(
            "%-15s %16s %16s %11s%s"
            % (
                row["group"],
                fmt_rate(row["mmap_patches_per_s"]),
                fmt_rate(row["ram_patches_per_s"]),
                "-" if ratio is None else "%.3f" % ratio,
                note,
            )
        )
    groups_seen = {row["group"] for row in rows}
    if "open" in groups_seen:
        print("(open: labels/s of Dataset::open and of reading its objects; ratio open/read)")
    if groups_seen & {"push", "pull"}:
        print("(push, pull: raw bytes/s of porepatch (mmap column) and of a plain object_store"
              " copy (ram column))")
    if "first_epoch" in groups_seen:
        print("(first_epoch: patches/s through a cold cache from the S3 server (mmap column) and"
              " from the warm local store (ram column))")
    print("(%s estimate; %s)" % (args.stat, args.dir))
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except BrokenPipeError:  # e.g. piped into head
        sys.exit(0)
