"""Per-part colours for plain meshes: only plain meshes change, left and right differ, blends follow skinning."""

from __future__ import annotations

import numpy as np
import pytest

from anymole_core.formats.part_colours import colour_parts, is_plain, part_vertex_colours
from anymole_core.rig.skeleton import Character, SkinnedMesh, Skeleton


def _character(vertex_colors=None, texture=None):
    sk = Skeleton(names=("Root", "Leg.L", "Leg.R"), parents=np.array([-1, 0, 0]),
                  offsets=np.array([[0, 0, 0], [1.0, 0, 0], [-1.0, 0, 0]]))
    v = np.array([[0, 0, 0], [1, 0, 0], [-1, 0, 0], [0.5, 0, 0]], float)
    j = np.array([[0, 0], [1, 0], [2, 0], [0, 1]])
    w = np.array([[1, 0], [1, 0], [1, 0], [0.5, 0.5]], float)
    mesh = SkinnedMesh(vertices=v, faces=np.array([[0, 1, 2], [0, 3, 1]]), joints=j, weights=w,
                       inverse_bind=np.tile(np.eye(4), (3, 1, 1)), vertex_colors=vertex_colors, texture=texture,
                       uvs=None if texture is None else np.zeros((4, 2)))
    return Character(skeleton=sk, meshes=(mesh,), name="t")


def test_plain_meshes_get_part_colours_left_and_right_differ():
    ch = _character()
    assert is_plain(ch.meshes[0])
    out = colour_parts(ch, "auto")
    vc = out.meshes[0].vertex_colors
    assert vc.shape == (4, 3) and np.isfinite(vc).all() and vc.min() >= 0 and vc.max() <= 1
    left, right = vc[1], vc[2]
    assert left[0] > left[2] and right[2] > right[0]  # left in reds, right in blues
    assert np.allclose(vc[3], 0.5 * (vc[0] + vc[1]))  # blended by the skinning weights
    assert not is_plain(out.meshes[0])
    assert ch.meshes[0].vertex_colors is None  # the input is untouched


def test_coloured_or_textured_meshes_are_kept_unless_forced():
    painted = _character(vertex_colors=np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1]], float))
    assert colour_parts(painted, "auto") is painted
    textured = _character(texture=np.zeros((2, 2, 3), np.uint8))
    assert colour_parts(textured, "auto") is textured
    forced = colour_parts(textured, "on").meshes[0]
    assert forced.texture is None and forced.vertex_colors.shape == (4, 3)
    assert colour_parts(_character(), "off").meshes[0].vertex_colors is None
    # a constant vertex colour counts as plain
    assert is_plain(_character(vertex_colors=np.full((4, 3), 0.7)).meshes[0])


def test_unknown_mode_is_an_error():
    with pytest.raises(ValueError, match="part colours"):
        colour_parts(_character(), "rainbow")


def test_part_vertex_colours_shape():
    ch = _character()
    jc = np.eye(3)
    assert np.allclose(part_vertex_colours(ch.meshes[0], jc)[3], [0.5, 0.5, 0.0])
