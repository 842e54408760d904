"""The bundled samples (anymole_core/samples): every dropdown name that is a file resolves to one, a
wrong name says which names exist, and the generated scene is two balls that fall and bounce, the
bouncier one higher."""

import numpy as np
import pytest

from anymole_core.errors import AnymoleError
from anymole_core.samples import GENERATED, SAMPLE_FILES, sample_names, sample_path
from anymole_core.samples.two_balls import bounce, make_two_balls


def test_every_sample_file_name_resolves_to_its_file():
    assert sample_names() == list(SAMPLE_FILES) + list(GENERATED)
    for name, fname in SAMPLE_FILES.items():
        p = sample_path(name)
        assert p.is_file() and p.name == fname and sample_path(fname) == p


def test_a_wrong_name_lists_the_samples():
    with pytest.raises(AnymoleError, match="bird \\(bvh\\)"):
        sample_path("dragon")


def test_two_balls_fall_and_the_bouncier_one_bounces_higher():
    char, motion = make_two_balls(seconds=3.0, fps=30.0, radius=0.25)
    assert char.skeleton.names == ("ball_red", "ball_blue") and list(char.skeleton.parents) == [-1, -1]
    y = np.asarray(motion.translations)[:, :, 1]
    assert motion.num_frames == 91 and y[0].tolist() == [2.2, 2.2]
    assert y.min() >= 0.25 - 1e-12  # never below the floor (the centre a radius above it)
    later = slice(30, None)  # after the first landing (about 0.6 s)
    assert y[later, 0].max() > y[later, 1].max()  # restitution 0.9 against 0.75
    t = np.linspace(0.0, 3.0, 301)
    assert np.allclose(bounce(t, 2.2, 0.0, 0.25)[t > 0.7], 0.25)  # no bounce at all: it stays down
