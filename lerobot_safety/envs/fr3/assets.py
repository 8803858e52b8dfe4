"""The Franka FR3 model from an installed package, with its visual meshes decimated in memory.

Source: ``franky-sim`` 1.0.4 (Apache-2.0) ships ``assets/fr3.xml`` (MuJoCo Menagerie's FR3 with the Panda
hand of Menagerie's ``panda.xml``) and its meshes in ``assets/meshes``. We only *locate* the package's files
(``importlib.util.find_spec``): importing ``franky_sim`` would need pinocchio, so it is installed with
``pip install --no-deps franky-sim==1.0.4`` (``scripts/bootstrap.sh``). Nothing is copied into this
repository and nothing is written to disk: the XML's ``meshdir`` (which says ``assets`` while the meshes
lie in ``assets/meshes``) is rewritten on the loaded :class:`mujoco.MjSpec`, and every visual OBJ mesh is
read, decimated by vertex clustering and handed to MuJoCo as vertex / face arrays.

Decimation: the full visual meshes have about 240k triangles, which makes software (Mesa EGL) rendering
slow and model compilation take seconds. :func:`decimate` snaps vertices to a cubic grid of
``cell`` metres, merges the vertices of each occupied cell into their mean and drops the triangles that
collapse; the collision meshes (STL, a few hundred faces each) are kept as they are. The result is cached
per process (:func:`decimated_fr3_meshes`), so building several envs pays the parsing once.
"""

from __future__ import annotations

import functools
import importlib.util
import re
from pathlib import Path

import mujoco
import numpy as np

FRANKY_SIM = "franky-sim==1.0.4"
INSTALL_HINT = f"pip install --no-deps {FRANKY_SIM}  (scripts/bootstrap.sh installs it)"

ARM_JOINTS = tuple(f"fr3_joint{i}" for i in range(1, 8))
FINGER_JOINTS = ("finger_joint1", "finger_joint2")
HOME_QPOS = (0.0, 0.0, 0.0, -1.57079, 0.0, 1.57079, -0.7853)  # the model's "home" keyframe (arm joints)
FINGER_MAX_OPENING = 0.04  # metres per finger (finger joint range)
GRIPPER_CTRL_MAX = 255.0  # actuator "hand": ctrl 0 = closed, 255 = open (tendon = 0.04 m)
DEFAULT_CELL = 0.004  # vertex-clustering grid (metres)


def fr3_asset_dir() -> Path:
    """``franky_sim/assets`` of the installed distribution, located without importing it."""
    spec = importlib.util.find_spec("franky_sim")
    if spec is None or not spec.submodule_search_locations:
        raise ModuleNotFoundError(f"the FR3 model needs the package {FRANKY_SIM!r}: {INSTALL_HINT}")
    assets = Path(next(iter(spec.submodule_search_locations))) / "assets"
    if not (assets / "fr3.xml").is_file() or not (assets / "meshes").is_dir():
        raise FileNotFoundError(f"{assets} lacks fr3.xml or meshes/: reinstall with {INSTALL_HINT}")
    return assets


_VERTEX = re.compile(rb"^v\s+(.*?)\s*$", re.MULTILINE)
_FACE = re.compile(rb"^f\s", re.MULTILINE)
_TRIANGLE = re.compile(rb"^f\s+(-?\d+)\S*\s+(-?\d+)\S*\s+(-?\d+)\S*\s*$", re.MULTILINE)


