#!/usr/bin/env python3
"""COLMAP mapping of a `porepatch features` database with pycolmap (pinned: 4.2.1), the step of a
DMCE round (`porepatch dmce`) that porepatch does not reimplement.

    python tools/dmce_map.py --db DB --images DIR --out SPARSE [--threads N]

1. geometric verification of the stored raw matches (`pycolmap.geometric_verification`: RANSAC,
   pycolmap's defaults, writes `two_view_geometries`);
2. incremental mapping with the intrinsics fixed (the cameras come from a calibrated rig, as
   the paper's NeRSemble captures): the models go to SPARSE/0, SPARSE/1, ...

Dense MVS needs a CUDA build of pycolmap (`pycolmap.has_cuda`); this helper reports whether one
is present and leaves the point cloud to the caller (`porepatch dmce` then uses the sparse
points and their tracks, and records that in the version's provenance).

Prints one JSON object on stdout: {"pycolmap": version, "cuda": bool, "models": n,
"registered": [images per model], "points": [points per model], "seconds": {"verify": s,
"mapping": s}}. Exit 0 also when no model could be made (models = 0); exit 2 on bad arguments
or a missing database.
"""

import argparse
import json
import sys
import time
from pathlib import Path


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--db", required=True, type=Path, help="database.db written by `porepatch features`")
    ap.add_argument("--images", required=True, type=Path, help="the image directory")
    ap.add_argument("--out", required=True, type=Path, help="output directory for the sparse models")
    ap.add_argument("--threads", type=int, default=-1, help="threads (-1: all)")
    args = ap.parse_args(argv)
    if not args.db.is_file():
        ap.error(f"no database at {args.db}")
    if not args.images.is_dir():
        ap.error(f"no image directory at {args.images}")

    import pycolmap  # imported late: --help works without it

    args.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    pycolmap.geometric_verification(str(args.db))
    t1 = time.perf_counter()
    options = pycolmap.IncrementalPipelineOptions()
    options.ba_refine_focal_length = False
    options.ba_refine_principal_point = False
    options.ba_refine_extra_params = False
    options.num_threads = args.threads
    models = pycolmap.incremental_mapping(str(args.db), str(args.images), str(args.out), options)
    t2 = time.perf_counter()
    order = sorted(models)
    report = {
        "pycolmap": pycolmap.__version__,
        "cuda": bool(getattr(pycolmap, "has_cuda", False)),
        "models": len(models),
        "registered": [models[i].num_reg_images() for i in order],
        "points": [models[i].num_points3D() for i in order],
        "seconds": {"verify": round(t1 - t0, 3), "mapping": round(t2 - t1, 3)},
    }
    json.dump(report, sys.stdout)
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
