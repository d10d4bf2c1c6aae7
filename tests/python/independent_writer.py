"""An independent PorePatch format 2 writer, from SPEC.md and `schema/` alone.

It imports a UBC PhotoTour directory as `porepatch import ubc` does (SPEC.md and the README's
import rules) and computes every object's bytes and the version id. Its own code: canonical
JSON per RFC 8785, Thrift compact encoding, canonical Parquet, the shard template. It calls
nothing of the crate; pyarrow, blake3 and Pillow are the only libraries.
"""

import math
import re
import struct
from pathlib import Path

import blake3
from PIL import Image

REPO = Path(__file__).resolve().parents[2]
PATCH = 64
PATCH_BYTES = PATCH * PATCH


def object_id(data: bytes) -> str:
    return blake3.blake3(data).hexdigest()


# --- RFC 8785 canonical JSON -----------------------------------------------------------------


def es_number(x) -> str:
    """ECMAScript Number::toString of a double (RFC 8785 §3.2.2.3)."""
    if isinstance(x, bool):
        raise TypeError("bool is not a number")
    if isinstance(x, int):
        if abs(x) > 2**53 - 1:
            raise ValueError(f"integer {x} beyond 2^53 - 1")
        return str(x)
    if not math.isfinite(x):
        raise ValueError("NaN and infinity have no JSON form")
    if x == 0:
        return "0"
    sign = "-" if x < 0 else ""
    # repr() gives the shortest round-trip digits; take them from its scientific form.
    r = repr(abs(x))
    if "e" in r:
        m, e = r.split("e")
        exp10 = int(e)
    else:
        m, exp10 = r, 0
    int_part, _, frac = m.partition(".")
    digits = (int_part + frac).lstrip("0")
    # Position of the decimal point relative to the first significant digit.
    lead_zeros = len(int_part + frac) - len((int_part + frac).lstrip("0"))
    n = len(int_part) - lead_zeros + exp10
    digits = digits.rstrip("0") or "0"
    k = len(digits)
    if k <= n <= 21:
        body = digits + "0" * (n - k)
    elif 0 < n <= 21:
        body = digits[:n] + "." + digits[n:]
    elif -6 < n <= 0:
        body = "0." + "0" * (-n) + digits
    else:
        e = n - 1
        body = (digits if k == 1 else digits[0] + "." + digits[1:]) + "e" + ("-" if e < 0 else "+") + str(abs(e))
    return sign + body


def jcs_string(s: str) -> str:
    out = ['"']
    for ch in s:
        o = ord(ch)
        if ch == '"':
            out.append('\\"')
        elif ch == "\\":
            out.append("\\\\")
        elif ch in "\b\t\n\f\r":
            out.append({"\b": "\\b", "\t": "\\t", "\n": "\\n", "\f": "\\f", "\r": "\\r"}[ch])
        elif o < 0x20:
            out.append(f"\\u{o:04x}")
        else:
            out.append(ch)
    out.append('"')
    return "".join(out)


def jcs(value) -> bytes:
    def enc(v) -> str:
        if v is None:
            return "null"
        if v is True:
            return "true"
        if v is False:
            return "false"
        if isinstance(v, (int, float)):
            return es_number(v)
        if isinstance(v, str):
            return jcs_string(v)
        if isinstance(v, list):
            return "[" + ",".join(enc(x) for x in v) + "]"
        if isinstance(v, dict):
            keys = sorted(v, key=lambda k: k.encode("utf-16-be"))
            return "{" + ",".join(jcs_string(k) + ":" + enc(v[k]) for k in keys) + "}"
        raise TypeError(type(v))

    return enc(value).encode("utf-8")


# --- Thrift compact protocol -----------------------------------------------------------------

T_TRUE, T_FALSE, T_BYTE, T_I32, T_I64, T_BINARY, T_LIST, T_STRUCT = 1, 2, 3, 5, 6, 8, 9, 12


def varint(v: int) -> bytes:
    out = bytearray()
    while v >= 0x80:
        out.append((v & 0x7F) | 0x80)
        v >>= 7
    out.append(v)
    return bytes(out)


def zigzag(v: int) -> bytes:
    return varint((v << 1) ^ (v >> 63))


def struct_bytes(fields) -> bytes:
    """fields: [(id, type, value)] in increasing id order; value already encoded for lists and
    structs (bytes), an int for integers, a bool for booleans, bytes for binaries."""
    out = bytearray()
    last = 0
    for fid, kind, value in fields:
        wire = kind
        if kind == "bool":
            wire = T_TRUE if value else T_FALSE
        delta = fid - last
        last = fid
        assert 1 <= delta <= 15
        out.append((delta << 4) | wire)
        if kind in (T_I32, T_I64):
            out += zigzag(value)
        elif kind == T_BYTE:
            out.append(value & 0xFF)
        elif kind == T_BINARY:
            out += varint(len(value)) + value
        elif kind in (T_LIST, T_STRUCT):
            out += value
    out.append(0)
    return bytes(out)


