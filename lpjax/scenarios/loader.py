"""TOML scenario files: parsing and validation (never executes code).

Errors raise :class:`ScenarioError` (a ``ValueError``) with one line naming the
file, the field and what is allowed. The schema is documented in
``lpjax/scenarios/SCHEMA.md`` and by the built-in files next to this module.
"""

from __future__ import annotations

import math
import sys
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from ..geometry.shapes import max_valid_curvature
from .model import (
    CONSTRAINT_FORMS,
    MODELS,
    ROBOT_KINDS,
    SHAPE_KINDS,
    BoundsSpec,
    CostSpec,
    ObstacleSpec,
    PlannerSpec,
    PoseSpec,
    RobotSpec,
    Scenario,
    ShapeSpec,
)

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

#: Resource limits on scenario files (absurd sizes are rejected, not attempted).
MAX_OBSTACLES = 256
MAX_COLLOCATION = 2000
MAX_CONTROL_POINTS = 400
MAX_ITERATIONS = 100_000
MAX_COORD = 1e6
MAX_P = 1000.0


class ScenarioError(ValueError):
    """A scenario file (or dict) is invalid; the message names file and field."""


class _Ctx:
    def __init__(self, source: str):
        self.source = source

    def fail(self, fld: str, msg: str) -> ScenarioError:
        return ScenarioError(f"{self.source}: {fld}: {msg}")


def _table(ctx: _Ctx, d: Any, fld: str, allowed: dict[str, bool]) -> dict[str, Any]:
    """Check ``d`` is a table whose keys are in ``allowed`` (value: required?)."""
    if not isinstance(d, dict):
        raise ctx.fail(fld, f"expected a table, got {type(d).__name__}")
    unknown = sorted(set(d) - set(allowed))
    if unknown:
        raise ctx.fail(
            f"{fld}.{unknown[0]}" if fld else unknown[0],
            f"unknown key; allowed keys: {', '.join(sorted(allowed))}",
        )
    for k, req in allowed.items():
        if req and k not in d:
            raise ctx.fail(f"{fld}.{k}" if fld else k, "missing required field")
    return d


def _real(
    ctx: _Ctx, v: Any, fld: str, lo: float = -math.inf, hi: float = math.inf, lo_open: bool = False
) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ctx.fail(fld, f"expected a number, got {type(v).__name__} {v!r}")
    x = float(v)
    if not math.isfinite(x):
        raise ctx.fail(fld, f"must be finite, got {x!r}")
    if x < lo or x > hi or (lo_open and x == lo):
        lo_s = f"{lo:g} {'<' if lo_open else '<='} " if lo > -math.inf else ""
        hi_s = f" <= {hi:g}" if hi < math.inf else ""
        raise ctx.fail(fld, f"must satisfy {lo_s}value{hi_s}, got {x!r}")
    return x


def _int(ctx: _Ctx, v: Any, fld: str, lo: int, hi: int) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise ctx.fail(fld, f"expected an integer, got {type(v).__name__} {v!r}")
    if not lo <= v <= hi:
        raise ctx.fail(fld, f"must satisfy {lo} <= value <= {hi}, got {v}")
    return int(v)


def _vec(ctx: _Ctx, v: Any, fld: str, n: int, **kw: Any) -> tuple[float, ...]:
    if not isinstance(v, list) or len(v) != n:
        raise ctx.fail(fld, f"expected a list of {n} numbers, got {v!r}")
    return tuple(_real(ctx, x, f"{fld}[{i}]", **kw) for i, x in enumerate(v))


def _str(ctx: _Ctx, v: Any, fld: str, choices: tuple[str, ...] | None = None) -> str:
    if not isinstance(v, str):
        raise ctx.fail(fld, f"expected a string, got {type(v).__name__} {v!r}")
    if choices is not None and v not in choices:
        raise ctx.fail(fld, f"must be one of {', '.join(choices)}; got {v!r}")
    return v


def _interval(ctx: _Ctx, v: Any, fld: str) -> tuple[float, float]:
    lo, hi = _vec(ctx, v, fld, 2, lo=-MAX_COORD, hi=MAX_COORD)
    if not lo <= hi:
        raise ctx.fail(fld, f"expected [lower, upper] with lower <= upper, got {v!r}")
    return (lo, hi)


