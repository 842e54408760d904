// AnyMoLe frontend extension: results that stay on every AnyMoLe node, presets that set their widgets,
// and validation problems shown on the node they belong to.
//
// The pack's nodes return their human-readable results (metrics, character info, task summary, saved
// paths, the smoke-configuration notice) as `ui.text`, which the stock frontend shows nowhere. Each
// AnyMoLe node gets a read-only text box, "results", made when the node is created (so the layout does
// not jump when results arrive). It is filled
//   - from the node's `executed` message (a node that ran, or one ComfyUI served from its cache),
//   - from the node outputs the frontend keeps per workflow (`onNodeOutputsUpdated`: switching tabs),
//   - from the server's execution history of this workflow (a reload, a new tab); there the previews come
//     back too: each node gets the outputs of its newest run, drawn by the frontend as after that run.
// Validation problems of a queued prompt (a bad overrides text, a missing model file) go into the box of
// the node concerned, once each, in red, and into a toast; a new run clears them. The pack's server-side
// prompt check sends them to the queueing page as its own websocket message ("anymole.problems", for
// every prompt, empty when nothing is wrong), so the extension needs no hook on the frontend's queue call.
// Choosing a preset sets the widgets it defines to its values (they ride on the preset widget's options,
// `anymole_preset_values`, generated from the settings dataclasses); the artist may then edit them.
// The box is never saved into the workflow nor sent with the prompt. Only the frontend's public
// extension API is used (app/api modules, registerExtension hooks, api events, addDOMWidget, toast,
// the version the frontend states, __COMFYUI_FRONTEND_VERSION__).
import { app } from "../../scripts/app.js";
import { api } from "../../scripts/api.js";

const NAME = "anymole.results";
const CATEGORY = "AnyMoLe";
const BOX = "results";
const PLACEHOLDER = "(results appear here after a run)";
const PRESET = "preset";
const PRESET_VALUES = "anymole_preset_values";
const SMOKE = "SMOKE CONFIGURATION";
const SMOKE_LINE = "SMOKE CONFIGURATION (tiny random models)"; // one line: the box keeps room for the results
const HISTORY_ITEMS = 64;
const MIN_ROWS = 2; // the box's height in Nodes 2.0, in lines of text: its text's, within these
const MAX_ROWS = 8;
const PROBLEMS_EVENT = "anymole.problems"; // nodes/_comfy.py PROBLEMS_EVENT
const ERROR_COLOR = "#ff6b6b"; // a results box showing a problem
// Frontends up to 1.27 (the one ComfyUI 0.3.64 pins) have a preview of Nodes 2.0 whose Vue nodes draw a
// widget only if its type is in their widget registry (widgetRegistry.ts, shouldRenderAsVue), so never a
// DOM widget of an extension's own type. There the box is a DOM widget of the type of ComfyUI's own
// multiline text box, "customtext", which that registry draws as a textarea (WidgetTextarea.vue) and the
// classic canvas as the box's element. Newer frontends draw DOM widgets themselves (WidgetDOM.vue) but a
// "customtext" one as their textarea: there the box keeps its own type.
const PREVIEW_TYPE = "customtext";
function vuePreviewFrontend() { // the frontend's version, as it states it for extensions
  const [major, minor] = String(globalThis.__COMFYUI_FRONTEND_VERSION__ || "").split(".").map(Number);
  return major === 1 && minor <= 27;
}

function isOurs(node) {
  return Boolean(node?.constructor?.nodeData?.category?.startsWith(CATEGORY));
}

function ourNodes() {
  return (app.graph?._nodes || app.graph?.nodes || []).filter(isOurs);
}

// ------------------------------------------------------------------------------------------ the box

