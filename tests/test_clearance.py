"""lpjax.collision.clearance against independent computations.

* dense brute-force sampling of the robot surface (the solver must never be
  beaten by a sample, and must be within the sampling resolution of the best);
* an optax two-stage reference (Adam on the unbent coordinates, re-projected
  onto the Lp sphere after every step) for the closest point;
* central finite differences for the gradients (poses, half-lengths, curvature
  including |kappa| < 1e-9 and exactly 0, obstacle half-lengths);
* exact containment cases (obstacle centre in the robot: value 0);
* batching, chunking, jit without recompilation, sharding across two CPU
  devices (subprocess), and bad input.
"""

from __future__ import annotations

import importlib
import json
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from scipy.spatial.transform import Rotation

import lpjax
from lpjax._pytree import build
from lpjax.collision import Clearance, clearance

OBSTACLE_HL = np.array([10.0, 2.0, 5.0])


def random_poses(n, seed, scale=(14.0, 7.0, 9.0)):
    rng = np.random.default_rng(seed)
    rot = Rotation.random(n, random_state=seed)
    pos = rng.uniform(-1.0, 1.0, (n, 3)) * np.asarray(scale)
    return rot.as_matrix(), pos, rot.as_quat()[:, [3, 0, 1, 2]]


def brute_force(robot, rot, pos, obstacle, n=40):
    """min over surface samples of N_o, and the argmin sample, per pose."""
    pts = robot.surface_points(n)

    def one(r, t):
        w = pts @ r.T + t[None, :]
        vals = lpjax.lp_norm(w, jnp.broadcast_to(obstacle.half_lengths, w.shape), obstacle.p)
        i = jnp.argmin(vals)
        return vals[i], pts[i]

    v, x = jax.jit(jax.vmap(one))(jnp.asarray(rot), jnp.asarray(pos))
    return np.asarray(v), np.asarray(x)


def sampling_slack(robot, obstacle, n):
    """Upper bound of (best sample - true min): Lipschitz constant x half the spacing."""
    s = np.asarray(robot.half_lengths)
    spacing = 2.0 * s.max() / (n - 1) * (1.0 + abs(float(getattr(robot, "curvature", 0.0))))
    lip = np.linalg.norm(1.0 / np.asarray(obstacle.half_lengths))
    return lip * spacing * np.sqrt(2.0) / 2.0


@pytest.fixture(scope="module")
def poses256():
    return random_poses(256, seed=11)


def test_regular_matches_brute_force(poses256):
    rot, pos, quat = poses256
    # p is a traced leaf: four exponents in one batch (64 poses each), one compile.
    p = np.repeat([2.0, 8.0, 200.0, 1000.0], 64)
    robot = build(lpjax.Cuboid, half_lengths=jnp.array([2.0, 1.0, 1.0]), p=jnp.asarray(p))
    obstacle = build(lpjax.Cuboid, half_lengths=jnp.asarray(OBSTACLE_HL), p=jnp.asarray(p))
    res = clearance(robot, lpjax.Pose(pos, quat), obstacle, lpjax.Pose(np.zeros(3)))
    assert isinstance(res, Clearance)
    v = np.asarray(res.value)
    assert np.all(np.isfinite(v)) and np.all(np.asarray(res.converged))
    pt = np.asarray(res.point)
    for k, pk in enumerate([2.0, 8.0, 200.0, 1000.0]):
        sl = slice(64 * k, 64 * (k + 1))
        rob_k = lpjax.Cuboid((2.0, 1.0, 1.0), pk)
        obs_k = lpjax.Cuboid(OBSTACLE_HL, pk)
        bv, _ = brute_force(rob_k, rot[sl], pos[sl], obs_k)
        vk = v[sl]
        out = vk > 0.0
        # Never beaten by a surface sample, never further than the sampling resolution.
        assert np.all(vk[out] <= bv[out] + 1e-9), pk
        assert np.all(vk[out] >= bv[out] - sampling_slack(rob_k, obs_k, 40)), pk
        # The returned point is on the robot surface and attains the value.
        np.testing.assert_allclose(np.asarray(rob_k.level(pt[sl]))[out], 1.0, atol=1e-9)
        w = np.einsum("nij,nj->ni", rot[sl], pt[sl]) + pos[sl]
        np.testing.assert_allclose(np.asarray(obs_k.level(w)), vk, rtol=1e-12, atol=1e-12)


def test_bent_matches_brute_force(poses256):
    rot, pos, quat = poses256
    kappas = [0.0, 3e-10, 0.3, -0.5]
    kappa = np.repeat(kappas, 64)
    robot = build(
        lpjax.BentCuboid,
        half_lengths=jnp.array([5.0, 1.0, 1.0]),
        curvature=jnp.asarray(kappa),
        p=jnp.asarray(200.0),
    )
    obstacle = lpjax.Cuboid(OBSTACLE_HL, 200.0)
    res = clearance(robot, lpjax.Pose(pos, quat), obstacle, lpjax.Pose(np.zeros(3)))
    v = np.asarray(res.value)
    assert np.all(np.isfinite(v))
    for k, kk in enumerate(kappas):
        sl = slice(64 * k, 64 * (k + 1))
        rob_k = lpjax.BentCuboid((5.0, 1.0, 1.0), kk, 200.0)
        bv, _ = brute_force(rob_k, rot[sl], pos[sl], obstacle, n=60)
        vk = v[sl]
        out = vk > 0.0
        slack = sampling_slack(rob_k, obstacle, 60)
        # Never below the sampled minimum by more than the sampling resolution.
        assert np.all(vk[out] >= bv[out] - slack)
        # The bent body is not convex (Remark 5): the multi-start solve finds the
        # global minimum on all but a few random poses; there it returns a local one.
        # Measured over 1000 poses (random_poses seed 5, 2026-12-24): above the
        # sampled minimum on 0.2 % at kappa = 0.3 and 0.1 % at -0.5, at most 0.013
        # above (before the face-refined grid starts: 1.0 % and 0.4 %, up to 0.15).
        # Here 2 of the 64 at kappa = 0.3, near contact: 0.0033 above (converged)
        # and 0.0136 (not converged), with and without those starts.
        # Straight (kappa ~ 0) bodies: always the global one.
        not_beaten = vk[out] <= bv[out] + 1e-9
        assert np.all(vk[out] <= bv[out] + 0.02)
        if abs(kk) < 1e-9:
            assert np.all(not_beaten)
        else:
            assert not_beaten.mean() >= 0.95, (kk, not_beaten.mean())


