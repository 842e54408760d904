"""TrainSceneEstimator: the scene-specific 3D joint estimator (frozen ViT backbones + trained head)."""

from __future__ import annotations

from . import _comfy
from ._base import ANYMOLE_ESTIMATOR, ANYMOLE_RENDERS, ANYMOLE_TASK, IMAGE, STRING, Combo, Hidden, Out, Socket, node

TINY = "tiny (CPU, random backbones + image CNN)"
BACKBONE_FILES = ("backbones/dinov2_vitb14_reg4_pretrain.pth", "backbones/dinov2_reg_small_finetuned.pth")
FULL = "dinov2_vitb14_reg4 + fit3d (published weights)"


def draw_joints(images, joints_px, colour=(1.0, 0.1, 0.1)):
    """IMAGE [N,H,W,3] with a small cross at each joint (pure torch, for previews)."""
    import torch

    out = images.clone()
    n, h, w, _ = out.shape
    c = torch.tensor(colour, dtype=out.dtype)
    for i in range(n):
        for x, y in joints_px[i, :, :2].tolist():
            xi, yi = int(x), int(y)
            for dx in range(-2, 3):
                for px, py in ((xi + dx, yi), (xi, yi + dx)):
                    if 0 <= px < w and 0 <= py < h:
                        out[i, py, px] = c
    return out


def known_frames_at_least(task_node) -> int:
    """The fewest known frames (context + keyframes) a Define Task node's widgets allow (its motion is
    read later): the context, and its keyframe count, list, or at least one."""
    from .task import parse_int_list

    if task_node is None or task_node[0] != "DefineTask":
        return 1
    w = task_node[1]
    ctx = w.get("context_frames") if isinstance(w.get("context_frames"), int) else 2
    try:
        listed = len(parse_int_list(w.get("keyframes") or ""))
    except Exception:  # noqa: BLE001 - Define Task reports its own bad list
        listed = 0
    count = w.get("num_keyframes") if isinstance(w.get("num_keyframes"), int) else 0
    return ctx + max(listed or count, 1)


def _settings_inputs():
    from anymole_core.estimator.settings import ESTIMATOR_PRESETS, EstimatorSettings

    from ._base import SettingsInputs

    return SettingsInputs(EstimatorSettings, ESTIMATOR_PRESETS, "cpu", ("steps", "batch", "synthetic_poses", "seed"))


SETTINGS = _settings_inputs()


@node(category="AnyMoLe/estimator", display="Train Scene Estimator (AnyMoLe)",
      oom_advice="lower batch or synthetic_poses, or the render size",
      inputs=[Socket("task", ANYMOLE_TASK), Socket("renders", ANYMOLE_RENDERS),
              Combo("backbones", [TINY, FULL], default=TINY,
                    tooltip="published DINOv2 ViT-B/14-reg4 + FiT3D ViT-S/14-reg4 from models/anymole/backbones/ "
                            "(use the 'paper' preset with them), or tiny random ones with an image CNN ('cpu')"),
              *SETTINGS.inputs(), Hidden(_comfy.GRAPH_PROBLEM, _comfy.GRAPH_PROBLEM_KIND)],
      outputs=[Out(ANYMOLE_ESTIMATOR, "estimator"),
               Out(IMAGE, "preview", "the front view with the estimated joints drawn on it"),
               Out(STRING, "report", "training summary: cache, error on the training frames, final loss")])
