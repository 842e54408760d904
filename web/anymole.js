// AnyMoLe frontend extension: every AnyMoLe node shows its text results on the canvas.
//
// The pack's nodes return their human-readable results (metrics, character info, task summary,
// saved paths, the smoke-configuration notice) as `ui.text`, which the stock frontend shows nowhere.
// Each AnyMoLe node gets a read-only text box, "results", made when the node is created (so the
// layout does not jump when results arrive) and filled from the node's `executed` message.
// Validation problems that ComfyUI reports for a queued prompt (node_errors, e.g. a missing model
// file) are written into the same box of the node concerned, so an artist reads them there.
// The box is never saved into the workflow nor sent with the prompt.
import { app } from "../../scripts/app.js";
import { api } from "../../scripts/api.js";
import { ComfyWidgets } from "../../scripts/widgets.js";

const CATEGORY = "AnyMoLe";
const BOX = "results";
const PLACEHOLDER = "(results appear here after a run)";

function isOurs(node) {
  return Boolean(node?.constructor?.nodeData?.category?.startsWith(CATEGORY));
}

function resultBox(node) {
  let w = node.widgets?.find((x) => x.name === BOX);
  if (!w) {
    w = ComfyWidgets.STRING(node, BOX, ["STRING", { multiline: true }], app).widget;
    w.serialize = false; // not part of widgets_values (the saved workflow)
    w.options = { ...(w.options || {}), serialize: false }; // not part of the prompt
    if (w.inputEl) {
      w.inputEl.readOnly = true;
      w.inputEl.placeholder = PLACEHOLDER;
      w.inputEl.style.opacity = "0.85";
      w.inputEl.dataset.anymole = "results";
    }
    w.value = "";
  }
  return w;
}

function show(node, lines, kind) {
  const w = resultBox(node);
  const text = (lines || []).map(String).join("\n");
  w.value = text;
  if (w.inputEl) {
    w.inputEl.value = text;
    w.inputEl.dataset.kind = kind;
    w.inputEl.style.color = kind === "error" ? "#ff8080" : "";
  }
  node.setDirtyCanvas?.(true, true);
}

function nodeErrorLines(entry) {
  return (entry?.errors || []).map((e) => {
    const where = e?.extra_info?.input_name ? ` (${e.extra_info.input_name})` : "";
    const details = e?.details ? `: ${e.details}` : "";
    return `problem${where}: ${e?.message || "invalid"}${details}`;
  });
}

function showNodeErrors(nodeErrors) {
  for (const [id, entry] of Object.entries(nodeErrors || {})) {
    const node = app.graph?.getNodeById?.(Number(id)) ?? app.graph?.getNodeById?.(id);
    if (node && isOurs(node)) show(node, nodeErrorLines(entry), "error");
  }
}

app.registerExtension({
  name: "anymole.results",

  async beforeRegisterNodeDef(nodeType, nodeData) {
    if (!nodeData?.category?.startsWith(CATEGORY)) return;
    const onExecuted = nodeType.prototype.onExecuted;
    nodeType.prototype.onExecuted = function (message) {
      onExecuted?.apply(this, arguments);
      if (message?.text) show(this, message.text, "result");
    };
  },

  nodeCreated(node) {
    if (isOurs(node)) resultBox(node);
  },

  setup() {
    // the node errors of a queued prompt: in the response (some outputs valid, the rest ran) or in
    // the rejection (nothing valid)
    const queuePrompt = api.queuePrompt.bind(api);
    api.queuePrompt = async function (...args) {
      try {
        const res = await queuePrompt(...args);
        showNodeErrors(res?.node_errors);
        return res;
      } catch (err) {
        showNodeErrors(err?.response?.node_errors);
        throw err;
      }
    };
  },
});
