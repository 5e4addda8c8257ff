"""Voxelization for the encoder: 5 cm, min-corner shift, mean xyz per voxel, sorted."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from sslang.voxels import VOXEL_SIZE, voxelize


def test_voxels_of_a_cloud():
    rng = np.random.default_rng(0)
    pts = rng.uniform([-3, 2, 0], [4, 6, 2.8], (20_000, 3))
    v = voxelize(pts)
    assert np.allclose(v.origin, pts.min(axis=0))
    assert v.coords.min() >= 0 and v.counts.sum() == len(pts)
    keys = [tuple(c) for c in v.coords.tolist()]
    assert keys == sorted(keys) and len(set(keys)) == len(keys)
    inside = (v.features >= v.coords * VOXEL_SIZE - 1e-6) & (v.features <= (v.coords + 1) * VOXEL_SIZE + 1e-6)
    assert inside.all()
    # the shift maps back: a decoded coordinate in the shifted frame returns to the world
    assert np.allclose(v.to_world(v.from_world(pts)), pts)
    assert np.allclose(v.to_world(v.features).min(axis=0), pts.min(axis=0), atol=VOXEL_SIZE)


def test_features_are_means_and_origin_can_be_given():
    pts = np.array([[0.01, 0.01, 0.01], [0.03, 0.02, 0.04], [0.2, 0.0, 0.0]])
    v = voxelize(pts, origin=np.zeros(3))
    assert v.coords.tolist() == [[0, 0, 0], [4, 0, 0]]
    assert np.allclose(v.features[0], [0.02, 0.015, 0.025])
    assert len(voxelize(np.zeros((0, 3)))) == 0


@settings(max_examples=30, deadline=None)
@given(arrays(np.float64, st.tuples(st.integers(1, 200), st.just(3)), elements=st.floats(-30, 30)))
def test_every_point_lies_in_its_voxel(pts):
    v = voxelize(pts)
    idx = np.floor((pts - v.origin) / VOXEL_SIZE).astype(int)
    have = {tuple(c) for c in v.coords.tolist()}
    assert all(tuple(c) in have for c in idx.tolist())
    assert v.counts.sum() == len(pts)
