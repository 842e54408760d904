"""The graph UI in a real browser: ComfyUI's own frontend in headless Chromium, served by the real
server, loaded the way an artist does (the template browser), read back from the page. Every test runs on
both frontends: the one ComfyUI 0.3.64 pins (1.27.10) and the newest that runs with it (1.38.3,
comfy_harness.NEWER_FRONTEND), the classic canvas and Nodes 2.0 (the Vue node rendering) each.

For every shipped workflow: its card in the template browser (once, with a thumbnail) loads it; the
graph on the page has no missing node types and no broken links, every widget holds the value the
file gives it (control_after_generate included), no two nodes or groups overlap at the sizes the
frontend drew them, its description is on the canvas in the frontend's note (left out of the prompt), and
a screenshot is saved under .test_output/browser/. Queued from the page, the
prompt the frontend builds is the one the pack's converter builds, the run finishes, and every text
result (info, summary, smoke notice, saved paths, metrics) is readable in the node's results box;
a workflow with missing model files shows the problem on the node concerned.
"""

from __future__ import annotations

import itertools
import json
import time
from dataclasses import dataclass

import pytest

from anymole_core.graph.build import NOTE_TYPE
from tests._support import comfy_harness as harness
from tests.integration.cdp import Browser, find_chromium
from tests._support.fast import WF, fast_overrides

pytestmark = [pytest.mark.comfyui, pytest.mark.browser]

SHIPPED = sorted(p.stem for p in WF.glob("*.json"))
RUNNABLE = ["baseline_compare", "anymole_cpu_tiny", "anymole_oracle", "two_balls"]