class TrainSceneEstimator:
    """Train the joint estimator on the render set (context + keyframes, keyframes weighted); cached by input hash."""

    @classmethod
    def VALIDATE_INPUTS(cls, backbones, anymole_graph_problem=None):
        """The published backbone files are checked before anything runs (and, inside ComfyUI, what the
        pack's prompt check found with the nodes upstream: VALIDATE_GRAPH)."""
        if anymole_graph_problem:
            return str(anymole_graph_problem)
        if backbones not in (TINY, FULL):
            return f"backbones {backbones!r} is not one of {[TINY, FULL]}"
        problem = _comfy.cache_dir_problem()
        if problem:
            return problem
        if backbones == FULL:
            return _comfy.missing_model_files(list(zip(BACKBONE_FILES, ("torch.hub DINOv2 ViT-B/14 reg4",
                                                                         "FiT3D ViT-S/14 reg4")))) or True
        return True

    @classmethod
    def VALIDATE_GRAPH(cls, inputs, upstream):
        """The estimator's memory in the host (estimator/footprint.py; on a GPU its network and steps are
        the device's) at the render size and views of the Render Multi-View node feeding it, with at least the context frames of the Define Task node and one
        keypoint (the character's joints come later: checked again with the real counts before training)."""
        from anymole_core.estimator.footprint import check_estimator
        from anymole_core.estimator.head import EstimatorConfig
        from anymole_core.estimator.scene import training_views
        from anymole_core.memory import problem
        from anymole_core.render.cameras import resolve_views

        render = upstream("renders")
        if render is None or render[0] != "RenderMultiView":
            return True
        views, h, w = (render[1].get(k) for k in ("views", "height", "width"))
        if not (isinstance(views, str) and isinstance(h, int) and isinstance(w, int)):
            return True
        try:
            st = SETTINGS.resolve(inputs)
        except Exception:  # noqa: BLE001 - VALIDATE_INPUTS reports a bad setting itself
            return True
        names = [n for n, _ in resolve_views(views)]
        cfg = (EstimatorConfig.full if inputs.get("backbones") == FULL else EstimatorConfig.tiny)(1, (h, w))
        return problem(check_estimator, cfg, st, len(training_views(names, st.exclude_back)),
                       known_frames_at_least(upstream("task")), at_least=True,
                       device=_comfy.get_torch_device().type) or True

    def run(self, task, renders, backbones, anymole_graph_problem=None, **settings):
        from anymole_core.estimator.head import EstimatorConfig
        from anymole_core.estimator.scene import train_scene_estimator
        from anymole_core.rig.markers import character_markers

        from .video import stage_cache

        st = SETTINGS.resolve(settings)
        # keypoints: the joints, then the bone markers
        nj = task.character.num_joints + character_markers(task.character, st.bone_markers).count
        hw = (renders.height, renders.width)
        if backbones == FULL:
            cfg = EstimatorConfig.full(nj, hw)
            bdir = _comfy.find_model_file("backbones/dinov2_vitb14_reg4_pretrain.pth", "torch.hub DINOv2").parent
            _comfy.find_model_file("backbones/dinov2_reg_small_finetuned.pth", "FiT3D")
        else:
            cfg, bdir = EstimatorConfig.tiny(nj, hw), None
        prog = _comfy.progress_callback(st.steps, "estimator")
        est = train_scene_estimator(task, renders, cfg, st, backbone_dir=bdir, cache=stage_cache(),
                                    device=_comfy.get_torch_device(), progress=prog, cancel=_comfy.cancel_callback())
        _comfy.soft_empty_cache()
        front = renders.view_images(0)
        full = est.estimate(front)
        pred = full[:, :est.num_joints]
        err = (pred[..., :2] - renders.joints_px[0]).norm(dim=-1).mean().item()
        losses = est.info.get("losses") or []
        rep = (f"estimator {'loaded from cache' if est.info.get('cached') else 'trained'} ({est.key}); "
               + (f"continued from {est.info['continued_from']} after the task's edit ({est.info['changed_fraction']:.0%} "
                  f"of the training poses changed: {est.info['steps_trained']} of {st.steps} steps"
                  + ("; its head kept: already at the held-out target" if est.info["steps_trained"] == 0 else "")
                  + "); " if "continued_from" in est.info else "")
               + (f"{est.markers.count} bone markers; " if est.markers.count else "")
               + f"front-view training-frame error {err:.2f} px"
               + (f"; early stop: {est.info['steps_trained']} of {st.steps} steps, held-out error "
                  f"{est.info['heldout_best_px']:.2f} px" if "heldout_best_px" in est.info else "")
               + (f"; final loss {losses[-1]:.3f}" if losses else ""))
        prev = draw_joints(front, pred)
        if est.markers.count:  # bone markers in blue beside the red joints
            prev = draw_joints(prev, full[:, est.num_joints:], colour=(0.1, 0.3, 1.0))
        ui = _comfy.preview_animation(prev, fps=10.0, prefix="anymole_estimator")
        ui.update(_comfy.text_ui(rep))
        return _comfy.with_ui(ui, est, prev, rep)
