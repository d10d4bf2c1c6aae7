"""Batches/s of 1024 patches as 32×32 float32 through a PyTorch input pipeline, in one run:

  (a) torchvision's PhotoTour on the UBC export of the version (the PhotoTour idiom: a
      transform resizing each 64×64 uint8 patch to 32×32 and normalizing it), DataLoader;
  (b) porepatch.torch.PatchDataset with the default collate, DataLoader;
  (c) porepatch.torch.PointBatchSampler + Dataset.gather_f32, one call per batch (0 workers:
      in the loop, into a new array or into one reused `out=`; 2 workers: a DataLoader with
      batch_sampler and porepatch.torch.collate, each batch one gather);
  (d) porepatch.torch.StreamingPatchDataset: the Rust stream's batches (0 workers: in the loop;
      2 workers: porepatch.torch.StreamingDataLoader, each worker its own stream);

each with 0 and 2 workers, over `--batches` batches of 1024. Prints one line per pipeline and
the ratios (c)/(a), then JSON. Usage:

    cargo run --release -p porepatch-cli -- demo --procedural --out /tmp/pp262 --subjects 16 --labels 2048 --views 8
    pip install ./tools/python && python tools/bench_python_loaders.py /tmp/pp262 demo

`--cli` names the porepatch binary that exports the UBC layout (default: target/release);
`--no-phototour` leaves (a) out (torchvision reads a large export for many minutes first).
"""

import argparse
import json
import subprocess
import tempfile
import time
from pathlib import Path

import torch
import torchvision
from torch.utils.data import DataLoader

import porepatch
import porepatch.torch as ppt

BATCH = 1024


def rate(batches, n_batches):
    """Patches/s over `n_batches` batches of the iterable (after one warm-up batch)."""
    it = iter(batches)
    next(it)
    t = time.perf_counter()
    done = 0
    for _ in range(n_batches):
        x = next(it)
        x = x[0] if isinstance(x, (list, tuple)) else x
        x = x["patches"] if isinstance(x, dict) else x
        assert x.shape[-2:] == (32, 32) and x.dtype == torch.float32
        done += x.shape[0]
    return done / (time.perf_counter() - t)


def phototour_transform(patch):
    x = patch.float().div_(255.0)[None, None]
    x = torch.nn.functional.interpolate(x, size=32, mode="area")[0]
    return (x - x.mean()) / x.std(unbiased=False).clamp(min=1e-8)


def forever(make):
    while True:
        yield from make()


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("store")
    ap.add_argument("ref")
    ap.add_argument("--batches", type=int, default=30)
    ap.add_argument("--no-phototour", action="store_true")
    ap.add_argument("--cli", default=str(Path(__file__).resolve().parents[1] / "target" / "release" / "porepatch"))
    args = ap.parse_args()
    torch.set_num_threads(2)
    ds = porepatch.open(args.store, ref=args.ref)
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        if not args.no_phototour:
            subprocess.run([args.cli, "export", "ubc", args.store, args.ref, "--out", f"{tmp}/liberty"],
                           check=True, capture_output=True)
            tour = torchvision.datasets.PhotoTour(tmp, name="liberty", download=False,
                                                  transform=phototour_transform)
        for workers in (0, 2):
            kw = dict(num_workers=workers, persistent_workers=workers > 0)
            n = len(ds) if args.no_phototour else min(len(tour), len(ds))
            order = torch.utils.data.RandomSampler(range(n), replacement=True, num_samples=10**9)
            if not args.no_phototour:
                loader = DataLoader(tour, batch_size=BATCH, sampler=order, **kw)
                results[f"a_phototour_w{workers}"] = rate(loader, args.batches)
            loader = DataLoader(ppt.PatchDataset(ds), batch_size=BATCH, sampler=order, **kw)
            results[f"b_patchdataset_w{workers}"] = rate(loader, args.batches)
            sampler = ppt.PointBatchSampler(ds, batch_size=BATCH // 2, split="all", mode="hardnet")
            stream = ppt.StreamingPatchDataset(ds, BATCH, split=None)
            if workers == 0:
                def batches():
                    for row in sampler.batches():
                        yield torch.from_numpy(ds.gather_f32(row))
                results["c_sampler_gather_w0"] = rate(forever(batches), args.batches)
                out = torch.empty((BATCH, 1, 32, 32))

                def into_out():
                    for row in sampler.batches():
                        ds.gather_f32(row, out=out.numpy())
                        yield out
                results["c_sampler_gather_out_w0"] = rate(forever(into_out), args.batches)
                results["d_stream_w0"] = rate(forever(lambda: stream), args.batches)
            else:
                loader = DataLoader(ppt.PatchDataset(ds), batch_sampler=sampler, collate_fn=ppt.collate, **kw)
                results["c_sampler_gather_w2"] = rate(forever(lambda: loader), args.batches)
                loader = ppt.StreamingDataLoader(stream, **kw)
                results["d_stream_w2"] = rate(forever(lambda: loader), args.batches)
    for k, v in results.items():
        print(f"{k:24s} {v / 1e3:10.1f} k patches/s")
    for w in (0, 2):
        if f"a_phototour_w{w}" in results:
            for k in ("c_sampler_gather", "d_stream"):
                print(f"({k[0]})/(a), {w} workers: {results[f'{k}_w{w}'] / results[f'a_phototour_w{w}']:.1f}x")
    print(json.dumps(results))


if __name__ == "__main__":
    main()
