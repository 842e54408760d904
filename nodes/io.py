"""Loading characters and saving motions (BVH + GLB into the output folder, never overwriting)."""

from __future__ import annotations

from . import _comfy
from ._base import (ANYMOLE_CHARACTER, ANYMOLE_MOTION, STRING, Bool, Combo, Float, Out, Socket, String, node)

FILE_CHOICE = "(file path below)"


def _sample_choices() -> list[str]:
    from anymole_core.samples import sample_names

    return sample_names() + [FILE_CHOICE]


@node(category="AnyMoLe/io", display="Load Character (AnyMoLe)",
      inputs=[Combo("sample", _sample_choices, default="fox (glb, quadruped)",
                    tooltip="a bundled sample, or the file path below"),
              String("path", "", tooltip="a .glb, .gltf, .bvh or .fbx file (used when sample is the file-path choice "
                                         "or when filled in)"),
              String("clip", "", tooltip="animation clip name (glTF animation, FBX take/stack); empty = the first clip "
                                         "(Fox: Survey, Walk, Run)"),
              Float("fps", 30.0, min=1.0, max=240.0, step=1.0, tooltip="frame rate the motion is resampled to")],
      outputs=[Out(ANYMOLE_CHARACTER, "character"), Out(ANYMOLE_MOTION, "motion"),
               Out(STRING, "info", "the character and its clip in one line of text (joints, meshes, frames, clips)")])
class LoadCharacter:
    """A rigged character and one of its motions from a glTF/GLB/BVH/FBX file or a bundled sample."""

    def run(self, sample, path, clip, fps):
        from anymole_core.formats import load_character
        from anymole_core.samples import GENERATED, sample_path

        path = (path or "").strip()
        if path or sample == FILE_CHOICE:
            if not path:
                from anymole_core.errors import AnymoleError

                raise AnymoleError("choose a bundled sample or give a file path (.glb, .gltf, .bvh, .fbx)")
            character, motion = load_character(path, clip=clip or None, fps=fps)
        elif sample in GENERATED:
            from anymole_core.rig.resample import resample_motion
            from anymole_core.samples.two_balls import make_two_balls

            character, motion = make_two_balls()
            if abs(motion.fps - fps) > 1e-9:
                motion = resample_motion(motion, fps)
        else:
            character, motion = load_character(sample_path(sample), clip=clip or None, fps=fps)
        sk = character.skeleton
        info = (f"{character.name or sample}: {sk.num_joints} joints, {len(sk.roots)} root(s), "
                f"{len(character.meshes)} mesh(es), clip '{motion.name}' {motion.num_frames} frames at "
                f"{motion.fps:g} fps ({motion.duration:.2f} s); clips: {', '.join(character.clips) or '-'}")
        return _comfy.with_ui(_comfy.text_ui(info), character, motion, info)


def inbetween_clip_name(character, motion) -> str:
    """The GLB clip name of a saved motion: a clip the character came with keeps its own name; an
    in-between is named after its source clip with `_inbetween` ('Walk[mimic]' -> 'Walk_inbetween')."""
    if any(m is motion for m in character.clips.values()):
        return motion.name or "clip"
    base = (motion.name or "").split("[")[0].strip() or "motion"
    return f"{base}_inbetween"


@node(category="AnyMoLe/io", display="Save Motion (AnyMoLe)", output_node=True,
      inputs=[Socket("character", ANYMOLE_CHARACTER), Socket("motion", ANYMOLE_MOTION),
              String("filename_prefix", "anymole/motion", tooltip="file name start in the output folder (a '/' makes "
                     "a subfolder); a number is added, nothing is overwritten"),
              Combo("formats", ["bvh+glb", "glb", "bvh"], default="bvh+glb",
                    tooltip="BVH (skeleton and motion), GLB (the character with the motion as a clip), or both"),
              Bool("keep_clips", True, optional=True, tooltip="GLB: keep every clip the character came with beside the "
                                                              "new one (e.g. Walk_inbetween); off: only the new clip")],
      outputs=[Out(STRING, "glb_path", "GLB path relative to the output folder (connect to Preview 3D - Animation)"),
               Out(STRING, "bvh_path", "BVH path relative to the output folder")])
class SaveMotion:
    """Write the motion as BVH and/or GLB (character, its own clips and the motion as a clip) with numbered
    names; never overwrites."""

    @classmethod
    def VALIDATE_INPUTS(cls, filename_prefix):
        """The prefix is checked before anything runs: inside the output folder, no NUL, names not too long."""
        return _comfy.prefix_problem(filename_prefix) or True

    def run(self, character, motion, filename_prefix, formats, keep_clips=True):
        from anymole_core.formats import encode_motion
        from anymole_core.graph.outputs import write_numbered_files

        exts = {"bvh+glb": [".bvh", ".glb"], "glb": [".glb"], "bvh": [".bvh"]}[formats]
        clip = inbetween_clip_name(character, motion)
        files = {ext: encode_motion(f"{filename_prefix}{ext}", character, motion, clip_name=clip,
                                    keep_clips=bool(keep_clips)) for ext in exts}
        paths = write_numbered_files(_comfy.output_dir(), filename_prefix, files)
        written = {ext: _comfy.output_relpath(p) for ext, p in zip(exts, paths)}
        lines = [f"saved {v}" for v in written.values()]
        if ".glb" in written:
            kept = [n for n in character.clips if keep_clips and character.clips[n] is not motion]
            lines.append(f"GLB clips: {', '.join(kept + [clip])}")
        return _comfy.with_ui(_comfy.text_ui(*lines), written.get(".glb", ""), written.get(".bvh", ""))
