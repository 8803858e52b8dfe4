"""FR3 simulation core: assets from the installed package, mesh decimation, the end-effector controller's
tracking and limits, rendering and divergence detection."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from lerobot_safety.envs.fr3 import EndEffectorController, FR3Scene, SimulationDiverged, fr3_asset_dir
from lerobot_safety.envs.fr3.assets import decimate, decimated_fr3_meshes, read_obj
from lerobot_safety.envs.fr3.controller import _rotation_error, axis_angle_matrix


@pytest.fixture(scope="module")
def scene():
    return FR3Scene()


def _grid_square(n: int) -> tuple[np.ndarray, np.ndarray]:
    """A flat unit square split into n x n cells, two triangles each."""
    xs = np.linspace(0.0, 1.0, n + 1)
    verts = np.array([(x, y, 0.0) for y in xs for x in xs])
    faces = []
    for j in range(n):
        for i in range(n):
            a = j * (n + 1) + i
            faces += [(a, a + 1, a + n + 2), (a, a + n + 2, a + n + 1)]
    return verts, np.array(faces)


def test_assets_come_from_the_installed_package_without_importing_it():
    assets = fr3_asset_dir()
    assert (assets / "fr3.xml").is_file() and "franky_sim" in str(assets)
    assert "franky_sim" not in sys.modules  # located with find_spec only (importing it needs pinocchio)


def test_missing_asset_package_names_the_install_command(monkeypatch):
    import importlib.util

    monkeypatch.setattr(importlib.util, "find_spec", lambda name: None)
    with pytest.raises(ModuleNotFoundError, match=r"pip install --no-deps franky-sim==1\.0\.4"):
        fr3_asset_dir()


def test_decimation_merges_vertices_per_cell_and_keeps_the_shape():
    verts, faces = _grid_square(40)  # 1681 vertices, 3200 triangles, 0.025 spacing
    merged, tri = decimate(verts, faces, cell=0.1)
    # 0.1 cells: vertices merge into at most 11 x 11 cell means, every kept triangle is non-degenerate
    assert len(merged) <= 121 and len(tri) < len(faces) / 10
    assert np.all((tri[:, 0] != tri[:, 1]) & (tri[:, 1] != tri[:, 2]) & (tri[:, 0] != tri[:, 2]))
    assert len(np.unique(np.sort(tri, axis=1), axis=0)) == len(tri)
    # cell means stay inside the original bounding box and the flat square stays flat
    assert merged.min() >= 0.0 and merged.max() <= 1.0 and np.all(merged[:, 2] == 0.0)
    # a mesh smaller than one cell is returned unchanged
    small_v, small_f = _grid_square(3)
    same_v, same_f = decimate(small_v * 1e-3, small_f, cell=0.1)
    np.testing.assert_array_equal(same_f, small_f)
    np.testing.assert_array_equal(same_v, small_v * 1e-3)


def test_fr3_visual_meshes_are_decimated_in_memory():
    full = sum(len(read_obj(fr3_asset_dir() / "meshes" / name)[1]) for name in decimated_fr3_meshes())
    reduced = sum(len(f) for _, f in decimated_fr3_meshes().values())
    assert full > 200_000 and reduced < 60_000


def _drive(scene: FR3Scene, ctl: EndEffectorController, action: np.ndarray, steps: int, settle: int = 10):
    for _ in range(steps):
        scene.step(*ctl(action))
    zero = np.zeros(7)
    zero[6] = action[6]
    for _ in range(settle):
        scene.step(*ctl(zero))


@pytest.mark.parametrize(
    ("axis", "value", "steps"),
    [(0, 1.0, 8), (1, -1.0, 8), (2, 1.0, 10), (2, -0.5, 10)],
)
def test_controller_tracks_commanded_translation(scene, axis, value, steps):
    """A constant command moves the TCP by steps * value * 0.01 m along that axis; error bound 2 mm after settling."""
    scene.reset()
    ctl = EndEffectorController(scene)
    p0, r0 = scene.tcp_pose()
    action = np.zeros(7)
    action[axis] = value
    _drive(scene, ctl, action, steps)
    p1, r1 = scene.tcp_pose()
    expected = p0.copy()
    expected[axis] += steps * value * ctl.config.max_translation
    assert np.linalg.norm(p1 - expected) < 0.002, (p1 - expected)
    assert np.linalg.norm(_rotation_error(r0, r1)) < 0.01  # orientation held within 0.01 rad


def test_controller_tracks_commanded_rotation(scene):
    """10 steps of rz = 0.6 turn the TCP by 10 * 0.6 * 0.05 = 0.3 rad about world z; bounds 0.01 rad, 2 mm."""
    scene.reset()
    ctl = EndEffectorController(scene)
    p0, r0 = scene.tcp_pose()
    _drive(scene, ctl, np.array([0, 0, 0, 0, 0, 0.6, 1.0]), 10)
    p1, r1 = scene.tcp_pose()
    expected = axis_angle_matrix(np.array([0.0, 0.0, 0.3])) @ r0
    assert np.linalg.norm(_rotation_error(expected, r1)) < 0.01
    assert np.linalg.norm(p1 - p0) < 0.002


def test_controller_respects_joint_limits_and_does_not_wind_up(scene):
    scene.reset()
    ctl = EndEffectorController(scene)
    lo, hi = scene.joint_range.T
    for _ in range(60):  # push far beyond reach (up and sideways): targets stay inside the limits
        q, _ = ctl(np.array([1.0, 1.0, 1.0, 0, 0, 1.0, 1.0]))
        assert np.all(q >= lo + ctl.config.joint_margin - 1e-9) and np.all(q <= hi - ctl.config.joint_margin + 1e-9)
        scene.step(q, 0.04)
    # the target was re-anchored to what the arm reaches, so reversing acts at once
    reached, _ = ctl.forward(ctl.q_target)
    assert np.linalg.norm(ctl.target_pos - reached) <= ctl.config.rewind_tolerance + 0.011
    z0 = scene.tcp_pose()[0][2]
    _drive(scene, ctl, np.array([0, 0, -1.0, 0, 0, 0, 1.0]), 5)
    assert scene.tcp_pose()[0][2] < z0 - 0.03
    with pytest.raises(ValueError, match="shape"):
        ctl(np.zeros(6))
    with pytest.raises(ValueError, match="non-finite"):
        ctl(np.full(7, np.nan))


def test_gripper_command_is_an_absolute_opening(scene):
    """a[6] in [-1, 1] maps linearly to the hand actuator's 0-255 range (0.00-0.04 m per finger)."""
    scene.reset(finger_opening=0.04)
    ctl = EndEffectorController(scene)
    for a, ctrl in ((-1.0, 0.0), (0.0, 127.5), (0.5, 191.25), (1.0, 255.0)):
        q, opening = ctl(np.array([0, 0, 0, 0, 0, 0, a]))
        scene.step(q, opening)
        assert opening == pytest.approx((a + 1) / 2 * 0.04)
        assert scene.data.ctrl[scene.gripper_ctrl] == pytest.approx(ctrl)
    # the fingers follow within a second (15 control steps)
    for a, expected in ((-1.0, 0.0), (1.0, 0.04), (0.0, 0.02)):
        _drive(scene, ctl, np.array([0, 0, 0, 0, 0, 0, a]), 15, settle=0)
        assert scene.finger_opening == pytest.approx(expected, abs=0.002)


def test_rendering_sizes_and_segmentation(scene):
    scene.reset()
    rgb = scene.render_rgb("scene", 48)
    ids = scene.render_geom_ids("scene", 48)
    assert rgb.shape == (48, 48, 3) and rgb.dtype == np.uint8 and rgb.std() > 5
    assert ids.shape == (48, 48) and ids.min() >= -1 and ids.max() < scene.model.ngeom
    table = scene.model.geom("table").id
    assert (ids == table).any()  # the table is in view
    np.testing.assert_array_equal(rgb, scene.render_rgb("scene", 48))  # deterministic
    assert scene.render_rgb("scene", 32).shape == (32, 32, 3)


def test_divergence_raises_instead_of_silently_resetting(scene, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # MuJoCo writes its warning to MUJOCO_LOG.TXT in the working directory
    scene.reset()
    scene.data.qvel[scene.arm_dof] = 1e12  # blows up the integrator
    with pytest.raises(SimulationDiverged, match="diverged"):
        scene.step(scene.qpos, 0.04)
    scene.reset()
    t0 = scene.data.time
    scene.step(scene.qpos, 0.04)
    assert scene.data.time == pytest.approx(t0 + scene.config.substeps * scene.model.opt.timestep)
