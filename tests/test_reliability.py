"""Reliability of ``clearance`` (issue 6): numerical extremes, chunking, determinism, bad input.

The small-sample twin of benchmarks/fuzz.py (which runs >= 10^6 poses per family):
the same sampler (p in {2, ..., 1000}, curvature in {-1, ..., 1} where valid,
aspect ratios 1:1000, centre distances log-uniform in [1e-9, 1e6], random
rotations), seeded. The independent references are: ``numpy.isfinite`` for the
finiteness claims, an unchunked evaluation for the chunked one, the bytes of a
second evaluation (in this process and in two fresh interpreters) for
determinism, and central finite differences for the forward-mode gradient (so
the gradient check cannot pass with a gradient that is finite but wrong, e.g.
identically zero).

Gradients use forward mode (``jax.jvp`` along the three axes, the rows of
``jax.jacfwd``): reverse mode of ``clearance`` is a known open issue of the
collision layer.

Documented NaN behaviour under ``jit`` (measured by the last test): see there.
"""

from __future__ import annotations

import hashlib
import importlib.util
import pathlib
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import lpjax
from lpjax._pytree import build
from lpjax.geometry import BentCuboid, Cuboid, Sphere
from lpjax.se3 import Pose

ROOT = pathlib.Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("lpjax_bench_fuzz", ROOT / "benchmarks" / "fuzz.py")
fuzz = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(fuzz)

POSES_PER_FAMILY = 500  # 6 families -> 3000 poses
SEED = 20260613
UNCHUNKED = 1 << 20  # chunk_size above the batch: one vmap, no lax.map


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
    """All three obstacle families for one robot kind, in one batch (one compilation)."""
    rng = np.random.default_rng([SEED, fuzz.ROBOTS.index(request.param)])
    fams = [f for f in fuzz.FAMILIES if f[0] == request.param]
    s = _concat([fuzz.sample(f, POSES_PER_FAMILY, rng) for f in fams])
    perm = rng.permutation(len(s["r_p"]))  # mix the families in the gradient subsample
    s = {k: (v[perm] if isinstance(v, np.ndarray) else v) for k, v in s.items()}
    robot, obstacle = fuzz.make_robot(s), fuzz.make_obstacle(s)
    rp, op = Pose(s["r_pos"], s["r_q"]), Pose(s["o_pos"], s["o_q"])
    c = lpjax.clearance(robot, rp, obstacle, op, chunk_size=UNCHUNKED)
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
        return lpjax.clearance(robot, Pose(x, q), obstacle, op, chunk_size=UNCHUNKED).value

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
    # Same batch shape as ``sampled``: the compiled primal is reused.
    dist = np.linalg.norm(s["r_pos"] - s["o_pos"], axis=1)
    ok = np.asarray(c0.converged) & (np.asarray(c0.value) > 1.05) & (dist > 0.1) & (dist < 1e2)
    h = 1e-6 * np.maximum(dist, 1.0)
    fds = []
    for scale in (1.0, 2.0):
        cols = []
        for axis in range(3):
            e = np.zeros((n, 3))
            e[:, axis] = scale * h
            diff = np.asarray(value(pos + e)) - np.asarray(value(pos - e))
            cols.append(diff / (2 * scale * h))
        fds.append(np.stack(cols, 1))
    scale_g = np.maximum(np.abs(fds[0]).max(1, keepdims=True), 1e-3)
    ok &= (np.abs(fds[0] - fds[1]) / scale_g).max(1) < 1e-4
    assert ok.sum() >= 50, "too few well-conditioned pairs to compare"
    err = (np.abs(jac - fds[0]) / scale_g).max(1)
    assert err[ok].max() < 1e-4, np.sort(err[ok])[-5:]
    # The gradient is not trivially zero where the bodies are apart.
    assert (np.abs(jac[ok]).max(1) > 1e-6).all()


def _chunk_compare(sampled):
    _, (robot, rp, obstacle, op), c = sampled  # c: one chunk (chunk_size=UNCHUNKED)
    chunked = lpjax.clearance(robot, rp, obstacle, op, chunk_size=128)  # 12 chunks, padded
    return c, chunked


@pytest.fixture(scope="module")
def chunk_pair(sampled):
    if sampled[0]["robot_kind"] != "Cuboid":
        pytest.skip("chunking is robot-independent (lax.map over vmap); one compile suffices")
    return _chunk_compare(sampled)


def test_chunked_equals_unchunked_where_converged(chunk_pair):
    c, chunked = chunk_pair
    np.testing.assert_array_equal(np.asarray(chunked.converged), np.asarray(c.converged))
    conv = np.asarray(c.converged)
    assert conv.mean() > 0.8
    # Same per-pair maths; last-bit freedom of vectorisation. ``iterations`` (the step at
    # which the residual first fell below tolerance) is not compared: rounding at that
    # threshold moves it on ~0.5% of pairs (reported to the collision layer).
    for name in ("value", "point", "multiplier"):
        a, b = np.asarray(getattr(c, name))[conv], np.asarray(getattr(chunked, name))[conv]
        np.testing.assert_allclose(b, a, rtol=1e-12, atol=1e-12, err_msg=name)


@pytest.mark.xfail(
    strict=True,
    reason="collision-layer bug: on non-converged pairs the returned value depends on the "
    "batch size / chunk (n = 1 vs n >= 2 vectorisation), e.g. 1.7217e-4 vs 1.5637e-4",
)
def test_chunked_equals_unchunked_all_pairs(chunk_pair):
    c, chunked = chunk_pair
    np.testing.assert_allclose(
        np.asarray(chunked.value), np.asarray(c.value), rtol=1e-12, atol=1e-12
    )


def _digest(c) -> str:
    h = hashlib.sha256()
    for name in ("value", "point", "multiplier", "converged", "iterations"):
        h.update(np.ascontiguousarray(np.asarray(getattr(c, name))).tobytes())
    return h.hexdigest()


def test_deterministic_in_process(sampled):
    _, (robot, rp, obstacle, op), c = sampled
    again = lpjax.clearance(robot, rp, obstacle, op, chunk_size=UNCHUNKED)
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


def test_jitted_nan_pose_is_never_reported_safe():
    """Under jit the eager checks cannot run (tracers). Measured behaviour (documented
    here): a NaN robot position gives ``value = 0.0`` with ``converged = True``, i.e.
    "deep contact", which is conservative (never "safe", value > 1) but not flagged."""
    good = _jitted_clearance(jnp.zeros(3))
    assert float(good.value) > 1.0 and bool(good.converged)  # 3 - 1 - 0.5 apart
    for bad_pos in ([np.nan, 0.0, 0.0], [0.0, np.inf, 0.0], [np.nan] * 3):
        bad = _jitted_clearance(jnp.array(bad_pos))
        value = float(bad.value)
        assert not (np.isfinite(value) and value > 1.0), (bad_pos, value)


@pytest.mark.xfail(
    strict=True,
    reason="collision-layer bug: a NaN pose under jit returns value 0.0 with converged=True "
    "(finite and flagged converged); issue 6 asks for a non-finite value or converged=False",
)
def test_jitted_nan_pose_propagates_or_flags():
    bad = _jitted_clearance(jnp.array([np.nan, 0.0, 0.0]))
    assert not (np.isfinite(float(bad.value)) and bool(bad.converged))
