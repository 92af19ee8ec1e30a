"""The numpy rotation conversions agree with Blender's own mathutils in every Euler order."""

import numpy as np
import pytest
from mathutils import Euler, Quaternion

from mab_repair import rotations as R

RNG = np.random.default_rng(7)


@pytest.mark.parametrize("order", R.EULER_ORDERS)
def test_euler_to_quaternion_matches_mathutils(order):
    e = RNG.uniform(-3.1, 3.1, (300, 3))
    q = R.from_euler(e, order)
    ref = np.array([list(Euler(x, order).to_quaternion()) for x in e])
    assert np.abs(np.abs(np.sum(q * ref, axis=-1)) - 1).max() < 1e-6


@pytest.mark.parametrize("order", R.EULER_ORDERS)
def test_both_euler_solutions_are_the_rotation(order):
    q = R.normalize(RNG.normal(size=(300, 4)))
    for sol in R.to_euler_pair(q, order):
        back = R.from_euler(sol, order)
        assert np.abs(np.abs(np.sum(back * q, axis=-1)) - 1).max() < 1e-9


@pytest.mark.parametrize("order", R.EULER_ORDERS)
def test_euler_near_reference_recovers_the_curve(order):
    e = RNG.uniform(-6.0, 6.0, (300, 3))  # beyond +-pi: only the reference can tell
    q = R.from_euler(e, order)
    near = R.to_euler_near(q, order, e + RNG.normal(0, 0.05, e.shape))
    assert np.abs(near - e).max() < 1e-6


def test_matrix_and_axis_angle_round_trips():
    q = R.normalize(RNG.normal(size=(300, 4)))
    m = R.to_matrix(q)
    ref = np.array([np.array(Quaternion(x).to_matrix()) for x in q])
    assert np.abs(m - ref).max() < 1e-6
    assert np.abs(np.abs(np.sum(R.from_matrix(m) * q, axis=-1)) - 1).max() < 1e-9
    aa = R.to_axis_angle(q)
    assert np.abs(np.abs(np.sum(R.from_axis_angle(aa) * q, axis=-1)) - 1).max() < 1e-9
    v = RNG.normal(size=(300, 3))
    assert np.abs(R.rotate(q, v) - np.einsum("nij,nj->ni", m, v)).max() < 1e-9


def test_align_signs_picks_the_near_hemisphere():
    q = R.normalize(RNG.normal(size=(50, 4)))
    flipped = R.align_signs(-q, q)
    assert np.allclose(flipped, q)
