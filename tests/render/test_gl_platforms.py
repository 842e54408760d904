"""Both offscreen GL platforms render (EGL default, OSMesa fallback), each in a fresh process because
PyOpenGL fixes its platform at import."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
CODE = """
from anymole_core.render.gl import ensure_gl_platform
from anymole_core.formats import load_character
from anymole_core.samples import sample_path
from anymole_core.task import make_task
from anymole_core.render.renderset import render_multiview
c, m = load_character(sample_path("bird (bvh)"))
rs = render_multiview(make_task(c, m, 61, 30), "front", 20, (48, 72))
img = rs.images[0, 0]
print(ensure_gl_platform(), float(img.min()), float(img.max()), int(rs.masks[0, 0].sum()))
"""


@pytest.mark.gl
@pytest.mark.parametrize("platform", ["", "osmesa"])
def test_platform_renders(platform):
    env = {k: v for k, v in os.environ.items() if k != "PYOPENGL_PLATFORM"}
    if platform:
        env["PYOPENGL_PLATFORM"] = platform
    out = subprocess.run([sys.executable, "-c", CODE], capture_output=True, text=True,
                         env=env, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    plat, lo, hi, mask = out.stdout.split()
    assert plat == (platform or "egl")
    assert float(hi) > 0.95 and float(lo) < 0.7 and int(mask) > 20  # white background, a visible character