# page-side helpers: read the graph back, load a template through the template browser, queue and wait
HELPERS = r"""
window.__anymole = (() => {
  const sleep = (ms) => new Promise((r) => setTimeout(r, ms));
  // generous waits: on the CI machine's 2 cores the server and the browser share the CPU
  const until = async (f, ms = 180000) => { const end = Date.now() + ms;
    while (Date.now() < end) { const v = f(); if (v) return v; await sleep(100); } throw new Error('timeout'); };
  const status = { last: null, progress: 0 };
  for (const kind of ['execution_success', 'execution_error', 'execution_interrupted'])
    app.api.addEventListener(kind, (e) => { status.last = { kind, prompt_id: e.detail?.prompt_id }; });
  app.api.addEventListener('progress', () => { status.progress += 1; });
  const rect = (b) => [b[0], b[1], b[2], b[3]];
  function readGraph() {
    const g = app.graph;
    const links = [];
    const all = g.links instanceof Map ? [...g.links.values()] : Object.values(g.links || {});
    for (const l of all) if (l) links.push({ id: l.id, origin: l.origin_id, oslot: l.origin_slot,
      target: l.target_id, tslot: l.target_slot, type: l.type });
    return {
      nodes: g._nodes.map((n) => ({
        id: n.id, type: n.type, registered: Boolean(LiteGraph.registered_node_types[n.type]),
        bounding: rect(n.getBounding()), mode: n.mode,
        inputs: (n.inputs || []).map((i) => ({ name: i.name, type: i.type, link: i.link })),
        outputs: (n.outputs || []).map((o) => ({ name: o.name, type: o.type, links: o.links || [] })),
        widgets: (n.widgets || []).map((w) => ({ name: w.name, value: w.value, serialize: w.serialize !== false })),
      })),
      links,
      groups: g._groups.map((gr) => ({ title: gr.title, bounding: rect(gr._bounding || gr.bounding) })),
    };
  }
  async function closeDialogs() {  // e.g. the frontend's own "prompt outputs failed validation" dialog
    for (let i = 0; i < 5 && document.querySelector('.p-dialog'); i++) {
      const btn = document.querySelector('.p-dialog .p-dialog-close-button, .p-dialog [aria-label="Close"]');
      if (btn) btn.click();
      else document.dispatchEvent(new KeyboardEvent('keydown', { key: 'Escape', bubbles: true }));
      await sleep(300);
    }
  }
  // the template browser on the pack's category until the card `name` and `count` cards are there
  async function browse(module, name, count) {
    await closeDialogs();
    await app.extensionManager.command.execute('Comfy.BrowseTemplates');
    // the category's entry in the dialog's list (1.27: a list item; 1.38: a navigation entry), innermost
    const entry = (text) => [...document.querySelectorAll('.p-dialog li, .p-dialog div, .p-dialog span')]
      .filter((e) => e.textContent.trim() === text && ![...e.children].some((c) => c.textContent.trim() === text)).pop();
    const item = await until(() => entry(module));
    const findCard = () => [...document.querySelectorAll('img')].find((i) => i.alt === name);
    item.click();
    let card = await until(findCard, 15000).catch(() => null);
    if (!card && item.closest('li')) item.closest('li').click();  // 1.27's list selects on its item
    card = card || await until(findCard);
    const dialog = card.closest('.p-dialog') || document;
    const listed = () => [...dialog.querySelectorAll('img')].filter((i) => i.alt && !/logo/i.test(i.alt));
    await until(() => listed().length >= count, 15000).catch(() => null);  // the cards arrive one by one
    return { card, cards: listed() };
  }
  async function showTemplates(module, name, count) {  // every card: its picture and the text on it
    const { cards } = await browse(module, name, count);
    await until(() => cards.every((i) => i.complete && i.naturalWidth > 0), 15000).catch(() => null);
    await sleep(500);
    const pixels = (img) => {  // the picture the card shows, 48 x 36 grey levels (the src is a blob: URL)
      const c = document.createElement('canvas'); c.width = 48; c.height = 36;
      const g = c.getContext('2d'); g.drawImage(img, 0, 0, 48, 36);
      const d = g.getImageData(0, 0, 48, 36).data;
      return Array.from({ length: 48 * 36 }, (_, k) => Math.round((d[4 * k] + d[4 * k + 1] + d[4 * k + 2]) / 3));
    };
    return cards.map((i) => { let card = i; while (card.parentElement && !card.parentElement.innerText.includes(i.alt)) card = card.parentElement;
      return { alt: i.alt, width: i.naturalWidth, pixels: pixels(i),
               text: (card.parentElement || card).innerText.trim().slice(0, 300) }; });
  }
  async function openTemplate(module, name, count) {
    const { card, cards } = await browse(module, name, count);
    await until(() => card.complete && card.naturalWidth > 0, 15000).catch(() => null);
    const thumb = { src: card.src, width: card.naturalWidth, cards: cards.map((i) => i.alt) };
    card.click();
    await until(() => !document.querySelector('.p-dialog') && app.graph._nodes.length > 0, 60000);
    await sleep(500);
    return thumb;
  }
  function setWidgets(values) {
    for (const [key, value] of Object.entries(values)) {
      const [id, name] = key.split('.');
      const node = app.graph.getNodeById(Number(id));
      const w = node?.widgets?.find((x) => x.name === name);
      if (!w) throw new Error('no widget ' + key);
      w.value = value;
    }
  }
  async function queueAndWait(ms) {
    status.last = null;
    status.progress = 0;
    const p = await app.graphToPrompt();
    await app.queuePrompt(0, 1);
    const done = await until(() => status.last, ms);
    // the frontend's own queue/history calls (the queue panel): the run is in its history
    const history = JSON.stringify(await app.api.getHistory(20));
    const queue = await app.api.getQueue();
    return { status: done.kind, prompt: p.output, progress: status.progress,
             inHistory: Boolean(done.prompt_id) && history.includes(done.prompt_id),
             queueOk: Array.isArray(queue?.Running) && Array.isArray(queue?.Pending) };
  }
  function results(id) {
    const w = app.graph.getNodeById(Number(id))?.widgets?.find((x) => x.name === 'results');
    const el = w?.element || w?.inputEl || null;
    return w ? { value: w.value, kind: el?.dataset?.kind || '', readOnly: Boolean(el?.readOnly),
                 color: el ? getComputedStyle(el).color : '',
                 scrolls: el ? el.scrollHeight <= el.clientHeight + 1 || getComputedStyle(el).overflowY !== 'hidden' : false }
             : null;
  }
  function allResults() {
    const out = {};
    for (const n of app.graph._nodes) {
      const w = n.widgets?.find((x) => x.name === 'results');
      if (w) out[n.id] = w.value;
    }
    return out;
  }
  function choose(id, name, value) {  // what the combo menu does: set the value, then the widget's callback
    const node = app.graph.getNodeById(Number(id));
    const w = node.widgets.find((x) => x.name === name);
    if (w.setValue) w.setValue(value, { node, canvas: app.canvas });
    else { w.value = value; w.callback?.(value, app.canvas, node); }
    return Object.fromEntries(node.widgets.filter((x) => x.name !== 'results').map((x) => [x.name, x.value]));
  }
  async function switchTab(command) {
    const before = app.extensionManager.workflow.activeWorkflow?.path;
    await app.extensionManager.command.execute(command);
    await until(() => app.extensionManager.workflow.activeWorkflow?.path !== before && app.graph._nodes.length > 0);
    await sleep(1500);
    return app.extensionManager.workflow.activeWorkflow.path;
  }
  function note() {  // the workflow's note as the page draws it: the classic canvas's text box or the Vue node's
    const n = app.graph._nodes.find((x) => x.type === 'Note');
    if (!n) return null;
    const w = n.widgets?.find((x) => x.name === 'text');
    const el = document.querySelector(`[data-node-id="${n.id}"] textarea`) || w?.element || w?.inputEl;
    const r = el?.isConnected ? el.getBoundingClientRect() : null;
    const c = app.canvas.canvas.getBoundingClientRect();
    const drawn = Boolean(r && el.offsetParent !== null && r.width > 0 && r.height > 0 && r.left >= c.left
                          && r.top >= c.top && r.right <= c.right && r.bottom <= c.bottom);
    return { id: n.id, value: w?.value ?? null, shown: el?.value ?? null, drawn, virtual: Boolean(n.isVirtualNode),
             whole: el ? el.scrollHeight <= el.clientHeight + 1 : false };
  }
  return { readGraph, showTemplates, openTemplate, setWidgets, queueAndWait, results, allResults, choose, switchTab, closeDialogs, status, note };
})();
true
"""


def _pack_errors(events: list[dict]) -> list[str]:
    """Exceptions and console errors raised from the pack's own script: the top frame is anymole.js (not
    the frontend logging a refused prompt, whose stack passes through the extension's queue hook)."""
    out = []
    for e in events:
        params = e.get("params") or {}
        if e.get("method") == "Runtime.exceptionThrown":
            d = params.get("exceptionDetails") or {}
            frames = [f.get("url", "") for f in (d.get("stackTrace") or {}).get("callFrames", [])][:1] or [d.get("url", "")]
            text = str((d.get("exception") or {}).get("description") or d.get("text"))
        elif e.get("method") == "Runtime.consoleAPICalled" and params.get("type") == "error":
            frames = [f.get("url", "") for f in (params.get("stackTrace") or {}).get("callFrames", [])][:1]
            text = " ".join(str(a.get("value", a.get("description", ""))) for a in params.get("args", []))
        else:
            continue
        if any("anymole.js" in f for f in frames):
            out.append(text)
    return out


READY = ("window.app && app.graph && app.canvas && window.LiteGraph && "
         "LiteGraph.registered_node_types['MotionMimic']")


def _load(b, url: str | None = None) -> None:
    """Open (or, without a url, reload) the page and install the helpers."""
    if url is None:
        b.call("Page.reload")
        time.sleep(1.0)
        b.wait_for("document.readyState === 'complete'", 120)
    else:
        b.goto(url)
    b.wait_for(READY, 180)
    b.evaluate(HELPERS)


