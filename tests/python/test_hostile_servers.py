"""Hostile object stores: an S3 server on 127.0.0.1, written here from the S3 protocol, that lies
in its listings and bodies (SPEC.md §2.8: every listing and download is bounded). Each CLI reader
runs under a 2 GiB address-space limit and must end with exit 1 or 2 and a message naming the key
and the rule; its peak RSS must stay within that of a benign run of the same command plus 16 ×
the bytes the server sent (SPEC.md §7) and a margin for the allocator. The peak RSS of each case
is printed (`pytest -s`) for the bad-input catalogue."""

import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from urllib.parse import parse_qs, urlsplit

import pytest

from pp_cli import BIN, require_bin, run_cli
from test_amplification import run_limited

BUCKET = "bkt"
PREFIX = "pp"
PAGE = 1000
# What RSS may differ by between two runs of one command that the allocator, not the data,
# explains (thread arenas, the page cache's share of the binary).
MARGIN_MIB = 24
# The most a reader may be sent before it refuses: the endless listing sends ~11 MiB by the time
# the reader stops at its key limit.
SEND_CAP = 64 << 20


class Lies:
    """What the server says, per key; `sent` counts the body bytes it wrote."""

    def __init__(self, config: bytes):
        self.config = config
        self.refs_listing = "empty"  # or "few" (3 keys, one page), or "endless"
        self.bodies = {}  # key -> (declared length, bytes actually sent)
        self.sent = 0
        self.lock = threading.Lock()

    def count(self, n: int):
        with self.lock:
            self.sent += n


def listing_page(prefix: str, token: str, mode: str) -> bytes:
    page = int(token or "0")
    endless = mode == "endless"
    count = {"empty": 0, "few": 3, "endless": PAGE}[mode]
    keys = [f"{prefix}r{page * PAGE + i:08d}" for i in range(count)]
    contents = "".join(
        f"<Contents><Key>{k}</Key><LastModified>2026-01-01T00:00:00.000Z</LastModified>"
        f'<ETag>"e"</ETag><Size>65</Size><StorageClass>STANDARD</StorageClass></Contents>'
        for k in keys
    )
    more = f"<IsTruncated>true</IsTruncated><NextContinuationToken>{page + 1}</NextContinuationToken>" if endless else "<IsTruncated>false</IsTruncated>"
    return (
        '<?xml version="1.0" encoding="UTF-8"?>'
        '<ListBucketResult xmlns="http://s3.amazonaws.com/doc/2006-03-01/">'
        f"<Name>{BUCKET}</Name><Prefix>{prefix}</Prefix><KeyCount>{len(keys)}</KeyCount>"
        f"<MaxKeys>{PAGE}</MaxKeys>{more}{contents}</ListBucketResult>"
    ).encode()


