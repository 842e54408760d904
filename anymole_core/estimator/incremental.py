"""Incremental re-runs of the scene estimator: after an edit of the task, continue from the previous head.

An artist moves a keyframe, adds or removes one, or changes the context, and runs again. Most of the
estimator's training set (the known frames' renders and the synthetic poses drawn from them) is the
same, so the head trained before is a far better start than random weights. The rules:

- **Lineage.** Runs whose estimators may continue one another: the same code (the estimator stage's
  digest), character (skeleton, meshes), source motion, render settings (views, elevation, size,
  light, floor), estimator config, settings (but `incremental`) and backbones; they differ only in
  the task. The cameras are not part of it: they are framed from the known frames, so an edit moves
  them a little, and the continued training re-learns every image under the new cameras.
- **Parent.** The most recent estimator entry of the lineage. An index beside the cache
  (`<cache>/index/estimator/<lineage>.json`, written atomically) records its key, and nothing else: the
  head and the digests of the poses it was trained on are read from the parent's own cache entry,
  verified like every entry (checksum, manifest, the head's tensor names, shapes and dtypes). A
  missing, unreadable, corrupt or foreign parent means a fresh training, never an error.
- **Key.** A continued head is cached under the fresh key's inputs plus the parent's key; the parent's
  key names its own parent in turn, and every stage key holds the code digest, so a key never serves a
  head of other code or another history. A fresh entry for the same inputs, when one exists, is
  served first (a full training is never worse than a continued one).
- **Steps.** The changed fraction f of the training set: the weight (keyframes count
  `keyframe_weight`) of the training poses that are not among the parent's, over the total weight,
  poses compared by their exact joint rotations and translations (pixels are not compared: a camera
  re-framed by the edit changes every pixel a little, not what there is to learn). The continued run
  takes at most ceil(f x steps) steps (at least one, unless its parent is at the target already:
  Stop): the last ones of the settings' one-cycle
  schedule, at the rates a fresh training has there (no warm-up and no second peak for a head that is
  already trained), and the head keeps the depth normalisation it was trained under (set anew from the
  edited targets, it would shift every depth the head reads at once, which those low rates undo only
  slowly). A moved keyframe changes its own pose, the synthetic blends that use it and the poses carried
  onto its two gaps; an added or removed known frame redraws every synthetic pose (they
  are drawn by position among the known frames), so f is then near 1 and the run is nearly a fresh one.
- **Stop.** Every run of a lineage reads its final head on a held-out set of its own task
  (`heldout_count` poses per view, drawn like the synthetic training poses with another seed, never
  trained on: estimator/heldout.py; the error counts depth as the lifting reads it, since a head can
  be right in 2D and off in depth), and records the lineage's target: the error the fresh run at
  the lineage's root reached on its set, handed down unchanged, so a chain of edits cannot drift. A
  continued run reads its held-out set before its first step and every `check_every` steps, and stops at
  the first reading at or below the target: it is then as good on the edited task as the fresh run was on
  its own. A parent's head that reads the edited task at the target already trains no step (a small edit:
  the tail's first steps would raise the error before bringing it back); the head of the best reading is
  kept, the parent's included. The
  held-out poses are drawn by position among the known frames, like the training poses, so those an
  edit did not touch are the same poses in both sets, and the comparison is mostly one of the
  changed poses. With `heldout_poses` set, its patience rule applies as well.

What else an edit redoes. Render Multi-View keeps the earlier run's cameras, floor and light while they
still frame the edited task (render/kept_scene.py), so the unchanged known frames render as before (and
are not drawn again). The
synthetic poses the parent rendered too are not rendered again in the views the edit left the same to a
quarter of a pixel (estimator/pose_renders.py). A continued head
differs from its parent, so every reading of every gap changes, and the mimic's measured weighting reads
the estimator's error on all the known frames of the video: Motion Mimic re-lifts every gap with the new
head (about 2 % of an oracle run) rather than reuse an earlier gap's result read by another head. The
oracle video is re-rendered (renders of the true motion, cheaper than a cache round trip). ICAdapt trains on
the context renders, which a kept scene leaves as they were, so it comes from the cache. The coarse and
fine videos are kept per window (video/generate.py: each window draws from its own generator), so only
the windows whose inputs the edit changed are sampled: the coarse windows from the moved keyframe's on (each
injects what the earlier ones generated), and the fine windows of the gaps whose ends or guidance changed.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
from dataclasses import asdict, dataclass
from typing import Any, Mapping, Optional

import numpy as np

from ..cache import StageCache, hash_inputs
from ..fileio import WRITE_ERRORS, atomic_write_bytes, confined
from ..stages import ESTIMATOR

log = logging.getLogger("anymole.estimator")

INDEX_FOLDER = "index"
UNKEYED = ("incremental",)  # settings that choose how a head is reached, not what it is


def keyed_settings(settings) -> dict:
    """The settings as they enter the estimator's keys: every field but the ones in UNKEYED."""
    return {k: v for k, v in asdict(settings).items() if k not in UNKEYED}