def test_bent_deep_penetrations_find_the_global_minimum():
    """Deep penetrations of a strongly bent robot (the obstacle centre outside it),
    where no box-dual or grid start lies in the basin of the global minimum. Without
    the face-refined grid starts the solve returned, as converged, local minima 0.046,
    0.16 and 0.039 above the global one (the first three poses) and did not converge
    on the last two (2026-12-24; poses 109 and 139 of benchmarks/clearance.py's seed
    0, 244, 310 and 91 of seed 1, here in the obstacle frame). Now each is converged
    at the dense-sampling minimum."""
    pos = np.array(
        [
            [-0.168484222, -1.633155034, 1.775456581],
            [4.297722308, -1.939487051, 4.917448929],
            [1.333218892, -2.006466401, 0.251025981],
            [2.036969609, -1.466677253, -2.535314751],
            [-1.374049948, 3.774594592, 4.518875125],
        ]
    )
    quat = np.array(
        [
            [0.257481682, 0.453325806, 0.17424117, 0.835367531],
            [-0.473393841, -0.570895242, -0.049496213, -0.668974603],
            [-0.382680758, -0.915941658, -0.082479369, -0.088337251],
            [-0.646903746, 0.155909844, -0.215596931, 0.714650703],
            [-0.831588129, 0.134790253, 0.533775767, 0.073322586],
        ]
    )
    quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    robot = lpjax.BentCuboid((5.0, 1.0, 1.0), 0.35, 200.0)
    obstacle = lpjax.Cuboid(OBSTACLE_HL, 200.0)
    res = clearance(robot, lpjax.Pose(pos, quat), obstacle, lpjax.Pose(np.zeros(3)))
    rot = Rotation.from_quat(quat[:, [1, 2, 3, 0]]).as_matrix()
    n = 200
    bv, _ = brute_force(robot, rot, pos, obstacle, n=n)
    v = np.asarray(res.value)
    assert np.all(np.asarray(res.converged)), np.asarray(res.converged)
    assert np.all(bv < 0.6)  # deep: far below contact
    # Between the sampled minimum minus its resolution and the sampled minimum.
    assert np.all(v >= bv - sampling_slack(robot, obstacle, n)), (v, bv)
    assert np.all(v <= bv + 1e-4), (v, bv)


def optax_reference(robot, rot, pos, obstacle, u0, steps=3000):
    """Two-stage reference: Adam on unbent coordinates, re-projected onto the Lp sphere.

    Vectorised over poses (rot (n, 3, 3), pos (n, 3), u0 (n, 3)); returns the values
    and the robot-frame points.
    """
    bent = isinstance(robot, lpjax.BentCuboid)
    sr, pr = robot.half_lengths, robot.p
    sched = optax.exponential_decay(3e-2, steps, 1e-3)
    opt = optax.adam(sched)

    def project(u):
        return u / lpjax.lp_norm(u, sr, pr)

    def one(r, t, u0):
        def objective(u):
            v = robot.bend(project(u)) if bent else project(u)
            return obstacle.level(r @ v + t)

        def step(carry, _):
            u, state = carry
            g = jax.grad(objective)(u)
            upd, state = opt.update(g, state, u)
            return (project(optax.apply_updates(u, upd)), state), None

        (u, _), _ = jax.lax.scan(step, (u0, opt.init(u0)), None, length=steps)
        return objective(u), robot.bend(u) if bent else u

    v, x = jax.jit(jax.vmap(one))(jnp.asarray(rot), jnp.asarray(pos), jnp.asarray(u0))
    return np.asarray(v), np.asarray(x)


@pytest.mark.parametrize("bent", [False, True])
def test_closest_point_matches_optax_reference(bent):
    rot, pos, quat = random_poses(256, seed=5)
    p = 12.0  # a smooth model, so that first-order Adam converges to ~1e-6
    if bent:
        robot = lpjax.BentCuboid((5.0, 1.0, 1.0), 0.2, p)
    else:
        robot = lpjax.Cuboid((2.0, 1.0, 1.0), p)
    obstacle = lpjax.Cuboid(OBSTACLE_HL, p)
    res = clearance(robot, lpjax.Pose(pos, quat), obstacle, lpjax.Pose(np.zeros(3)))
    bv, bx = brute_force(robot, rot, pos, obstacle, n=30)
    u0 = np.asarray(robot.unbend(bx)) if bent else bx
    rv, rx = optax_reference(robot, rot, pos, obstacle, u0)
    v = np.asarray(res.value)
    outside = v > 0.0
    assert outside.sum() >= 200
    agree = np.abs(v - rv) < 1e-4
    if bent:
        # Non-convex body: ~1 % of poses end in a local minimum (see the brute-force
        # test); the reference, started from the best sample, may find a better one.
        assert agree[outside].mean() >= 0.975, agree[outside].mean()
        assert np.all(v[outside] <= rv[outside] + 0.1)
    else:
        assert np.all(v[outside] <= rv[outside] + 1e-7)
        assert np.all(agree[outside])
    # Points agree where the reference reached the same value (a well-defined minimiser).
    same = outside & (np.abs(v - rv) < 1e-6)
    assert same.sum() >= 150
    dist = np.linalg.norm(np.asarray(res.point) - rx, axis=-1)
    assert np.all(dist[same] < 5e-2), dist[same].max()


def test_containment_cases():
    robot = lpjax.Cuboid((2.0, 1.0, 1.0), 200.0)
    obstacle = lpjax.Cuboid((10.0, 2.0, 5.0), 200.0)
    big_robot = lpjax.Cuboid((20.0, 20.0, 20.0), 200.0)
    poses = lpjax.Pose(
        np.array([[0.0, 0.0, 0.0], [3.0, 0.5, 1.0], [0.0, 0.0, 0.0], [50.0, 0.0, 0.0]]),
        Rotation.random(4, random_state=1).as_quat()[:, [3, 0, 1, 2]],
    )
    # coincident centres / obstacle centre inside the robot: exactly 0 at c_o
    r = clearance(big_robot, poses, obstacle, lpjax.Pose(np.zeros(3)))
    np.testing.assert_array_equal(np.asarray(r.value)[:3], 0.0)
    c_o = np.asarray(poses.apply_inverse(np.zeros(3)))
    np.testing.assert_allclose(np.asarray(r.point)[:3], c_o[:3], atol=1e-12)
    assert np.all(np.asarray(r.converged)[:3])
    # small robot whose centre is inside the obstacle: value < 1 (deep penetration)
    r2 = clearance(robot, poses, obstacle, lpjax.Pose(np.zeros(3)))
    v = np.asarray(r2.value)
    assert v[0] == 0.0  # coincident centres
    assert 0.0 < v[1] < 1.0
    assert v[3] > 1.0
    centre_value = float(obstacle.level(np.array([3.0, 0.5, 1.0])))
    assert v[1] <= centre_value


