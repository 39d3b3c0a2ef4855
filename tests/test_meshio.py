"""Mesh loading and cleaning: scenes merged, duplicates merged, degenerate faces dropped."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from t2s_data.errors import MeshError
from t2s_data.meshio import clean_mesh, load_mesh
from t2s_data.tsdf import boundary_cycle


def test_scene_with_two_geometries_is_merged_with_transforms(tmp_path):
    a = trimesh.creation.box(extents=[1, 1, 1])
    b = trimesh.creation.box(extents=[1, 1, 1])
    scene = trimesh.Scene()
    scene.add_geometry(a, node_name="a", transform=trimesh.transformations.translation_matrix([-2, 0, 0]))
    scene.add_geometry(b, node_name="b", transform=trimesh.transformations.translation_matrix([2, 0, 0]))
    path = tmp_path / "two.glb"
    scene.export(path)
    v, f = load_mesh(path)
    assert len(f) == 24
    assert np.allclose(v.min(0), [-2.5, -0.5, -0.5]) and np.allclose(v.max(0), [2.5, 0.5, 0.5])
    assert len(boundary_cycle(f)) == 0  # each box closed after merging duplicate vertices


def test_unreferenced_and_degenerate_dropped():
    s = trimesh.creation.icosphere(1)
    v = np.concatenate([s.vertices, [[9.0, 9.0, 9.0]]])  # unreferenced vertex
    f = np.concatenate([s.faces, [[0, 0, 1], [0, 1, 1]]])  # repeated-index faces
    v2, f2 = clean_mesh(v, f)
    assert len(f2) == len(s.faces) and len(v2) == len(s.vertices)
    assert np.abs(v2).max() <= 1 + 1e-12


def test_split_vertices_are_merged_to_close_the_surface():
    s = trimesh.creation.icosphere(2)
    soup = s.vertices[s.faces].reshape(-1, 3)  # every face with its own three vertices
    v, f = clean_mesh(soup, np.arange(len(soup)).reshape(-1, 3))
    assert len(v) == len(s.vertices) and len(boundary_cycle(f)) == 0


def test_faces_out_of_range():
    with pytest.raises(MeshError, match="do not exist"):
        clean_mesh(np.zeros((3, 3)), np.array([[0, 1, 5]]))
