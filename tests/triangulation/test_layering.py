"""Layering of handvis.triangulation: the array layer imports no camera / file code, no import loops,
the one camera dispatch gives the same answers for a rig, Cameras and projections, and the one
TOML reader behind read_toml and CameraRig.from_aniposelib_toml."""
from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pytest

import handvis.triangulation as T
from handvis.errors import CalibrationError, ShapeError
from handvis.triangulation import dlt, errors_stats, robust
from handvis.triangulation.calibration import read_toml
from handvis.triangulation.simulate import ring_rig

PKG = Path(T.__file__).parent
ARRAY_LAYER = ("dlt.py", "robust.py", "errors_stats.py")
ABOVE = ("cameras", "calibration", "calibration_formats", "readers", "datasets", "schemes", "study", "cli")


def _imports(path: Path) -> list[tuple[str, bool]]:
    """(absolute module name, inside a function) for every import of ``path``."""
    tree = ast.parse(path.read_text())
    rel = path.relative_to(PKG.parent.parent).with_suffix("").parts       # ("handvis", "triangulation", ...)
    package = rel[:-1] if rel[-1] != "__init__" else rel
    out = []

    def visit(node: ast.AST, in_func: bool) -> None:
        for child in ast.iter_child_nodes(node):
            inner = in_func or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef))
            if isinstance(child, ast.Import):
                out.extend((a.name, in_func) for a in child.names)
            elif isinstance(child, ast.ImportFrom):
                base = child.module or ""
                if child.level:
                    base = ".".join(package[:len(package) - child.level + 1] + ((base,) if base else ()))
                # `from pkg import module` imports the module; `from module import name` the module
                subs = [f"{base}.{a.name}" for a in child.names if _is_module(f"{base}.{a.name}")]
                out.extend((m, in_func) for m in (subs or [base]))
            visit(child, inner)

    visit(tree, False)
    return out


def _is_module(name: str) -> bool:
    rel = Path(*name.split("."))
    root = PKG.parent.parent
    return (root / rel).with_suffix(".py").is_file() or (root / rel / "__init__.py").is_file()


