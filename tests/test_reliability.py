"""Reliability of ``clearance`` (issue 6): numerical extremes, chunking, determinism, bad input.

The small-sample twin of benchmarks/fuzz.py (which runs >= 10^6 poses per family):
the same sampler (p in {2, ..., 1000}, curvature in {-1, ..., 1} where valid,
aspect ratios 1:1000, centre distances log-uniform in [1e-9, 1e6], random
rotations), seeded. The independent references are: ``numpy.isfinite`` for the
finiteness claims, an evaluation in the smallest chunks (another compiled program)
for the default-chunked one, the bytes of a
second evaluation (in this process and in two fresh interpreters) for
determinism, and central finite differences for the forward-mode gradient (so
the gradient check cannot pass with a gradient that is finite but wrong, e.g.
identically zero).

Gradients use forward mode (``jax.jvp`` along the three axes, the rows of
``jax.jacfwd``): reverse mode of ``clearance`` is a known open issue of the
collision layer.

Non-finite input: eager calls raise ``ValueError``; under ``jit`` the pair gets a
NaN value and ``converged = False`` (the last tests).
"""

from __future__ import annotations

import hashlib
import importlib.util
import pathlib
import subprocess
import sys
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import lpjax
from lpjax._pytree import build
from lpjax.collision.clearance import DEFAULT_CHUNK_SIZE
from lpjax.geometry import BentCuboid, Cuboid, Sphere
from lpjax.se3 import Pose

ROOT = pathlib.Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("lpjax_bench_fuzz", ROOT / "benchmarks" / "fuzz.py")
fuzz = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(fuzz)

POSES_PER_FAMILY = 500  # 6 families -> 3000 poses
SEED = 20260613
# The smallest chunks: two tiles per lane and call (chunk_size is rounded up to that), so
# many calls of another compiled program than the default's; for regular robots the
# program of test_clearance's chunked calls (the persistent compilation cache serves it).
SMALL_CHUNK = 64


def _unit_rows(rng: np.random.Generator, n: int, k: int) -> np.ndarray:
    """n Gaussian rows of length k scaled to unit norm: uniformly random unit
    quaternions (k = 4) or directions (k = 3)."""
    x = rng.normal(size=(n, k))
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def _concat(samples: list[dict]) -> dict:
    out = {"robot_kind": samples[0]["robot_kind"]}
    for key in samples[0]:
        if key != "robot_kind":
            out[key] = np.concatenate([s[key] for s in samples])
    return out


def _take(s: dict, n: int) -> dict:
    return {k: (v[:n] if isinstance(v, np.ndarray) else v) for k, v in s.items()}


@pytest.fixture(scope="module", params=fuzz.ROBOTS)
def sampled(request):
    """All three obstacle families for one robot kind, in one batch, default chunking:
    one call per chunk of the one program that every eager batch runs
    (test_clearance_oracle's included, so the compilation is shared)."""
    rng = np.random.default_rng([SEED, fuzz.ROBOTS.index(request.param)])
    fams = [f for f in fuzz.FAMILIES if f[0] == request.param]
    s = _concat([fuzz.sample(f, POSES_PER_FAMILY, rng) for f in fams])
    perm = rng.permutation(len(s["r_p"]))  # mix the families in the gradient subsample
    s = {k: (v[perm] if isinstance(v, np.ndarray) else v) for k, v in s.items()}
    robot, obstacle = fuzz.make_robot(s), fuzz.make_obstacle(s)
    rp, op = Pose(s["r_pos"], s["r_q"]), Pose(s["o_pos"], s["o_q"])
    c = lpjax.clearance(robot, rp, obstacle, op)
    return s, (robot, rp, obstacle, op), c


def test_sampler_covers_the_extremes(sampled):
    s, _, _ = sampled
    assert set(np.unique(s["r_p"])) == set(fuzz.P_VALUES)
    dist = np.linalg.norm(s["r_pos"] - s["o_pos"], axis=1)
    assert dist.min() < 1e-7 and dist.max() > 1e4
    ratio = s["r_hl"].max(1) / s["r_hl"].min(1)
    assert ratio.max() >= 999.0
    if s["robot_kind"] == "BentCuboid":
        assert set(np.unique(s["kappa"])) == set(fuzz.CURVATURES)
        for hl, k in zip(s["r_hl"], s["kappa"], strict=True):  # only valid bends drawn
            fuzz.check_bend_validity(hl, k)