def test_touching_and_extreme_inputs_are_finite():
    obstacle = lpjax.Cuboid((10.0, 2.0, 5.0), 200.0)
    robot = lpjax.Cuboid((2.0, 1.0, 1.0), 200.0)
    # face-to-face touching along y: robot centre at y = 3
    touch = clearance(robot, lpjax.Pose([0.0, 3.0, 0.0]), obstacle, lpjax.Pose(np.zeros(3)))
    np.testing.assert_allclose(float(touch.value), 1.0, atol=1e-9)
    # p from 2 to 1000 on the robot and the obstacle, random poses incl. deep ones
    rot, pos, quat = random_poses(256, seed=2, scale=(3.0, 3.0, 3.0))
    for p_r, p_o in [(2.0, 1000.0), (1000.0, 2.0), (1000.0, 1000.0), (2.0, 2.0)]:
        r = clearance(
            lpjax.Cuboid((2.0, 1.0, 1.0), p_r),
            lpjax.Pose(pos, quat),
            lpjax.Cuboid((10.0, 2.0, 5.0), p_o),
            lpjax.Pose(np.zeros(3)),
        )
        for leaf in (r.value, r.point, r.multiplier):
            assert np.all(np.isfinite(np.asarray(leaf)))
    # spheres and ellipsoids as obstacles
    r = clearance(robot, lpjax.Pose(pos, quat), lpjax.Sphere(1.5), lpjax.Pose([0.5, 0.0, 0.0]))
    assert np.all(np.isfinite(np.asarray(r.value)))


def _outputs_fn(bent):
    def f(params):
        pos, quat, hl, kappa, opos, ohl = params
        if bent:
            robot = build(lpjax.BentCuboid, half_lengths=hl, curvature=kappa, p=jnp.array(200.0))
        else:
            robot = build(lpjax.Cuboid, half_lengths=hl, p=jnp.array(200.0))
        obstacle = build(lpjax.Cuboid, half_lengths=ohl, p=jnp.array(200.0))
        rp = build(lpjax.Pose, position=pos, quaternion=quat)
        op = build(lpjax.Pose, position=opos, quaternion=jnp.array([1.0, 0.0, 0.0, 0.0]))
        r = clearance(robot, rp, obstacle, op)
        return jnp.concatenate([r.value[None], r.point, r.multiplier[None]])

    return f


def _central_difference(f, params, h=1e-6):
    out = []
    for li, leaf in enumerate(params):
        x = np.asarray(leaf, float)
        cols = []
        for idx in np.ndindex(x.shape):
            xp, xm = x.copy(), x.copy()
            xp[idx] += h
            xm[idx] -= h
            pp, pm = list(params), list(params)
            pp[li], pm[li] = jnp.asarray(xp), jnp.asarray(xm)
            cols.append((np.asarray(f(tuple(pp))) - np.asarray(f(tuple(pm)))) / (2 * h))
        out.append(np.stack(cols, axis=-1).reshape((-1,) + x.shape))
    return out


def _params(bent, kappa):
    quat = np.asarray(lpjax.Pose.from_axis_angle((1.0, 2.0, 0.5), 0.7).quaternion)
    return (
        jnp.array([6.0, 3.5, 2.0]),
        jnp.asarray(quat),
        jnp.array([5.0, 1.0, 1.0]) if bent else jnp.array([2.0, 1.0, 1.0]),
        jnp.asarray(kappa),
        jnp.array([0.3, -0.2, 0.1]),
        jnp.asarray(OBSTACLE_HL),
    )


def test_value_gradient_reverse_mode_matches_finite_differences():
    f = _outputs_fn(False)
    params = _params(False, 0.0)
    grad = jax.grad(lambda q: f(q)[0])(params)
    fd = _central_difference(f, params)
    for g, d in zip(grad, fd, strict=True):
        np.testing.assert_allclose(np.asarray(g), d[0], atol=2e-8, rtol=1e-6)


@pytest.mark.parametrize("kappa", [0.3, -2e-10, 0.0])
def test_bent_tangents_match_finite_differences(kappa):
    """value, point and multiplier tangents (custom_jvp: envelope + IFT) vs central FD,
    for every pose and shape parameter, curvature near and exactly 0 included."""
    f = _outputs_fn(True)
    params = _params(True, kappa)
    jac = jax.jacfwd(f)(params)
    fd = _central_difference(f, params)
    for j, d in zip(jac, fd, strict=True):
        j = np.asarray(j).reshape(d.shape)
        np.testing.assert_allclose(j[0], d[0], atol=2e-8, rtol=1e-6)  # value
        np.testing.assert_allclose(j[1:], d[1:], atol=2e-6, rtol=1e-4)  # point, multiplier
    assert abs(float(np.asarray(jac[3])[0])) > 1e-3  # d value / d curvature is not trivial


def _position_value_fn():
    """(value(x), x0): the clearance value of one regular pair against its robot
    position."""
    robot = lpjax.Cuboid((2.0, 1.0, 1.0), 8.0)
    obstacle = lpjax.Cuboid((3.0, 2.0, 1.0), 8.0)
    op = lpjax.Pose(jnp.zeros(3), jnp.array([1.0, 0.0, 0.0, 0.0]))
    q = lpjax.Pose.from_axis_angle((1.0, 2.0, 0.5), 0.7).quaternion

    def value(x):
        return clearance(robot, lpjax.Pose(x, q), obstacle, op).value

    return value, jnp.array([5.0, 3.0, 2.0])


def _fd_hessian(value, x0, h=1e-5):
    """Central differences of jax.grad(value) at x0 (a vector of n), (n, n)."""
    grad = jax.grad(value)
    return np.stack(
        [
            (np.asarray(grad(x0 + h * e)) - np.asarray(grad(x0 - h * e))) / (2 * h)
            for e in np.eye(x0.shape[0])
        ]
    )


def test_eager_derivatives_reuse_the_eager_solver_program(monkeypatch):
    """An eager jax.jvp / jax.grad solves the primal with the one eager program (the
    batch-level rule) and compiles only the tangent program: the traced solver
    (``_clearance_flat``) is never called, and no second eager program is compiled."""
    mod = importlib.import_module("lpjax.collision.clearance")
    flat_calls = []

    def spy(*args, **kwargs):
        flat_calls.append(1)
        return flat(*args, **kwargs)

    flat = mod._clearance_flat
    monkeypatch.setattr(mod, "_clearance_flat", spy)
    value, x0 = _position_value_fn()
    np.asarray(value(x0))
    eager = mod._clearance_eager._cache_size()
    _, t = jax.jvp(value, (x0,), (jnp.array([1.0, 0.0, 0.0]),))
    g = jax.grad(value)(x0)
    assert float(t) == pytest.approx(float(g[0]), rel=1e-12, abs=1e-15)
    assert not flat_calls
    assert mod._clearance_eager._cache_size() == eager