def list_bytes(elem_type: int, items) -> bytes:
    header = bytes([(len(items) << 4) | elem_type]) if len(items) < 15 else bytes([0xF0 | elem_type]) + varint(len(items))
    body = b""
    for item in items:
        if elem_type == T_I32:
            body += zigzag(item)
        elif elem_type == T_BINARY:
            body += varint(len(item)) + item
        else:
            body += item
    return header + body


# --- Canonical Parquet (SPEC.md §4.0) --------------------------------------------------------

# type name -> (physical, repetition, converted, logical INTEGER bit width or "string" or None)
LEAVES = {
    "utf8": (6, 0, 0, "string"),
    "utf8?": (6, 1, 0, "string"),
    "bool": (0, 0, None, None),
    "uint8": (1, 0, 11, 8),
    "uint32": (1, 0, 13, 32),
    "int32": (1, 0, None, None),
    "uint64": (2, 0, 14, 64),
    "float32": (4, 0, None, None),
    "float64": (5, 0, None, None),
}
ROW_GROUP = 1 << 20


def rle_levels(levels) -> bytes:
    runs = bytearray()
    i = 0
    while i < len(levels):
        j = i
        while j < len(levels) and levels[j] == levels[i]:
            j += 1
        runs += varint((j - i) << 1) + bytes([levels[i]])
        i = j
    return struct.pack("<I", len(runs)) + bytes(runs)


