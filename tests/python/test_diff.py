"""`porepatch diff` through the CLI on the synthetic demo: the JSON validates against
schema/diff.schema.json, the push cost equals `porepatch push --dry-run` to a store holding A,
and the Markdown renders the Table 2 deltas a publisher pastes into release notes."""

import json
import shutil

import jsonschema
import pytest

from pp_cli import REPO, run_cli

SCHEMA = json.loads((REPO / "schema" / "diff.schema.json").read_text())


@pytest.fixture(scope="module")
def versions(synth_demo_store, tmp_path_factory):
    """A copy of the demo store with `v2`: the demo rebuilt with a tighter anchor threshold."""
    store = tmp_path_factory.mktemp("diff") / "store"
    shutil.copytree(synth_demo_store, store)
    ws = synth_demo_store.parent / "ws"
    run_cli("build", "--workspace", ws, "--store", store, "--ref", "v2", "--label", "v2",
            "--anchor-threshold", "2")
    return store


def diff_json(store, a, b, *flags):
    out = json.loads(run_cli("diff", store, a, b, "--json", *flags).stdout)
    jsonschema.Draft202012Validator(SCHEMA).validate(out)
    return out


def test_the_json_validates_and_names_the_rebuilds_changes(versions):
    d = diff_json(versions, "demo", "v2")
    assert d["format"] == "porepatch-diff/1"
    paths = {c["path"]: c for c in d["lineage"]["options"]}
    assert paths["provenance.anchor_threshold_px"]["b"] == 2.0
    assert d["subjects"]["changed"], "a tighter threshold changes every subject's points"
    for c in d["subjects"]["changed"]:
        assert c["points"]["method"] == "point_id"
        assert c["points"]["lost"] >= 0 and c["delta_points"] == c["b"]["points"] - c["a"]["points"]
    p = d["points"]
    assert p["persisted"] + p["lost"] == sum(c["a"]["points"] for c in d["subjects"]["changed"] if c["points"])
    patches = {r["metric"]: r for r in d["counts"]["table2"]}["patches_total"]
    assert patches["delta"] == patches["b"] - patches["a"]


def test_a_version_against_itself_is_empty(versions):
    d = diff_json(versions, "demo", "demo", "--pixels")
    assert d["lineage"]["relation"] == "same"
    assert not d["subjects"]["changed"] and not d["subjects"]["added"] and not d["subjects"]["removed"]
    assert d["objects"]["push"]["objects"] == 0
    assert d["reads"] == {"shards_a": 0, "shards_b": 0, "pixels": True}


def test_the_push_cost_is_what_push_sends(versions, tmp_path):
    published = tmp_path / "published"
    run_cli("push", versions, published, "demo")
    dry = json.loads(run_cli("push", versions, published, "v2", "--dry-run", "--json").stdout)
    d = diff_json(versions, "demo", "v2")
    assert (d["objects"]["push"]["objects"], d["objects"]["push"]["bytes"]) == (
        dry["objects_sent"], dry["bytes_sent"])
    # From the published copy as A's store (--store-b): the same answer.
    cross = diff_json(published, "demo", "v2", "--store-b", versions)
    assert cross["objects"]["push"] == d["objects"]["push"]


def test_markdown_and_stat_render_the_table2_deltas(versions):
    d = diff_json(versions, "demo", "v2")
    md = run_cli("diff", versions, "demo", "v2", "--md").stdout
    rows = {r["metric"]: r for r in d["counts"]["table2"]}
    line = next(l for l in md.splitlines() if l.startswith("| Total patches |"))
    cells = [c.strip() for c in line.strip("|").split("|")]
    assert cells[1] == f"{rows['patches_total']['a']:,}" and cells[2] == f"{rows['patches_total']['b']:,}"
    assert cells[3] == f"{rows['patches_total']['delta']:+,}".replace("+0", "0")
    assert md.startswith("## v2 (") and "### Table 2" in md and "| Dense points |" in md
    stat = run_cli("diff", versions, "demo", "v2", "--stat").stdout
    assert len(stat.splitlines()) <= 10 and "subjects" in stat
    text = run_cli("diff", versions, "demo", "v2").stdout
    assert "Table 2" in text and "read:" in text