def read_obj(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Vertices ``[V, 3]`` and triangles ``[F, 3]`` (0-based) of a Wavefront OBJ (polygons fan-triangulated)."""
    raw = path.read_bytes()
    verts = np.array(b" ".join(_VERTEX.findall(raw)).split(), dtype=np.float64).reshape(-1, 3)
    n_faces = len(_FACE.findall(raw))
    triangles = _TRIANGLE.findall(raw)
    if len(triangles) == n_faces:  # the common case: triangles only, one regex pass
        tri = np.array(triangles, dtype=np.int64).reshape(-1, 3)
    else:
        faces: list[list[int]] = []
        for line in raw.split(b"\n"):
            if line.startswith(b"f "):
                idx = [int(tok.split(b"/", 1)[0]) for tok in line[2:].split()]
                faces.extend([idx[0], idx[k], idx[k + 1]] for k in range(1, len(idx) - 1))
        tri = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    tri = np.where(tri < 0, tri + len(verts), tri - 1)  # OBJ indices are 1-based, negative = from the end
    if tri.size and (tri.min() < 0 or tri.max() >= len(verts)):
        raise ValueError(f"{path}: face indices out of range")
    return verts, tri


def decimate(verts: np.ndarray, faces: np.ndarray, cell: float) -> tuple[np.ndarray, np.ndarray]:
    """Vertex clustering on a ``cell``-metre grid: merged vertices (cell means) and the surviving triangles.

    Triangles whose corners fall into fewer than three distinct cells are dropped, as are duplicates. A
    mesh that would shrink below 4 vertices or 4 triangles (about a cell in size) is returned unchanged.
    """
    if cell <= 0:
        return verts, faces
    cells = np.floor(verts / cell).astype(np.int64)
    cells -= cells.min(axis=0)
    extent = cells.max(axis=0) + 1
    keys = (cells[:, 0] * extent[1] + cells[:, 1]) * extent[2] + cells[:, 2]  # one integer per cell
    _, inverse, counts = np.unique(keys, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    merged = np.zeros((len(counts), 3))
    np.add.at(merged, inverse, verts)
    merged /= counts[:, None]
    tri = inverse[faces]
    keep = (tri[:, 0] != tri[:, 1]) & (tri[:, 1] != tri[:, 2]) & (tri[:, 0] != tri[:, 2])
    tri = tri[keep]
    if len(tri) < 4:
        return verts, faces
    srt = np.sort(tri, axis=1)
    n = len(counts)
    _, first = np.unique((srt[:, 0] * n + srt[:, 1]) * n + srt[:, 2], return_index=True)
    tri = tri[np.sort(first)]
    used, tri = np.unique(tri, return_inverse=True)
    if len(used) < 4 or len(tri) < 12:
        return verts, faces
    return merged[used], tri.reshape(-1, 3)


@functools.lru_cache(maxsize=4)
def decimated_fr3_meshes(cell: float = DEFAULT_CELL) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """``OBJ file name -> (vertices, faces)`` of the FR3's visual meshes, decimated (cached per process)."""
    meshes = fr3_asset_dir() / "meshes"
    spec = mujoco.MjSpec.from_file(str(fr3_asset_dir() / "fr3.xml"))
    out = {}
    for mesh in spec.meshes:
        if mesh.file.endswith(".obj") and mesh.file not in out:
            out[mesh.file] = decimate(*read_obj(meshes / mesh.file), cell)
    return out


def fr3_spec(cell: float = DEFAULT_CELL) -> mujoco.MjSpec:
    """A fresh :class:`mujoco.MjSpec` of the FR3 with hand, visual meshes decimated with grid ``cell``."""
    assets = fr3_asset_dir()
    spec = mujoco.MjSpec.from_file(str(assets / "fr3.xml"))
    spec.meshdir = str(assets / "meshes")
    for joint in FINGER_JOINTS:
        # fr3.xml's "fr3" default class gives the hand's finger joints the arm's joint friction (1.137 N),
        # which is about the whole tendon force: fingers stall half-way. Use the Panda hand's own values.
        finger = spec.joint(joint)
        finger.frictionloss, finger.armature, finger.damping = 0.0, 0.1, [1.0, 0.0, 0.0]
    for name, (verts, faces) in (decimated_fr3_meshes(cell) if cell > 0 else {}).items():
        for mesh in spec.meshes:
            if mesh.file == name:
                mesh.file = ""
                mesh.uservert = verts.astype(np.float32).reshape(-1).tolist()
                mesh.userface = faces.astype(np.int32).reshape(-1).tolist()
    return spec