def plain(ty: str, values) -> bytes:
    if ty in ("utf8", "utf8?"):
        return b"".join(struct.pack("<I", len(s.encode())) + s.encode() for s in values if s is not None)
    if ty == "bool":
        out = bytearray((len(values) + 7) // 8)
        for i, v in enumerate(values):
            if v:
                out[i // 8] |= 1 << (i % 8)
        return bytes(out)
    fmt = {"uint8": "<I", "uint32": "<I", "int32": "<i", "uint64": "<Q", "float32": "<f", "float64": "<d"}[ty]
    return b"".join(struct.pack(fmt, v) for v in values)


def page(ty: str, values):
    """(number of level entries, page data) of one column chunk."""
    if ty == "list<float64>":
        reps, defs, flat = [], [], []
        for lst in values:
            if not lst:
                reps.append(0)
                defs.append(0)
            for i, x in enumerate(lst):
                reps.append(1 if i else 0)
                defs.append(2)
                flat.append(x)
        return len(reps), rle_levels(reps) + rle_levels(defs) + plain("float64", flat)
    data = b""
    if ty == "utf8?":
        data += rle_levels([0 if v is None else 1 for v in values])
    return len(values), data + plain(ty, values)


def schema_elements(name: str, ty: str):
    if ty == "list<float64>":
        return [
            struct_bytes([(3, T_I32, 0), (4, T_BINARY, name.encode()), (5, T_I32, 1), (6, T_I32, 3),
                          (10, T_STRUCT, struct_bytes([(3, T_STRUCT, struct_bytes([]))]))]),
            struct_bytes([(3, T_I32, 2), (4, T_BINARY, b"list"), (5, T_I32, 1)]),
            struct_bytes([(1, T_I32, 5), (3, T_I32, 1), (4, T_BINARY, b"item")]),
        ]
    physical, repetition, converted, logical = LEAVES[ty]
    fields = [(1, T_I32, physical), (3, T_I32, repetition), (4, T_BINARY, name.encode())]
    if converted is not None:
        if logical == "string":
            lt = struct_bytes([(1, T_STRUCT, struct_bytes([]))])
        else:
            lt = struct_bytes([(10, T_STRUCT, struct_bytes([(1, T_BYTE, logical), (2, "bool", False)]))])
        fields += [(6, T_I32, converted), (10, T_STRUCT, lt)]
    return [struct_bytes(fields)]


def parquet(columns) -> bytes:
    """columns: [(name, type, values)]; types as in schema/*.arrow.json, `utf8?` nullable."""
    rows = len(columns[0][2]) if columns else 0
    out = bytearray(b"PAR1")
    groups = []
    for start in range(0, rows, ROW_GROUP):
        end = min(start + ROW_GROUP, rows)
        chunks = []
        for name, ty, values in columns:
            n, data = page(ty, values[start:end])
            header = struct_bytes([
                (1, T_I32, 0), (2, T_I32, len(data)), (3, T_I32, len(data)),
                (5, T_STRUCT, struct_bytes([(1, T_I32, n), (2, T_I32, 0), (3, T_I32, 3), (4, T_I32, 3)])),
            ])
            offset = len(out)
            out += header + data
            size = len(header) + len(data)
            leaf_ty = "float64" if ty == "list<float64>" else ty
            levels = ty in ("utf8?", "list<float64>")
            path = [name, "list", "item"] if ty == "list<float64>" else [name]
            meta = struct_bytes([
                (1, T_I32, LEAVES[leaf_ty][0]),
                (2, T_LIST, list_bytes(T_I32, [0, 3] if levels else [0])),
                (3, T_LIST, list_bytes(T_BINARY, [p.encode() for p in path])),
                (4, T_I32, 0), (5, T_I64, n), (6, T_I64, size), (7, T_I64, size), (9, T_I64, offset),
            ])
            chunks.append((size, struct_bytes([(2, T_I64, 0), (3, T_STRUCT, meta)])))
        groups.append(struct_bytes([
            (1, T_LIST, list_bytes(T_STRUCT, [c for _, c in chunks])),
            (2, T_I64, sum(s for s, _ in chunks)),
            (3, T_I64, end - start),
        ]))
    root = struct_bytes([(4, T_BINARY, b"schema"), (5, T_I32, len(columns))])
    elements = [root] + [e for name, ty, _ in columns for e in schema_elements(name, ty)]
    footer = struct_bytes([
        (1, T_I32, 1),
        (2, T_LIST, list_bytes(T_STRUCT, elements)),
        (3, T_I64, rows),
        (4, T_LIST, list_bytes(T_STRUCT, groups)),
        (6, T_BINARY, b"porepatch"),
    ])
    return bytes(out + footer + struct.pack("<I", len(footer)) + b"PAR1")


# --- Shards (SPEC.md §3.2) -------------------------------------------------------------------


def shard_template():
    sections, current = {"header": bytearray(), "tail": bytearray()}, None
    for line in (REPO / "schema" / "shard-template.hex").read_text().splitlines():
        if line.startswith("#"):
            continue
        if line in ("[header]", "[tail]"):
            current = line[1:-1]
        else:
            sections[current] += bytes.fromhex(line)
    return sections["header"], sections["tail"]


def shard(rows) -> bytes:
    """rows: [(label, point_id, image_id, x, y, pixels)] in (label, image_id) order."""
    header, tail = shard_template()
    header, tail = bytearray(header), bytearray(tail)
    r = len(rows)
    pad = lambda b: b + b"\0" * (-len(b) % 64)
    cols = [
        pad(b"".join(struct.pack("<I", x[0]) for x in rows)),
        pad(b"".join(struct.pack("<Q", x[1]) for x in rows)),
        pad(b"".join(struct.pack("<I", x[2]) for x in rows)),
        pad(b"".join(struct.pack("<f", x[3]) for x in rows)),
        pad(b"".join(struct.pack("<f", x[4]) for x in rows)),
        b"".join(x[5] for x in rows),
    ]
    widths = [4, 8, 4, 4, 4, PATCH_BYTES]
    body = sum(len(c) for c in cols)
    put = lambda buf, at, v: buf.__setitem__(slice(at, at + 8), struct.pack("<Q", v))
    put(header, 544, body)
    put(header, 584, r)
    start = 0
    for k in range(6):
        put(header, 600 + 16 * k, r)
        put(header, 704 + 32 * k, start)
        put(header, 704 + 32 * k + 16, start)
        put(header, 704 + 32 * k + 24, r * widths[k])
        start += len(cols[k])
    put(tail, 424, body)
    return bytes(header) + b"".join(cols) + bytes(tail)


# --- The UBC import (README "import ubc"; src docs of the layout) ----------------------------


def read_ubc(directory: Path):
    info = [int(line.split()[0]) for line in (directory / "info.txt").read_text().splitlines()]
    interest = []
    for line in (directory / "interest.txt").read_text().splitlines():
        c = line.split()
        interest.append((int(c[0]), struct.unpack("<f", struct.pack("<f", float(c[1])))[0],
                         struct.unpack("<f", struct.pack("<f", float(c[2])))[0]))
    sheets = sorted(p for p in directory.iterdir() if p.name.endswith("bmp"))
    cells = []
    for sheet in sheets:
        img = Image.open(sheet).convert("L")
        assert img.size == (1024, 1024)
        raw = img.tobytes()
        for cell in range(256):
            r, c = divmod(cell, 16)
            cells.append(b"".join(raw[(r * 64 + y) * 1024 + c * 64:(r * 64 + y) * 1024 + c * 64 + 64] for y in range(64)))
    m50 = sorted((int(re.match(r"m50_(\d+)_", p.name).group(1)), p) for p in directory.glob("m50_*.txt"))
    return info, interest, cells[: len(info)], sheets, m50


def import_ubc(directory: Path, created: str, builder_version: str, name="liberty", split="test"):
    """Returns {object id: bytes} and the version id, as `porepatch import ubc` would store."""
    info, interest, cells, sheets, m50 = read_ubc(directory)
    n = len(info)
    order = sorted(range(n), key=lambda i: (info[i], interest[i][0], i))
    inv = [0] * n
    for k, i in enumerate(order):
        inv[i] = k
    point_ids = sorted(set(info))
    label_of = {p: l for l, p in enumerate(point_ids)}
    n_views = [0] * len(point_ids)
    for p in info:
        n_views[label_of[p]] += 1
    rows = [(label_of[info[i]], info[i], interest[i][0], interest[i][1], interest[i][2], cells[i]) for i in order]
    assert len(m50) == 1, "this writer handles the one-file (nested) case"
    size, path = m50[0]
    pairs = []
    for line in path.read_text().splitlines():
        c = line.split()
        a, pa, b, pb = int(c[0]), int(c[1]), int(c[3]), int(c[4])
        pairs.append((inv[a], inv[b], pa == pb))

    objects = {}

    def put(data: bytes) -> dict:
        oid = object_id(data)
        objects[oid] = data
        return {"id": oid, "raw_size": len(data)}

    shard_ref = put(shard(rows))
    subjects = parquet([
        ("id", "utf8", [name]), ("status", "utf8", ["ok"]), ("reason", "utf8?", [None]),
        ("split", "utf8", [split]), ("n_images", "uint32", [0]), ("n_points", "uint32", [len(point_ids)]),
        ("n_patches", "uint64", [n]),
    ])
    cameras = parquet([
        ("subject", "utf8", []), ("image_id", "uint32", []), ("name", "utf8", []), ("model_id", "int32", []),
        ("model_name", "utf8", []), ("width", "uint64", []), ("height", "uint64", []),
        ("params", "list<float64>", []),
    ] + [(c, "float64", []) for c in ("qw", "qx", "qy", "qz", "tx", "ty", "tz")])
    L = len(point_ids)
    points = parquet([
        ("subject", "utf8", [name] * L), ("point_id", "uint64", point_ids), ("label", "uint32", list(range(L))),
    ] + [(c, "float64", [0.0] * L) for c in "xyz"]
      + [(c, "float32", [0.0] * L) for c in ("nx", "ny", "nz")]
      + [(c, "uint8", [0] * L) for c in "rgb"]
      + [("n_views", "uint32", n_views), ("anchor_dist_px", "float32", [0.0] * L)])
    pairs_table = parquet([
        ("patch_a", "uint32", [p[0] for p in pairs]), ("patch_b", "uint32", [p[1] for p in pairs]),
        ("is_match", "bool", [p[2] for p in pairs]),
    ])
    tables = {}
    for t, data, count in (("subjects", subjects, 1), ("cameras", cameras, 0), ("points", points, L), ("pairs", pairs_table, len(pairs))):
        tables[t] = dict(put(data), kind=f"table:{t}", rows=count)
    manifest = {
        "format": "porepatch/2",
        "required_features": [],
        "dataset": "UBC PhotoTour",
        "label": "ubc",
        "parents": [],
        "created": created,
        "provenance": {
            "generator": {"name": "UBC PhotoTour", "architecture": "unknown (imported)", "weights_blake3": None, "trained_on": None},
            "keypoint_detector": "unknown (UBC PhotoTour import)",
            "anchor_threshold_px": 0.0,
            "patch_size": 64,
            "source": {"dataset": f"UBC PhotoTour/{name}", "subjects": [name]},
            "builder": {
                "name": "porepatch import ubc",
                "version": builder_version,
                "options": {"name": name, "split": split, "sheets": len(sheets), "m50_sizes": [size]},
            },
        },
        "tables": tables,
        "shards": [dict(shard_ref, kind="shard", subject=name, rows=n, first_label=0, labels=L)],
        "pair_source": {"source": "explicit"},
        "stats": {
            "subjects_ok": 1, "subjects_failed": 0, "dense_points": L, "patches_total": n,
            "patches_train": n if split == "train" else 0, "patches_test": n if split == "test" else 0,
            "patches_holdout": n if split == "holdout" else 0,
        },
    }
    data = jcs(manifest)
    version = object_id(data)
    objects[version] = data
    return version, objects, {"subjects": subjects, "cameras": cameras, "points": points, "pairs": pairs_table}
