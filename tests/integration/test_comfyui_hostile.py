"""Issue 29's hostile inputs through ComfyUI's POST /prompt: refused at validation with the node named
(the nodes' VALIDATE_INPUTS, which the headless runner calls too), before anything runs."""

from __future__ import annotations

import json

import pytest

from tests._support import comfy_harness as harness
from tests._support.fast import WF

pytestmark = pytest.mark.comfyui

CASES = [
    ({"10.filename_prefix": "anymole/m\x00x"}, "10", "NUL byte"),
    ({"10.filename_prefix": "anymole/" + "p" * 300}, "10", "limited to 215 bytes"),
    ({"10.filename_prefix": "../../escape"}, "10", "points outside the output folder"),
    ({"12.filename_prefix": "/tmp/metrics"}, "12", "points outside the output folder"),
    ({"4.model": "dynamicrafter/dynamicrafter_512_interp_fp16_pruned.safetensors", "4.clip_vision": "/etc/shadow",
      "4.width": 128},
     "4", "points outside the model folder"),
    ({"4.model": "dynamicrafter/model.ckpt", "4.height": 96}, "4", "divisible by 64"),
    ({"3.views": "research", "3.height": 4096, "3.width": 4096}, "3", "ANYMOLE_MAX_MEMORY_MB"),
    # the estimator's own widgets are fine; the render size of node 3 feeding it is not (the pack's
    # prompt check, VALIDATE_GRAPH, hands its verdict to the node's VALIDATE_INPUTS)
    ({"3.height": 1024, "3.width": 1536}, "8", "or the render size"),
]


def _only_outputs_depending_on(prompt: dict, node: str, registry) -> dict:
    """The prompt with only the output nodes downstream of `node` (and what they need), so that nothing
    of it is valid and ComfyUI runs none of it."""
    from anymole_core.graph.spec import is_output_node

    def ancestors(nid: str) -> set[str]:
        seen, stack = set(), [nid]
        while stack:
            n = stack.pop()
            if n in seen:
                continue
            seen.add(n)
            stack += [v[0] for v in prompt[n]["inputs"].values() if isinstance(v, list) and len(v) == 2]
        return seen

    outs = [n for n, e in prompt.items() if is_output_node(registry[e["class_type"]]) and node in ancestors(n)]
    keep = set().union(*(ancestors(n) for n in outs)) if outs else {node}
    return {n: e for n, e in prompt.items() if n in keep}


@pytest.mark.parametrize("overrides,node,why", CASES)
def test_hostile_prompts_are_refused_at_validation_naming_the_node(client, registry, comfy_server, overrides, node,
                                                                   why):
    prompt = harness.api_prompt(WF / "anymole_cpu_tiny.json", registry)
    for key, value in overrides.items():
        nid, name = key.split(".")
        prompt[nid]["inputs"][name] = value
    prompt = _only_outputs_depending_on(prompt, node, registry)
    try:
        body = client.queue(prompt)
    except harness.PromptRejected as e:
        body = e.body
    errors = body.get("node_errors") or {}
    assert node in errors, json.dumps(body)[:2000]
    text = json.dumps(errors[node])
    assert why in text, text[:2000]
    assert "Traceback" not in text
