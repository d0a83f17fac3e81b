"""Headless OpenGL platform selection (render.gl).

Each case runs in a fresh interpreter: OpenGL's platform is fixed at import, so only a new
process shows what a worker would see.
"""

import json
import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def run_py(code, **env_changes):
    env = dict(os.environ)
    env.pop("PYOPENGL_PLATFORM", None)
    for k, v in env_changes.items():
        if v is None:
            env.pop(k, None)
        else:
            env[k] = v
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=120)
    return proc


REPORT = """
import json, os
import render.gl as gl
probes = []
_probe = gl.probe_platform
def counting_probe(name):
    probes.append(name)
    return _probe(name)
gl.probe_platform = counting_probe
p = gl.setup_headless_gl()
first = len(probes)
q = gl.setup_headless_gl()
again = len(probes) - first
print(json.dumps(dict(name=p.name, source=p.source, renderer=p.renderer, env=os.environ.get(
    "PYOPENGL_PLATFORM"), cached=p is q, first=first, again=again)))
"""


def test_auto_selection_probes_once_and_exports():
    proc = run_py(REPORT)
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["name"] in ("egl", "osmesa")
    assert out["source"] == "probe" and out["renderer"]
    assert out["env"] == out["name"]  # exported for worker processes
    assert out["cached"] and out["again"] == 0  # answered from the cache, no second probe
    assert 1 <= out["first"] <= 2


def test_selected_platform_renders():
    code = """
import numpy as np, trimesh
from render.gl import setup_headless_gl
name = setup_headless_gl().name
from render.camera import Camera, look_at
from render.rgb import RGBRenderer
with RGBRenderer() as r:
    res = r.render(trimesh.creation.icosphere(2), Camera.perspective(32, 32, 0.8, look_at([0, 0, 3.0])))
    print(name, r.platform, int((res.mask > 0).sum()), int((res.depth > 0).sum()))
"""
    proc = run_py(code)
    assert proc.returncode == 0, proc.stderr
    name, used, cov, hits = proc.stdout.split()
    assert name == used
    assert int(cov) > 100 and int(hits) > 100


def test_user_choice_is_respected():
    proc = run_py(REPORT, PYOPENGL_PLATFORM="osmesa")
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["name"] == "osmesa" and out["source"] == "user" and out["env"] == "osmesa"
    assert out["first"] == 0  # the user's choice is not probed


def test_opengl_imported_first_is_an_error():
    code = """
import OpenGL.GL
from render.gl import setup_headless_gl
try:
    setup_headless_gl()
except RuntimeError as e:
    print("ERR", e)
"""
    proc = run_py(code)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith("ERR") and "before OpenGL" in proc.stdout


def test_nothing_works_gives_one_install_hint():
    # an EGL device index that does not exist makes the EGL probe fail on any machine
    code = """
from render.gl import setup_headless_gl
try:
    setup_headless_gl(candidates=("egl",))
except RuntimeError as e:
    print("ERR", e)
"""
    proc = run_py(code, EGL_DEVICE_ID="97")
    assert proc.returncode == 0, proc.stderr
    msg = proc.stdout
    assert msg.startswith("ERR") and "no headless OpenGL platform works" in msg
    assert "egl:" in msg and "libegl1 libegl-mesa0 libgl1-mesa-dri" in msg
    assert "libosmesa6" in msg and "PyOpenGL>=3.1.10" in msg


def test_osmesa_needs_new_pyopengl():
    from render import gl

    ok, reason = gl._library_present("osmesa")
    ver = gl._pyopengl_version()
    if ver is not None and ver < gl.OSMESA_MIN_PYOPENGL:
        assert not ok and ("PyOpenGL" in reason or "libOSMesa" in reason)
    with pytest.raises(ValueError, match="cannot probe"):
        gl.probe_platform("glx")


def test_rendering_then_importing_timm_does_not_crash(tmp_path):
    """triton (pulled in by timm) segfaults when first imported after an EGL context exists;
    setup_headless_gl() pre-imports it so a process can render, then train or predict."""
    pytest.importorskip("timm")
    script = tmp_path / "render_then_timm.py"
    script.write_text(
        "import trimesh\n"
        "from render import Camera, look_at\n"
        "from render.renderers import render_rgb\n"
        "cam = Camera.perspective(24, 24, 1.0, look_at((0, 0, 3)))\n"
        "res = render_rgb(trimesh.creation.box(), cam)\n"
        "assert res.mask.max() > 0\n"
        "import timm\n"
        "print('ok')\n")
    env = {k: v for k, v in os.environ.items() if k != "PYOPENGL_PLATFORM"}
    proc = subprocess.run([sys.executable, str(script)], capture_output=True, text=True,
                          cwd=ROOT, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.strip().endswith("ok")