function resultBox(node) {
  let w = node.widgets?.find((x) => x.name === BOX);
  if (w) return w;
  const el = document.createElement("textarea");
  el.className = "comfy-multiline-input anymole-results";
  el.readOnly = true;
  el.placeholder = PLACEHOLDER;
  el.spellcheck = false;
  el.dataset.anymole = "results";
  el.dataset.kind = "";
  // width and height 100 %: what the classic canvas gives a DOM widget's element anyway (it sizes the box from
  // the node); in Nodes 2.0 (1.38) the box is a grid cell of the node's widgets: it fills the node's width and
  // the height its row gets, at least its text (rows, up to MAX_ROWS, then it scrolls)
  Object.assign(el.style, { opacity: "0.9", overflowY: "auto", whiteSpace: "pre-wrap", resize: "none",
                            fontSize: "11px", lineHeight: "1.3", width: "100%", height: "100%",
                            boxSizing: "border-box" });
  el.rows = MIN_ROWS;
  fitRows.observe(el);
  const preview = vuePreviewFrontend();
  w = node.addDOMWidget(BOX, preview ? PREVIEW_TYPE : "anymole_results", el, {
    getValue: () => el.value,
    setValue: () => {}, // results come from runs, never from a saved workflow
    serialize: false,
    // what the preview's textarea gets as its attributes (WidgetTextarea.vue binds the widget's options)
    ...(preview ? { readonly: true, "data-anymole": "results" } : {}),
  });
  w.serialize = false; // not part of widgets_values (the saved workflow)
  w.options = { ...(w.options || {}), serialize: false }; // not part of the prompt
  w.anymole = { el, lines: [], kind: "" };
  return w;
}

function render(node) {
  const w = resultBox(node);
  const { el, lines, kind } = w.anymole;
  const smoke = kind === "result" && node.constructor?.nodeData?.output_node && smokeUpstream(node)
    && !lines.some((l) => String(l).includes(SMOKE));
  const text = (smoke ? [SMOKE_LINE, ...lines] : lines).map(String).join("\n");
  el.value = text;
  el.rows = rowsFor(el);
  el.title = text; // the whole text on hover, even where the box scrolls
  el.dataset.kind = kind;
  el.style.color = kind === "error" ? ERROR_COLOR : "";
  // the preview's Vue node copies a widget's value only when its callback runs: the DOM widget's value
  // setter calls it (the value itself stays the box's text, setValue keeps nothing); its textarea reads that
  // value only when it is drawn anew (WidgetTextarea.vue watches no change of it): the text goes into the
  // textareas it has drawn too, so a box shows a new result, or loses an old problem, at once
  if (w.type === PREVIEW_TYPE) {
    w.value = text;
    for (const t of document.querySelectorAll(drawnBoxes(node))) if (t !== el) t.value = text;
  }
  paintErrors();
  node.setDirtyCanvas?.(true, true);
}

// 1.27's preview draws the box as its own textarea and drops the style and class a widget's options give it
// (WidgetTextarea.vue, filterWidgetProps), and re-creates it when the node is drawn anew (zoom, a reload of
// the renderer): a style sheet rule names the Vue nodes of the open graph whose box shows a problem, so their
// boxes are red whenever and however often the frontend draws them. (Elsewhere the box is the element above,
// coloured directly; the rule matches it there too.)
function drawnBoxes(node) { // CSS selector: the textareas the preview's Vue node of `node` draws as its box
  return `[data-node-id=${JSON.stringify(String(node.id))}] textarea[data-anymole="results"]`;
}
const errorSheet = document.createElement("style");
errorSheet.dataset.anymole = "errors";
function paintErrors() {
  const boxes = ourNodes().filter((n) => boxKind(n) === "error").map(drawnBoxes);
  errorSheet.textContent = boxes.length ? `${boxes.join(",\n")} { color: ${ERROR_COLOR} !important; }` : "";
  if (!errorSheet.isConnected) document.head.appendChild(errorSheet);
}

// The rows the box's text takes at the box's width, MIN_ROWS to MAX_ROWS: measured at one row (the box's
// scroll height is then its text's height), or counted from the text where the box is not on the page.
function rowsFor(el) {
  const lineH = parseFloat(getComputedStyle(el).lineHeight) || 14;
  let rows;
  if (el.isConnected && el.clientWidth > 0) {
    el.rows = 1;
    rows = Math.ceil((el.scrollHeight - 4) / lineH); // 4: the frontend's 2 px padding above and below
  } else {
    rows = el.value.split("\n").length;
  }
  return Math.min(MAX_ROWS, Math.max(MIN_ROWS, rows));
}

