"""Reading back an estimator head file (what `estimator.train.save_head` writes; bench_estimator
saves heads with --save-head): the pack never reloads one, the tests check that a saved head is the
model it was saved from."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional, Union

from safetensors import safe_open

from anymole_core.errors import FormatError
from anymole_core.estimator.head import EstimatorConfig, JointEstimator
from anymole_core.estimator import backbones as bb
from anymole_core.estimator.head import BRANCH_NAMES
from anymole_core.estimator.train import _META_KIND


def config_from_dict(d: dict) -> EstimatorConfig:
    """The inverse of `EstimatorConfig.to_dict` (the JSON a head file stores)."""
    d = dict(d)
    for k in BRANCH_NAMES:
        if d.get(k) is not None:
            d[k] = bb.ViTConfig(**d[k])
    for k in ("render_hw", "backbone_hw", "head_channels", "depth_hidden", "cnn_channels"):
        d[k] = tuple(d[k])
    return EstimatorConfig(**d)


def read_head_config(path: Union[str, Path]) -> EstimatorConfig:
    """The EstimatorConfig stored in a head file (to rebuild the model before `load_head`)."""
    meta = _read_meta(Path(path))
    return config_from_dict(json.loads(meta["config"]))


def _read_meta(path: Path) -> dict:
    if not path.is_file():
        raise FormatError(path, "estimator head file not found")
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
    except Exception as e:  # noqa: BLE001
        raise FormatError(path, f"not a safetensors file: {e}") from e
    if meta.get("kind") != _META_KIND:
        raise FormatError(path, "not an AnyMoLe estimator head")
    return meta


def load_head(path: Union[str, Path], model: Optional[JointEstimator] = None,
              backbone_dir=None) -> JointEstimator:
    """Load a saved head into `model` (or into a new model built from the file's config; its backbones
    are then loaded from `backbone_dir`, or random-deterministic if None). Refuses a head trained on
    other backbone weights or another config. Returns the model in eval mode."""
    from safetensors.torch import load_file

    path = Path(path)
    meta = _read_meta(path)
    cfg = config_from_dict(json.loads(meta["config"]))
    if model is None:
        from anymole_core.estimator.head import build_estimator

        model = build_estimator(cfg, backbone_dir)
    elif model.cfg != cfg:
        raise FormatError(path, "head was saved for a different estimator config")
    if meta.get("backbone_fingerprint") != model.backbone_fingerprint():
        raise FormatError(path, "head was trained on different backbone weights")
    sd = load_file(str(path))
    want = model.head_state_dict()
    if set(sd) != set(want):
        raise FormatError(path, "head tensors do not match the estimator")
    model.load_state_dict({**model.state_dict(), **sd}, strict=True)
    return model.eval()