class Handler(BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"

    def log_message(self, *args):
        pass

    def headers_for(self, length: int, kind="application/octet-stream"):
        self.send_header("Content-Length", str(length))
        self.send_header("Content-Type", kind)
        self.send_header("ETag", '"e"')
        self.send_header("Last-Modified", "Thu, 01 Jan 2026 00:00:00 GMT")
        self.end_headers()

    def body(self, declared: int, data: bytes):
        self.headers_for(declared)
        if self.command == "HEAD":
            return
        try:
            self.wfile.write(data)
            self.server.lies.count(len(data))
        except (BrokenPipeError, ConnectionResetError):
            pass
        if len(data) < declared:
            self.close_connection = True

    def do_HEAD(self):
        self.do_GET()

    def do_GET(self):
        lies = self.server.lies
        url = urlsplit(self.path)
        query = parse_qs(url.query)
        if url.path.rstrip("/") == f"/{BUCKET}" and "list-type" in query:
            prefix = query.get("prefix", [""])[0]
            token = query.get("continuation-token", [""])[0]
            mode = lies.refs_listing if prefix.startswith(f"{PREFIX}/refs") else "empty"
            page = listing_page(prefix, token, mode)
            self.send_response(200)
            self.headers_for(len(page), "application/xml")
            self.wfile.write(page)
            lies.count(len(page))
            return
        key = url.path.removeprefix(f"/{BUCKET}/{PREFIX}/")
        if key == "porepatch-store.json" and key not in lies.bodies:
            self.send_response(200)
            self.body(len(lies.config), lies.config)
        elif key in lies.bodies:
            declared, data = lies.bodies[key]
            self.send_response(200)
            self.body(declared, data)
        else:
            self.send_response(404)
            self.headers_for(0, "application/xml")


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    require_bin()
    store = tmp_path_factory.mktemp("hs") / "store"
    # Any store's configuration (the server serves its bytes as its own).
    run_cli("demo", "--procedural", "--out", store, "--subjects", "1", "--labels", "2", "--views", "2")
    lies = Lies((store / "porepatch-store.json").read_bytes())
    httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    httpd.daemon_threads = True
    httpd.lies = lies
    threading.Thread(target=httpd.serve_forever, daemon=True).start()
    yield httpd
    httpd.shutdown()


def env_for(httpd, cache: Path) -> dict:
    return dict(
        AWS_ENDPOINT_URL=f"http://127.0.0.1:{httpd.server_address[1]}",
        AWS_ALLOW_HTTP="true",
        AWS_ACCESS_KEY_ID="testing",
        AWS_SECRET_ACCESS_KEY="testing",
        AWS_REGION="us-east-1",
        XDG_CACHE_HOME=str(cache),
    )


MANIFEST_ID = "ab" * 32
# name: (what the server lies about, the reader's arguments, words the message must contain)
CASES = {
    "endless refs listing (info)": (
        lambda l: setattr(l, "refs_listing", "endless"), ["info", "URL"], ["refs", "keys listed"]),
    "endless refs listing (verify)": (
        lambda l: setattr(l, "refs_listing", "endless"), ["verify", "URL"], ["refs", "keys listed"]),
    "ref declaring 1 TiB": (
        lambda l: l.bodies.update({"refs/good": (1 << 40, b"0" * (64 << 10))}),
        ["info", "URL", "good"], ["refs/good", "object size"]),
    "ref of 1 MiB": (
        lambda l: l.bodies.update({"refs/good": (1 << 20, b"0" * (1 << 20))}),
        ["info", "URL", "good"], ["refs/good", "object size"]),
    "store config declaring 1 TiB": (
        lambda l: l.bodies.update({"porepatch-store.json": (1 << 40, b"{" * (64 << 10))}),
        ["info", "URL", "good"], ["porepatch-store.json", "object size"]),
    "manifest declaring 1 TiB": (
        lambda l: l.bodies.update({
            "refs/good": (65, (MANIFEST_ID + "\n").encode()),
            f"objects/{MANIFEST_ID[:2]}/{MANIFEST_ID[2:]}": (1 << 40, b"\0" * (64 << 10)),
        }),
        ["info", "URL", "good"], [MANIFEST_ID[:2], "object size"]),
}


def run_reader(httpd, args, tmp: Path):
    url = f"s3://{BUCKET}/{PREFIX}"
    argv = [BIN, *[url if a == "URL" else a for a in args]]
    tmp.mkdir(parents=True, exist_ok=True)
    return run_limited(argv, tmp, env_for(httpd, tmp / "cache"))


def reset(lies):
    lies.refs_listing = "empty"
    lies.bodies = {}
    lies.sent = 0


@pytest.mark.parametrize("case", list(CASES))
def test_hostile_servers_end_in_a_clear_error_within_the_bound(server, tmp_path, case):
    lie, args, words = CASES[case]
    lies = server.lies
    reset(lies)
    # The benign run: the same command against an empty store (a ref that is absent).
    _, _, benign = run_reader(server, args, tmp_path / "benign")
    reset(lies)
    lie(lies)
    code, said, rss = run_reader(server, args, tmp_path / "hostile")
    sent_mib = lies.sent / (1 << 20)
    problem = next((l for l in said.splitlines() if "error" in l.lower()), "")
    print(f"amplification | {case} | {args[0]} | {rss:.0f} MiB (benign {benign:.0f}, "
          f"sent {sent_mib:.1f} MiB) | exit {code} | {problem.strip()[:200]}")
    assert code in (1, 2), f"{case}: exit {code}\n{said}"
    for w in words:
        assert w in said, f"{case}: the message lacks {w!r}:\n{said}"
    bound = benign + 16 * sent_mib + MARGIN_MIB
    assert rss <= bound, f"{case}: peak RSS {rss:.0f} MiB > {bound:.0f} MiB"
    assert lies.sent < SEND_CAP


def test_the_server_speaks_s3_well_enough_for_a_benign_read(server, tmp_path):
    """The lies above are refused for what they are, not for a protocol the client rejects: the
    same server with honest answers has its store read and its refs listed and read (three refs:
    `info` without a ref names them)."""
    reset(server.lies)
    server.lies.refs_listing = "few"
    for i in range(3):
        server.lies.bodies[f"refs/r{i:08d}"] = (65, (MANIFEST_ID + "\n").encode())
    code, said, _ = run_reader(server, ["info", "URL"], tmp_path)
    assert code == 2, said
    assert "refs: r00000000, r00000001, r00000002" in said, said
