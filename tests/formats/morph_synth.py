"""A glTF whose only animation is morph-target weights (a blend-shape face, no skin, no node motion)."""

from __future__ import annotations

import base64
import json
import struct
from pathlib import Path


def morph_only_gltf(folder: Path, name: str = "morph.gltf", with_node_motion: bool = False) -> Path:
    pos = [0, 0, 0, 1, 0, 0, 0, 1, 0]
    target = [0, 0, 0, 0, 0, 0, 0, 0.5, 0]
    times = [0.0, 1.0, 2.0]
    weights = [0.0, 1.0, 0.0]
    trans = [0, 0, 0, 1, 0, 0, 0, 0, 0]
    blob = struct.pack("<9f", *pos) + struct.pack("<9f", *target) + struct.pack("<3f", *times) + \
        struct.pack("<3f", *weights) + struct.pack("<9f", *trans)
    views = [{"buffer": 0, "byteOffset": o, "byteLength": n} for o, n in ((0, 36), (36, 36), (72, 12), (84, 12), (96, 36))]
    acc = [{"bufferView": 0, "componentType": 5126, "count": 3, "type": "VEC3", "min": [0, 0, 0], "max": [1, 1, 0]},
           {"bufferView": 1, "componentType": 5126, "count": 3, "type": "VEC3", "min": [0, 0, 0], "max": [0, 0.5, 0]},
           {"bufferView": 2, "componentType": 5126, "count": 3, "type": "SCALAR", "min": [0], "max": [2]},
           {"bufferView": 3, "componentType": 5126, "count": 3, "type": "SCALAR"},
           {"bufferView": 4, "componentType": 5126, "count": 3, "type": "VEC3"}]
    channels = [{"sampler": 0, "target": {"node": 0, "path": "weights"}}]
    samplers = [{"input": 2, "output": 3, "interpolation": "LINEAR"}]
    if with_node_motion:
        channels.append({"sampler": 1, "target": {"node": 0, "path": "translation"}})
        samplers.append({"input": 2, "output": 4, "interpolation": "LINEAR"})
    doc = {"asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0]}],
           "nodes": [{"name": "Face", "mesh": 0}],
           "meshes": [{"primitives": [{"attributes": {"POSITION": 0}, "targets": [{"POSITION": 1}]}], "weights": [0.0]}],
           "buffers": [{"byteLength": len(blob),
                        "uri": "data:application/octet-stream;base64," + base64.b64encode(blob).decode()}],
           "bufferViews": views, "accessors": acc,
           "animations": [{"name": "Smile", "channels": channels, "samplers": samplers}]}
    p = folder / name
    p.write_text(json.dumps(doc))
    return p
