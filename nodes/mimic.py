"""MotionMimic (lift the generated video onto the rig), the oracle video, and motion previews."""

from __future__ import annotations

from . import _comfy
from ._base import (ANYMOLE_ESTIMATOR, ANYMOLE_MOTION, ANYMOLE_RENDERS, ANYMOLE_TASK, ANYMOLE_VIDEO, IMAGE,
                    Bool, Combo, Float, Int, Out, Socket, node)


def render_front(character, motion, renders, frames):
    """GL renders of `frames` of `motion` in the render set's front camera, IMAGE [F,H,W,3]."""
    return renders.render_motion(character, motion, frames, views=[0])["images_f"][0]


@node(category="AnyMoLe/mimic", display="Motion Mimic (AnyMoLe)",
      inputs=[Socket("task", ANYMOLE_TASK), Socket("video", ANYMOLE_VIDEO), Socket("estimator", ANYMOLE_ESTIMATOR),
              Socket("renders", ANYMOLE_RENDERS),
              Int("iterations", 100, min=1, max=100000, tooltip="Adam iterations per step"),
              Int("frames_per_step", 1, min=1, max=64, tooltip="frames optimised per side per step"),
              Float("w_joint", 1.0, min=0.0, max=1e9), Float("w_image", 50.0, min=0.0, max=1e9),
              Float("w_root", 7000.0, min=0.0, max=1e9), Float("w_rot", 30000.0, min=0.0, max=1e9),
              Float("w_free", 3e5, min=0.0, max=1e12,
                    tooltip="pull what the video cannot show (twist about a bone, leaf joints) towards the "
                            "keyframe interpolation; 0 = the paper"),
              Float("joint_robust", 25.0, min=0.0, max=1e6,
                    tooltip="robust (Cauchy) scale of the joint term in reference pixels, so a misread joint "
                            "cannot drag the pose; 0 = plain squared error (the paper)"),
              Combo("depth_source", ["estimator", "interpolation", "mean"], default="estimator",
                    tooltip="depth targets of the joint term: the estimator's (the paper), the keyframe "
                            "interpolation's (the video then gives the 2D joints only), or the mean of both"),
              Float("smooth_sigma", 1.0, min=0.0, max=10.0, tooltip="Gaussian smoothing on the video-rate curve"),
              Combo("parameterisation", ["quaternion", "axis_angle_delta", "rot6d"], default="quaternion"),
              Combo("optimizer", ["adam", "lm"], default="adam",
                    tooltip="adam: the paper's (iterations per step); lm: Levenberg-Marquardt on the same objective "
                            "(lm_iterations per step; converges on long chains where Adam stalls; the image term, "
                            "if on, is then refined by Adam)"),
              Int("lm_iterations", 30, min=1, max=10000, tooltip="Levenberg-Marquardt iterations per step"),
              Combo("free_reference", ["slerp", "context"], default="slerp",
                    tooltip="what the unseen rotation parts follow: the keyframe slerp, or the context frames "
                            "nearest each frame's first fit (a second sweep; gait cycles)"),
              Float("w_context", 0.0, min=0.0, max=1e12,
                    tooltip="with free_reference=context: weight of a pull of every joint rotation towards the "
                            "retrieved context pose (0 = only the unseen parts)"),
              Float("w_depth", 1.0, min=0.0, max=100.0, step=0.05,
                    tooltip="weight of the estimated depth inside the joint term (1 = the paper; lower it when "
                            "the estimator's depth is much noisier than its 2D joints)"),
              Bool("root_from_context", False,
                   tooltip="scale w_root by how straight the root moves in the context: full weight for a root "
                           "that travels in straight lines, much less for one that bobs")],
      outputs=[Out(ANYMOLE_MOTION, "motion"), Out(IMAGE, "preview")])
class MotionMimic:
    """Optimise root and joint rotations frame by frame from both keyframes inwards to match the video."""

    def run(self, task, video, estimator, renders, iterations, frames_per_step, w_joint, w_image, w_root, w_rot,
            w_free, joint_robust, depth_source, smooth_sigma, parameterisation, optimizer="adam", lm_iterations=30,
            free_reference="slerp", w_context=0.0, w_depth=1.0, root_from_context=False):
        import torch

        from anymole_core.mimic.from_video import mimic_video
        from anymole_core.mimic.objective import MimicConfig

        cfg = MimicConfig(w_joint=w_joint, w_image=w_image, w_root=w_root, w_rot=w_rot, w_free=w_free,
                          joint_robust=joint_robust or None, depth_source=depth_source, iterations=iterations,
                          frames_per_step=frames_per_step, smooth_sigma=smooth_sigma,
                          parameterisation=parameterisation, optimizer=optimizer, lm_iterations=lm_iterations,
                          free_reference=free_reference, w_context=w_context, w_depth=w_depth,
                          root_from_context=bool(root_from_context))
        times = video.times[video.generated_mask()]
        prog = _comfy.progress_callback(max(len(times), 1), "mimic")
        motion, frames = mimic_video(task, video, estimator, renders, cfg, progress=prog,
                                     cancel=_comfy.cancel_callback())
        # preview: the result rendered next to the generated video, at the video's times
        fidx = [int(round(t * task.fps)) for t in times]
        ours = render_front(task.character, motion, renders, fidx)
        prev = torch.cat([frames, ours], dim=2)
        ui = _comfy.preview_animation(prev, fps=min(video.fps, 15.0), prefix="anymole_mimic")
        return _comfy.with_ui(ui, motion, prev)


@node(category="AnyMoLe/mimic", display="Oracle Video (AnyMoLe)",
      inputs=[Socket("task", ANYMOLE_TASK), Socket("renders", ANYMOLE_RENDERS),
              Float("video_fps", 15.0, min=1.0, max=120.0)],
      outputs=[Out(ANYMOLE_VIDEO, "video"), Out(IMAGE, "frames")])
class OracleVideo:
    """Renders of the TRUE motion in the front view at the video rate, standing in for the generated video."""

    def run(self, task, renders, video_fps):
        from anymole_core.mimic.oracle import oracle_video

        video = oracle_video(task, renders, video_fps)
        return _comfy.with_ui(_comfy.preview_animation(video.images, fps=min(video_fps, 15.0), prefix="anymole_oracle"),
                              video, video.images)


@node(category="AnyMoLe/mimic", display="Preview Motion (AnyMoLe)", output_node=True,
      inputs=[Socket("task", ANYMOLE_TASK), Socket("motion", ANYMOLE_MOTION), Socket("renders", ANYMOLE_RENDERS),
              Int("stride", 2, min=1, max=30, tooltip="render every Nth frame")],
      outputs=[Out(IMAGE, "frames")])
class PreviewMotion:
    """The motion rendered in the front camera over the whole task (ground truth next to it when there is one)."""

    def run(self, task, motion, renders, stride):
        import torch

        frames = list(range(0, min(task.num_frames, motion.num_frames), stride))
        imgs = render_front(task.character, motion, renders, frames)
        if task.has_ground_truth:
            imgs = torch.cat([imgs, render_front(task.character, task.motion, renders, frames)], dim=2)
        return _comfy.with_ui(_comfy.preview_animation(imgs, fps=task.fps / stride, prefix="anymole_motion"), imgs)
