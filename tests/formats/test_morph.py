"""A glTF whose only animation is morph targets is refused with a message, not read as a 1-joint rig."""

from __future__ import annotations

import pytest

from anymole_core.errors import FormatError
from anymole_core.formats import load_character
from tests.formats.morph_synth import morph_only_gltf


def test_morph_only_animation_is_a_clear_error(tmp_path):
    p = morph_only_gltf(tmp_path)
    with pytest.raises(FormatError, match="only animation is morph targets.*'Smile'.*armature"):
        load_character(p)


def test_morphs_beside_node_motion_still_load(tmp_path):
    ch, mo = load_character(morph_only_gltf(tmp_path, with_node_motion=True))
    assert list(ch.clips) == ["Smile"] and mo.num_frames == 61
