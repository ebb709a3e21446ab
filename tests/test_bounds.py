"""lpjax.collision.clearance_lower_bound: a certified lower bound of the clearance.

Checked against things it does not compute itself:

* the bent-box support function against the maximum over a dense grid of bent
  box points (never below it, within the grid's resolution above it);
* the bound against dense brute-force sampling of the robot surface (the sampled
  minimum is an upper bound of the true one, so the bound must stay below it) and
  against :func:`lpjax.clearance`'s achieved value;
* for regular robots, equality with the converged clearance (strong duality);
* a flat-on-flat contact from the curved-passage plan on which the Newton solve
  does not converge, yet the bound certifies the pair clear.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lpjax import BentCuboid, Cuboid, Pose
from lpjax.collision import clearance, clearance_lower_bound
from lpjax.collision.bounds import bent_box_support
from lpjax.geometry import bent as B

IDENTITY = Pose(jnp.zeros(3), jnp.array([1.0, 0.0, 0.0, 0.0]))


def _poses(n, seed, scale=8.0):
    rng = np.random.default_rng(seed)
    q = Rotation.random(n, random_state=seed).as_quat(scalar_first=True)
    return Pose(jnp.asarray(rng.uniform(-scale, scale, (n, 3))), jnp.asarray(q))


@pytest.mark.parametrize("kappa", [0.0, 1e-10, -1e-10, 0.3, -0.3, 0.9])
def test_bent_box_support_equals_grid_maximum(kappa):
    sigma = np.array([1.0, 0.5, 0.3])
    n = 81
    g = np.stack(np.meshgrid(*[np.linspace(-1.0, 1.0, n)] * 3, indexing="ij"), -1)
    pts = np.asarray(B.bend(jnp.asarray(g.reshape(-1, 3) * sigma), kappa))
    rng = np.random.default_rng(3)
    d = rng.normal(size=(300, 3))
    d /= np.linalg.norm(d, axis=1)[:, None]
    h = np.asarray(jax.vmap(lambda e: bent_box_support(e, jnp.asarray(sigma), kappa))(d))
    grid_max = (pts @ d.T).max(axis=0)
    assert np.all(h >= grid_max - 1e-12)
    # grid spacing 2 sigma / (n - 1): the maximiser is at most half a cell from a node
    # (first-order change <= |d| times that distance in every coordinate)
    assert np.all(h <= grid_max + np.sqrt(3) * np.max(sigma) / (n - 1))


@pytest.mark.parametrize("p", [2.0, 20.0, 200.0])
def test_regular_bound_is_the_converged_clearance(p):
    rob = Cuboid(jnp.array([2.0, 1.0, 1.0]), p)
    obs = Cuboid(jnp.array([10.0, 2.0, 5.0]), p)
    poses = _poses(400, 11)
    c = clearance(rob, poses, obs, IDENTITY)
    lo = np.asarray(clearance_lower_bound(rob, poses, obs, IDENTITY, c.point))
    v = np.asarray(c.value)
    conv = np.asarray(c.converged)
    assert conv.mean() > 0.99
    assert np.all(lo <= v + 1e-12)
    assert np.all(lo >= 0.0)
    outside = conv & (v > 0)
    np.testing.assert_allclose(lo[outside], v[outside], rtol=1e-9, atol=1e-12)
    # without a point the 30 box-dual normals still give a valid bound
    lo0 = np.asarray(clearance_lower_bound(rob, poses, obs, IDENTITY))
    assert np.all(lo0 <= v + 1e-12)


@pytest.mark.parametrize("kappa", [0.0, 0.25, -0.4])
def test_bent_bound_below_brute_force_minimum(kappa):
    rob = BentCuboid(jnp.array([2.0, 1.0, 1.0]), kappa, 20.0)
    obs = Cuboid(jnp.array([3.0, 1.5, 2.0]), 8.0)
    poses = _poses(60, 5, scale=4.0)
    surf = np.asarray(rob.surface_points(40))  # robot frame
    c = clearance(rob, poses, obs, IDENTITY)
    lo = np.asarray(clearance_lower_bound(rob, poses, obs, IDENTITY, c.point))
    pos = np.asarray(poses.position)
    R = Rotation.from_quat(np.asarray(poses.quaternion), scalar_first=True).as_matrix()
    world = np.einsum("nij,kj->nki", R, surf) + pos[:, None, :]
    brute = np.asarray(jax.vmap(obs.level)(jnp.asarray(world))).min(axis=1)
    v = np.asarray(c.value)
    assert np.all(lo <= v + 1e-12)
    # the robot centre's obstacle value is also an achieved one (solid body)
    centre = np.asarray(obs.level(jnp.asarray(pos)))
    assert np.all(lo <= np.minimum(brute, centre) + 1e-12)
    # and it is not vacuous: within a few percent of the value away from contact
    clear = v > 0.5
    assert clear.sum() > 20
    assert np.median((v - lo)[clear] / v[clear]) < 0.05


def test_bound_certifies_a_pair_the_newton_solve_leaves_unconverged():
    # A strongly bent robot near an obstacle edge (pose 1974 of benchmarks/clearance.py's
    # seed 0, in the obstacle frame): after the default 20 iterations the returned
    # start is unconverged, its achieved value 1.203; 30 iterations converge to the minimum,
    # 1.188. (The curved-passage pair this test used until 2026-12-24 now converges:
    # the face-refined grid starts of the bent solve.)
    rob = BentCuboid(jnp.array([5.0, 1.0, 1.0]), 0.35, 200.0)
    obs = Cuboid(jnp.array([10.0, 2.0, 5.0]), 200.0)
    pose = Pose(
        jnp.array([12.859178498, 6.873513928, -3.234466529]),
        jnp.array([-0.871401458, 0.149364988, 0.131428474, 0.448415159]),
    )
    c = clearance(rob, pose, obs, IDENTITY)
    assert not bool(c.converged)
    lo = float(clearance_lower_bound(rob, pose, obs, IDENTITY, c.point))
    assert 1.15 < lo <= float(c.value)
    # a bound of the minimum itself, not only of the unconverged value
    done = clearance(rob, pose, obs, IDENTITY, iterations=40)
    assert bool(done.converged)
    assert lo <= float(done.value) < float(c.value)


def test_bound_jit_vmap_and_bad_input():
    rob = BentCuboid(jnp.array([2.0, 1.0, 1.0]), 0.3, 20.0)
    obs = Cuboid(jnp.array([3.0, 1.5, 2.0]), 8.0)
    poses = _poses(8, 2)
    eager = np.asarray(clearance_lower_bound(rob, poses, obs, IDENTITY))
    jitted = jax.jit(lambda pp: clearance_lower_bound(rob, pp, obs, IDENTITY))(poses)
    np.testing.assert_allclose(np.asarray(jitted), eager, rtol=0, atol=1e-14)
    assert eager.shape == (8,)
    with pytest.raises(ValueError, match="point"):
        clearance_lower_bound(rob, poses, obs, IDENTITY, jnp.zeros((8, 2)))
    with pytest.raises(ValueError, match="point"):
        clearance_lower_bound(rob, poses, obs, IDENTITY, jnp.zeros((5, 3)))