@dataclass
class UI:
    """One frontend version served by a running ComfyUI, and its API client."""

    version: str
    server: harness.Server
    client: harness.Client

    def shots(self, artifacts, mode: str = "classic"):
        d = artifacts / "browser" / self.version / mode
        d.mkdir(parents=True, exist_ok=True)
        return d


@pytest.fixture(scope="module", params=harness.FRONTENDS)
def ui(request, comfy_python, tmp_path_factory, artifacts, figures):
    """The pinned frontend on the session's server; the newer one on a server of its own (its package
    pip-installed from the index on first use)."""
    version = request.param
    t0 = time.monotonic()
    root = harness.frontend_root(harness.comfyui_home(), version, artifacts / "comfyui_setup.log")
    if root is None:
        comfy_server = request.getfixturevalue("comfy_server")
        yield UI(version, comfy_server, harness.Client(comfy_server.url))
    else:
        server = harness.start(harness.comfyui_home(), tmp_path_factory.mktemp(f"comfyui-{version}"), comfy_python,
                               frontend=root)
        try:
            yield UI(version, server, harness.Client(server.url))
        finally:
            server.stop()
            (artifacts / f"comfyui_server_{version}.log").write_text(server.log.read_text(errors="replace"))
    figures[f"browser_tests_s_frontend_{version}"] = round(time.monotonic() - t0, 1)


def _from_pack(e: dict) -> bool:
    """A console message the pack caused: it names the pack, or a frame of its stack is the extension."""
    frames = [f.get("url", "") for f in (e["params"].get("stackTrace") or {}).get("callFrames", [])]
    return "anymole" in _console_text(e).lower() or any("anymole.js" in f for f in frames)


def _console_text(e: dict) -> str:
    return " ".join(str(a.get("value", a.get("description", ""))) for a in e["params"].get("args", []))


@pytest.fixture(scope="module")
def page(ui, artifacts):
    exe = find_chromium()
    if exe is None:
        harness.skip_or_fail("no Chromium for the browser tests (apt-get install chromium)")
    with Browser(exe) as b:
        _load(b, ui.server.url + "/")
        yield b
        logs = [e for e in b.events if e.get("method") == "Runtime.consoleAPICalled"]
        (ui.shots(artifacts).parent / "console.txt").write_text(
            "\n".join(f"{e['params'].get('type')}: {_console_text(e)}"[:500] for e in logs))
        errors = _pack_errors(b.events)
        assert not errors, errors  # nothing the pack's extension did threw or logged as an error in the page
        pack = [_console_text(e) for e in logs if _from_pack(e) and ("deprecat" in _console_text(e).lower()
                                                                       or "already registered" in _console_text(e))]
        assert not pack, pack  # no deprecation of what the extension uses, registered once


def _js(page, expr: str, timeout: float = 120.0):
    return page.evaluate(f"(async () => {{ return {expr}; }})()", timeout=timeout)


# the template browser's title of the pack's category: the pack's locale names ComfyUI's key (the folder)
CATEGORY = json.loads((harness.ROOT / "locales" / "en" / "main.json").read_text())["templateWorkflows"]["category"][
    harness.PACK_NAME]


def _open(page, name: str) -> dict:
    """Load a shipped workflow the way an artist does: Templates -> the pack's category -> its card."""
    return _js(page, f"__anymole.openTemplate({json.dumps(CATEGORY)}, {json.dumps(name)}, {len(SHIPPED)})", timeout=600)


def _widget_values(ui_node: dict, cls) -> list[tuple[str, object]]:
    """(widget name, value) in the file's order, control_after_generate after seed widgets."""
    from anymole_core.graph.spec import input_infos

    vals = list(ui_node.get("widgets_values") or [])
    out, pos = [], 0
    for info in input_infos(cls):
        if not info.is_widget:
            continue
        out.append((info.name, vals[pos]))
        pos += 1
        if info.has_control_after_generate:
            out.append(("control_after_generate", vals[pos]))
            pos += 1
    return out


def _overlapping(boxes: list[tuple[str, list]]) -> list[str]:
    bad = []
    for i, (na, a) in enumerate(boxes):
        for nb, b in boxes[i + 1:]:
            if a[0] < b[0] + b[2] and b[0] < a[0] + a[2] and a[1] < b[1] + b[3] and b[1] < a[1] + a[3]:
                bad.append(f"{na} / {nb}")
    return bad


def test_the_template_browser_shows_every_card_with_its_own_picture(ui, page, artifacts):
    """The pack's category lists each workflow once, each card with its own picture (<name>.jpg, which carries
    the workflow's description: the frontend describes a pack's card by its file name)."""
    cards = _js(page, f"__anymole.showTemplates({json.dumps(CATEGORY)}, {json.dumps(SHIPPED[0])}, {len(SHIPPED)})",
                timeout=300)
    page.screenshot(ui.shots(artifacts) / "templates.png")
    _js(page, "__anymole.closeDialogs()")
    assert sorted(c["alt"] for c in cards) == SHIPPED, [c["alt"] for c in cards]
    for c in cards:
        assert c["width"] >= 128, (c["alt"], c["width"])
        assert c["alt"].replace("_", " ") in c["text"].replace("_", " "), c["text"]  # what the frontend writes on it
    for a, b in itertools.combinations(cards, 2):  # pictures that differ on the page
        assert sum(abs(x - y) for x, y in zip(a["pixels"], b["pixels"])) / len(a["pixels"]) > 5, (a["alt"], b["alt"])
    (ui.shots(artifacts) / "templates.json").write_text(json.dumps({c["alt"]: c["text"] for c in cards}, indent=2))