_POSE_KEYS = {
    "position": True,
    "quaternion": False,
    "axis": False,
    "angle": False,
    "angle_deg": False,
}


def _pose(ctx: _Ctx, d: Any, fld: str, extra: dict[str, bool] | None = None) -> PoseSpec:
    allowed = dict(_POSE_KEYS)
    allowed.update(extra or {})
    _table(ctx, d, fld, allowed)
    pos = _vec(ctx, d["position"], f"{fld}.position", 3, lo=-MAX_COORD, hi=MAX_COORD)
    has_q = "quaternion" in d
    has_aa = "axis" in d or "angle" in d or "angle_deg" in d
    if has_q and has_aa:
        raise ctx.fail(fld, "give either quaternion or axis with angle/angle_deg, not both")
    if has_q:
        q = np.array(_vec(ctx, d["quaternion"], f"{fld}.quaternion", 4))
        n = float(np.linalg.norm(q))
        if abs(n - 1.0) > 1e-6:
            raise ctx.fail(
                f"{fld}.quaternion", f"must be a unit quaternion (w, x, y, z), |q| = {n!r}"
            )
        return PoseSpec(pos, tuple(float(x) for x in q / n))  # type: ignore[arg-type]
    if has_aa:
        if "axis" not in d:
            raise ctx.fail(f"{fld}.axis", "missing (required with angle)")
        if ("angle" in d) == ("angle_deg" in d):
            raise ctx.fail(fld, "give exactly one of angle (radians) or angle_deg")
        axis = np.array(_vec(ctx, d["axis"], f"{fld}.axis", 3, lo=-MAX_COORD, hi=MAX_COORD))
        n = float(np.linalg.norm(axis))
        if n == 0.0:
            raise ctx.fail(f"{fld}.axis", "must be a non-zero vector")
        if "angle" in d:
            ang = _real(ctx, d["angle"], f"{fld}.angle", -1e3, 1e3)
        else:
            ang = math.radians(_real(ctx, d["angle_deg"], f"{fld}.angle_deg", -1e5, 1e5))
        axis = axis / n
        q = (math.cos(ang / 2), *(math.sin(ang / 2) * axis))
        return PoseSpec(pos, tuple(float(x) for x in q))  # type: ignore[arg-type]
    return PoseSpec(pos)


_SHAPE_KEYS = {"kind": True, "half_lengths": False, "radius": False, "p": False, "model": False}


def _shape(ctx: _Ctx, d: dict[str, Any], fld: str, kinds: tuple[str, ...]) -> ShapeSpec:
    kind = _str(ctx, d["kind"], f"{fld}.kind", kinds)
    if kind == "sphere":
        if "radius" not in d or "half_lengths" in d:
            raise ctx.fail(fld, "a sphere takes radius (and no half_lengths)")
        r = _real(ctx, d["radius"], f"{fld}.radius", 0.0, MAX_COORD, lo_open=True)
        hl = (r, r, r)
    else:
        if "half_lengths" not in d or "radius" in d:
            raise ctx.fail(fld, f"a {kind} takes half_lengths (and no radius)")
        hl = _vec(
            ctx, d["half_lengths"], f"{fld}.half_lengths", 3, lo=0.0, hi=MAX_COORD, lo_open=True
        )
    if kind in ("sphere", "ellipsoid"):
        if "p" in d and float(d["p"]) != 2.0:
            raise ctx.fail(f"{fld}.p", f"a {kind} is the Lp body with p = 2; omit p")
        return ShapeSpec(kind, hl, 2.0, "lp")  # type: ignore[arg-type]
    p = _real(ctx, d.get("p", 200.0), f"{fld}.p", 1.0, MAX_P)
    model = _str(ctx, d.get("model", "lp"), f"{fld}.model", MODELS)
    return ShapeSpec(kind, hl, p, model)  # type: ignore[arg-type]