def test_eager_derivatives_of_every_size_and_input_share_one_jacobian_program(monkeypatch):
    """Eager jvp, grad and jacrev, of batches of 1 and 300 pairs, with respect to the
    robot position, the obstacle half-lengths or the robot exponent, all run the one
    eager Jacobian program (at most one compilation, none of the traced tangent
    program), and give the tangents of the traced rule (``jax.jit`` of the jvp of the
    300 pairs: another program) to rounding. Reverse mode keeps only the Jacobian
    columns of the differentiated leaves."""
    mod = importlib.import_module("lpjax.collision.clearance")
    traced_calls = []

    def spy(*args, **kwargs):
        traced_calls.append(1)
        return traced(*args, **kwargs)

    traced = mod._clearance_tangents
    monkeypatch.setattr(mod, "_clearance_tangents", spy)
    kept = []  # the shape of the first output of every eager chunked evaluation
    chunks = mod._eager_chunks

    def spy_chunks(*args, **kwargs):
        out = chunks(*args, **kwargs)
        kept.append(out[0].shape)
        return out

    monkeypatch.setattr(mod, "_eager_chunks", spy_chunks)
    rng = np.random.default_rng(21)
    q = lpjax.Pose.from_axis_angle((1.0, 2.0, 0.5), 0.7).quaternion
    op = lpjax.Pose(jnp.zeros(3))

    def value(x, hl, p):
        robot = build(lpjax.Cuboid, half_lengths=jnp.array([2.0, 1.0, 1.0]), p=p)
        obstacle = build(lpjax.Cuboid, half_lengths=hl, p=jnp.asarray(8.0))
        return clearance(robot, lpjax.Pose(x, q), obstacle, op).value

    hl, p = jnp.array([3.0, 2.0, 1.0]), jnp.asarray(8.0)
    before = mod._jacobian_eager._cache_size()
    for n in (1, 300):
        x = jnp.asarray(rng.uniform(4.0, 6.0, (n, 3)))
        dx = jnp.asarray(rng.normal(size=(n, 3)))
        _, t = jax.jvp(lambda x_: value(x_, hl, p), (x,), (dx,))
        if n > 1:  # (one traced program: ~15 s to compile)
            with monkeypatch.context() as m:
                m.setattr(mod, "_clearance_tangents", traced)  # the traced rule's program
                t_jit = jax.jit(lambda x_, d: jax.jvp(lambda z: value(z, hl, p), (x_,), (d,))[1])
                t_jit = t_jit(x, dx)
            np.testing.assert_allclose(np.asarray(t), np.asarray(t_jit), rtol=1e-12, atol=1e-15)
        g_hl = jax.grad(lambda h, x=x: value(x, h, p).sum())(hl)
        assert kept[-1] == (n, 5, 3)  # reverse mode keeps the obstacle half-lengths' columns
        e0 = jnp.array([1.0, 0.0, 0.0])
        _, t_hl = jax.jvp(lambda h, x=x: value(x, h, p).sum(), (hl,), (e0,))
        assert float(g_hl[0]) == pytest.approx(float(t_hl), rel=1e-12, abs=1e-15)
        j_p = jax.jacrev(lambda p_, x=x: value(x, hl, p_))(p)
        assert kept[-1] == (n, 5, 1)  # and only the robot exponent's here
        _, t_p = jax.jvp(lambda p_, x=x: value(x, hl, p_), (p,), (jnp.asarray(1.0),))
        assert j_p.shape == (n,) and np.any(np.asarray(t_p) != 0)
        np.testing.assert_allclose(np.asarray(j_p), np.asarray(t_p), rtol=1e-12, atol=1e-15)
    assert mod._jacobian_eager._cache_size() - before <= 1
    assert not traced_calls


@pytest.mark.slow  # 30 s of compilation in the default suite (CI 2026-12-24)
def test_second_derivatives_forward_over_forward():
    """d^2 value / d position^2 by jacfwd(jacfwd) (the implicit rule differentiated
    again) against finite differences of the gradient. A regular robot only, one
    composition: jacrev(jacfwd) and the bent robot (kappa 0.3) pass too (measured
    2026-12-24), for ~60 s more compilation."""
    value, x0 = _position_value_fn()
    fd = _fd_hessian(value, x0)
    h = jax.jacfwd(jax.jacfwd(value))(x0)
    np.testing.assert_allclose(np.asarray(h), fd, atol=1e-6 * np.abs(fd).max())


@pytest.mark.slow  # 20 s of compilation
def test_second_derivatives_forward_over_reverse():
    """jax.hessian (jacfwd of jacrev) against finite differences of the gradient. It was
    off by 0.2 on this pair (entries ~0.1) until the fast log's implementation carried
    its own derivative: jax drops custom JVP rules inside the tangent program's
    ``lax.map`` under forward-over-reverse (lpjax._fastmath.log's docstring)."""
    value, x0 = _position_value_fn()
    fd = _fd_hessian(value, x0)
    np.testing.assert_allclose(np.asarray(jax.hessian(value)(x0)), fd, atol=1e-6 * np.abs(fd).max())


@pytest.mark.slow  # ~70 s of compilation
def test_second_derivatives_bent_in_pose_curvature_and_exponents():
    """The 6 x 6 Hessian of a bent pair's value in (position, curvature, obstacle p,
    robot p): jax.hessian equals jacfwd(jacfwd), and both equal finite differences of
    the gradient (measured 2026-12-24: 2e-16 and 3e-10 apart, entries up to 0.34)."""
    op = lpjax.Pose(jnp.zeros(3), jnp.array([1.0, 0.0, 0.0, 0.0]))
    q = lpjax.Pose.from_axis_angle((1.0, 2.0, 0.5), 0.7).quaternion

    def value(th):
        robot = lpjax.BentCuboid((2.0, 1.0, 1.0), th[3], th[5])
        obstacle = lpjax.Cuboid((3.0, 2.0, 1.0), th[4])
        return clearance(robot, lpjax.Pose(th[:3], q), obstacle, op).value

    th0 = jnp.array([5.0, 3.0, 2.0, 0.3, 8.0, 7.5])
    fd = _fd_hessian(value, th0)
    fwd_rev = np.asarray(jax.hessian(value)(th0))
    fwd_fwd = np.asarray(jax.jacfwd(jax.jacfwd(value))(th0))
    scale = np.abs(fd).max()
    assert scale > 0.1
    np.testing.assert_allclose(fwd_rev, fwd_fwd, atol=1e-12 * scale)
    np.testing.assert_allclose(fwd_fwd, fd, atol=1e-6 * scale)