// a box whose width changes (the Vue node mounting it, a resize) wraps its text anew: its rows follow,
// a frame later (resizing an observed element inside the observer's callback would be a resize loop)
const boxWidths = new WeakMap();
const fitRows = new ResizeObserver((entries) => {
  for (const { target: el } of entries) {
    if (!el.clientWidth || boxWidths.get(el) === el.clientWidth) continue;
    boxWidths.set(el, el.clientWidth);
    requestAnimationFrame(() => { el.rows = rowsFor(el); });
  }
});

function show(node, lines, kind) {
  const w = resultBox(node);
  w.anymole.lines = [...new Set((lines || []).map(String))];
  w.anymole.kind = lines?.length ? kind : "";
  render(node);
  if (kind === "result") for (const n of ourNodes()) if (n !== node && n.constructor?.nodeData?.output_node) render(n);
}

function boxKind(node) {
  return node.widgets?.find((x) => x.name === BOX)?.anymole?.kind || "";
}

function linkOf(id) {
  const links = app.graph?.links;
  return links?.get ? links.get(id) : links?.[id];
}

function smokeUpstream(node) {
  const seen = new Set();
  const stack = [node];
  while (stack.length) {
    const n = stack.pop();
    for (const inp of n.inputs || []) {
      const l = inp.link == null ? null : linkOf(inp.link);
      const src = l ? app.graph.getNodeById(l.origin_id) : null;
      if (!src || seen.has(src.id)) continue;
      seen.add(src.id);
      const lines = src.widgets?.find((x) => x.name === BOX)?.anymole?.lines || [];
      if (lines.some((t) => String(t).includes(SMOKE))) return true;
      stack.push(src);
    }
  }
  return false;
}

// ------------------------------------------------------------------------------------------ results

function showOutputs(outputs, onlyEmpty) {
  for (const node of ourNodes()) {
    const out = outputs?.[String(node.id)];
    if (!out?.text) continue;
    if (onlyEmpty && boxKind(node)) continue;
    show(node, out.text, "result");
  }
}

function workflowId() {
  try {
    return app.graph?.id || app.graph?.serialize?.()?.id || null;
  } catch {
    return null;
  }
}

// After a reload or in a new tab the frontend keeps no node outputs, so no previews either. Each node of
// the graph still without outputs gets those of its newest run of this workflow, through the frontend's own
// handling of an `executed` message (it draws the images and the 3D view as after that run). Not while the
// server runs a prompt (one queued before a reload goes on sending this page its nodes' results, which the
// replay would interleave with). An AnyMoLe node's text is left to its box's own restore.
async function serverBusy() {
  try {
    const res = await api.fetchApi("/queue");
    return Boolean((await res.json())?.queue_running?.length);
  } catch {
    return true; // cannot tell: no replay
  }
}

async function replayOutputs(items, workflow) { // true: the outputs were handed to the frontend
  if (await serverBusy() || workflowId() !== workflow) return false;
  const have = app.nodeOutputs || {};
  for (const node of app.graph?._nodes || app.graph?.nodes || []) {
    const id = String(node.id);
    if (have[id]) continue;
    const h = items.find((x) => x.prompt?.[2]?.[id]?.class_type === node.type && x.outputs?.[id]);
    if (!h) continue;
    const { text, ...rest } = h.outputs[id];
    const output = isOurs(node) ? rest : h.outputs[id];
    if (!Object.keys(output).length) continue;
    api.dispatchCustomEvent("executed", { node: id, display_node: id, output, prompt_id: h.prompt[1] });
  }
  return true;
}