def _module_name(path: Path) -> str:
    parts = path.relative_to(PKG.parent.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


@pytest.mark.parametrize("name", ARRAY_LAYER)
def test_array_layer_imports_no_camera_or_file_code(name):
    forbidden = tuple(f"handvis.triangulation.{m}" for m in ABOVE) + ("handvis.triangulation.camera",)
    bad = [m for m, _ in _imports(PKG / name) if m.startswith(forbidden)]
    assert bad == [], f"{name} imports {bad}"
    # nor does it test for camera types (an isinstance(x, CameraRig) needs the import it avoids)
    tree = ast.parse((PKG / name).read_text())
    used = {n.id for n in ast.walk(tree) if isinstance(n, ast.Name)} | \
        {n.attr for n in ast.walk(tree) if isinstance(n, ast.Attribute)}
    assert not used & {"Camera", "CameraRig"}, f"{name} refers to {used & {'Camera', 'CameraRig'}}"


def test_no_import_loops_and_no_function_level_handvis_imports_in_triangulation():
    files = sorted(PKG.rglob("*.py"))
    names = {_module_name(p): p for p in files}
    graph = {}
    for mod, path in names.items():
        imps = _imports(path)
        late = [m for m, in_func in imps if in_func and m.startswith("handvis.triangulation")]
        # cli.py loads the study only when the verb runs (start-up time, not a loop)
        assert late == [] or mod == "handvis.triangulation.cli", f"{mod} imports {late} inside a function"
        graph[mod] = {m for m, _ in imps if m in names and m != mod}
    # depth-first search for a cycle
    state: dict[str, int] = {}

    def visit(m: str, stack: list[str]) -> None:
        state[m] = 1
        for n in graph[m]:
            if state.get(n) == 1:
                raise AssertionError("import loop: " + " -> ".join(stack[stack.index(n):] + [m, n]))
            if n not in state:
                visit(n, stack + [m])
        state[m] = 2

    for m in graph:
        if m not in state:
            visit(m, [])


def _rig(V=4, seed=0, distortion=0.0):
    K, R, t = ring_rig(np.random.default_rng(seed), 1, V)
    cams = [T.Camera(K[0, v], R[0, v], t[0, v], [distortion, 0, 0, 0, 0], name=f"c{v}") for v in range(V)]
    return T.CameraRig(cams)


def test_one_dispatch_rig_cameras_and_projections_agree():
    rig = _rig(distortion=-0.05)
    X = np.random.default_rng(1).normal(scale=0.05, size=(3, 21, 3))
    pts = rig.project(X)                                                        # distorted pixels
    a = T.triangulate(pts, rig).points_3d
    b = T.triangulate(pts, list(rig)).points_3d
    c = rig.triangulate(pts).points_3d
    np.testing.assert_allclose(a, X, atol=1e-6)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(a, c)
    # the array layer takes pinhole pixels and projections, and gives the same point
    d = dlt.triangulate(rig.undistort_points(pts), rig.projections()).points_3d
    np.testing.assert_array_equal(a, d)
    # reprojection errors: the rig applies its distortion, projections are pinhole
    np.testing.assert_allclose(T.reprojection_error(a, pts, rig), 0.0, atol=1e-6)
    np.testing.assert_allclose(rig.reprojection_error(a, pts), T.reprojection_error(a, pts, rig))
    pin = rig.undistort_points(pts)
    np.testing.assert_allclose(errors_stats.reprojection_error(a, pin, rig.projections()), 0.0, atol=1e-6)
    res, inl = T.triangulate_ransac(pts, rig)
    res2, inl2 = robust.triangulate_ransac(pin, rig.projections())
    np.testing.assert_array_equal(res.points_3d, res2.points_3d)
    np.testing.assert_array_equal(inl, inl2)


def test_array_layer_refuses_a_rig_with_a_pointer_to_the_camera_api():
    rig = _rig()
    pts = rig.project(np.zeros((21, 3)))
    for f in (dlt.triangulate, robust.triangulate_ransac, robust.triangulate_irls):
        with pytest.raises(ShapeError, match="CameraRig.*handvis.triangulation.triangulate|"
                                             "handvis.triangulation.triangulate"):
            f(pts, rig)
    with pytest.raises(ShapeError, match="field 'projections'"):
        errors_stats.project_points(np.zeros((21, 3)), rig)


_CAM = ('name = "{n}"\nsize = [640, 480]\nmatrix = [[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]]\n'
        'distortions = [0.0, 0.0, 0.0, 0.0, 0.0]\nrotation = [0.0, {r}, 0.0]\ntranslation = [0.0, 0.0, 1000.0]\n')


def test_one_toml_reader_refuses_a_camera_table_without_matrix(tmp_path):
    # A [cam_*] table without 'matrix' is an error naming the file and the field, from both entry points
    # (read_toml used to skip it silently, which shifts every later view by one).
    path = tmp_path / "calibration.toml"
    path.write_text("[cam_0]\n" + _CAM.format(n="a", r=0.1) + "\n[cam_1]\n"
                    + _CAM.format(n="b", r=0.2).replace("matrix", "matrx") + "\n[metadata]\nadjusted = false\n")
    for read in (read_toml, T.CameraRig.from_aniposelib_toml):
        with pytest.raises(CalibrationError, match=r"calibration.toml.*field 'cam_1.matrix'.*camera 'b' has no"):
            read(path)
    path.write_text("[cam_1]\n" + _CAM.format(n="b", r=0.2) + "\n[cam_0]\n" + _CAM.format(n="a", r=0.1)
                    + "\n[metadata]\nadjusted = false\n")
    for read in (read_toml, T.CameraRig.from_aniposelib_toml):
        rig = read(path)
        assert rig.names == ["a", "b"]                                          # aniposelib order, metadata skipped
    # a NaN rotation names its TOML field in both
    path.write_text("[cam_0]\n" + _CAM.format(n="a", r="nan"))
    for read in (read_toml, T.CameraRig.from_aniposelib_toml):
        with pytest.raises(CalibrationError, match=r"field 'cam_0.rotation'.*NaN"):
            read(path)
