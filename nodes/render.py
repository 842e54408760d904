"""RenderMultiView: the task's context frames and keyframes from several fixed views."""

from __future__ import annotations

from . import _comfy
from ._base import ANYMOLE_RENDERS, ANYMOLE_TASK, IMAGE, Bool, Combo, Float, Int, Out, Socket, String, node


def parse_vec3(text: str):
    from anymole_core.errors import AnymoleError

    text = (text or "").strip()
    if not text:
        return None
    try:
        v = [float(x) for x in text.replace(";", ",").split(",")]
    except ValueError:
        v = []
    if len(v) != 3:
        raise AnymoleError(f"look_at must be three numbers 'x,y,z', got {text!r}")
    return v


@node(category="AnyMoLe/render", display="Render Multi-View (AnyMoLe)",
      oom_advice="lower the render size",
      inputs=[Socket("task", ANYMOLE_TASK),
              Combo("views", ["paper", "research", "front"], default="paper",
                    tooltip="paper: front/left/right/back at 90 deg; research: front, front +-5 deg, back at -179 deg"),
              Float("elevation_deg", 20.0, min=-89.0, max=89.0, step=1.0,
                    tooltip="camera elevation (a snake seen level shows its wave edge-on)"),
              Int("height", 320, min=16, max=4096, step=8, tooltip="render height in pixels (the paper: 320)"),
              Int("width", 512, min=16, max=4096, step=8, tooltip="render width in pixels (the paper: 512)"),
              Float("distance", 0.0, min=0.0, max=1e6, tooltip="0 = automatic framing"),
              Float("fov_deg", 0.0, min=0.0, max=170.0, tooltip="0 = 40 degrees"),
              String("look_at", "", tooltip="x,y,z; empty = centre of the motion's bounding volume"),
              Bool("keep_scene", True, optional=True,
                   tooltip="after an edit of the task, keep the cameras, floor and light of an earlier run while "
                           "they still frame it, so unchanged frames render as before; off = frame afresh")],
      outputs=[Out(ANYMOLE_RENDERS, "renders"),
               Out(IMAGE, "views_side_by_side", "every view of each known frame, side by side"),
               Out(IMAGE, "front", "the front view of each known frame")])
class RenderMultiView:
    """Render context frames and keyframes from N views (pyrender offscreen) with joint pixels, depth and masks.

    With `keep_scene` on, an edited task (a keyframe moved, another context) is rendered in the cameras, floor and
    light an earlier run of the same character, motion and settings used, while they still frame it: every point
    inside half the framing margin, a fresh framing no more than a few pixels away, the floor where a fresh one
    would be (the thresholds: anymole_core/render/kept_scene.py). Its unchanged frames then render as before, so
    ICAdapt's context clips and the estimator's kept renders stay valid, and they are not drawn again: each scene
    keeps the renders of the last task drawn in it. The scenes are kept in the stage cache folder (`render_scenes/`,
    their frames in `render_frames/`)."""

    @classmethod
    def VALIDATE_INPUTS(cls, views, height, width):
        """The render buffers at this size are estimated against ANYMOLE_MAX_MEMORY_MB before anything runs
        (one frame: the task's frame count comes later, and is checked again before rendering). Taking
        these inputs exempts them from the option and range checks, so those are done here too."""
        from anymole_core.memory import check_render, problem
        from anymole_core.render.cameras import resolve_views

        declared = _comfy.declared_problem(cls, views=views, height=height, width=width)
        if declared:
            return declared
        if views is None or height is None or width is None:
            return True
        return problem(check_render, len(resolve_views(views)), 1, height, width, at_least=True) or True

    def run(self, task, views, elevation_deg, height, width, distance, fov_deg, look_at, keep_scene=True):
        from anymole_core.render.kept_scene import SceneStore
        from anymole_core.render.renderset import render_multiview

        n = len(task.known_frames)
        prog = _comfy.progress_callback(n, "render")
        rs = render_multiview(task, views=views, elevation_deg=elevation_deg, size=(height, width),
                              distance=distance or None, look_at=parse_vec3(look_at), fov_deg=fov_deg or None,
                              progress=prog, cancel=_comfy.cancel_callback(),
                              scenes=SceneStore(_comfy.cache_dir()) if keep_scene else None)
        sbs = rs.side_by_side()
        # shown on the node and kept as a file in the output folder (animated WebP, numbered)
        ui = _comfy.preview_animation(sbs, fps=min(task.fps, 15.0), prefix="anymole/renders", temp=False)
        kept = n - (rs.drawn if rs.drawn is not None else n)
        ui.update(_comfy.text_ui(f"{n} frames x {rs.num_views} views"
                                 + (f" ({rs.drawn} drawn, {kept} as an earlier run drew them)" if kept else "") + "; "
                                 + ("cameras, floor and light kept from an earlier run" if rs.scene == "kept"
                                    else "cameras framed on this task")))
        return _comfy.with_ui(ui, rs, sbs, rs.view_images(0))