def test_batch_broadcasting_matches_single_calls():
    robot = lpjax.Cuboid((2.0, 1.0, 1.0), 200.0)
    rng = np.random.default_rng(0)
    rp = lpjax.Pose(
        rng.normal(size=(3, 1, 3)) * 6,
        Rotation.random(3, random_state=0).as_quat()[:, None, [3, 0, 1, 2]],
    )
    op = lpjax.Pose(
        rng.normal(size=(2, 3)), Rotation.random(2, random_state=1).as_quat()[:, [3, 0, 1, 2]]
    )
    obstacles = build(
        lpjax.Cuboid,
        half_lengths=jnp.array([[10.0, 2.0, 5.0], [3.0, 3.0, 1.0]]),
        p=jnp.array([200.0, 8.0]),
    )
    r = clearance(robot, rp, obstacles, op)
    assert r.value.shape == (3, 2) and r.point.shape == (3, 2, 3)
    for i in range(3):
        for j in range(2):
            single = clearance(
                robot,
                lpjax.Pose(rp.position[i, 0], rp.quaternion[i, 0]),
                lpjax.Cuboid(obstacles.half_lengths[j], obstacles.p[j]),
                lpjax.Pose(op.position[j], op.quaternion[j]),
            )
            assert single.value.shape == ()
            np.testing.assert_allclose(float(r.value[i, j]), float(single.value), rtol=1e-12)


def test_chunking_and_jit_without_recompilation():
    rot, pos, quat = random_poses(256, seed=4)
    robot = lpjax.Cuboid((2.0, 1.0, 1.0), 200.0)
    obstacle = lpjax.Cuboid(OBSTACLE_HL, 200.0)
    full = clearance(robot, lpjax.Pose(pos, quat), obstacle, lpjax.Pose(np.zeros(3)))
    chunked = clearance(
        robot, lpjax.Pose(pos, quat), obstacle, lpjax.Pose(np.zeros(3)), chunk_size=64
    )
    np.testing.assert_allclose(np.asarray(chunked.value), np.asarray(full.value), rtol=1e-12)

    @jax.jit
    def run(position, p):
        rb = build(lpjax.Cuboid, half_lengths=jnp.array([2.0, 1.0, 1.0]), p=p)
        return clearance(rb, lpjax.Pose(position, quat), obstacle, lpjax.Pose(jnp.zeros(3))).value

    v1 = run(jnp.asarray(pos), jnp.asarray(200.0))
    np.testing.assert_allclose(np.asarray(v1), np.asarray(full.value), rtol=1e-12)
    before = run._cache_size()
    run(jnp.asarray(pos) + 0.5, jnp.asarray(50.0))  # new values, same shapes: no compile
    assert run._cache_size() == before


def test_eager_batches_of_every_size_share_one_compiled_program():
    """Every eager batch, below or above a chunk, runs through the one program of one
    chunk (computing only the tiles that hold pairs): five batch sizes (1 pair to 8
    chunks) compile at most that one program, none of them the traced one, and give
    the bits of the pairs evaluated in a batch of their own with another chunk size
    (another program)."""
    from lpjax.collision.clearance import _clearance_eager, _clearance_flat

    robot = lpjax.Cuboid((2.0, 1.0, 1.0), 20.0)
    obstacle = lpjax.Cuboid(OBSTACLE_HL, 20.0)
    _, pos, quat = random_poses(1000, seed=9)
    before = _clearance_eager._cache_size()
    before_traced = _clearance_flat._cache_size()
    runs = {}
    for n in (1, 50, 300, 700, 1000):  # chunk_size=128: 2 tiles (the least) per call
        runs[n] = clearance(
            robot, lpjax.Pose(pos[:n], quat[:n]), obstacle, lpjax.Pose(np.zeros(3)), chunk_size=128
        )
    assert _clearance_eager._cache_size() - before <= 1
    assert _clearance_flat._cache_size() == before_traced
    alone = clearance(
        robot, lpjax.Pose(pos[650:700], quat[650:700]), obstacle, lpjax.Pose(np.zeros(3))
    )
    for n in (700, 1000):
        got = np.asarray(runs[n].value)[650:700]
        assert got.tobytes() == np.asarray(alone.value).tobytes()
    assert np.asarray(runs[50].value).tobytes() == np.asarray(runs[1000].value)[:50].tobytes()
    assert np.asarray(runs[1].value).tobytes() == np.asarray(runs[300].value)[:1].tobytes()
    assert isinstance(runs[300].value, jax.Array) and runs[300].value.shape == (300,)


def _run_two_devices(code: str) -> str:
    env = dict(os.environ)
    env["XLA_FLAGS"] = env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"
    env["JAX_PLATFORMS"] = "cpu"
    proc = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc.stdout


def test_sharded_batch_is_split_across_devices():
    """A batch sharded over two CPU devices is computed one half per device (the
    kernel's outputs stay sharded, where a replicated loop would gather them), eager
    calls spread themselves over both devices, and both agree with one device."""
    code = """
        import json, importlib
        import numpy as np, jax, jax.numpy as jnp
        from jax.sharding import Mesh, NamedSharding, PartitionSpec
        from scipy.spatial.transform import Rotation
        import lpjax
        C = importlib.import_module("lpjax.collision.clearance")
        assert len(jax.devices()) == 2 and C._lanes() == 2
        rng = np.random.default_rng(0)
        # two tiles per device: the traced batch needs no padding, so the outputs of
        # a user's jit are the kernel's own (sharded, or gathered by a replicated loop)
        n = 4 * C.TILE["regular"]
        assert C._num_tiles(n, C.DEFAULT_CHUNK_SIZE, C.TILE["regular"], 2) == 4
        pos = rng.uniform(-8, 8, (n, 3))
        quat = Rotation.random(n, random_state=0).as_quat()[:, [3, 0, 1, 2]]
        robot = lpjax.Cuboid((2.0, 1.0, 1.0), 200.0)
        obstacle = lpjax.Cuboid((10.0, 2.0, 5.0), 200.0)
        op = lpjax.Pose(np.zeros(3))
        sh = NamedSharding(Mesh(np.array(jax.devices()), ("pairs",)), PartitionSpec("pairs"))
        def run(p, q):
            return C.clearance(robot, lpjax.Pose(p, q), obstacle, op).value
        value = jax.jit(run)(jax.device_put(pos, sh), jax.device_put(quat, sh))
        assert value.sharding.spec == PartitionSpec("pairs"), value.sharding
        assert [s.data.shape[0] for s in value.addressable_shards] == [n // 2, n // 2]
        # the eager program too, on one chunk per device: the pairs fill the first k
        # tiles of each lane (kp pairs), only those are computed
        _, leaves = C._leaves(robot, lpjax.Pose(pos, quat), obstacle, op)
        chunk = C.DEFAULT_CHUNK_SIZE
        k = -(-n // (2 * C.TILE["regular"]))
        kp = k * C.TILE["regular"]
        assert 2 * kp == n and kp < chunk  # a lane's last tiles hold no pairs
        full = []
        for x in leaves:
            x = np.asarray(x).reshape((2, kp) + x.shape[1:])  # lane-major halves
            x = np.concatenate([x, np.repeat(x[:, :1], chunk - kp, 1)], 1)
            full.append(jax.device_put(x.reshape((2 * chunk,) + x.shape[2:]), sh))
        # (the arguments as clearance passes them: the eager call below reuses this program)
        ev = C._clearance_eager(
            tuple(full), jnp.asarray(k, jnp.int32), bent=False,
            iters=jnp.asarray(10, jnp.int32), pieces=1, starts=1, lanes=2,
        )[0]
        n_eager = C._clearance_eager._cache_size()
        assert ev.sharding.spec == PartitionSpec("pairs"), ev.sharding
        assert [s.data.shape[0] for s in ev.addressable_shards] == [chunk, chunk]
        eager = np.asarray(run(pos, quat))
        assert C._clearance_eager._cache_size() == n_eager  # the same program
        ev = np.asarray(ev).reshape(2, chunk)[:, :kp].reshape(-1)[:n]
        np.testing.assert_array_equal(ev, eager)
        # a batch that fills the second lane's tile with copies of its first pair only
        # partly: the same program, and each pair's bits wherever it lands
        part = np.asarray(run(pos[:300], quat[:300]))
        assert C._clearance_eager._cache_size() == n_eager
        np.testing.assert_array_equal(part, eager[:300])
        # a user's own jit compiles the kernel in another context: last bits only
        np.testing.assert_allclose(np.asarray(value), eager, rtol=1e-12, atol=1e-14)
        print(json.dumps(eager.tolist()))
        """
    two = np.array(json.loads(_run_two_devices(code).strip().splitlines()[-1]))
    n = 4 * importlib.import_module("lpjax.collision.clearance").TILE["regular"]
    rng = np.random.default_rng(0)
    pos = rng.uniform(-8, 8, (n, 3))
    quat = Rotation.random(n, random_state=0).as_quat()[:, [3, 0, 1, 2]]
    one = clearance(
        lpjax.Cuboid((2.0, 1.0, 1.0), 200.0),
        lpjax.Pose(pos, quat),
        lpjax.Cuboid((10.0, 2.0, 5.0), 200.0),
        lpjax.Pose(np.zeros(3)),
    )
    assert bool(np.all(one.converged))
    np.testing.assert_allclose(two, np.asarray(one.value), rtol=1e-12, atol=1e-14)