def test_invalid_bends_are_skipped_explicitly():
    valid, skipped = fuzz.bent_combos()
    assert {(s["half_lengths"], s["curvature"]) for s in skipped} == {
        ((1.0, 1.0, 1e-3), -1.0),
        ((1.0, 1.0, 1e-3), 1.0),
        ((1000.0, 1.0, 1.0), -1.0),
        ((1000.0, 1.0, 1.0), -0.5),
        ((1000.0, 1.0, 1.0), 0.5),
        ((1000.0, 1.0, 1.0), 1.0),
    }
    # |kappa| = 1 is drawn for the base robot (1, .5, .5).
    assert (0, 1.0) in valid and (0, -1.0) in valid


def test_fuzz_outputs_finite(sampled):
    _, _, c = sampled
    for name in ("value", "point", "multiplier"):
        arr = np.asarray(getattr(c, name))
        assert np.isfinite(arr).all(), f"{name}: {int((~np.isfinite(arr)).sum())} non-finite"
    # value is N_o of an actual body point: never negative.
    assert (np.asarray(c.value) >= 0).all()


def _value_fn(robot, obstacle, op, q):
    def value(x):
        return lpjax.clearance(robot, Pose(x, q), obstacle, op).value

    return value


def test_fuzz_forward_gradient_finite_and_matches_finite_differences(sampled):
    """d value / d robot position by forward mode (three ``jax.jvp`` on the whole batch,
    i.e. the rows of ``jacfwd``; every pair is independent), against central FD."""
    s, (robot, rp, obstacle, op), c0 = sampled
    pos, q = jnp.asarray(s["r_pos"]), jnp.asarray(s["r_q"])
    value = _value_fn(robot, obstacle, op, q)
    n = pos.shape[0]
    eye = np.eye(3)
    jac = np.stack(
        [
            np.asarray(jax.jvp(value, (pos,), (jnp.broadcast_to(eye[i], (n, 3)),))[1])
            for i in range(3)
        ],
        axis=1,
    )
    assert np.isfinite(jac).all(), int((~np.isfinite(jac)).any(1).sum())
    # Independent check on the well-conditioned pairs: centre distance 0.1 .. 100,
    # converged, not in contact, and the value smooth there (FD at h and 2h agree).
    # The finite differences are taken on the pairs that pass the first three tests
    # only (about 1 in 10 here): eager results do not depend on the batch, so these
    # are the bits the whole batch would give for them.
    dist = np.linalg.norm(s["r_pos"] - s["o_pos"], axis=1)
    pre = np.asarray(c0.converged) & (np.asarray(c0.value) > 1.05) & (dist > 0.1) & (dist < 1e2)
    idx = np.flatnonzero(pre)
    robot_s, _, obstacle_s, op_s = _subset(sampled, idx)
    value_s = _value_fn(robot_s, obstacle_s, op_s, q[idx])
    pos_s, jac_s = pos[idx], jac[idx]
    h = 1e-6 * np.maximum(dist[idx], 1.0)
    fds = []
    for scale in (1.0, 2.0):
        cols = []
        for axis in range(3):
            e = np.zeros((idx.size, 3))
            e[:, axis] = scale * h
            diff = np.asarray(value_s(pos_s + e)) - np.asarray(value_s(pos_s - e))
            cols.append(diff / (2 * scale * h))
        fds.append(np.stack(cols, 1))
    scale_g = np.maximum(np.abs(fds[0]).max(1, keepdims=True), 1e-3)
    ok = (np.abs(fds[0] - fds[1]) / scale_g).max(1) < 1e-4
    assert ok.sum() >= 50, "too few well-conditioned pairs to compare"
    err = (np.abs(jac_s - fds[0]) / scale_g).max(1)
    assert err[ok].max() < 1e-4, np.sort(err[ok])[-5:]
    # The gradient is not trivially zero where the bodies are apart.
    assert (np.abs(jac_s[ok]).max(1) > 1e-6).all()


