"""Scenario data model: what a planning problem is, independent of how it is solved.

A scenario is plain, immutable Python data (frozen dataclasses of floats and
tuples) parsed from TOML by :mod:`lpjax.scenarios.loader`. ``build_*`` methods
turn it into lpjax shapes and poses.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

from ..geometry import BentCuboid, Cuboid, Ellipsoid, Shape, Sphere
from ..se3 import Pose

SHAPE_KINDS = ("cuboid", "ellipsoid", "sphere")
ROBOT_KINDS = ("cuboid", "bent_cuboid")
MODELS = ("lp", "enclosing")
CONSTRAINT_FORMS = ("multiplier", "projection")


@dataclass(frozen=True)
class PoseSpec:
    """A pose: position and unit quaternion (w, x, y, z)."""

    position: tuple[float, float, float]
    quaternion: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)

    def build(self) -> Pose:
        return Pose(self.position, self.quaternion)


@dataclass(frozen=True)
class ShapeSpec:
    """An obstacle or robot body.

    ``kind``: cuboid | ellipsoid | sphere (obstacles), cuboid | bent_cuboid (robot).
    ``model``: "lp" uses the Lp body with these half-lengths; "enclosing" scales
    them by 3^(1/p) so that the Lp body contains the real box (DESIGN.md item 8;
    ellipsoids and spheres are exact and ignore it).
    """

    kind: str
    half_lengths: tuple[float, float, float]
    p: float = 200.0
    model: str = "lp"

    @property
    def exact(self) -> bool:
        """True when the Lp body is the real shape (ellipsoids, spheres)."""
        return self.kind in ("ellipsoid", "sphere")

    def effective_half_lengths(self) -> tuple[float, float, float]:
        if self.model == "enclosing" and not self.exact:
            s = 3.0 ** (1.0 / self.p)
            return tuple(h * s for h in self.half_lengths)  # type: ignore[return-value]
        return self.half_lengths

    def build(self, curvature: float = 0.0, p: float | None = None) -> Shape:
        """The lpjax shape; ``p`` overrides the file's p (continuation in p)."""
        pp = self.p if p is None else p
        spec = dataclasses.replace(self, p=pp)
        hl = spec.effective_half_lengths()
        if self.kind == "sphere":
            return Sphere(hl[0])
        if self.kind == "ellipsoid":
            return Ellipsoid(hl)
        if self.kind == "bent_cuboid":
            return BentCuboid(hl, curvature, pp)
        return Cuboid(hl, pp)

    def describe(self) -> str:
        if self.exact:
            return f"{self.kind} {self.half_lengths} (exact, p=2)"
        return f"{self.kind} {self.half_lengths}, p={self.p:g}, model={self.model}"


@dataclass(frozen=True)
class ObstacleSpec:
    name: str
    shape: ShapeSpec
    pose: PoseSpec


@dataclass(frozen=True)
class RobotSpec:
    """The robot. For a bendable robot the curvature is a planned trajectory."""

    shape: ShapeSpec
    velocity_direction: tuple[float, float, float] = (1.0, 0.0, 0.0)  # e0, body frame
    curvature_start: float = 0.0
    curvature_goal: float = 0.0
    curvature_bounds: tuple[float, float] = (0.0, 0.0)

    @property
    def bendable(self) -> bool:
        return self.shape.kind == "bent_cuboid"


@dataclass(frozen=True)
class BoundsSpec:
    speed: tuple[float, float] = (-30.0, 30.0)  # u
    omega: tuple[float, float] = (-math.pi / 2, math.pi / 2)  # each body rate


@dataclass(frozen=True)
class CostSpec:
    """Cost = path length of the centre + curvature_weight * int |kappa| dt
    + rotation_weight * int |omega_tau|^2 dtau (the well-posedness regulariser,
    DESIGN.md item 9; reported separately from the path length)
    + translation_weight * int |p'/L_ref|^2 dtau (spreads the motion evenly over
    tau, so that the collocation nodes cover translation as well as rotation; with
    the rotation term it makes the tau-parametrisation unique)
    + curvature_rate_weight * int (dkappa/dtau)^2 dtau (bendable robots: spreads a bend
    over several nodes, where it would otherwise be squeezed between two of them)
    + time_weight * T_f.

    ``length_smoothing`` (relative to the start-goal distance) and
    ``curvature_smoothing`` smooth |p'| and |kappa| as sqrt(x^2 + eps^2);
    ``quaternion_weight`` weighs the gauge penalty int (|q|^2 - 1)^2 dtau of the
    unnormalised quaternion spline (:mod:`lpjax.trajectory.transcription`).
    """

    curvature_weight: float = 0.0
    rotation_weight: float = 0.01
    translation_weight: float = 0.1
    curvature_rate_weight: float = 0.01
    time_weight: float = 0.0
    length_smoothing: float = 0.01
    curvature_smoothing: float = 0.01
    quaternion_weight: float = 1.0


@dataclass(frozen=True)
class PlannerSpec:
    """Transcription and solver settings (defaults chosen by the planner).

    ``control_points`` per spline should be about ``collocation`` (each collocation
    node adds two lateral-velocity equations; far fewer control points over-determine
    the kinematics). ``safety_margin`` is the initial margin on the obstacle norm at
    the nodes, ``max_refinements`` the number of re-solves with tightened margins after
    a failed dense check, ``penalty_steps`` the Adam steps of the initial penalty phase,
    ``proximal_weight`` the weight of the proximal term on the auxiliary closest points
    (re-centred at every continuation stage; see :mod:`lpjax.planner`).
    """

    collocation: int = 40
    degree: int = 3
    control_points: int = 40
    p_schedule: tuple[float, ...] = (4.0, 6.0, 9.0, 13.5, 20.0)
    constraint_form: str = "multiplier"
    dense_samples: int = 10
    max_iterations: int = 1000
    time_limit: float = 600.0
    tolerance: float = 1e-6
    safety_margin: float = 0.0
    max_refinements: int = 4
    penalty_steps: int = 250
    proximal_weight: float = 1.0


@dataclass(frozen=True)
class Scenario:
    name: str
    robot: RobotSpec
    obstacles: tuple[ObstacleSpec, ...]
    start: PoseSpec
    goal: PoseSpec
    description: str = ""
    bounds: BoundsSpec = field(default_factory=BoundsSpec)
    cost: CostSpec = field(default_factory=CostSpec)
    planner: PlannerSpec = field(default_factory=PlannerSpec)
    source: str = "<memory>"

    def build_obstacles(self, p: float | None = None) -> list[tuple[Shape, Pose]]:
        """(shape, pose) for each obstacle; ``p`` overrides the file's p for Lp cuboids."""
        out = []
        for o in self.obstacles:
            pp = None if (p is None or o.shape.exact) else p
            out.append((o.shape.build(p=pp), o.pose.build()))
        return out

    def build_robot(self, curvature: float = 0.0, p: float | None = None) -> Shape:
        return self.robot.shape.build(curvature=curvature, p=p)

    def shape_models(self) -> dict[str, str]:
        """Human-readable description of every body model used (for results)."""
        d = {"robot": self.robot.shape.describe()}
        for o in self.obstacles:
            d[o.name] = o.shape.describe()
        return d