@pytest.mark.parametrize("name", SHIPPED)
def test_template_loads_a_faithful_graph(name, ui, page, registry, artifacts):
    thumb = _open(page, name)
    assert sorted(thumb["cards"]) == SHIPPED  # each workflow once
    assert thumb["width"] >= 128, f"thumbnail of {name} did not load: {thumb}"
    g = _js(page, "__anymole.readGraph()")
    wf = json.loads((WF / f"{name}.json").read_text())
    by_id = {n["id"]: n for n in g["nodes"]}
    assert sorted(by_id) == sorted(n["id"] for n in wf["nodes"])
    assert all(n["registered"] for n in g["nodes"]), [n["type"] for n in g["nodes"] if not n["registered"]]
    # links: both ends exist, the slots point back at the link, the types agree
    assert len(g["links"]) == len(wf["links"])
    for lk in g["links"]:
        src, dst = by_id[lk["origin"]], by_id[lk["target"]]
        assert lk["id"] in src["outputs"][lk["oslot"]]["links"]
        assert dst["inputs"][lk["tslot"]]["link"] == lk["id"]
        assert dst["inputs"][lk["tslot"]]["type"] in (lk["type"], "*")
    # every widget holds the file's value
    for ui_node in wf["nodes"]:
        if ui_node["type"] == NOTE_TYPE:
            continue  # (its text: _the_note_is_drawn)
        page_widgets = {w["name"]: w["value"] for w in by_id[ui_node["id"]]["widgets"]}
        for wname, want in _widget_values(ui_node, registry[ui_node["type"]]):
            assert page_widgets.get(wname) == want, (name, ui_node["id"], ui_node["type"], wname)
        if str(getattr(registry[ui_node["type"]], "CATEGORY", "")).startswith("AnyMoLe"):
            assert "results" in page_widgets  # the pack's extension gave it a results box
    # nothing overlaps at the sizes the frontend drew
    assert _overlapping([(f"node {n['id']} {n['type']}", n["bounding"]) for n in g["nodes"]]) == []
    assert _overlapping([(f"group {gr['title']}", gr["bounding"]) for gr in g["groups"]]) == []
    _js(page, "app.extensionManager.command.execute('Comfy.Canvas.FitView')")
    time.sleep(0.5)
    assert page.screenshot(ui.shots(artifacts) / f"{name}.png").stat().st_size > 10000
    _the_note_is_drawn(page, wf, ui.shots(artifacts) / f"{name}_note.png", whole=True)


def _the_note_is_drawn(page, wf: dict, shot, whole: bool) -> None:
    """The workflow's description, on the canvas at 100 % in the frontend's note: its text box holds the text
    and is on screen (`whole`: all of it, no scrolling), and the frontend keeps the note out of the prompt."""
    from anymole_core.graph.workflow import workflow_description

    want = workflow_description(wf)
    nid = next(n["id"] for n in wf["nodes"] if n["type"] == NOTE_TYPE)
    _focus(page, nid)
    page.screenshot(shot)
    note = _js(page, "__anymole.note()")
    assert note and note["id"] == nid and note["virtual"], note
    assert want and note["value"] == want and note["shown"] == want and note["drawn"], (note, want)
    if whole:
        assert note["whole"], note
    prompt = _js(page, "app.graphToPrompt().then((p) => p.output)")
    assert str(nid) not in prompt and NOTE_TYPE not in {v["class_type"] for v in prompt.values()}


FRONTEND_ONLY = {"Preview3D": {"image"}, "Preview3DAnimation": {"image"}}  # the 3D viewer's own widget
SAME_NODE = {"Preview3DAnimation": "Preview3D"}


def _declared(prompt: dict, registry) -> dict:
    """Per node: class and the inputs its INPUT_TYPES declares (the frontend adds its viewer widgets)."""
    from anymole_core.graph.spec import input_infos

    out = {}
    for k, v in prompt.items():
        # newer frontends load ComfyUI's deprecated Preview3DAnimation as Preview3D (same input, same viewer)
        v = dict(v, class_type=SAME_NODE.get(v["class_type"], v["class_type"]))
        names = {i.name for i in input_infos(registry[v["class_type"]])}
        extra = set(v["inputs"]) - names
        assert extra <= FRONTEND_ONLY.get(v["class_type"], set()), (k, v["class_type"], extra)
        out[k] = {"class_type": v["class_type"], "inputs": {n: x for n, x in v["inputs"].items() if n in names}}
    return out


SMOKE = "SMOKE CONFIGURATION"
RAN = "done: ran in the last run"
EXPECTED_TEXT = {  # node id -> a piece of the text its results box must show after the run
    "baseline_compare": {"1": "joints", "2": "frames", "3": RAN, "4": RAN, "5": "interpolation: lafan1_l2q",
                         "7": "saved anymole/"},
    "anymole_cpu_tiny": {"1": "joints", "2": "frames", "3": "frames x 4 views", "4": SMOKE, "5": "final loss", "6": "coarse video",
                         "7": "fine video", "8": "estimator", "9": RAN, "10": "saved anymole/",
                         "12": "anymole: lafan1_l2q", "13": RAN, "14": "interpolation: lafan1_l2q", "16": RAN},
    "anymole_oracle": {"1": "joints", "3": "frames x 4 views", "7": RAN, "8": "estimator", "9": RAN, "10": "saved anymole/",
                       "12": "oracle mimic: lafan1_l2q", "16": RAN},
    "two_balls": {"1": "joints", "4": SMOKE, "9": RAN, "10": "saved anymole/two_balls"},
}
# the output nodes fed by the smoke configuration say so themselves
SMOKE_OUTPUTS = {"anymole_cpu_tiny": ["10", "12", "16"], "two_balls": ["10", "12", "16"]}


