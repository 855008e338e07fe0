"""Procedural objects, user meshes, HPMB trajectories and seed splits."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from dsmnet_ros.errors import ConfigError, InputFileError
from dsmnet_ros.geometry.se3 import make_T
from dsmnet_ros.sim.objects import OBJECT_NAMES, load_mesh, make_object
from dsmnet_ros.sim.splits import EVAL_SEEDS, TRAIN_SEEDS, split_of
from dsmnet_ros.sim.trajectories import hpmb_poses, rot_z


def test_library_has_the_required_objects():
    assert len(OBJECT_NAMES) >= 10
    for name in ("quadruped", "chair", "sofa", "cabinet", "table", "lamp", "statue", "vehicle"):
        assert name in OBJECT_NAMES


@pytest.mark.parametrize("name", OBJECT_NAMES)
def test_objects_are_sized_placed_and_seeded(name):
    mesh = make_object(name, 3)
    lo, hi = mesh.bounds
    assert 0.5 - 1e-9 <= np.max(hi - lo) <= 2.0 + 1e-9
    assert lo[2] == pytest.approx(0.0, abs=1e-9)  # stands on the turntable
    assert (lo[:2] + hi[:2]) / 2 == pytest.approx([0.0, 0.0], abs=1e-9)
    assert len(mesh.faces) >= 100
    again = make_object(name, 3)
    assert np.array_equal(mesh.vertices, again.vertices) and np.array_equal(mesh.faces, again.faces)
    other = make_object(name, 4)
    assert len(other.vertices) != len(mesh.vertices) or not np.allclose(other.vertices, mesh.vertices)


def test_objects_have_thin_structure():
    # a quadruped's legs and a chair's legs are a few cm thick: a horizontal slice at 10 cm
    # height crosses only small, separate footprints, not one solid block
    for name in ("quadruped", "chair", "table"):
        mesh = make_object(name, 0)
        section = mesh.section(plane_origin=[0, 0, 0.1], plane_normal=[0, 0, 1])
        assert section is not None
        vertices = np.asarray(section.vertices)[:, :2]
        pairs = cKDTree(vertices).query_pairs(0.02, output_type="ndarray")
        graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(vertices),) * 2)
        n_parts, label = connected_components(graph, directed=False)
        extents = [np.ptp(vertices[label == i], axis=0).max() for i in range(n_parts)]
        assert n_parts >= 3 and max(extents) < 0.15, (name, extents)


@pytest.mark.parametrize("suffix", [".ply", ".obj", ".off", ".stl"])
def test_load_mesh_reads_every_supported_format(tmp_path, suffix):
    source = trimesh.creation.box(extents=[0.4, 0.8, 1.2], transform=make_T(translation=np.array([3.0, -1.0, 5.0])))
    path = tmp_path / f"box{suffix}"
    source.export(path)
    mesh = load_mesh(path)
    assert np.allclose(mesh.extents, [0.4, 0.8, 1.2], atol=1e-5)
    assert np.allclose(mesh.bounds[0], [-0.2, -0.4, 0.0], atol=1e-5)
    raw = load_mesh(path, normalize=False)
    assert np.allclose(raw.bounds[0], [2.8, -1.4, 4.4], atol=1e-5)


def test_load_mesh_errors(tmp_path):
    with pytest.raises(InputFileError, match="does not exist"):
        load_mesh(tmp_path / "missing.ply")
    (tmp_path / "mesh.xyz").write_text("0 0 0\n")
    with pytest.raises(InputFileError, match="suffix"):
        load_mesh(tmp_path / "mesh.xyz")
    (tmp_path / "broken.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\nend_header\n")
    with pytest.raises(InputFileError):
        load_mesh(tmp_path / "broken.ply")
    with pytest.raises(ConfigError, match="object='dragon'"):
        make_object("dragon", 0)


def test_hpmb_protocol_geometry():
    poses, group, turn = hpmb_poses(n_groups=18, turns_per_group=5, rail_step_m=0.05, turn_step_deg=5.0,
                                    distance_m=2.0, sensor_height_m=0.6)
    assert poses.shape == (90, 4, 4)
    assert np.array_equal(group, np.repeat(np.arange(18), 5))
    assert np.allclose(turn, np.arange(90) * 5.0)
    # undo the turntable: the sensor sits on the lab rail, level, facing the axis from 2 m
    lab = np.stack([rot_z(a) @ T for a, T in zip(turn, poses)])
    assert np.allclose(lab[:, :3, :3], np.eye(3), atol=1e-12)
    assert np.allclose(lab[:, 0, 3], -2.0) and np.allclose(lab[:, 2, 3], 0.6)
    rail = lab[:, 1, 3]
    assert np.allclose(np.diff(rail[::5]), 0.05)  # 5 cm between groups
    assert np.allclose(rail.reshape(18, 5), rail.reshape(18, 5)[:, :1])  # still within a group
    assert rail.mean() == pytest.approx(0.0, abs=1e-12)
    # the sensor always looks at the turntable axis: horizontal distance sqrt(2^2 + rail^2)
    assert np.allclose(np.hypot(poses[:, 0, 3], poses[:, 1, 3]), np.hypot(2.0, rail))


def test_seed_splits_are_disjoint():
    assert set(TRAIN_SEEDS).isdisjoint(EVAL_SEEDS)
    assert len(TRAIN_SEEDS) == len(EVAL_SEEDS) == 1000
    assert split_of([0, 5, 999]) == "train"
    assert split_of([10_000, 10_999]) == "eval"
    assert split_of([3, 10_003]) == "mixed"
    assert split_of([5000]) == "other"
