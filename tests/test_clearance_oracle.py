"""clearance verdicts against coal's exact collision checking of the real boxes.

The Lp models (p = 200) differ from the boxes they model by less than 0.1 in
every direction for the paper's shapes (DESIGN.md item 8: 0.5 % of the diagonal
at the corners), so the verdict ``value > 1`` must agree with coal's exact box
verdict on every pose farther than 0.1 from contact:

* regular robot (2, 1, 1) vs obstacle (10, 2, 5): coal.distance on two
  coal.Box (full side lengths) is the exact signed distance (negative: the
  penetration depth, via EPA on the two polytopes);
* bent robot: a dense triangle mesh of the real bent box (the unbent box faces
  on a fine grid, mapped by BentCuboid.bend) as coal.BVHModelOBBRSS vs the box.
  Separated poses: coal's distance > 0.1. Colliding poses: the mesh collides
  with the obstacle box shrunk by 0.1 in every half-length, which certifies a
  penetration depth >= 0.1 (every translation shorter than 0.1 keeps the overlap).

With the enclosing models (half-lengths x 3^(1/p), Cuboid.enclosing) the models
contain the boxes, so ``value > 1`` must imply that coal reports no collision,
on every pose.

Poses: half near the obstacle surface (offset along a face normal by -1.5..3),
half anywhere around it, random rotations, seeded.
"""

from __future__ import annotations

import coal
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import lpjax
from lpjax.collision import clearance

OBSTACLE_HL = np.array([10.0, 2.0, 5.0])
OBSTACLE_POSE = lpjax.Pose.from_axis_angle((1.0, 1.0, 0.0), np.pi / 4)
BAND = 0.1


def sample_poses(n, seed, obstacle_hl=OBSTACLE_HL):
    rng = np.random.default_rng(seed)
    half = n // 2
    # near-contact: a point on a face (chosen by area), pushed along its normal
    areas = np.array([obstacle_hl[1] * obstacle_hl[2], obstacle_hl[0] * obstacle_hl[2],
                      obstacle_hl[0] * obstacle_hl[1]])  # fmt: skip
    axis = rng.choice(3, size=half, p=areas / areas.sum())
    sign = rng.choice([-1.0, 1.0], size=half)
    local = rng.uniform(-1.0, 1.0, (half, 3)) * obstacle_hl
    offset = rng.uniform(-1.5, 3.0, half)
    local[np.arange(half), axis] = sign * (obstacle_hl[axis] + offset)
    broad = rng.uniform(-1.0, 1.0, (n - half, 3)) * (obstacle_hl + 6.0)
    local = np.concatenate([local, broad])
    rot_o = np.asarray(OBSTACLE_POSE.rotation_matrix())
    pos = local @ rot_o.T + np.asarray(OBSTACLE_POSE.position)
    rot = Rotation.random(n, random_state=seed)
    return rot.as_matrix(), pos, rot.as_quat()[:, [3, 0, 1, 2]]


def coal_signed_distance(shape, rot, pos, box_hl=OBSTACLE_HL):
    obstacle = coal.Box(*(2.0 * box_hl))
    t_o = coal.Transform3s(
        np.asarray(OBSTACLE_POSE.rotation_matrix()), np.asarray(OBSTACLE_POSE.position)
    )
    req, res = coal.DistanceRequest(), coal.DistanceResult()
    out = np.empty(len(pos))
    for i in range(len(pos)):
        res.clear()
        out[i] = coal.distance(shape, coal.Transform3s(rot[i], pos[i]), obstacle, t_o, req, res)
    return out


def coal_collides(shape, rot, pos, box_hl):
    obstacle = coal.Box(*(2.0 * box_hl))
    t_o = coal.Transform3s(
        np.asarray(OBSTACLE_POSE.rotation_matrix()), np.asarray(OBSTACLE_POSE.position)
    )
    req, res = coal.CollisionRequest(), coal.CollisionResult()
    out = np.empty(len(pos), dtype=bool)
    for i in range(len(pos)):
        res.clear()
        out[i] = coal.collide(shape, coal.Transform3s(rot[i], pos[i]), obstacle, t_o, req, res) > 0
    return out