@pytest.mark.parametrize("name", RUNNABLE)
def test_queued_from_the_page_it_runs_and_shows_its_results(name, ui, page, registry, artifacts):
    _open(page, name)
    fast = fast_overrides(name, registry)
    page.evaluate(f"__anymole.setWidgets({json.dumps(fast)})")
    ui.client.post("/free", {"free_memory": True})  # a fresh execution: every node runs and reports
    out = _js(page, "__anymole.queueAndWait(900000)", timeout=960)
    assert out["status"] == "execution_success", out["status"]
    # progress reached the page; the frontend's queue and history calls answer and list the run
    assert out["inHistory"] and out["queueOk"], {k: out[k] for k in ("inHistory", "queueOk")}
    if name != "baseline_compare":  # the training nodes report progress
        assert out["progress"] > 0, out["progress"]
    # the frontend's own UI -> API conversion equals the pack's converter
    assert _declared(out["prompt"], registry) == _declared(harness.api_prompt(WF / f"{name}.json", registry, fast), registry)
    for nid, piece in EXPECTED_TEXT[name].items():
        box = _js(page, f"__anymole.results({json.dumps(nid)})")
        assert box and piece in box["value"], (name, nid, box)
        assert box["readOnly"] and box["scrolls"], (name, nid, box)
    for nid in SMOKE_OUTPUTS.get(name, []):
        assert _js(page, f"__anymole.results({json.dumps(nid)})")["value"].startswith(SMOKE), (name, nid)
    shown = _js(page, "__anymole.allResults()")
    (ui.shots(artifacts) / f"{name}_results.json").write_text(json.dumps(shown, indent=2))
    # the previews that arrived did not make nodes grow into each other
    g = _js(page, "__anymole.readGraph()")
    assert _overlapping([(f"node {n['id']} {n['type']}", n["bounding"]) for n in g["nodes"]]) == []
    _js(page, "app.extensionManager.command.execute('Comfy.Canvas.FitView')")
    page.screenshot(ui.shots(artifacts) / f"{name}_after_run.png")
    # and at 100 % on the outputs, where the text is legible
    _focus(page, next(n["id"] for n in g["nodes"] if n["type"] == "EvaluateMotion"))
    page.screenshot(ui.shots(artifacts) / f"{name}_results.png")
    # what the run gave each node besides text (the boxes hold that): images, 3D (ComfyUI's `result`)
    outputs = _js(page, "Object.fromEntries(Object.entries(app.nodeOutputs || {}).map(([k, v]) => "
                        "[k, Object.keys(v || {}).filter((x) => x !== 'text' && (v[x] || []).length).sort()])"
                        ".filter(([k, kinds]) => kinds.length))")
    assert any("images" in keys for keys in outputs.values()) or name == "baseline_compare", (name, outputs)
    _after_the_run_in_nodes_2_0(ui, page, name, artifacts, outputs)


def _focus(page, node_id) -> None:
    """The canvas at 100 % with the node near its top left."""
    page.evaluate(f"(() => {{ const n = app.graph.getNodeById({json.dumps(node_id)}); app.canvas.ds.scale = 1; "
                  "app.canvas.ds.offset = [-n.pos[0] + 80, -n.pos[1] + 120]; app.canvas.setDirty(true, true); })()")
    time.sleep(1.0)


def _after_the_run_in_nodes_2_0(ui, page, name: str, artifacts, outputs: dict) -> None:
    """The run just made, seen in Nodes 2.0 (no second run): the page reloads into the Vue renderer and the
    extension fills the boxes and puts back the node outputs (`outputs`: node id -> the kinds of output besides
    text the run gave it: images, 3D) from the server's history, so the previews are drawn again; on 1.38.3 each
    node that had images shows them. Every results box on screen at 100 % on the
    outputs shows its text, read-only, not red, and no box's text is in the prompt or the saved workflow
    (widgets_values); on 1.38.3 nothing overlaps or sticks out of a group, at the
    zoom that fits the workflow and at 100 %, and the boxes are at least 80 % of their node's width and show
    their whole text or READABLE_LINES lines of it. (1.27.10's Vue nodes, a preview, draw the box as their
    own small textarea and lay nodes out at their own heights: there only the boxes are checked.)"""
    shots = ui.shots(artifacts, "nodes2")
    want = EXPECTED_TEXT[name]
    _vue(page, True)
    try:
        page.wait_for(f"Object.entries({json.dumps(want)}).every(([i, p]) => "
                      "String(__anymole.allResults()[i] || '').includes(p))", 60)
        page.wait_for(f"Object.entries({json.dumps(outputs)}).every(([i, kinds]) => kinds.every((k) => "
                      "((app.nodeOutputs || {})[i]?.[k] || []).length))", 30)
        lay = _js(page, "__anymoleVue.layout()")
        assert len(lay["nodes"]) == lay["count"], (name, "not every node is a Vue node", lay["count"])
        out_id = next(n["id"] for n in lay["nodes"] if n["type"] == "EvaluateMotion")
        _js(page, "app.extensionManager.command.execute('Comfy.Canvas.FitView')")
        time.sleep(1.0)
        fitted = _js(page, "__anymoleVue.layout()")
        page.screenshot(shots / f"{name}_after_run.png")
        _focus(page, out_id)
        close = _js(page, "__anymoleVue.layout()")
        page.screenshot(shots / f"{name}_results.png")
        boxes = {b["node"]: b for b in _js(page, "__anymoleVue.boxes()")}
        assert out_id in boxes, (name, "the outputs' box is not drawn", sorted(boxes))
        for nid, piece in want.items():
            if nid in boxes:  # the nodes' boxes in the page (1.27.10's preview keeps those off screen, at 0 px)
                assert piece in boxes[nid]["value"] and boxes[nid]["readOnly"], (name, nid, boxes[nid])
                assert boxes[nid]["color"] != RED, (name, nid, boxes[nid])
        assert boxes[out_id]["width"] > 0 and boxes[out_id]["client"] > 0, (name, boxes[out_id])  # on screen
        # what the boxes show is neither in the prompt the frontend builds nor in the workflow it saves
        shown = {str(t) for t in _js(page, "__anymole.allResults()").values() if t}
        sent = _js(page, "app.graphToPrompt().then((p) => ({ prompt: p.output, "
                         "saved: p.workflow.nodes.map((n) => n.widgets_values || []) }))")
        assert shown and not any("results" in n["inputs"] for n in sent["prompt"].values()), name
        assert not shown & {v for vals in sent["saved"] for v in vals if isinstance(v, str)}, name
        assert not shown & {v for n in sent["prompt"].values() for v in n["inputs"].values() if isinstance(v, str)}
        if ui.version == VUE_PREVIEW:
            return
        pictured = _js(page, "[...document.querySelectorAll('[data-node-id]')].filter((e) => "
                             "[...e.querySelectorAll('img')].some((i) => i.complete && i.naturalWidth > 0))"
                             ".map((e) => e.dataset.nodeId)")
        want_images = sorted(i for i, kinds in outputs.items() if "images" in kinds)
        assert sorted(set(pictured) & set(want_images)) == want_images, (name, "previews not drawn", pictured)
        assert _vue_problems(fitted) == [] and _vue_problems(close) == [], (name, "after the run")
        assert _cramped(boxes.values()) == [], name
    finally:
        _vue(page, False)