FIELDS = ("value", "point", "multiplier", "converged", "iterations")


def _assert_bit_identical(got, ref, idx=None, what=""):
    """Every field of ``got`` equals ``ref`` (restricted to ``idx``) bit for bit."""
    for name in FIELDS:
        a = np.asarray(getattr(ref, name))
        a = a if idx is None else a[idx]
        b = np.asarray(getattr(got, name))
        assert a.dtype == b.dtype and a.shape == b.shape, (what, name)
        same = a.view(np.uint8).reshape(a.shape[0], -1) == b.view(np.uint8).reshape(b.shape[0], -1)
        bad = np.where(~same.all(1))[0]
        assert bad.size == 0, f"{what} {name}: {bad.size} pairs differ, e.g. {bad[:5]}"


def _subset(sampled, idx):
    s, _, _ = sampled
    t = {k: (v[idx] if isinstance(v, np.ndarray) else v) for k, v in s.items()}
    rp, op = Pose(t["r_pos"], t["r_q"]), Pose(t["o_pos"], t["o_q"])
    return fuzz.make_robot(t), rp, fuzz.make_obstacle(t), op


@pytest.fixture(scope="module")
def chunk_pair(sampled):
    _, (robot, rp, obstacle, op), chunked = sampled  # default chunks, one call each
    assert rp.position.shape[0] > DEFAULT_CHUNK_SIZE  # so `chunked` took several calls
    c = lpjax.clearance(robot, rp, obstacle, op, chunk_size=SMALL_CHUNK)
    return c, chunked


def test_default_chunks_equal_smallest_chunks_where_converged(chunk_pair):
    c, chunked = chunk_pair
    conv = np.asarray(c.converged)
    assert conv.mean() > 0.8
    _assert_bit_identical(chunked, c, what="default vs smallest chunks")


def test_default_chunks_equal_smallest_chunks_all_pairs(chunk_pair):
    """Bit-identical on every pair, the non-converged ones included (where a last-bit
    difference of the vectorised code would grow to ~1e-4), ``iterations`` too."""
    c, chunked = chunk_pair
    assert (~np.asarray(c.converged)).sum() >= 10  # the pairs this test is about
    _assert_bit_identical(chunked, c, what="default vs smallest chunks")


def test_result_independent_of_batch_size_and_position(sampled):
    """The non-converged pairs (and a few converged ones) evaluated alone (n = 1) and
    as a small batch in reverse order give the bits of the full batch."""
    _, _, c = sampled
    conv = np.asarray(c.converged)
    idx = np.concatenate([np.where(~conv)[0], np.where(conv)[0][:5]])[::-1]
    sub = lpjax.clearance(*_subset(sampled, idx))
    _assert_bit_identical(sub, c, idx, what=f"sub-batch of {idx.size}")
    for i in [*np.where(~conv)[0][:3], np.where(conv)[0][0]]:
        one = lpjax.clearance(*_subset(sampled, np.array([i])))
        _assert_bit_identical(one, c, np.array([i]), what=f"pair {i} alone")
        # Unbatched (scalar batch shape) too.
        robot, rp, obstacle, op = _subset(sampled, i)
        alone = lpjax.clearance(robot, rp, obstacle, op)
        assert alone.value.shape == ()
        assert np.asarray(alone.value).tobytes() == np.asarray(c.value)[i].tobytes()
        assert int(alone.iterations) == int(np.asarray(c.iterations)[i])


def _digest(c) -> str:
    h = hashlib.sha256()
    for name in ("value", "point", "multiplier", "converged", "iterations"):
        h.update(np.ascontiguousarray(np.asarray(getattr(c, name))).tobytes())
    return h.hexdigest()


def test_deterministic_in_process(sampled):
    _, (robot, rp, obstacle, op), c = sampled
    again = lpjax.clearance(robot, rp, obstacle, op)
    assert _digest(again) == _digest(c)