def test_regular_verdicts_agree_with_coal_boxes():
    n = 20_000
    rot, pos, quat = sample_poses(n, seed=2024)
    robot_box = coal.Box(4.0, 2.0, 2.0)
    d = coal_signed_distance(robot_box, rot, pos)
    poses = lpjax.Pose(pos, quat)
    value = np.asarray(
        clearance(
            lpjax.Cuboid((2.0, 1.0, 1.0), 200.0), poses, lpjax.Cuboid(OBSTACLE_HL, 200.0),
            OBSTACLE_POSE,
        ).value
    )  # fmt: skip
    tested = np.abs(d) > BAND
    near = np.abs(d) <= 1.0
    print(
        f"\nregular: {n} poses, {tested.sum()} with |distance| > {BAND} (tested), "
        f"{(~tested).sum()} in the band, {near.sum()} within 1 of contact, "
        f"{(d < 0).sum()} colliding"
    )
    assert near.sum() > 4000 and (d < -BAND).sum() > 2000 and (d > BAND).sum() > 2000
    disagree = tested & ((value > 1.0) != (d > 0.0))
    assert not disagree.any(), np.where(disagree)[0][:10]
    # enclosing models contain the boxes: safe for the models => safe for the boxes
    value_enc = np.asarray(
        clearance(
            lpjax.Cuboid.enclosing((2.0, 1.0, 1.0), 200.0), poses,
            lpjax.Cuboid.enclosing(OBSTACLE_HL, 200.0), OBSTACLE_POSE,
        ).value
    )  # fmt: skip
    unsafe_claimed_safe = (value_enc > 1.0) & (d <= 0.0)
    assert not unsafe_claimed_safe.any()
    assert (value_enc > 1.0).sum() > 0.3 * n  # the implication is not vacuous


def bent_box_mesh(robot, counts=(121, 13, 13)):
    """Triangle mesh of the real bent box: a grid on each unbent box face, bent by B."""
    s = np.asarray(robot.half_lengths)
    axes = [np.linspace(-1.0, 1.0, c) for c in counts]
    verts, tris = [], []
    for axis in range(3):
        o1, o2 = [i for i in range(3) if i != axis]
        for sign in (-1.0, 1.0):
            g1, g2 = np.meshgrid(axes[o1], axes[o2], indexing="ij")
            pts = np.zeros(g1.shape + (3,))
            pts[..., axis] = sign
            pts[..., o1] = g1
            pts[..., o2] = g2
            base = sum(len(v) for v in verts)
            n1, n2 = g1.shape
            idx = base + np.arange(n1 * n2).reshape(n1, n2)
            a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
            tris.append(np.stack([a, b, c], -1).reshape(-1, 3))
            tris.append(np.stack([a, c, d], -1).reshape(-1, 3))
            verts.append((pts * s).reshape(-1, 3))
    u = np.concatenate(verts)
    v = np.asarray(robot.bend(jnp.asarray(u)))
    tri = np.concatenate(tris).astype(np.int64)
    mesh = coal.BVHModelOBBRSS()
    mesh.beginModel(len(tri), len(v))
    mesh.addVertices(v)
    mesh.addTriangles(tri)
    mesh.endModel()
    return mesh


@pytest.mark.parametrize("kappa", [0.35, -0.5])
def test_bent_verdicts_agree_with_coal_mesh(kappa):
    n = 3000
    rot, pos, quat = sample_poses(n, seed=7 + int(10 * abs(kappa)))
    robot = lpjax.BentCuboid((5.0, 1.0, 1.0), kappa, 200.0)
    mesh = bent_box_mesh(robot)
    d = coal_signed_distance(mesh, rot, pos)
    collides = coal_collides(mesh, rot, pos, OBSTACLE_HL)
    deep = coal_collides(mesh, rot, pos, OBSTACLE_HL - BAND)
    value = np.asarray(
        clearance(
            robot, lpjax.Pose(pos, quat), lpjax.Cuboid(OBSTACLE_HL, 200.0), OBSTACLE_POSE
        ).value
    )
    separated = ~collides & (d > BAND)
    print(
        f"\nbent kappa={kappa}: {n} poses, {separated.sum()} separated by > {BAND}, "
        f"{deep.sum()} penetrating by >= {BAND}, {n - separated.sum() - deep.sum()} in the band"
    )
    assert separated.sum() > 500 and deep.sum() > 500
    assert np.all(value[separated] > 1.0), np.where(separated & (value <= 1.0))[0][:10]
    assert np.all(value[deep] < 1.0), np.where(deep & (value >= 1.0))[0][:10]