def test_missing_model_files_are_shown_on_the_node(page):
    """Each node names all its missing files and the folder, once, in red; a toast says it; nothing runs
    (not even the baseline branch, which needs no model)."""
    _open(page, 'anymole_full')
    _js(page, "(__anymole.status.last = null, app.queuePrompt(0, 1).catch(() => null))")
    page.wait_for("__anymole.results('4') && __anymole.results('4').kind === 'error'", 60)
    box = _js(page, "__anymole.results('4')")
    assert "dynamicrafter/model.ckpt" in box["value"] and "anymole" in box["value"], box
    assert box["value"].count("dynamicrafter/model.ckpt") == 1, box  # once, not once per input checked
    est = _js(page, "__anymole.results('8')")
    assert est["kind"] == "error", est
    for f in ("dinov2_vitb14_reg4_pretrain.pth", "dinov2_reg_small_finetuned.pth"):
        assert est["value"].count(f) == 1, est
    toast = _js(page, "[...document.querySelectorAll('.p-toast-message')].map((t) => t.innerText).join(' | ')")
    assert "AnyMoLe" in toast and "model.ckpt" in toast, toast
    time.sleep(2.0)
    assert _js(page, "__anymole.status.last") is None  # no execution started


def test_choosing_a_preset_sets_its_widgets_and_the_artist_can_edit_them(page, registry):
    from nodes.video import ICADAPT

    _open(page, 'anymole_cpu_tiny')
    assert _js(page, "__anymole.choose('5', 'preset', 'cpu')")["steps"] == ICADAPT.widget_values("cpu")["steps"]
    got = _js(page, "__anymole.choose('5', 'preset', 'paper')")
    assert {k: got[k] for k in ICADAPT.widgets} == ICADAPT.widget_values("paper")
    got = _js(page, "__anymole.choose('5', 'preset', '24gb')")
    assert got["memory"] == "lean-bf16" and got["steps"] == 500
    page.evaluate("__anymole.setWidgets({'5.steps': 3})")  # the artist edits a widget after the preset
    prompt = _js(page, "app.graphToPrompt().then((p) => p.output)")
    assert prompt["5"]["inputs"]["preset"] == "24gb" and prompt["5"]["inputs"]["steps"] == 3
    saved = _js(page, "app.graph.serialize().nodes.find((n) => n.id === 5).widgets_values")
    assert "24gb" in saved and 3 in saved and "lean-bf16" in saved  # the saved workflow records what runs


def test_a_bad_override_is_refused_before_anything_runs(page, registry, figures):
    _open(page, 'anymole_cpu_tiny')
    page.evaluate(f"__anymole.setWidgets({json.dumps(fast_overrides('anymole_cpu_tiny', registry))})")
    page.evaluate("__anymole.setWidgets({'9.overrides': 'w_rot=abc'})")
    t = _js(page, """(async () => {
      __anymole.status.last = null;
      const t0 = performance.now();
      await app.queuePrompt(0, 1).catch(() => null);
      const end = Date.now() + 30000;
      while (Date.now() < end && __anymole.results('9').kind !== 'error') await new Promise((r) => setTimeout(r, 20));
      return performance.now() - t0;
    })()""", timeout=60)
    figures["browser_bad_override_rejected_ms"] = round(t, 1)
    box = _js(page, "__anymole.results('9')")
    assert box["kind"] == "error" and "w_rot must be a finite number, 0 or more, got 'abc'" in box["value"], box
    assert box["value"].count("w_rot must be") == 1  # once, not once per input the check takes
    assert RED in box["color"]
    time.sleep(2.0)
    assert _js(page, "__anymole.status.last") is None  # no execution started
    assert _js(page, "__anymole.results('5')")["value"] == ""  # ICAdapt (a branch without the fault) did not run
    # fixed, the next run clears the message (and runs)
    page.evaluate("__anymole.setWidgets({'9.overrides': ''})")
    out = _js(page, "__anymole.queueAndWait(900000)", timeout=960)
    assert out["status"] == "execution_success"
    assert _js(page, "__anymole.results('9')")["kind"] != "error"