def test_padding_gives_every_lane_at_least_two_tiles():
    num_tiles = importlib.import_module("lpjax.collision.clearance")._num_tiles
    for lanes in (1, 2, 3, 8):
        for n in (1, 63, 64, 65, 1000, 5000, 100_000):
            t = num_tiles(n, 1024, 64, lanes)
            assert t % lanes == 0 and t // lanes >= 2 and t * 64 >= n, (n, lanes, t)
    # one device: the buckets as before lanes (powers of two up to a chunk of 16 tiles,
    # whole chunks beyond); two: the same per lane
    expect = {1: [2, 2, 2, 2, 16, 80, 1568], 2: [4, 4, 4, 4, 16, 96, 1568]}
    for lanes, tiles in expect.items():
        got = [num_tiles(n, 1024, 64, lanes) for n in (1, 63, 64, 65, 1000, 5000, 100_000)]
        assert got == tiles, (lanes, got)


def test_an_empty_batch_gives_empty_results():
    """Zero pairs, eager and under jit: empty fields of the right shapes and dtypes
    (padding had no first pair to copy, and failed inside numpy / jax)."""
    robot = lpjax.Cuboid((2.0, 1.0, 1.0), 20.0)
    obstacle = lpjax.Cuboid(OBSTACLE_HL, 20.0)

    def run(position):
        return clearance(robot, lpjax.Pose(position), obstacle, lpjax.Pose(jnp.zeros(3)))

    for c in (run(np.zeros((0, 2, 3))), jax.jit(run)(jnp.zeros((0, 2, 3)))):
        assert c.value.shape == (0, 2) and c.point.shape == (0, 2, 3)
        assert c.multiplier.shape == (0, 2) and c.converged.dtype == bool
        assert c.iterations.shape == (0, 2) and c.iterations.dtype == jnp.int32


def test_bad_input_raises_clear_errors():
    robot = lpjax.Cuboid((2.0, 1.0, 1.0), 200.0)
    obstacle = lpjax.Cuboid(OBSTACLE_HL, 200.0)
    with pytest.raises(ValueError, match="robot_pose.position batch \\(3,\\).*obstacle_pose"):
        clearance(robot, lpjax.Pose(np.zeros((3, 3))), obstacle, lpjax.Pose(np.zeros((2, 3))))
    bad_pose = build(
        lpjax.Pose, position=jnp.array([np.nan, 0.0, 0.0]), quaternion=jnp.array([1.0, 0, 0, 0])
    )
    with pytest.raises(ValueError, match="robot_pose.position"):
        clearance(robot, bad_pose, obstacle, lpjax.Pose(np.zeros(3)))
    with pytest.raises(ValueError, match="obstacle: expected lpjax.Cuboid"):
        clearance(
            robot,
            lpjax.Pose(np.zeros(3)),
            lpjax.BentCuboid((5, 1, 1), 0.2),
            lpjax.Pose(np.zeros(3)),
        )
    with pytest.raises(ValueError, match="robot: expected"):
        clearance("box", lpjax.Pose(np.zeros(3)), obstacle, lpjax.Pose(np.zeros(3)))
    with pytest.raises(ValueError, match="robot_pose: expected an lpjax.Pose"):
        clearance(robot, np.zeros(3), obstacle, lpjax.Pose(np.zeros(3)))
    with pytest.raises(ValueError, match="p >= 2|2 <= p"):
        clearance(
            lpjax.Cuboid((2, 1, 1), 1.5), lpjax.Pose(np.zeros(3)), obstacle, lpjax.Pose(np.zeros(3))
        )
    with pytest.raises(ValueError, match="chunk_size"):
        clearance(robot, lpjax.Pose(np.zeros(3)), obstacle, lpjax.Pose(np.zeros(3)), chunk_size=0)


def test_every_iteration_count_runs_one_compiled_program():
    """``iterations`` is traced: the planner's retry with more Newton steps (and any
    user's choice) reuses the program of the default count, and still changes the
    result (fewer steps: a larger residual on a slow pair)."""
    from lpjax.collision.clearance import _clearance_eager
    from lpjax.geometry import Cuboid
    from lpjax.se3 import Pose

    rng = np.random.default_rng(5)
    pos = rng.uniform(-3.0, 3.0, (16, 3))
    robot, obstacle = Cuboid((2.0, 1.0, 1.0), 10.0), Cuboid((1.5, 1.0, 0.5), 8.0)
    before = _clearance_eager._cache_size()
    runs = {
        it: lpjax.clearance(robot, Pose(pos), obstacle, Pose(np.zeros(3)), iterations=it)
        for it in (1, 3, 40)
    }
    assert _clearance_eager._cache_size() - before <= 1
    assert not np.array_equal(np.asarray(runs[1].value), np.asarray(runs[40].value))
    assert np.all(np.asarray(runs[1].iterations) <= 1)
    assert np.asarray(runs[40].converged).all()


