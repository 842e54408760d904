"""The full-size weight writer (benchmarks/full_weights.py): its files' keys, shapes and dtypes equal
the published checkpoints' manifests (from the same code path that writes them, without writing GBs),
and tiny stand-ins written by it load strictly, both DynamiCrafter layouts to the same model."""

import json
import zipfile
from collections import OrderedDict

import pytest
import torch

from anymole_core.estimator import backbones as bb
from anymole_core.video.network.config import VideoModelConfig
from anymole_core.video.sampling.schedule import BUFFER_NAMES
from anymole_core.video.network.weights import TensorSource, load_video_model
from benchmarks import full_weights as fw


def _manifest(shared_dir, name):
    return json.loads((shared_dir / "fixtures" / name).read_text())


def _rows(spec):
    return [(e.key, list(e.shape), str(e.dtype).replace("torch.", "")) for e in spec.entries]


def test_ckpt_layout_equals_the_manifest(shared_dir):
    man = _manifest(shared_dir, "dynamicrafter/keys_512_interp.json")
    spec = fw.ckpt_layout(VideoModelConfig.full())
    assert spec.wrap == "state_dict" and spec.fmt == "torch"
    assert _rows(spec) == [(e["key"], e["shape"], e["dtype"]) for e in man["entries"]]  # order included
    assert spec.nbytes == man["fp32_bytes"]


def test_pruned_layout_is_the_manifest_without_clip_and_buffers(shared_dir):
    man = _manifest(shared_dir, "dynamicrafter/keys_512_interp.json")
    spec = fw.pruned_layout(VideoModelConfig.full())
    keep = [e for e in man["entries"] if e["group"] not in ("cond_stage_model", "embedder", "buffer")]
    assert _rows(spec) == [(e["key"], e["shape"], "float16") for e in keep]
    assert len(spec.entries) == man["n_entries_without_clip_encoders"] - man["n_buffers"]


def test_clip_layouts_cover_the_manifest_encoders(shared_dir):
    man = _manifest(shared_dir, "dynamicrafter/keys_512_interp.json")
    numel = {e["key"]: torch.Size(e["shape"]).numel() for e in man["entries"]}
    vision = fw.clip_vision_layout(VideoModelConfig.full())
    assert all(e.key.startswith(("vision_model.", "visual_projection.")) for e in vision.entries)
    assert sum(torch.Size(e.shape).numel() for e in vision.entries) == sum(
        n for k, n in numel.items() if k.startswith("embedder.model.visual."))
    text = fw.clip_text_layout(VideoModelConfig.full())
    want = {k[len("cond_stage_model.model."):]: n for k, n in numel.items() if k.startswith("cond_stage_model.model.")}
    want.update({k[len("embedder.model."):]: n for k, n in numel.items() if k.startswith("embedder.model.visual.")})
    assert {e.key: torch.Size(e.shape).numel() for e in text.entries} == want


@pytest.mark.parametrize("cfg,path,manifest", [
    (bb.full_dinov2_vitb14_reg4(), fw.DINOV2, "backbones/keys_dinov2_vitb14_reg4.json"),
    (bb.full_fit3d_small_reg4(), fw.FIT3D, "backbones/keys_fit3d_dinov2_reg_small_fine.json"),
])
def test_backbone_layouts_equal_their_manifests(shared_dir, cfg, path, manifest):
    man = _manifest(shared_dir, manifest)
    spec = fw.backbone_layout(cfg, path)
    assert _rows(spec) == [(e["key"], e["shape"], e["dtype"]) for e in man["state_dict"]]
    assert sum(torch.Size(e.shape).numel() for e in spec.entries) == man["total_numel"]


@pytest.fixture(scope="module")
def tiny_files(tmp_path_factory):
    root = tmp_path_factory.mktemp("models")
    specs = fw.layouts(fw.LAYOUTS, VideoModelConfig.tiny(), (bb.tiny_dinov2(), bb.tiny_fit3d()), seed=3)
    fw.write_all(root, specs, log=lambda *_: None)
    return root, {s.path: s for s in specs}


def test_tiny_files_have_the_published_containers(tiny_files):
    root, specs = tiny_files
    ckpt = torch.load(root / fw.CKPT, weights_only=True, mmap=True)
    assert list(ckpt) == ["state_dict"] and isinstance(ckpt["state_dict"], OrderedDict)
    assert list(ckpt["state_dict"]) == [e.key for e in specs[fw.CKPT].entries]
    assert zipfile.is_zipfile(root / fw.CKPT)
    first = specs[fw.CKPT].entries[20]
    assert torch.equal(ckpt["state_dict"][first.key], first.make())  # the values went into the file
    text = torch.load(root / fw.CLIP_TEXT, weights_only=True)
    assert "token_embedding.weight" in text and "visual.conv1.weight" in text and "state_dict" not in text
    with open(root / fw.CLIP_VISION, "rb") as f:
        header = json.loads(f.read(int.from_bytes(f.read(8), "little")))
    assert "vision_model.encoder.layers.0.self_attn.q_proj.weight" in header
    assert header["vision_model.embeddings.patch_embedding.weight"]["dtype"] == "F32"


def test_both_video_layouts_load_strictly_to_the_same_model(tiny_files):
    root, _ = tiny_files
    cfg = VideoModelConfig.tiny()
    a = load_video_model(cfg, root / fw.CKPT, dtype=torch.float32)
    b = load_video_model(cfg, pruned_path=root / fw.PRUNED, clip_vision_path=root / fw.CLIP_VISION,
                         clip_text_path=root / fw.CLIP_TEXT, dtype=torch.float32)
    assert a.load_report.ok and b.load_report.ok and not a.load_report.filled
    sa, sb = a.state_dict(), b.state_dict()
    aliased = {f.split(" <- ")[0] for f in b.load_report.filled}  # unused text stubs of the image embedder
    assert len(aliased) == 6
    for k in sa:
        if k in aliased:
            continue
        from_pruned = not k.startswith(("cond_stage_model.", "embedder.")) and k not in BUFFER_NAMES
        tol = 1e-3 * sa[k].abs().max().item() if from_pruned else 0.0  # the pruned file is fp16
        assert (sa[k] - sb[k]).abs().max().item() <= tol, k
    # a model's tensors are its own memory, not views of the mapped checkpoint
    src = TensorSource(root / fw.CKPT)
    assert src.mapped
    mapped = {t.untyped_storage().data_ptr() for t in (src.get(k) for k in src.keys())}
    assert not any(t.untyped_storage().data_ptr() in mapped for t in sa.values())


def test_tiny_backbones_load(tiny_files):
    root, _ = tiny_files
    for cfg in (bb.tiny_dinov2(), bb.tiny_fit3d()):
        m = bb.load_backbone(root / "backbones", cfg)
        assert not any(p.requires_grad for p in m.parameters())
        assert all(p.dtype == torch.float32 and not p.is_meta for p in m.parameters())
        x = torch.randn(1, 3, 28, 42)
        assert torch.isfinite(m.patch_features(x)).all()