// The last completed runs of this workflow (the server's history, newest first) fill the boxes still
// empty and put back the previews: after a reload or in a new tab the frontend keeps no node outputs of
// its own.
async function restoreFromHistory() {
  const id = workflowId();
  if (!id) return;
  let data;
  try {
    const res = await api.fetchApi(`/history?max_items=${HISTORY_ITEMS}`);
    data = await res.json();
  } catch {
    return;
  }
  if (workflowId() !== id) return; // another workflow was opened meanwhile
  const items = Object.values(data || {})
    .filter((h) => h?.prompt?.[3]?.extra_pnginfo?.workflow?.id === id)
    .sort((a, b) => (b.prompt[0] ?? 0) - (a.prompt[0] ?? 0));
  const replayed = await replayOutputs(items, id);
  if (workflowId() !== id) return;
  for (const node of ourNodes()) {
    if (boxKind(node)) continue;
    for (const h of items) {
      const id = String(node.id);
      if (h.prompt?.[2]?.[id]?.class_type !== node.type) continue;
      const text = h.outputs?.[id]?.text;
      if (text) {
        show(node, text, "result");
      } else if (h.status?.status_str === "success") {
        const cached = new Set((h.status.messages || []).filter((m) => m?.[0] === "execution_cached")
          .flatMap((m) => (m[1]?.nodes || []).map(String)));
        const how = cached.has(id) ? CACHED : RAN;
        show(node, [replayed && h.outputs?.[id]?.images?.length ? `${how}; ${PREVIEW}` : how], "result");
      } else {
        continue;
      }
      break;
    }
  }
}

// Nodes that report no text of their own (a baseline, a render, the mimic, a preview) still say that they
// ran, or that ComfyUI served them from its cache, once their prompt has finished.
const RAN = "done: ran in the last run";
const CACHED = "done: served from ComfyUI's cache in the last run (inputs unchanged)";
const PREVIEW = "its preview is on the node";
let current = null; // { id, ran: Set, cached: Set }

async function historyOf(promptId) {
  // the history entry is stored just after execution_success is sent: wait for it a little
  for (let i = 0; i < 20; i++) {
    try {
      const res = await api.fetchApi(`/history/${encodeURIComponent(promptId)}`);
      const entry = (await res.json())?.[promptId];
      if (entry) return entry;
    } catch {
      return null;
    }
    await new Promise((r) => setTimeout(r, 250));
  }
  return null;
}

// ComfyUI sends no `executed` message for a cached node that is not an output node, but the prompt's
// history holds its outputs: those fill its box; the others say they ran or were cached.
async function markDone(c) {
  const silent = ourNodes().map((n) => String(n.id)).filter((id) => !c.texted.has(id));
  const needHistory = silent.some((id) => c.cached.has(id));
  const outputs = needHistory ? (await historyOf(c.id))?.outputs || {} : {};
  for (const node of ourNodes()) {
    const id = String(node.id);
    if (c.texted.has(id)) continue; // it said what it did
    const text = outputs[id]?.text;
    if (text?.length) {
      show(node, text, "result");
      continue;
    }
    const how = c.ran.has(id) ? RAN : c.cached.has(id) ? CACHED : null;
    const images = c.images.has(id) || outputs[id]?.images?.length;
    if (how) show(node, [images ? `${how}; ${PREVIEW}` : how], "result");
  }
}

function trackExecution() {
  api.addEventListener("execution_start", ({ detail }) => {
    current = { id: detail?.prompt_id, ran: new Set(), cached: new Set(), images: new Set(), texted: new Set(),
                workflow: workflowId() };
  });
  api.addEventListener("execution_cached", ({ detail }) => {
    if (current?.id === detail?.prompt_id) for (const n of detail?.nodes || []) current.cached.add(String(n));
  });
  api.addEventListener("executing", ({ detail }) => {
    const id = typeof detail === "object" && detail !== null ? detail.display_node ?? detail.node : detail;
    if (current && id != null) current.ran.add(String(id));
  });
  api.addEventListener("executed", ({ detail }) => {
    const id = String(detail?.display_node ?? detail?.node);
    if (current && detail?.output?.images?.length) current.images.add(id);
    if (current && detail?.output?.text?.length) current.texted.add(id);
  });
  api.addEventListener("execution_success", ({ detail }) => {
    if (!current || current.id !== detail?.prompt_id) return;
    if (current.workflow !== workflowId()) return; // another workflow tab is open now
    markDone(current);
  });
}