_DET_SCRIPT = r"""
import hashlib, sys
import numpy as np
import lpjax
from lpjax.geometry import Cuboid
from lpjax.se3 import Pose
rng = np.random.default_rng(7)
pos = rng.uniform(-3.0, 3.0, size=(257, 3))
q = rng.normal(size=(257, 4))
q /= np.linalg.norm(q, axis=1, keepdims=True)
c = lpjax.clearance(Cuboid((1.0, 0.5, 0.2), 10.0), Pose(pos, q), Cuboid((0.4, 0.4, 0.9), 4.0),
                    Pose(np.array([0.1, -0.2, 0.3])), chunk_size=64)
h = hashlib.sha256()
for name in ("value", "point", "multiplier", "converged", "iterations"):
    h.update(np.ascontiguousarray(np.asarray(getattr(c, name))).tobytes())
print(h.hexdigest())
"""


def test_deterministic_across_processes():
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", _DET_SCRIPT], stdout=subprocess.PIPE, stderr=subprocess.PIPE
        )
        for _ in range(2)
    ]
    digests = []
    for p in procs:
        out, err = p.communicate(timeout=300)
        assert p.returncode == 0, err.decode()
        digests.append(out.decode().strip().splitlines()[-1])
    assert len(digests[0]) == 64
    assert digests[0] == digests[1]


# ----------------------------------------------------------------------------- bad input
ROBOT = Cuboid((1.0, 0.5, 0.5), 10.0)
OBST = Sphere(0.5)


def test_non_finite_robot_pose_rejected():
    bad = build(Pose, position=jnp.array([np.nan, 0.0, 0.0]), quaternion=jnp.array([1.0, 0, 0, 0]))
    with pytest.raises(ValueError, match=r"robot_pose\.position"):
        lpjax.clearance(ROBOT, bad, OBST, Pose(np.zeros(3)))
    badq = build(Pose, position=jnp.zeros(3), quaternion=jnp.array([np.inf, 0.0, 0.0, 0.0]))
    with pytest.raises(ValueError, match=r"robot_pose\.quaternion"):
        lpjax.clearance(ROBOT, badq, OBST, Pose(np.zeros(3)))
    # The Pose constructor itself refuses too, naming its argument.
    with pytest.raises(ValueError, match="position"):
        Pose(np.array([0.0, np.inf, 0.0]))


def test_non_finite_obstacle_pose_rejected():
    bad = build(Pose, position=jnp.array([0.0, 0.0, np.inf]), quaternion=jnp.array([1.0, 0, 0, 0]))
    with pytest.raises(ValueError, match=r"obstacle_pose\.position"):
        lpjax.clearance(ROBOT, Pose(np.zeros(3)), OBST, bad)


def test_non_finite_shape_parameters_rejected():
    robot = build(Cuboid, half_lengths=jnp.array([1.0, np.nan, 1.0]), p=jnp.asarray(4.0))
    with pytest.raises(ValueError, match=r"robot\.half_lengths"):
        lpjax.clearance(robot, Pose(np.zeros(3)), OBST, Pose(np.ones(3)))
    bent = build(
        BentCuboid,
        half_lengths=jnp.array([1.0, 0.5, 0.5]),
        curvature=jnp.asarray(np.inf),
        p=jnp.asarray(4.0),
    )
    with pytest.raises(ValueError, match=r"robot\.curvature"):
        lpjax.clearance(bent, Pose(np.zeros(3)), OBST, Pose(np.ones(3)))


def test_mismatched_batch_shapes_rejected():
    rp = Pose(np.zeros((5, 3)))
    op = Pose(np.ones((4, 3)))
    with pytest.raises(ValueError, match=r"robot_pose\.position batch \(5,\).*obstacle_pose"):
        lpjax.clearance(ROBOT, rp, OBST, op)


@pytest.mark.parametrize(
    ("robot", "robot_pose", "obstacle", "name"),
    [
        ("box", Pose(np.zeros(3)), OBST, "robot"),
        (ROBOT, Pose(np.zeros(3)), np.ones(3), "obstacle"),
        (ROBOT, np.zeros(3), OBST, "robot_pose"),
        (ROBOT, Pose(np.zeros(3)), BentCuboid((1.0, 0.5, 0.5), 0.5, 4.0), "obstacle"),
    ],
)
def test_non_shape_objects_rejected(robot, robot_pose, obstacle, name):
    with pytest.raises(ValueError, match=rf"^{name}:"):
        lpjax.clearance(robot, robot_pose, obstacle, Pose(np.ones(3)))


