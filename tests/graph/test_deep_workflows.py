"""Graph walking has no recursion limit below the declared workflow-size limit: long Reroute and
bypass chains validate and run (issue 29: 900 Reroutes failed with "nested too deeply")."""

from __future__ import annotations

import pytest

from anymole_core.graph.validate import validate
from anymole_core.graph.workflow import load_workflow
from tests._support.graph_fakes import UI


def _chain_workflow(n: int, bypass_every: int = 0) -> dict:
    """LoadCharacter -> n Reroutes (every `bypass_every`-th a bypassed node) on each of its two outputs ->
    SaveMotion (BVH only)."""
    ui = UI()
    ui.add(1, "LoadCharacter", ["bird (bvh)", "", "", 30.0], outputs=["ANYMOLE_CHARACTER", "ANYMOLE_MOTION", "STRING"])
    ui.add(2, "SaveMotion", ["deep/m", "bvh", True], sockets=[("character", "ANYMOLE_CHARACTER"),
                                                        ("motion", "ANYMOLE_MOTION")], outputs=["STRING", "STRING"])
    nid = 10
    for slot, (name, typ) in enumerate([("character", "ANYMOLE_CHARACTER"), ("motion", "ANYMOLE_MOTION")]):
        src, src_slot = 1, slot
        for k in range(n):
            if bypass_every and k % bypass_every == bypass_every - 1:
                ui.add(nid, "BaselineInbetween", ["interp"], sockets=[("in", typ)], outputs=[typ], mode=4)
            else:
                ui.add(nid, "Reroute", None, sockets=[("", "*")], outputs=[typ])
            ui.link(src, src_slot, nid, "in" if ui.nodes[nid]["type"] != "Reroute" else "", typ)
            src, src_slot, nid = nid, 0, nid + 1
        ui.link(src, src_slot, 2, name, typ)
    return ui.json()


@pytest.mark.parametrize("n,bypass", [(900, 0), (900, 7), (4900, 0)])
def test_long_reroute_chains_validate(n, bypass):
    from nodes.headless import registry

    reg = registry()
    g = load_workflow(_chain_workflow(n, bypass), reg)
    assert not g.problems, g.problems[:3]
    plan = validate(g, reg)
    assert plan.order == ("1", "2")


def test_a_900_reroute_chain_runs(tmp_path, monkeypatch):
    from nodes.headless import run_workflow

    monkeypatch.setenv("ANYMOLE_HEADLESS", "1")
    res = run_workflow(_chain_workflow(900), tmp_path / "out")
    assert [p.suffix for p in res.files] == [".bvh"]


def test_a_reroute_loop_is_reported_not_followed_forever():
    from nodes.headless import registry

    wf = _chain_workflow(3)
    reroutes = [n for n in wf["nodes"] if n["type"] == "Reroute"]
    first, last = reroutes[0], reroutes[2]
    wf["links"].append([999, last["id"], 0, first["id"], 0, "*"])
    first["inputs"][0]["link"] = 999
    g = load_workflow(wf, registry())
    assert any("loop" in w for w in g.warnings)