def _regular_frames(n, seed):
    """(leaves, a, b) of n regular pairs: the oracle's near-contact and broad poses."""
    from test_clearance_oracle import sample_poses

    C = importlib.import_module("lpjax.collision.clearance")
    _, pos, quat = sample_poses(n, seed)
    robot = lpjax.Cuboid((2.0, 1.0, 1.0), 200.0)
    obstacle = lpjax.Cuboid(OBSTACLE_HL, 200.0)
    pose_o = lpjax.Pose.from_axis_angle((1.0, 1.0, 0.0), np.pi / 4)
    _, th = C._leaves(robot, lpjax.Pose(pos, quat), obstacle, pose_o)
    th = tuple(jnp.asarray(t) for t in th)
    a, b = jax.vmap(C._frame)(th)
    return (robot, obstacle, pose_o, pos, quat), th, a, b


def test_box_seed_is_the_30_direction_box_dual_with_exact_zeros():
    """The scalar box dual picks the maximum (and the first maximising direction) of
    the general 30-direction form, on random frames and on axis-aligned ones (where
    candidates tie); its robot-frame direction A^T d is exact, so the Newton seed is
    the same eagerly and under jit (a computed A^T d with a 1e-17 component moved a
    p = 200 support point by 0.8 of a face between the two)."""
    S = importlib.import_module("lpjax.collision._solver")
    _, th, a, b = _regular_frames(2000, seed=3)
    a = jnp.concatenate([a, jnp.broadcast_to(jnp.eye(3), (8, 3, 3))])
    b = jnp.concatenate([b, jnp.asarray(np.random.default_rng(0).normal(size=(8, 3)) * 8)])
    s_r, s_o = jnp.array([2.0, 1.0, 1.0]), jnp.asarray(OBSTACLE_HL)

    def general(a, b):
        d, ok = S.seed_directions(a)
        phi = S.box_dual(a, b, s_r, s_o, d, ok)
        k = jnp.argmax(phi)
        return phi[k], d[k]

    phi_g, d_g = jax.vmap(general)(a, b)
    phi, d, atd = jax.vmap(lambda a, b: S.box_seed(a, b, s_r, s_o))(a, b)
    np.testing.assert_allclose(np.asarray(phi), np.asarray(phi_g), rtol=0, atol=1e-12)
    d_unit = np.asarray(d) / np.linalg.norm(np.asarray(d), axis=1, keepdims=True)
    np.testing.assert_allclose(d_unit, np.asarray(d_g), rtol=0, atol=1e-12)
    np.testing.assert_allclose(
        np.asarray(atd), np.einsum("nji,nj->ni", np.asarray(a), np.asarray(d)), atol=1e-14
    )
    # Exact zeros wherever the candidate's structure puts them: e_j (two in d), a_i
    # (two in A^T d), e_j x a_i (one in each); axis-aligned frames, where e_j wins
    # and A^T d = e_j, have all four.
    zeros = np.sum(np.asarray(d) == 0.0, axis=1) + np.sum(np.asarray(atd) == 0.0, axis=1)
    assert np.all(zeros >= 2)
    assert np.all(zeros[-8:] == 4)

    hl_r, p_r, k_r, _, _, hl_o, p_o, _, _ = th

    def seed(a, b, hl_r, p_r, k_r, hl_o, p_o):
        consts = S.curve_consts(p_r) + S.curve_consts(p_o)
        return S._seed_regular(a, b, hl_r, p_r, k_r, hl_o, p_o, consts)

    args = (a[:2000], b[:2000], hl_r, p_r, k_r, hl_o, p_o)
    eager = np.asarray(jax.vmap(seed)(*args))
    traced = np.asarray(jax.jit(jax.vmap(seed))(*args))
    np.testing.assert_allclose(traced, eager, rtol=0, atol=1e-9)


def test_compacted_newton_gives_each_pair_its_own_iterates():
    """A tile in which more pairs are still iterating after the common evaluations
    than one compacted group holds (so several groups run, each with empty slots at
    the end) gives every pair the iterates it gets from a plain loop over the whole
    tile (the same stopping rule, no gathering), and bit for bit the results it gets
    alone in a tile."""
    C = importlib.import_module("lpjax.collision.clearance")
    S = importlib.import_module("lpjax.collision._solver")
    tile = C.TILE["regular"]
    (robot, obstacle, pose_o, pos, quat), th, a, b = _regular_frames(3000, seed=8)
    first = clearance(robot, lpjax.Pose(pos, quat), obstacle, pose_o)
    its = np.asarray(first.iterations)
    slow = np.nonzero(its >= S.COMPACT_AFTER)[0]
    fast = np.nonzero(its < S.COMPACT_AFTER)[0]
    n_slow = 2 * S.COMPACT_SLOTS + 5
    assert len(slow) >= n_slow, len(slow)
    pick = np.random.default_rng(1).permutation(
        np.concatenate([slow[:n_slow], fast[: tile - n_slow]])
    )
    ths = tuple(t[pick] for t in th)

    hl_r, p_r, k_r, _, _, hl_o, p_o, _, _ = ths
    at, bt = a[pick], b[pick]
    iters = C.DEFAULT_ITERATIONS["regular"]
    consts = jax.vmap(lambda pr, po: S.curve_consts(pr) + S.curve_consts(po))(p_r, p_o)
    x0 = jax.vmap(S._seed_regular)(at, bt, hl_r, p_r, k_r, hl_o, p_o, consts)

    def cols(z):
        return tuple(z[:, i] for i in range(z.shape[1]))

    soa = (
        tuple(cols(at[:, j]) for j in range(3)),
        cols(bt),
        cols(hl_r),
        p_r,
        cols(hl_o),
        p_o,
        consts,
    )
    xs, n, rn = jax.jit(lambda x, s: S._newton_compact(x, s, iters))(cols(x0), soa)

    body = jax.vmap(lambda x, n, rn, s: S._until_converged(x, n, rn, s, iters))

    def plain(x):
        st = (x, jnp.zeros((tile,), jnp.int32), jnp.full((tile,), jnp.inf), jnp.ones((tile,), bool))
        return jax.lax.while_loop(lambda st: jnp.any(st[3]), lambda st: body(*st[:3], soa), st)

    xr, nr, rnr, _ = jax.jit(plain)(cols(x0))
    assert np.sum(np.asarray(n) >= S.COMPACT_AFTER) > S.COMPACT_SLOTS
    np.testing.assert_array_equal(np.asarray(n), np.asarray(nr))
    np.testing.assert_allclose(np.stack(xs), np.stack(xr), rtol=0, atol=1e-12)
    assert np.all((np.asarray(rn) <= S.TOL) == (np.asarray(rnr) <= S.TOL))

    batch = clearance(robot, lpjax.Pose(pos[pick], quat[pick]), obstacle, pose_o)
    for i in range(0, tile, 37):
        alone = clearance(robot, lpjax.Pose(pos[pick[i]], quat[pick[i]]), obstacle, pose_o)
        for field in ("value", "point", "multiplier", "iterations"):
            got = np.asarray(getattr(batch, field))[i]
            assert got.tobytes() == np.asarray(getattr(alone, field)).tobytes(), (i, field)