def test_obstacle_pose_not_a_pose_rejected():
    with pytest.raises(ValueError, match=r"^obstacle_pose:"):
        lpjax.clearance(ROBOT, Pose(np.zeros(3)), OBST, {"position": np.zeros(3)})


# ----------------------------------------------------------------------------- NaN under jit
@jax.jit
def _jitted_clearance(pos):
    return lpjax.clearance(ROBOT, Pose(pos), OBST, Pose(jnp.array([3.0, 0.0, 0.0])))


def test_jitted_nan_pose_propagates_or_flags():
    """Under jit the eager checks cannot run (tracers): a non-finite pose gives a NaN
    value, point and multiplier and ``converged = False``, never a finite value."""
    good = _jitted_clearance(jnp.zeros(3))
    assert float(good.value) > 1.0 and bool(good.converged)  # 3 - 1 - 0.5 apart
    for bad_pos in ([np.nan, 0.0, 0.0], [0.0, np.inf, 0.0], [-np.inf] * 3, [np.nan] * 3):
        bad = _jitted_clearance(jnp.array(bad_pos))
        assert np.isnan(float(bad.value)), (bad_pos, float(bad.value))
        assert not bool(bad.converged), bad_pos
        assert np.isnan(np.asarray(bad.point)).all() and np.isnan(float(bad.multiplier))


@jax.jit
def _jitted_batch(pos, quat, obstacle_p):
    obstacle = build(Cuboid, half_lengths=jnp.array([0.4, 0.6, 0.5]), p=obstacle_p)
    return lpjax.clearance(ROBOT, Pose(pos, quat), obstacle, Pose(jnp.array([0.5, 0.0, 0.0])))


def test_jitted_non_finite_entries_flag_only_their_pairs():
    rng = np.random.default_rng(3)
    pos = rng.uniform(-3.0, 3.0, size=(40, 3))
    q = _unit_rows(rng, 40, 4)
    p_o = np.full(40, 6.0)
    ref = _jitted_batch(pos, q, p_o)
    assert np.isfinite(np.asarray(ref.value)).all()
    pos_b, q_b, p_b = pos.copy(), q.copy(), p_o.copy()
    pos_b[3, 1] = np.nan
    q_b[17, 0] = np.inf
    p_b[29] = np.nan  # a shape parameter
    bad = _jitted_batch(pos_b, q_b, p_b)
    flagged = np.zeros(40, bool)
    flagged[[3, 17, 29]] = True
    value = np.asarray(bad.value)
    assert np.isnan(value[flagged]).all() and not np.asarray(bad.converged)[flagged].any()
    # The other pairs are untouched, bit for bit (same compiled function).
    _assert_bit_identical(
        types.SimpleNamespace(**{f: np.asarray(getattr(bad, f))[~flagged] for f in FIELDS}),
        ref,
        np.where(~flagged)[0],
        what="finite pairs next to non-finite ones",
    )


@pytest.mark.parametrize(
    "robot", [Cuboid((2.0, 1.0, 1.0), 200.0), BentCuboid((2.0, 1.0, 1.0), 0.3, 10.0)]
)
def test_far_pairs_report_the_obstacle_norm_of_their_separation(robot):
    """Regression: pairs ~1e308 apart reported value 0 ('touching'), most of them as
    converged: the Lp kernels' 1 / m was a flushed subnormal beyond 2^1022, and a
    bent iterate that overflowed got N_o(NaN) = 0. So far apart the body is below
    the rounding of A v + b: the minimum is N_o(b) to rounding, whether or not the
    Newton iteration could converge (``converged`` may be False there)."""
    obstacle = Cuboid((10.0, 2.0, 5.0), 200.0)
    op = Pose(jnp.zeros(3))
    for d in (1e100, 1e300, 5e307, 1e308):
        pos = jnp.array([[d, 0.0, 0.0], [d, d, 0.0], [0.0, 0.0, -d]])
        c = lpjax.clearance(robot, Pose(pos), obstacle, op)
        # N_o(b) exactly: one non-zero coordinate, or (d/2)(1 + 0.2^200)^(1/200)
        np.testing.assert_allclose(c.value, [d / 10, d / 2, d / 5], rtol=1e-14, err_msg=str(d))


