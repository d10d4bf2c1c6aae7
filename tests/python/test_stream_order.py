"""The streaming order of `porepatch::stream` (module docs, steps 1-6), reimplemented from its
specification in plain Python (SplitMix64, derive_seed, Fisher-Yates; the manifest for the
layout, pyarrow for the points table's n_views) and compared line by line with
`porepatch stream-order` for patch and point streams, several options and topologies."""

import json
import os
import subprocess
from pathlib import Path

import pyarrow.parquet as pq
import pyarrow as pa
import pytest

REPO = Path(__file__).resolve().parents[2]
BIN = os.environ.get("POREPATCH_BIN", str(REPO / "target" / "debug" / "porepatch"))
M64 = (1 << 64) - 1


class SplitMix64:
    def __init__(self, seed):
        self.state = seed & M64

    def next_u64(self):
        self.state = (self.state + 0x9E3779B97F4A7C15) & M64
        z = self.state
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & M64
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & M64
        return z ^ (z >> 31)

    def below(self, n):
        zone = M64 - (M64 % n)
        while True:
            v = self.next_u64()
            if v < zone:
                return v % n


def derive_seed(seed, words):
    h = seed
    for w in words:
        h = SplitMix64(h ^ w).next_u64()
    return h


def shuffle(v, rng):
    for i in range(len(v) - 1):
        j = i + rng.below(len(v) - i)
        v[i], v[j] = v[j], v[i]


def epoch_order(layout, o, epoch):
    """Steps 2-5: the global order, a list of samples."""
    groups = []  # consecutive entries of one shard move together
    for shard, rng_ in layout:
        if groups and groups[-1][0][0] == shard:
            groups[-1].append((shard, rng_))
        else:
            groups.append([(shard, rng_)])
    if o["shuffle"]:
        shuffle(groups, SplitMix64(derive_seed(o["seed"], [16, epoch])))
    x = [(shard, i) for g in groups for shard, r in g for i in r]
    n, c, u = len(x), o["partitions"], o["chunk"]
    if o["tail"] == "drop":
        part = n // (c * u) * u
    else:
        part = -(-n // (c * u)) * u
    xp = [x[i % n] for i in range(c * part)]
    parts = []
    for ci in range(c):
        elems = xp[ci * part:(ci + 1) * part]
        blocks, spans, prev = [], 0, None
        for shard, i in elems:
            if shard != prev:
                if not blocks or spans == o["block_shards"]:
                    blocks.append([])
                    spans = 0
                spans += 1
                prev = shard
            blocks[-1].append(i)
        if o["shuffle"]:
            for b, blk in enumerate(blocks):
                shuffle(blk, SplitMix64(derive_seed(o["seed"], [17, epoch, ci, b])))
        parts.append([i for blk in blocks for i in blk])
    out = []
    for p in range(c * part):
        q = p // u
        out.append(parts[q % c][(q // c) * u + p % u])
    return out


def consumers(order, tail, w, k, b, start=0):
    """Step 6: (position, sample, rank, worker) in step order."""
    remaining = max(len(order) - start, 0)
    steps = remaining // (w * b) if tail == "drop" else -(-remaining // (w * b))
    lines = []
    for t in range(steps):
        for r in range(w):
            for j in range(b):
                p = start + t * w * b + r * b + j
                lines.append((p, order[p % len(order)], r, t % k))
    return lines


def run_cli(*args):
    proc = subprocess.run([BIN, *map(str, args)], capture_output=True, text=True)
    assert proc.returncode == 0, f"porepatch {args}: {proc.returncode}\n{proc.stderr}"
    return proc.stdout


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    if not os.access(BIN, os.X_OK):
        pytest.fail(f"porepatch binary not found at {BIN}")
    s = tmp_path_factory.mktemp("stream") / "store"
    run_cli("demo", "--procedural", "--out", s, "--subjects", 9, "--labels", 25, "--views", 3)
    info = json.loads(run_cli("info", s, "demo", "--json"))
    subjects = table(s, info, "subjects")
    info["splits"] = dict(zip(subjects.column("id").to_pylist(), subjects.column("split").to_pylist()))
    return s, info


def table(store, info, kind):
    object_id = info["manifest"]["tables"][kind]["id"]
    data = (store / "objects" / object_id[:2] / object_id[2:]).read_bytes()
    return pq.read_table(pa.BufferReader(data))


def layout(info, split=None, views=0, n_views=None):
    man = info["manifest"]
    splits = info["splits"]
    out, start = [], 0
    for number, sh in enumerate(man["shards"]):
        rows = sh["rows"]
        if rows and (split is None or splits.get(sh["subject"]) == split):
            if views == 0:
                out.append((number, range(start, start + rows)))
            else:
                labels = [lab for lab in range(sh["first_label"], sh["first_label"] + sh["labels"])
                          if n_views[lab] >= views]
                runs = []
                for lab in labels:
                    if runs and runs[-1][-1] == lab - 1:
                        runs[-1].append(lab)
                    else:
                        runs.append([lab])
                out.extend((number, range(r[0], r[-1] + 1)) for r in runs)
        start += rows
    return out


CASES = [
    # (options, world, workers, batch, extra flags)
    (dict(seed=3, partitions=1, block_shards=2, chunk=1, tail="drop", shuffle=True), 2, 3, 7, []),
    (dict(seed=8, partitions=3, block_shards=1, chunk=5, tail="pad", shuffle=True), 3, 2, 5, []),
    (dict(seed=1, partitions=2, block_shards=3, chunk=4, tail="drop", shuffle=False), 4, 1, 4, ["--no-shuffle"]),
    (dict(seed=77, partitions=4, block_shards=2, chunk=2, tail="pad", shuffle=True), 1, 1, 9, []),
]


@pytest.mark.parametrize("o,w,k,b,extra", CASES)
def test_patch_stream_order_matches_the_specification(store, o, w, k, b, extra):
    s, info = store
    flags = ["--seed", o["seed"], "--partitions", o["partitions"], "--block-shards", o["block_shards"],
             "--chunk", o["chunk"], "--tail", o["tail"], "--world-size", w, "--workers", k,
             "--batch-size", b, "--epoch", 5, *extra]
    got = [tuple(map(int, line.split())) for line in run_cli("stream-order", s, "demo", *flags).splitlines()]
    want = consumers(epoch_order(layout(info), o, 5), o["tail"], w, k, b)
    assert got == want


def test_point_stream_and_split_match_the_specification(store):
    s, info = store
    n_views = table(s, info, "points").column("n_views").to_pylist()
    o = dict(seed=21, partitions=2, block_shards=2, chunk=3, tail="drop", shuffle=True)
    flags = ["--seed", 21, "--partitions", 2, "--block-shards", 2, "--chunk", 3, "--views", 3,
             "--world-size", 2, "--batch-size", 3, "--epoch", 1]
    got = [tuple(map(int, line.split())) for line in run_cli("stream-order", s, "demo", *flags).splitlines()]
    want = consumers(epoch_order(layout(info, views=3, n_views=n_views), o, 1), "drop", 2, 1, 3)
    assert got == want and len(got) > 0
    got = [tuple(map(int, line.split())) for line in
           run_cli("stream-order", s, "demo", "--split", "test", "--seed", 4, "--batch-size", 2).splitlines()]
    o = dict(seed=4, partitions=1, block_shards=4, chunk=1, tail="drop", shuffle=True)
    lay = layout(info, split="test")
    assert lay, "the demo has test subjects"
    assert got == consumers(epoch_order(lay, o, 0), "drop", 1, 1, 2)
