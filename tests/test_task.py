import numpy as np
import pytest

from anymole_core.errors import AnymoleError, TaskError
from anymole_core.rig.skeleton import Character, Motion, Skeleton
from anymole_core.task import loop_motion, make_task


def _char_motion(T, fps=30.0):
    sk = Skeleton(names=("root", "child"), parents=[-1, 0], offsets=[[0, 0, 0], [0, 1, 0]])
    tr = np.tile(sk.offsets, (T, 1, 1)).astype(np.float64)
    tr[:, 0, 0] = np.arange(T) * 0.1
    return Character(sk), Motion(np.tile([1.0, 0, 0, 0], (T, 2, 1)), tr, fps, "walk")


def test_defaults_are_the_papers():
    c, m = _char_motion(181)
    task = make_task(c, m)
    assert task.n_context == 61 and task.fps == 30.0
    assert task.keyframes == (90, 120, 150, 180)
    assert task.num_frames == 181
    assert task.known_frames.tolist() == list(range(61)) + [90, 120, 150, 180]
    gen = task.generated_frames
    assert len(gen) == 180 - 60 - 4 and gen[0] == 61 and gen[-1] == 179
    assert task.gaps() == [(60, 90), (90, 120), (120, 150), (150, 180)]
    assert np.allclose(task.frame_times([0, 30]), [0.0, 1.0])


def test_interval_options():
    c, m = _char_motion(181)
    assert make_task(c, m, n_context=31, keyframe_interval=15).keyframes == tuple(range(45, 181, 15))
    assert make_task(c, m, num_keyframes=2).keyframes == (90, 120)


def test_explicit_keyframes_and_adjacent():
    c, m = _char_motion(100)
    task = make_task(c, m, n_context=10, keyframes=[20, 21, 40])
    assert task.keyframes == (20, 21, 40)
    assert task.gaps() == [(9, 20), (21, 40)]
    assert 21 not in task.generated_frames and 20 not in task.generated_frames


def test_too_short_says_what_fits():
    c, m = _char_motion(67)  # e.g. the CMU walk at 30 fps
    with pytest.raises(TaskError) as e:
        make_task(c, m)
    msg = str(e.value)
    assert "91" in msg and "67" in msg and ("shorten" in msg or "loop" in msg)


def test_out_of_range_and_unsorted():
    c, m = _char_motion(100)
    with pytest.raises(TaskError, match="100"):
        make_task(c, m, n_context=10, keyframes=[20, 150])
    with pytest.raises(TaskError, match="increasing"):
        make_task(c, m, n_context=10, keyframes=[40, 20])
    with pytest.raises(TaskError, match="increasing"):
        make_task(c, m, n_context=10, keyframes=[20, 20])
    with pytest.raises(TaskError, match="after the context"):
        make_task(c, m, n_context=10, keyframes=[5, 20])
    with pytest.raises(TaskError, match="context"):
        make_task(c, m, n_context=1, keyframes=[5])
    with pytest.raises(TaskError, match="interval"):
        make_task(c, m, n_context=10, keyframe_interval=1)


def test_wrong_rig_is_rejected():
    c, m = _char_motion(100)
    bad = Motion(m.rotations[:, :1], m.translations[:, :1], 30.0)
    with pytest.raises(AnymoleError, match="joints"):
        make_task(c, bad, n_context=10, keyframes=[20])


def test_loop_extends_cyclic_clip():
    c, m = _char_motion(21)
    with pytest.raises(TaskError):
        make_task(c, m, n_context=10, keyframes=[30, 50])
    task = make_task(c, m, n_context=10, keyframes=[30, 50], loop=True)
    assert task.motion.num_frames == 51
    # The root keeps walking: displacement per frame stays 0.1 across the seams.
    x = task.motion.translations[:, 0, 0]
    np.testing.assert_allclose(np.diff(x), 0.1, atol=1e-12)
    np.testing.assert_array_equal(task.motion.translations[:, 1], np.tile([0, 1.0, 0], (51, 1)))


def test_loop_motion_length_and_errors():
    _, m = _char_motion(5)
    assert loop_motion(m, 13).num_frames == 13
    with pytest.raises(TaskError):
        loop_motion(m.frames(slice(0, 1)), 5)


def test_messages_name_what_fits():
    c, m = _char_motion(100)
    with pytest.raises(TaskError, match=r"at most frame 99 \(these fit: \[20\]\)"):
        make_task(c, m, n_context=10, keyframes=[20, 150])
    c, m = _char_motion(67)
    with pytest.raises(TaskError, match="context of at most 37 frames"):
        make_task(c, m)


def test_task_character_gets_part_colours_only_when_plain():
    """The spider sample is an untextured white glTF: the task's character is painted by part, the loaded
    character is not; the textured Fox keeps its texture; "off" keeps the spider white."""
    from anymole_core.formats import load_character
    from anymole_core.samples import sample_path
    from anymole_core.task import make_task

    ch, motion = load_character(sample_path("spider (gltf, 8 legs)"))
    task = make_task(ch, motion, 11, 10, num_keyframes=1)
    assert ch.meshes[0].vertex_colors is None and task.character.meshes[0].vertex_colors is not None
    assert make_task(ch, motion, 11, 10, num_keyframes=1, part_colours="off").character is ch
    fox, fm = load_character(sample_path("fox (glb, quadruped)"), clip="Walk")
    assert make_task(fox, fm, 11, 10, num_keyframes=1).character.meshes[0].texture is not None


def test_huge_looped_task_is_refused_before_allocating():
    import time

    from anymole_core.limits import LimitExceeded
    from anymole_core.samples.two_balls import make_two_balls
    from anymole_core.task import make_task

    char, motion = make_two_balls()
    t0 = time.perf_counter()
    with pytest.raises(LimitExceeded, match="ANYMOLE_MAX_FRAMES"):
        make_task(char, motion, n_context=11, keyframes=[90, 10_000_000], loop=True)
    with pytest.raises(LimitExceeded, match="ANYMOLE_MAX_"):
        make_task(char, motion, n_context=11, keyframe_interval=10, num_keyframes=10 ** 12, loop=True)
    with pytest.raises(TaskError, match="at least 1"):
        make_task(char, motion, n_context=11, keyframe_interval=10, num_keyframes=-1)
    assert time.perf_counter() - t0 < 5
