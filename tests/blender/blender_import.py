"""Runs inside Blender's Python (the bpy module in .venv-blender): import files, report what Blender sees.

`python blender_import.py JOBS.json` where JOBS.json is a list of {"path", "out", "fps" ({clip name:
the pack's rate}, used for glTF, whose key times Blender places at its own scene rate)}. For each file it writes an
.npz with the armatures and bones Blender made and, per action, the world positions of every bone
head at each of the pack's frames, in the pack's frame (Y up): Blender's (x, y, z) is (x, -z, y) there.
"""

import json
import sys

import bpy
import numpy as np


def _import(path: str) -> None:
    low = path.lower()
    if low.endswith(".fbx"):
        bpy.ops.import_scene.fbx(filepath=path)
    elif low.endswith((".glb", ".gltf")):
        bpy.ops.import_scene.gltf(filepath=path)
    elif low.endswith(".bvh"):
        bpy.ops.import_anim.bvh(filepath=path, update_scene_fps=True, update_scene_duration=True)
    else:
        raise ValueError(path)


def _assign(arm, action) -> None:
    ad = arm.animation_data or arm.animation_data_create()
    for track in list(ad.nla_tracks):  # only the action under test moves the armature
        track.mute = True
    ad.action = action
    if getattr(ad, "action_slot", None) is None and getattr(action, "slots", None):
        ad.action_slot = action.slots[0]


def run(job: dict) -> None:
    bpy.ops.wm.read_factory_settings(use_empty=True)
    path = job["path"]
    _import(path)
    scene = bpy.context.scene
    arms = [o for o in bpy.data.objects if o.type == "ARMATURE"]
    for o in [o for o in bpy.data.objects if o.type != "ARMATURE"]:
        bpy.data.objects.remove(o, do_unlink=True)  # meshes only slow frame changes down
    out = {"armatures": np.array(len(arms))}
    scene_fps = scene.render.fps / scene.render.fps_base
    out["scene_fps"] = np.array(scene_fps)
    if arms:
        arm = arms[0]
        names = [b.name for b in arm.data.bones]
        out["names"] = np.array(names, dtype=str)
        actions = [a for a in bpy.data.actions]
        out["actions"] = np.array([a.name for a in actions], dtype=str)
        out["ranges"] = np.array([tuple(a.frame_range) for a in actions], np.float64).reshape(-1, 2)
        is_gltf = path.lower().endswith((".glb", ".gltf"))
        for ai, act in enumerate(actions):
            _assign(arm, act)
            f0, f1 = act.frame_range
            if is_gltf:  # key times t land on frame f0 + t * scene_fps
                rates = job["fps"]
                step = scene_fps / float(rates.get(act.name, next(iter(rates.values()))))
                n = int(round((f1 - f0) / step)) + 1
                frames = [f0 + k * step for k in range(n)]
            else:  # FBX and BVH keys are whole frames (the scene takes the file's rate)
                frames = [f0 + k for k in range(int(round(f1 - f0)) + 1)]
            pos = np.zeros((len(frames), len(names), 3))
            for k, f in enumerate(frames):
                whole = int(np.floor(f + 1e-6))
                scene.frame_set(whole, subframe=max(f - whole, 0.0))
                mw = arm.matrix_world
                for j, pb in enumerate(arm.pose.bones[n] for n in names):
                    h = mw @ pb.head
                    pos[k, j] = (h.x, h.z, -h.y)
            out[f"pos{ai}"] = pos
    np.savez(job["out"], **out)


if __name__ == "__main__":
    with open(sys.argv[1]) as fh:
        jobs = json.load(fh)
    for job in jobs:
        run(job)
    sys.stdout.flush()