// ------------------------------------------------------------------------------------------ errors

function showProblems(problems) {
  const shown = [];
  for (const [id, text] of Object.entries(problems || {})) {
    const node = app.graph?.getNodeById?.(Number(id)) ?? app.graph?.getNodeById?.(id);
    if (!node || !isOurs(node)) continue;
    show(node, [`problem: ${text}`], "error");
    shown.push(`${node.title || node.type}: ${text}`);
  }
  if (shown.length) {
    app.extensionManager?.toast?.add?.({ severity: "error", summary: "AnyMoLe: the workflow cannot run as it is",
                                         detail: shown.join("\n"), life: 15000 });
  }
}

function clearErrors() {
  for (const node of ourNodes()) if (boxKind(node) === "error") show(node, [], "");
}

// ------------------------------------------------------------------------------------------ presets

function presetValues(nodeData) {
  const spec = nodeData?.input?.required?.[PRESET] || nodeData?.input?.optional?.[PRESET];
  return spec?.[1]?.[PRESET_VALUES] || null;
}

function applyPreset(node, table, preset) {
  const values = table?.[preset];
  if (!values) return;
  for (const [name, value] of Object.entries(values)) {
    const linked = node.inputs?.some((i) => (i.widget?.name === name || i.name === name) && i.link != null);
    const w = node.widgets?.find((x) => x.name === name);
    if (!w || linked) continue;
    w.value = value;
  }
  node.setDirtyCanvas?.(true, true);
  app.graph?.setDirtyCanvas?.(true, true);
}

function hookPreset(node) {
  const table = presetValues(node.constructor?.nodeData);
  const w = node.widgets?.find((x) => x.name === PRESET);
  if (!table || !w || w.anymolePreset) return;
  w.anymolePreset = true;
  const callback = w.callback;
  w.callback = function (value, ...rest) {
    const r = callback?.apply(this, [value, ...rest]);
    applyPreset(node, table, value ?? w.value);
    return r;
  };
}

// ------------------------------------------------------------------------------------------ extension

if (!globalThis.__anymoleResultsRegistered) { // served twice (another folder name): register once
  globalThis.__anymoleResultsRegistered = true;
  app.registerExtension({
    name: NAME,

    async beforeRegisterNodeDef(nodeType, nodeData) {
      if (!nodeData?.category?.startsWith(CATEGORY)) return;
      const onExecuted = nodeType.prototype.onExecuted;
      nodeType.prototype.onExecuted = function (message) {
        onExecuted?.apply(this, arguments);
        if (message?.text) show(this, message.text, "result");
      };
    },

    nodeCreated(node) {
      if (!isOurs(node)) return;
      resultBox(node);
      hookPreset(node);
    },

    // switching workflow tabs (and opening a run from the queue): the outputs the frontend kept
    onNodeOutputsUpdated(outputs) {
      showOutputs(outputs, false);
    },

    async afterConfigureGraph() {
      for (const node of ourNodes()) hookPreset(node);
      paintErrors(); // another graph (a tab switch, a load): its own nodes' problems
      setTimeout(() => restoreFromHistory(), 0);
    },

    setup() {
      trackExecution();
      api.addEventListener("execution_error", ({ detail }) => {
        const node = app.graph?.getNodeById?.(Number(detail?.node_id));
        if (node && isOurs(node)) show(node, [`failed: ${detail?.exception_message || "error"}`], "error");
      });
      // the pack's check of each prompt this page queues: a new queueing clears the problems shown before
      api.addEventListener(PROBLEMS_EVENT, ({ detail }) => {
        clearErrors();
        showProblems(detail?.problems);
      });
      setTimeout(() => restoreFromHistory(), 0);
    },
  });
}
