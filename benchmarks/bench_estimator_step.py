"""CPU seconds per step of `train_estimator` on random frames of the oracle workflow's shapes (bird:
16 joints, 128x192, preset 'cpu', batch 32), one thread (a figure the machine's other load inflates
little), with or without `backbone_once` and crops. To compare two code revisions, run it with
PYTHONPATH pointing at the other revision's anymole_core (e.g. `git archive REV anymole_core | tar -x
-C /tmp/old`), by path rather than with -m (which puts this checkout first). Prints one JSON line.

    python benchmarks/bench_estimator_step.py after 8 0 1     # label, steps, backbone_once, crops
"""
import sys, time, json
import torch
from anymole_core.estimator.head import EstimatorConfig, build_estimator
from anymole_core.estimator import train as T
from anymole_core.estimator.settings import ESTIMATOR_PRESETS, EstimatorSettings
from anymole_core.settings import resolve, apply
torch.set_num_threads(1); torch.set_flush_denormal(True)
label, steps, once, crops = sys.argv[1], int(sys.argv[2]), sys.argv[3] == "1", sys.argv[4] == "1"
torch.manual_seed(0)
cfg = EstimatorConfig.tiny(16, (128, 192)); m = build_estimator(cfg)
img = torch.rand(96, 128, 192, 3); t = torch.rand(96, 16, 3) * 100; t[..., 2] = torch.rand(96, 16)
boxes = torch.tensor([[96.0, 64.0, 120.0, 80.0]]).repeat(96, 1) if crops else None
s = resolve(EstimatorSettings, ESTIMATOR_PRESETS, "cpu")
kw = dict(steps=steps, batch=32)
if once:
    kw["backbone_once"] = True
s = apply(s, kw)
tc = 0.0
if once:  # the one-time feature pass, measured alone and taken out of the per-step figure
    views = img if boxes is None else T._crops(img, T.base_boxes(boxes, s), (128, 192))
    c0 = time.process_time(); T._feature_cache(m, views, "cpu", None); tc = time.process_time() - c0
t0 = time.process_time()
_, c = T.train_estimator(m, img, t, settings=s, boxes=boxes)
print(json.dumps({"variant": label, "crops": crops, "cpu_s_per_step": round((time.process_time() - t0 - tc) / steps, 3),
                  "one_time_cpu_s_per_image": round(tc / len(img), 4)}))