def lineage_key(task, renders, cfg: dict, settings, fingerprint: str) -> Optional[str]:
    """The lineage of an estimator run (module docstring), or None when the task carries no character
    and motion to name one by (then there is nothing to continue from)."""
    ch, motion = getattr(task, "character", None), getattr(task, "motion", None)
    if ch is None or motion is None or not hasattr(renders, "azimuths"):
        return None
    return hash_inputs("estimator lineage", ESTIMATOR.version, ch.skeleton, tuple(ch.meshes), bool(ch.objects),
                       np.asarray(motion.rotations), np.asarray(motion.translations), float(motion.fps),
                       tuple(renders.view_names), tuple(renders.azimuths), float(renders.elevation_deg),
                       (int(renders.height), int(renders.width)), renders.lighting, renders.floor is not None,
                       cfg, keyed_settings(settings), fingerprint)


def pose_digests(rotations: np.ndarray, translations: np.ndarray, weights: np.ndarray) -> list[str]:
    """A short digest per training pose: its exact rotations [N,J,4], translations [N,J,3] and weight."""
    rot = np.ascontiguousarray(rotations, np.float64)
    tr = np.ascontiguousarray(translations, np.float64)
    w = np.asarray(weights, np.float64)
    out = []
    for i in range(len(rot)):
        h = hashlib.blake2b(digest_size=8)
        h.update(rot[i].tobytes())
        h.update(tr[i].tobytes())
        h.update(w[i].tobytes())
        out.append(h.hexdigest())
    return out


def changed_fraction(digests: list[str], weights: np.ndarray, parent: list[str]) -> float:
    """The weight of the poses in `digests` not among `parent`'s, over the total weight."""
    known = set(parent)
    w = np.asarray(weights, np.float64)
    new = np.array([d not in known for d in digests])
    total = float(w.sum())
    return float(w[new].sum() / total) if total > 0 else 1.0


def steps_needed(fraction: float, steps: int) -> int:
    """The continued run's steps: the changed fraction of the schedule, at least one, at most all."""
    return int(min(max(math.ceil(fraction * steps - 1e-9), 1), steps))


REFERENCE_POSES = 32  # held-out poses per view read by a lineage's runs when `heldout_poses` is 0: 96 in the 3
# training views, about a quarter of them changed by a moved keyframe, so the target is compared on ~20-25 poses


def heldout_count(settings, lineage: bool) -> int:
    """Held-out poses per view a run renders: the settings' (early stopping), else REFERENCE_POSES for a
    run of a lineage (its reading and target), else none."""
    return settings.heldout_poses if settings.heldout_poses > 0 else (REFERENCE_POSES if lineage else 0)


@dataclass(frozen=True)
class Parent:
    """A verified estimator entry of the lineage: its key, head tensors and metadata."""

    key: str
    tensors: dict
    meta: dict

    @property
    def digests(self) -> Optional[list]:
        d = self.meta.get("pose_digests")
        return d if isinstance(d, list) and all(isinstance(x, str) for x in d) else None

    @property
    def target(self) -> Optional[float]:
        """The lineage's held-out error target (px) the parent recorded, or None (then a continued run
        trains all its steps)."""
        t = self.meta.get("target_px")
        return float(t) if isinstance(t, (int, float)) and math.isfinite(t) and t > 0 else None


def _index_path(cache: StageCache, lineage: str):
    return confined(cache.root, f"{INDEX_FOLDER}/{ESTIMATOR.name}/{lineage}.json", "estimator index",
                    "the stage cache folder")


def indexed_key(cache: Optional[StageCache], lineage: Optional[str]) -> Optional[str]:
    """The key the lineage's index names, or None (no index, or an unreadable or foreign one)."""
    if cache is None or lineage is None:
        return None
    path = _index_path(cache, lineage)
    try:
        record = json.loads(path.read_text(encoding="utf-8"))
        key = record["key"] if record.get("lineage") == lineage else None
    except (OSError, ValueError, TypeError, KeyError, AttributeError):
        return None
    return key if isinstance(key, str) and key.isalnum() else None


def latest(cache: Optional[StageCache], lineage: Optional[str], expect: Mapping[str, Any]) -> Optional[Parent]:
    """The lineage's most recent entry, verified, or None (no index, no entry, or a bad one)."""
    key = indexed_key(cache, lineage)
    if key is None:
        return None
    path = _index_path(cache, lineage)
    hit = cache.load(ESTIMATOR.name, key, expect)
    if hit is None:
        log.warning("estimator index %s names %s, which is missing or corrupt: training afresh", path, key)
        return None
    return Parent(key, hit[0], hit[1])


def record(cache: Optional[StageCache], lineage: Optional[str], key: str) -> None:
    """Make `key` the lineage's most recent entry (an atomic replace of the index record). Best effort: an
    index the cache folder cannot take costs the next edit its parent (a fresh training), not this run its head."""
    if cache is None or lineage is None:
        return
    data = json.dumps({"lineage": lineage, "key": key}).encode()
    try:
        atomic_write_bytes(_index_path(cache, lineage), data, overwrite=True)
    except WRITE_ERRORS as e:
        log.warning("could not record the estimator's lineage in %s (%s): the next edit trains afresh", cache.root, e)
