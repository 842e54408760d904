"""MotionMimic (lift the generated video onto the rig), the oracle video, and motion previews."""

from __future__ import annotations

from . import _comfy
from ._base import (ANYMOLE_ESTIMATOR, ANYMOLE_MOTION, ANYMOLE_RENDERS, ANYMOLE_TASK, ANYMOLE_VIDEO, IMAGE, Float,
                    Int, Out, Socket, node)


def render_front(character, motion, renders, frames):
    """GL renders of `frames` of `motion` in the render set's front camera, IMAGE [F,H,W,3]."""
    return renders.render_motion(character, motion, frames, views=[0], masks=False).images_f[0]


def _settings_inputs():
    from anymole_core.mimic.settings import MIMIC_PRESETS, MimicSettings

    from ._base import SettingsInputs

    return SettingsInputs(MimicSettings, MIMIC_PRESETS, "cpu", ("iterations", "lm_iterations"))


SETTINGS = _settings_inputs()


@node(category="AnyMoLe/mimic", display="Motion Mimic (AnyMoLe)",
      oom_advice="set w_image to 0 (no differentiable render) or lower the render size",
      inputs=[Socket("task", ANYMOLE_TASK), Socket("video", ANYMOLE_VIDEO), Socket("estimator", ANYMOLE_ESTIMATOR),
              Socket("renders", ANYMOLE_RENDERS), *SETTINGS.inputs()],
      outputs=[Out(ANYMOLE_MOTION, "motion"),
               Out(IMAGE, "preview", "the video's frames beside the result rendered in the same camera")])
class MotionMimic:
    """Optimise root and joint rotations frame by frame from both keyframes inwards to match the video."""

    def run(self, task, video, estimator, renders, **settings):
        import torch

        from anymole_core.mimic.from_video import mimic_video

        st = SETTINGS.resolve(settings)
        times = video.times[video.generated_mask()]
        prog = _comfy.progress_callback(max(len(times), 1), "mimic")
        motion, frames = mimic_video(task, video, estimator, renders, st, progress=prog,
                                     cancel=_comfy.cancel_callback())
        # preview: the result rendered next to the generated video, at the video's times
        fidx = [int(round(t * task.fps)) for t in times]
        ours = render_front(task.character, motion, renders, fidx)
        prev = torch.cat([frames, ours], dim=2)
        ui = _comfy.preview_animation(prev, fps=min(video.fps, 15.0), prefix="anymole_mimic")
        return _comfy.with_ui(ui, motion, prev)


@node(category="AnyMoLe/mimic", display="Oracle Video (AnyMoLe)",
      inputs=[Socket("task", ANYMOLE_TASK), Socket("renders", ANYMOLE_RENDERS),
              Float("video_fps", 15.0, min=1.0, max=120.0, tooltip="frame rate of the stand-in video (the fine "
                    "video's: 15)")],
      outputs=[Out(ANYMOLE_VIDEO, "video"), Out(IMAGE, "frames", "the renders of the true motion")])
class OracleVideo:
    """Renders of the TRUE motion in the front view at the video rate, standing in for the generated video."""

    def run(self, task, renders, video_fps):
        from anymole_core.video.oracle import oracle_video

        video = oracle_video(task, renders, video_fps)
        return _comfy.with_ui(_comfy.preview_animation(video.images, fps=min(video_fps, 15.0), prefix="anymole_oracle"),
                              video, video.images)


@node(category="AnyMoLe/mimic", display="Preview Motion (AnyMoLe)", output_node=True,
      inputs=[Socket("task", ANYMOLE_TASK), Socket("motion", ANYMOLE_MOTION), Socket("renders", ANYMOLE_RENDERS),
              Int("stride", 2, min=1, max=30, tooltip="render every Nth frame")],
      outputs=[Out(IMAGE, "frames", "the rendered frames (the ground truth on the right when there is one)")])
class PreviewMotion:
    """The motion rendered in the front camera over the whole task (ground truth next to it when there is one)."""

    def run(self, task, motion, renders, stride):
        import torch

        frames = list(range(0, min(task.num_frames, motion.num_frames), stride))
        imgs = render_front(task.character, motion, renders, frames)
        if task.has_ground_truth:
            imgs = torch.cat([imgs, render_front(task.character, task.motion, renders, frames)], dim=2)
        return _comfy.with_ui(_comfy.preview_animation(imgs, fps=task.fps / stride, prefix="anymole_motion"), imgs)