@pytest.mark.parametrize(
    "robot", [Cuboid((2.0, 1.0, 1.0), 200.0), BentCuboid((2.0, 1.0, 1.0), 0.3, 10.0)]
)
def test_far_pairs_converge_to_the_rounding_of_their_separation(robot):
    """Pairs 1e8 - 1e14 apart (random directions and orientations): the frame
    residual A v + b - t w cannot fall below ~eps |b|, so an absolute 1e-8 test
    called 6 % of them unconverged at 1e8 and ~all beyond 1e10. With the tolerance
    max(1e-8, 64 eps |b|) every pair that converges 1e4 apart converges there too
    (a pair on a flat p = 200 face may not at any distance), and the values are
    N_o(b) up to the robot's extent: |N_o(b + A v) - N_o(b)| <= |v| / sigma_min(o)
    <= 3 / 2, and N_o(b) >= d / 10."""
    rng = np.random.default_rng(8)
    q = _unit_rows(rng, 64, 4)
    dirs = _unit_rows(rng, 64, 3)
    obstacle = Cuboid((10.0, 2.0, 5.0), 200.0)
    op = Pose(jnp.zeros(3))
    near = np.asarray(lpjax.clearance(robot, Pose(dirs * 1e4, q), obstacle, op).converged)
    assert near.mean() > 0.9
    for d in (1e8, 1e11, 1e14):
        c = lpjax.clearance(robot, Pose(dirs * d, q), obstacle, op)
        lost = near & ~np.asarray(c.converged)
        assert not lost.any(), (d, np.where(lost)[0])
        n_b = np.asarray(lpjax.geometry.lp_norm(dirs * d, obstacle.half_lengths, 200.0))
        np.testing.assert_allclose(c.value, n_b, rtol=1.5 * 10 / d, atol=0)


@pytest.mark.parametrize(("p_robot", "p_obstacle"), [(200.0, 2.0), (2.0, 200.0), (4.0, 200.0)])
def test_unequal_exponents_converge_by_default(p_robot, p_obstacle):
    """Regression: with unequal exponents (a p = 200 robot against a sphere or
    ellipsoid, an ellipsoid against a p = 200 box) 0.2-0.3 % of random regular pairs
    need 11-15 Newton iterations, and the old default of 10 left them unconverged
    (23-26 of these 8000), with values above the minimum (robot p = 1000 against
    p = 7.3: by 9.6 % and 79 % in two probes). The default count now converges all
    but a few; those that do converge are checked against the surface minimum
    sampled on a grid (an upper bound of the minimum, tight to the grid's
    resolution)."""
    rng = np.random.default_rng(7)
    n = 8000
    q = _unit_rows(rng, n, 4)
    pose = Pose(jnp.asarray(rng.normal(size=(n, 3)) * 3.0), jnp.asarray(q))
    robot = Cuboid((2.0, 1.0, 0.5), p_robot)
    obstacle = Cuboid((3.0, 1.5, 1.0), p_obstacle)
    op = Pose(jnp.zeros(3))
    c = lpjax.clearance(robot, pose, obstacle, op)
    conv = np.asarray(c.converged)
    assert (~conv).sum() <= 4, np.flatnonzero(~conv)
    # a subsample against the sampled surface: the solver's value is never above it
    pts = robot.surface_points(40)
    idx = rng.choice(np.flatnonzero(conv), 64, replace=False)
    sampled = jax.vmap(lambda p, q: jnp.min(obstacle.level(Pose(p, q).apply(pts))))(
        pose.position[idx], pose.quaternion[idx]
    )
    value = np.asarray(c.value)[idx]
    assert np.all(value <= np.asarray(sampled) * (1 + 1e-9)), np.max(value - sampled)