def test_results_stay_after_a_tab_switch_a_reload_and_in_a_new_tab(ui, page):
    _open(page, 'baseline_compare')
    ui.client.post("/free", {"free_memory": True})
    assert _js(page, "__anymole.queueAndWait(300000)", timeout=320)["status"] == "execution_success"
    page.wait_for("[1, 2, 3, 4, 5, 6, 7].every((i) => __anymole.allResults()[i])", 60)
    after_run = _js(page, "__anymole.allResults()")
    assert all(after_run[str(i)] for i in range(1, 8)), after_run
    view3d = "JSON.stringify((app.nodeOutputs || {})['8']?.result || null)"  # the 3D preview's file and camera
    shown3d = _js(page, view3d)
    assert shown3d != "null" and ".glb" in shown3d, shown3d
    _open(page, 'two_balls')  # another tab
    assert not any(_js(page, "__anymole.allResults()").values())
    assert "baseline_compare" in _js(page, "__anymole.switchTab('Workspace.PreviousOpenedWorkflow')")
    # the boxes of nodes without text of their own come back from the server's history (a request): wait
    page.wait_for("[1, 2, 3, 4, 5, 6, 7].every((i) => __anymole.allResults()[i])", 30)
    assert _js(page, "__anymole.allResults()") == after_run
    _load(page)  # a reload: the frontend keeps no outputs, the server's history has them
    page.wait_for("__anymole.results('5') && __anymole.results('5').value !== ''", 30)
    assert _js(page, "__anymole.allResults()") == after_run
    page.wait_for(f"{view3d} !== 'null'", 30)  # the previews are put back too
    assert _js(page, view3d) == shown3d
    page.evaluate("sessionStorage.clear()")  # a new tab: only what the browser keeps for every tab
    _load(page)
    page.wait_for("__anymole.results('5') && __anymole.results('5').value !== ''", 30)
    assert _js(page, "__anymole.allResults()") == after_run
    page.wait_for(f"{view3d} !== 'null'", 30)
    assert _js(page, view3d) == shown3d
    # queued again in the fresh page, everything is served from ComfyUI's cache and still says what it did
    assert _js(page, "__anymole.queueAndWait(300000)", timeout=320)["status"] == "execution_success"
    page.wait_for("__anymole.results('3').value.includes('cache')", 30)
    again = _js(page, "__anymole.allResults()")
    for nid in ("1", "2", "5", "6", "7"):
        assert again[nid] == after_run[nid], (nid, again[nid])
    assert "served from ComfyUI's cache" in again["3"]


# Nodes 2.0 (the frontend's Vue node rendering): the DOM's own boxes of nodes and groups, on screen
VUE_SETTING = "Comfy.VueNodes.Enabled"  # the frontend's setting id (1.27.10 and 1.38.3 alike)
VUE_HELPERS = r"""
window.__anymoleVue = (() => {
  function layout() {
    const ds = app.canvas.ds;
    const c = app.canvas.canvas.getBoundingClientRect();
    const screen = ([x, y, w, h]) => [(x + ds.offset[0]) * ds.scale + c.left, (y + ds.offset[1]) * ds.scale + c.top,
                                      w * ds.scale, h * ds.scale];
    const els = [...document.querySelectorAll('[data-node-id]')].filter((e) => !e.parentElement.closest('[data-node-id]'));
    const nodes = els.map((e) => { const r = e.getBoundingClientRect(); const n = app.graph.getNodeById(Number(e.dataset.nodeId));
      return { id: e.dataset.nodeId, type: n?.type, box: [r.x, r.y, r.width, r.height], pos: n ? [...n.pos] : null }; });
    const groups = app.graph._groups.map((g) => ({ title: g.title, canvas: [...(g._bounding || g.bounding)],
                                                   box: screen(g._bounding || g.bounding) }));
    return { nodes, groups, scale: ds.scale, count: app.graph._nodes.length };
  }
  function boxes() {  // sizes: on screen (box, node) and in the box's own CSS pixels (client, scroll, line)
    return [...document.querySelectorAll('[data-node-id] textarea[data-anymole="results"]')].map((t) => {
      const node = t.closest('[data-node-id]');
      return { node: node.dataset.nodeId, readOnly: t.readOnly, kind: t.dataset.kind, value: t.value,
               color: getComputedStyle(t).color, width: t.getBoundingClientRect().width,
               nodeWidth: node.getBoundingClientRect().width, client: t.clientHeight, scroll: t.scrollHeight,
               line: parseFloat(getComputedStyle(t).lineHeight) };
    });
  }
  return { layout, boxes };
})();
true
"""


RED = "rgb(255, 107, 107)"  # web/anymole.js: an error in a results box
READABLE_LINES = 6  # a results box shows its whole text, or at least this many lines of it (then it scrolls)


def _cramped(boxes) -> list[str]:
    """Results boxes (Nodes 2.0, __anymoleVue.boxes) narrower than 80 % of their node, or showing neither their
    whole text nor READABLE_LINES lines of it."""
    bad = []
    for b in boxes:
        if b["width"] < 0.8 * b["nodeWidth"]:
            bad.append(f"node {b['node']}: box {b['width']:.0f} px wide in a node of {b['nodeWidth']:.0f} px")
        if b["scroll"] > b["client"] + 1 and b["client"] < READABLE_LINES * b["line"]:
            bad.append(f"node {b['node']}: box {b['client']} px high for {b['scroll']} px of text "
                       f"(lines of {b['line']} px)")
    return bad


# 1.27.10's Vue nodes are a preview: they apply only after a reload, draw only the widget types of their
# registry (at 100 %; at the zoom that fits a workflow only each node's title), the results box as their
# own small textarea (web/anymole.js), and lay nodes out at their own heights
VUE_PREVIEW = harness.PINNED_FRONTEND


def _vue(page, on: bool) -> None:
    _js(page, f"app.extensionManager.setting.set({json.dumps(VUE_SETTING)}, {json.dumps(on)})")
    time.sleep(1.0)
    _load(page)  # the frontend builds its node renderer on load
    page.evaluate(VUE_HELPERS)


