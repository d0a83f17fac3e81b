"""Package layout rules of docs/design.md, checked on the source (no imports run):
layers import only downwards, no import circle in render/, one exception type for a wrong
argument type, one logger name."""

from __future__ import annotations

import ast
import pathlib
import re

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent


def _imports(package: str) -> dict:
    """{module: set of absolute module names it imports} for the files of a package."""
    root = ROOT
    out = {}
    for path in sorted((root / package).rglob("*.py")):
        mod = ".".join(path.relative_to(root).with_suffix("").parts).removesuffix(".__init__")
        names = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                names.update(a.name for a in node.names)
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    pkg = mod.split(".")[: len(mod.split(".")) - node.level + (path.name == "__init__.py")]
                    base = ".".join(pkg + ([base] if base else []))
                names.add(base)
                names.update(f"{base}.{a.name}" for a in node.names)
        out[mod] = names
    return out


@pytest.mark.parametrize("package,above", [("render", ("shards", "thickgen", "train_geometry")),
                                           ("shards", ("render", "thickgen", "train_geometry")),
                                           ("thickgen", ("train_geometry",))])
def test_layers_import_only_downwards(package, above):
    """render < shards < thickgen < train_geometry; shards needs no renderer either (the
    area average lives in shards.grid)."""
    bad = sorted(f"{m} imports {n}" for m, names in _imports(package).items() for n in names
                 if n.split(".")[0] in above)
    assert not bad, bad


def _assert_no_circle(mods: dict) -> None:
    """No import circle among ``mods`` ({module: imported names}); a submodule importing its
    own package (``from . import _geometry``) is no circle: the package is initialised first."""
    graph = {m: {n for n in names if n in mods and not m.startswith(n + ".")} - {m}
             for m, names in mods.items()}
    state = {}

    def visit(m, path):
        if state.get(m) == "open":
            raise AssertionError("import circle: " + " -> ".join(path[path.index(m):] + [m]))
        if state.get(m) != "done":
            state[m] = "open"
            for n in sorted(graph[m]):
                visit(n, path + [m])
            state[m] = "done"

    for m in sorted(graph):
        visit(m, [])


def test_render_has_no_import_circle():
    _assert_no_circle(_imports("render"))


PACKAGES = ("render", "shards", "thickgen", "train_geometry")


def test_no_import_circle_anywhere():
    """No module of the packages imports, directly or through others, one that imports it
    back -- also not through a function-local import."""
    mods = {}
    for package in PACKAGES:
        mods.update(_imports(package))
    _assert_no_circle(mods)


def _code_lines(node) -> int:
    """Lines of a function without its docstring."""
    n = node.end_lineno - node.lineno + 1
    first = node.body[0]
    if (isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant)
            and isinstance(first.value.value, str)):
        n -= first.end_lineno - first.lineno + 1
    return n


#: files excepted from the rule (none: every file of the packages is held to it)
NOT_YET_SPLIT: set = set()


def _long_functions(path: pathlib.Path, limit: int = 80) -> list:
    """``"path:line name lines"`` for each function (nested ones too) in ``path`` with more
    than ``limit`` lines of code."""
    return [f"{path.relative_to(ROOT)}:{node.lineno} {node.name} {_code_lines(node)}"
            for node in ast.walk(ast.parse(path.read_text()))
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef))
            and _code_lines(node) > limit]


@pytest.mark.parametrize("package", PACKAGES)
def test_no_function_over_80_lines(package):
    """Issue 13's aim: no function in the packages over ~80 lines (of code; the docstring
    left out), each named for its one job (files in ``NOT_YET_SPLIT`` excepted)."""
    long = [entry for path in sorted((ROOT / package).rglob("*.py"))
            if path.relative_to(ROOT).as_posix() not in NOT_YET_SPLIT
            for entry in _long_functions(path)]
    assert not long, long


def test_function_length_rule_can_fail():
    """The rule sees a long function: the counter on a 90-line function with a docstring."""
    body = "\n".join(f"    x{i} = {i}" for i in range(90))
    tree = ast.parse(f'def f():\n    """doc\n    more doc"""\n{body}\n')
    assert _code_lines(tree.body[0]) == 91
    assert all((ROOT / name).is_file() for name in NOT_YET_SPLIT)


@pytest.mark.parametrize("package", ["render", "shards", "thickgen", "train_geometry"])
def test_one_logger_name(package):
    """Every module that logs has ``log = logging.getLogger(__name__)`` (no ``_logger``,
    no root-logger calls)."""
    bad = []
    for path in sorted((ROOT / package).rglob("*.py")):
        text = path.read_text()
        for m in re.finditer(r"^.*getLogger\(.*$", text, re.M):
            if m.group(0).strip() != "log = logging.getLogger(__name__)":
                bad.append(f"{path.name}: {m.group(0).strip()}")
        if re.search(r"\blogging\.(debug|info|warning|error|exception)\(", text):
            bad.append(f"{path.name}: logs on the root logger")
        if re.search(r"\blog\.\w+\(", text) and "log = logging.getLogger(__name__)" not in text:
            bad.append(f"{path.name}: uses log without defining it")
    assert not bad, bad


def test_render_wrong_type_is_type_error():
    """render/: an argument of the wrong type raises TypeError (ValueError is for a right
    type with a bad value), in both RGB backends and the camera conversion."""
    import trimesh

    from render.camera import Camera, look_at
    from render.raycast_shading import RaycastRGBRenderer
    from render.rgb import RGBRenderer, pyrender_camera

    cam = Camera.perspective(8, 8, 1.0, look_at([0, 0, 3.0], [0, 0, 0]))
    box = trimesh.creation.box()
    for r in (RGBRenderer(), RaycastRGBRenderer()):
        with r:
            with pytest.raises(TypeError, match="Camera"):
                r.render(box, "camera")
            with pytest.raises(TypeError, match="SceneOptions"):
                r.render(box, cam, options={"ambient": 0.1})
            with pytest.raises(TypeError, match="trimesh"):
                r.render(42, cam)
    with pytest.raises(TypeError, match="Camera"):
        pyrender_camera(None)


def test_tracer_wrong_type_is_type_error():
    import trimesh

    from render.raycast import Tracer

    with pytest.raises(TypeError, match="Camera"):
        Tracer(trimesh.creation.box()).trace("camera")
    with pytest.raises(TypeError, match="trimesh.Trimesh"):
        Tracer("mesh")