def parse_scenario(data: dict[str, Any], source: str = "<dict>") -> Scenario:
    """Validate a parsed TOML document and build the :class:`Scenario`."""
    ctx = _Ctx(source)
    _table(
        ctx,
        data,
        "",
        {
            "name": True,
            "description": False,
            "robot": True,
            "obstacles": True,
            "start": True,
            "goal": True,
            "bounds": False,
            "cost": False,
            "planner": False,
        },
    )
    name = _str(ctx, data["name"], "name")
    desc = _str(ctx, data.get("description", ""), "description")

    rd = _table(
        ctx,
        data["robot"],
        "robot",
        {
            **_SHAPE_KEYS,
            "velocity_direction": False,
            "curvature_start": False,
            "curvature_goal": False,
            "curvature_bounds": False,
        },
    )
    rshape = _shape(ctx, rd, "robot", ROBOT_KINDS)
    e0 = _vec(ctx, rd.get("velocity_direction", [1.0, 0.0, 0.0]), "robot.velocity_direction", 3)
    if abs(float(np.linalg.norm(e0)) - 1.0) > 1e-9:
        raise ctx.fail("robot.velocity_direction", f"must be a unit vector, got {list(e0)}")
    if rshape.kind == "bent_cuboid":
        for k in ("curvature_start", "curvature_goal", "curvature_bounds"):
            if k not in rd:
                raise ctx.fail(f"robot.{k}", "missing (required for a bent_cuboid robot)")
        kb = _interval(ctx, rd["curvature_bounds"], "robot.curvature_bounds")
        kmax = max_valid_curvature(rshape.effective_half_lengths())
        k0 = _real(ctx, rd["curvature_start"], "robot.curvature_start", kb[0], kb[1])
        kf = _real(ctx, rd["curvature_goal"], "robot.curvature_goal", kb[0], kb[1])
        for k, v in (("curvature_start", k0), ("curvature_goal", kf)):
            if abs(v) >= kmax:
                raise ctx.fail(
                    f"robot.{k}",
                    f"|curvature| must be < {kmax:.6g} for these "
                    f"half-lengths (inner radius > 0, bend angle < 2 pi), got {v!r}",
                )
    else:
        for k in ("curvature_start", "curvature_goal", "curvature_bounds"):
            if k in rd:
                raise ctx.fail(f"robot.{k}", "only a bent_cuboid robot has a curvature")
        k0 = kf = 0.0
        kb = (0.0, 0.0)
    robot = RobotSpec(rshape, e0, k0, kf, kb)  # type: ignore[arg-type]

    obs_list = data["obstacles"]
    if not isinstance(obs_list, list):
        raise ctx.fail("obstacles", "expected an array of tables ([[obstacles]])")
    if len(obs_list) > MAX_OBSTACLES:
        raise ctx.fail("obstacles", f"at most {MAX_OBSTACLES} obstacles, got {len(obs_list)}")
    obstacles = []
    names: set[str] = set()
    for i, od in enumerate(obs_list):
        fld = f"obstacles[{i}]"
        _table(ctx, od, fld, {**_SHAPE_KEYS, **_POSE_KEYS, "name": False})
        oname = _str(ctx, od.get("name", f"obstacle{i}"), f"{fld}.name")
        if oname in names or oname == "robot":
            raise ctx.fail(f"{fld}.name", f"must be unique and not 'robot', got {oname!r}")
        names.add(oname)
        shape = _shape(ctx, od, fld, SHAPE_KINDS)
        pose = _pose(ctx, {k: v for k, v in od.items() if k in _POSE_KEYS}, fld)
        obstacles.append(ObstacleSpec(oname, shape, pose))

    start = _pose(ctx, data["start"], "start")
    goal = _pose(ctx, data["goal"], "goal")

    bd = _table(ctx, data.get("bounds", {}), "bounds", {"speed": False, "omega": False})
    bounds = BoundsSpec(
        _interval(ctx, bd.get("speed", [-30.0, 30.0]), "bounds.speed"),
        _interval(ctx, bd.get("omega", [-math.pi / 2, math.pi / 2]), "bounds.omega"),
    )
    for f_, (lo, hi) in (("bounds.speed", bounds.speed), ("bounds.omega", bounds.omega)):
        if not (lo < 0.0 < hi):
            raise ctx.fail(f_, f"must contain 0 strictly inside, got [{lo}, {hi}]")

    cd = _table(
        ctx, data.get("cost", {}), "cost", {"curvature_weight": False, "rotation_weight": False}
    )
    cost = CostSpec(
        _real(ctx, cd.get("curvature_weight", 0.0), "cost.curvature_weight", 0.0, 1e6),
        _real(ctx, cd.get("rotation_weight", 0.01), "cost.rotation_weight", 0.0, 1e6),
    )

    default = PlannerSpec()
    pdd = _table(
        ctx,
        data.get("planner", {}),
        "planner",
        {f: False for f in PlannerSpec.__dataclass_fields__},
    )
    sched = pdd.get("p_schedule", list(default.p_schedule))
    if not isinstance(sched, list) or not sched:
        raise ctx.fail("planner.p_schedule", "expected a non-empty list of exponents >= 1")
    sched_t = tuple(
        _real(ctx, x, f"planner.p_schedule[{i}]", 1.0, MAX_P) for i, x in enumerate(sched)
    )
    if any(b <= a for a, b in zip(sched_t, sched_t[1:], strict=False)):
        raise ctx.fail("planner.p_schedule", f"must be strictly increasing, got {list(sched_t)}")
    planner = PlannerSpec(
        collocation=_int(
            ctx,
            pdd.get("collocation", default.collocation),
            "planner.collocation",
            4,
            MAX_COLLOCATION,
        ),
        degree=_int(ctx, pdd.get("degree", default.degree), "planner.degree", 1, 7),
        control_points=_int(
            ctx,
            pdd.get("control_points", default.control_points),
            "planner.control_points",
            4,
            MAX_CONTROL_POINTS,
        ),
        p_schedule=sched_t,
        constraint_form=_str(
            ctx,
            pdd.get("constraint_form", default.constraint_form),
            "planner.constraint_form",
            CONSTRAINT_FORMS,
        ),
        dense_samples=_int(
            ctx, pdd.get("dense_samples", default.dense_samples), "planner.dense_samples", 1, 1000
        ),
        max_iterations=_int(
            ctx,
            pdd.get("max_iterations", default.max_iterations),
            "planner.max_iterations",
            1,
            MAX_ITERATIONS,
        ),
        time_limit=_real(
            ctx,
            pdd.get("time_limit", default.time_limit),
            "planner.time_limit",
            0.0,
            86400.0,
            lo_open=True,
        ),
        tolerance=_real(
            ctx, pdd.get("tolerance", default.tolerance), "planner.tolerance", 1e-12, 1e-1
        ),
    )
    if planner.control_points <= planner.degree:
        raise ctx.fail(
            "planner.control_points",
            f"must exceed planner.degree = {planner.degree}, got {planner.control_points}",
        )
    return Scenario(
        name=name,
        description=desc,
        robot=robot,
        obstacles=tuple(obstacles),
        start=start,
        goal=goal,
        bounds=bounds,
        cost=cost,
        planner=planner,
        source=source,
    )


def builtin_names() -> list[str]:
    """Names of the scenarios shipped with lpjax."""
    files = resources.files("lpjax.scenarios")
    return sorted(f.name[:-5] for f in files.iterdir() if f.name.endswith(".toml"))


def load_scenario(name_or_path: str | Path) -> Scenario:
    """Load a built-in scenario by name (e.g. ``"paper-rigid"``) or a TOML file by path."""
    s = str(name_or_path)
    path = Path(s)
    if s in builtin_names():
        text = (resources.files("lpjax.scenarios") / f"{s}.toml").read_text()
        source = f"{s}.toml (built-in)"
    elif path.is_file():
        if path.stat().st_size > 4 * 1024 * 1024:
            raise ScenarioError(f"{s}: file larger than 4 MiB; not a scenario")
        text = path.read_text()
        source = s
    else:
        raise ScenarioError(
            f"{s}: no such file and not a built-in scenario; "
            f"built-ins: {', '.join(builtin_names())}"
        )
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError(f"{source}: not valid TOML: {e}") from None
    return parse_scenario(data, source)