def _vue_problems(lay: dict) -> list[str]:
    """Nodes whose DOM boxes overlap, and nodes that stick out of the group holding them (the group whose
    canvas box holds the node's position), in screen pixels (half a pixel of rounding allowed)."""
    eps = 0.5
    shrunk = [(f"node {n['id']} {n['type']}", [n["box"][0] + eps, n["box"][1] + eps, n["box"][2] - 2 * eps,
                                                n["box"][3] - 2 * eps]) for n in lay["nodes"]]
    bad = _overlapping(shrunk)
    for n in lay["nodes"]:
        x, y = n["pos"]
        holder = [g for g in lay["groups"] if g["canvas"][0] <= x <= g["canvas"][0] + g["canvas"][2]
                  and g["canvas"][1] <= y <= g["canvas"][1] + g["canvas"][3]]
        for g in holder:
            b, gb = n["box"], g["box"]
            if b[0] < gb[0] - eps or b[1] < gb[1] - eps or b[0] + b[2] > gb[0] + gb[2] + eps or b[1] + b[3] > gb[1] + gb[3] + eps:
                out = [round(gb[0] - b[0], 1), round(gb[1] - b[1], 1), round(b[0] + b[2] - gb[0] - gb[2], 1),
                       round(b[1] + b[3] - gb[1] - gb[3], 1)]
                bad.append(f"node {n['id']} {n['type']} out of group {g['title']} by {out} px (left, top, right, bottom)")
    return bad


def _drawn_at_the_preview_size(lay: dict, registry) -> None:
    """1.27.10's preview draws each node (on screen, at 100 %) at the size the layout keeps room for
    (graph/build.py preview_size, preview_note_size: a note at most that)."""
    from anymole_core.graph.build import preview_note_size, preview_size

    assert lay["scale"] == 1, lay["scale"]
    drawn = [n for n in lay["nodes"] if n["box"][3] > 0]
    assert len(drawn) >= 2, lay
    for n in drawn:
        if n["type"] == NOTE_TYPE:
            assert n["box"][2] <= preview_note_size()[0] + 0.5 and n["box"][3] <= preview_note_size()[1] + 0.5, n
        else:
            want = preview_size(registry[n["type"]])
            assert abs(n["box"][2] - want[0]) <= 0.5 and abs(n["box"][3] - want[1]) <= 0.5, (n, want)


def test_nodes_2_0_read_only_boxes_red_errors_no_overlaps_inside_groups(ui, page, registry, artifacts):
    """In Nodes 2.0 every shipped workflow is drawn with a Vue node for each node, without overlaps and inside
    its groups (on 1.27.10 too, whose preview draws nodes at their own, larger sizes); on 1.38.3 with read-only
    results boxes as wide as their node; its description drawn in the frontend's note; and a refused override
    shows in its box, in red (1.27.10's preview draws the box as its own textarea: red by the extension's
    style sheet), and in the pack's toast, no longer red once queued without the fault. (The runnable ones
    after their run: test_queued_from_the_page_it_runs_and_shows_its_results.)"""
    _vue(page, True)
    shots = ui.shots(artifacts, "nodes2")
    try:
        for name in SHIPPED:
            _open(page, name)
            time.sleep(2.0)
            lay = _js(page, "__anymoleVue.layout()")
            assert len(lay["nodes"]) == lay["count"], (name, "not every node is a Vue node", lay["count"])
            boxes = _js(page, "__anymoleVue.boxes()")
            assert _vue_problems(lay) == [], (name, "before the run")  # 1.27.10's preview too (its own sizes)
            if ui.version != VUE_PREVIEW:
                assert boxes and all(b["readOnly"] for b in boxes), (name, boxes)
                assert _cramped(boxes) == [], name
            _js(page, "app.extensionManager.command.execute('Comfy.Canvas.FitView')")
            time.sleep(1.0)
            page.screenshot(shots / f"{name}.png")
            # the description note, drawn by both frontends' Vue nodes at 100 % (1.27.10's preview narrow, cut)
            _the_note_is_drawn(page, json.loads((WF / f"{name}.json").read_text()), shots / f"{name}_note.png",
                               whole=ui.version != VUE_PREVIEW)
            # at 100 % (every widget drawn: the nodes at their largest), top left: still apart and inside groups
            close = _js(page, "__anymoleVue.layout()")
            close["nodes"] = [n for n in close["nodes"] if n["box"][2] > 0 and n["box"][3] > 0]  # (culled: 0 px)
            assert _vue_problems(close) == [], (name, "at 100 %")
            if ui.version == VUE_PREVIEW:
                _drawn_at_the_preview_size(close, registry)
        # a refused override: red in the Vue node's box
        _open(page, "anymole_cpu_tiny")
        page.evaluate("__anymole.setWidgets({'9.overrides': 'w_rot=abc'})")
        _js(page, "app.queuePrompt(0, 1).catch(() => null)")
        page.wait_for("__anymole.results('9') && __anymole.results('9').kind === 'error'", 60)
        toast = _js(page, "[...document.querySelectorAll('.p-toast-message')].map((t) => t.innerText).join(' | ')")
        assert "AnyMoLe" in toast and "w_rot must be" in toast, toast
        _js(page, "__anymole.closeDialogs()")
        _focus(page, 9)
        boxes = {b["node"]: b for b in _js(page, "__anymoleVue.boxes()")}
        assert "9" in boxes, ("the box of node 9 is not drawn", sorted(boxes))
        box = boxes["9"]
        assert "w_rot must be" in box["value"] and box["readOnly"] and box["width"] > 0, box
        assert box["color"] == RED, box  # 1.27.10's preview too, though its textarea takes no style of ours
        page.screenshot(shots / "refused_override.png")
        # queued again without the fault, the box is no longer red (the run is stopped at once: not needed here)
        page.evaluate("__anymole.setWidgets({'9.overrides': ''})")
        _js(page, "(__anymole.status.last = null, app.queuePrompt(0, 1).catch(() => null))")
        page.wait_for("__anymole.results('9').kind !== 'error'", 60)
        _js(page, """(async () => { const end = Date.now() + 120000;  // until the run has started and stopped
          while (!__anymole.status.last && Date.now() < end) { await app.api.interrupt();
            await new Promise((r) => setTimeout(r, 1000)); } return __anymole.status.last; })()""", timeout=150)
        _focus(page, 9)
        box = {b["node"]: b for b in _js(page, "__anymoleVue.boxes()")}["9"]
        assert box["color"] != RED and "w_rot must be" not in box["value"], box
    finally:
        _vue(page, False)