def test_bent_starts_stop_when_converged_with_the_iterates_of_a_full_count():
    """The starts of bent pairs are swept in gathered groups (``_newton_lanes``): with
    more unfinished starts than one group holds (several groups, the last with empty
    slots), every start gets the iterates and count it gets when its own group of
    ``BENT_SLOTS`` starts is iterated without gathering, and a pair gets bit for bit
    the results it gets alone; the starts that converge stop early, with the point
    that the full fixed count of Newton steps reaches (to rounding: the step after
    TOL), and the others stop at the count."""
    C = importlib.import_module("lpjax.collision.clearance")
    S = importlib.import_module("lpjax.collision._solver")
    (robot, obstacle, pose_o, pos, quat), th, a, b = _regular_frames(12, seed=4)
    n = a.shape[0]
    s_r = jnp.broadcast_to(jnp.array([2.0, 1.0, 1.0]), (n, 3))
    s_o = jnp.broadcast_to(jnp.asarray(OBSTACLE_HL), (n, 3))
    p_r = jnp.full((n,), 200.0)
    p_o = jnp.full((n,), 200.0)
    kappa = jnp.asarray(np.linspace(-0.6, 0.6, n))
    args = (a, b, s_r, p_r, kappa, s_o, p_o)
    x0s, consts = jax.jit(jax.vmap(lambda *z: S._bent_seeds(*z, pieces=8, starts=10)))(*args)
    k = x0s.shape[1]
    lanes, slots = n * k, S.BENT_SLOTS
    assert lanes > 2 * slots and lanes % slots != 0
    per = jax.tree.map(lambda z: jnp.repeat(z, k, axis=0), args + (consts,))
    x0 = x0s.reshape(lanes, 8)
    iters = C.DEFAULT_ITERATIONS["bent"]
    xs, cnt, rn = jax.jit(lambda x, s: S._newton_lanes(x, s, iters, slots))(x0, per)

    body = jax.vmap(lambda x, n, rn, d, s: S._until_converged_bent(x, n, rn, d, s, iters))
    pad = -lanes % slots

    def padded(z):
        return jnp.concatenate([z, jnp.repeat(z[-1:], pad, axis=0)]).reshape(
            (-1, slots) + z.shape[1:]
        )

    def own_group(g):  # one group of consecutive starts, iterated as it is
        x, s = g
        z = jnp.zeros((slots,), bool)
        st = (x, jnp.zeros((slots,), jnp.int32), jnp.full((slots,), jnp.inf), z, ~z)
        return jax.lax.while_loop(lambda st: jnp.any(st[4]), lambda st: body(*st[:4], s), st)

    xr, nr, rnr, _, _ = jax.jit(lambda g: jax.lax.map(own_group, g))(
        (padded(x0), jax.tree.map(padded, per))
    )
    np.testing.assert_array_equal(np.asarray(cnt), np.asarray(nr).reshape(-1)[:lanes])
    assert np.asarray(xs).tobytes() == np.asarray(xr).reshape(-1, 8)[:lanes].tobytes()
    assert np.asarray(rn).tobytes() == np.asarray(rnr).reshape(-1)[:lanes].tobytes()

    bent = lpjax.BentCuboid((2.0, 1.0, 1.0), 0.35, 200.0)
    batch = clearance(bent, lpjax.Pose(pos, quat), obstacle, pose_o)
    for i in range(0, n, 5):
        alone = clearance(bent, lpjax.Pose(pos[i], quat[i]), obstacle, pose_o)
        for field in ("value", "point", "multiplier", "iterations"):
            got = np.asarray(getattr(batch, field))[i]
            assert got.tobytes() == np.asarray(getattr(alone, field)).tobytes(), (i, field)

    def fixed(x, s):  # every start the full count, as a loop over it would
        def step(_, x):
            dx, _, _ = S._step(x, *s)
            x_new, finite = S._damped_update(list(x), list(dx))
            return jnp.where(finite, jnp.stack(x_new), x)

        x = jax.lax.fori_loop(0, iters, step, x)
        return x, S._step(x, *s)[1]

    xf, rf = jax.jit(jax.vmap(fixed))(x0, per)
    cnt, rn = np.asarray(cnt), np.asarray(rn)
    done = rn <= S.TOL
    assert np.sum(done & (cnt < iters // 2)) > lanes // 2  # most stop well before the count
    assert np.any(cnt == iters) and np.all(cnt[~done] == iters)
    both = done & (np.asarray(rf) <= S.TOL)
    assert np.sum(both) > 0.7 * lanes
    # the converged point is the full count's (chart coordinates, O(1))
    np.testing.assert_allclose(np.asarray(xs)[both], np.asarray(xf)[both], rtol=0, atol=1e-12)


def test_top_k_by_argmax_passes_equals_lax_top_k():
    """The bent seeding's selection (``_top_k``, argmax passes instead of XLA:CPU's
    sorting TopK) gives lax.top_k's values and indices: ties to the lower index,
    -inf entries last in index order (the box dual's excluded candidates), a row of
    only -inf; vmapped and jitted, at the seeding's sizes (240 box-dual candidates,
    10 kept; 470 grid points, 8 kept) and a small row with k = 1."""
    S = importlib.import_module("lpjax.collision._solver")
    rng = np.random.default_rng(0)
    for n, k in ((240, 10), (470, 8), (12, 1)):
        rows = rng.normal(size=(60, n))
        rows[::3] = np.round(rows[::3], 1)  # many ties
        rows[1::4][rng.random((len(rows[1::4]), n)) < 0.5] = -np.inf
        rows[5] = -np.inf
        rows = jnp.asarray(rows)
        want_v, want_i = jax.vmap(lambda r, k=k: jax.lax.top_k(r, k))(rows)
        got_v, got_i = jax.jit(jax.vmap(lambda r, k=k: S._top_k(r, k)))(rows)
        np.testing.assert_array_equal(np.asarray(got_i), np.asarray(want_i))
        np.testing.assert_array_equal(np.asarray(got_v), np.asarray(want_v))
        ties = [np.unique(np.asarray(v)).size < k for v in want_v]
        assert k == 1 or sum(ties) > 5
