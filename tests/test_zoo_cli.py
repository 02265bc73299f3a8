"""`edgevio zoo`: the listing, one model's details, JSON output, exit codes."""

import json

from click.testing import CliRunner

from edgevio import zoo
from edgevio.cli import cli


def test_zoo_lists_every_model_with_sizes_and_paper_figures(tmp_path):
    js = tmp_path / "zoo.json"
    r = CliRunner().invoke(cli, ["zoo", "--json", str(js)])
    assert r.exit_code == 0, r.output
    for name in zoo.names():
        assert name in r.output
    assert "468 KiB f32, 120.61 KiB int8" in r.output and "44,728,732 params" in r.output
    rows = json.loads(js.read_text())["models"]
    assert [m["name"] for m in rows] == zoo.names()
    csa = next(m for m in rows if m["name"] == "seed000_csa")
    assert csa["deploy"] is True and csa["inputs"] == [{"name": "window", "shape": [1, 50, 17]}]


def test_zoo_details_of_one_model(tmp_path):
    js = tmp_path / "one.json"
    r = CliRunner().invoke(cli, ["zoo", "seed001_vsvio_mcu", "--json", str(js)])
    assert r.exit_code == 0, r.output
    assert "image_pair: (1, 6, 64, 128)" in r.output and "hidden_out" in r.output
    d = json.loads(js.read_text())
    assert d["params"] == zoo.describe("seed001_vsvio_mcu")["params"] and d["seed"] == "001"


def test_zoo_unknown_model_exits_2():
    r = CliRunner().invoke(cli, ["zoo", "seed9"])
    assert r.exit_code == 2 and "unknown zoo model" in r.output
