"""TOML scenario files: parsing and validation (never executes code).

Errors raise :class:`ScenarioError` (a ``ValueError``) with one line naming the
file, the field and what is allowed. The schema is documented in
``lpjax/scenarios/SCHEMA.md`` and by the built-in files next to this module.
"""

from __future__ import annotations

import math
import re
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
#: collocation points x obstacles: the number of closest-point blocks in the NLP.
MAX_COLLISION_PAIRS = 20_000
#: collocation x dense_samples x obstacles: clearance evaluations of the dense check.
MAX_DENSE_CHECKS = 2_000_000
MAX_FILE_BYTES = 4 * 1024 * 1024
MAX_DESCRIPTION = 500
#: Scenario and obstacle names: used in output folder names and JSON keys.
NAME_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}")


class ScenarioError(ValueError):
    """A scenario file (or dict) is invalid; the message names file and field."""


class _Ctx:
    def __init__(self, source: str):
        self.source = source

    def fail(self, fld: str, msg: str) -> ScenarioError:
        # One line, always: the CLI prints the message as is.
        return ScenarioError(" ".join(f"{self.source}: {fld}: {msg}".split()))


def _key(k: Any) -> str:
    """A key as shown in a message: plain names as is, anything else quoted and escaped
    (a key with terminal control characters must not reach the terminal raw)."""
    return k if isinstance(k, str) and re.fullmatch(r"[A-Za-z0-9_-]{1,64}", k) else _short(k, 40)


def _short(v: Any, n: int = 60) -> str:
    """repr(v), cut to n characters (an error line must stay one readable line)."""
    r = repr(v)
    return r if len(r) <= n else r[: n - 3] + "..."


def _table(ctx: _Ctx, d: Any, fld: str, allowed: dict[str, bool]) -> dict[str, Any]:
    """Check ``d`` is a table whose keys are in ``allowed`` (value: required?)."""
    if not isinstance(d, dict):
        raise ctx.fail(fld, f"expected a table, got {type(d).__name__}")
    unknown = sorted(set(d) - set(allowed), key=str)
    if unknown:
        key = _key(unknown[0])
        raise ctx.fail(
            f"{fld}.{key}" if fld else key,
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
        raise ctx.fail(fld, f"expected a number, got {type(v).__name__} {_short(v)}")
    try:
        x = float(v)
    except OverflowError:  # a TOML integer beyond float range
        raise ctx.fail(fld, f"must be finite, got an integer of {len(str(v))} digits") from None
    if not math.isfinite(x):
        raise ctx.fail(fld, f"must be finite, got {x!r}")
    if x < lo or x > hi or (lo_open and x == lo):
        lo_s = f"{lo:g} {'<' if lo_open else '<='} " if lo > -math.inf else ""
        hi_s = f" <= {hi:g}" if hi < math.inf else ""
        raise ctx.fail(fld, f"must satisfy {lo_s}value{hi_s}, got {x!r}")
    return x


def _int(ctx: _Ctx, v: Any, fld: str, lo: int, hi: int) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise ctx.fail(fld, f"expected an integer, got {type(v).__name__} {_short(v)}")
    if not lo <= v <= hi:
        raise ctx.fail(fld, f"must satisfy {lo} <= value <= {hi}, got {_short(v)}")
    return int(v)


def _vec(ctx: _Ctx, v: Any, fld: str, n: int, **kw: Any) -> tuple[float, ...]:
    if not isinstance(v, list) or len(v) != n:
        raise ctx.fail(fld, f"expected a list of {n} numbers, got {_short(v)}")
    return tuple(_real(ctx, x, f"{fld}[{i}]", **kw) for i, x in enumerate(v))


def _str(ctx: _Ctx, v: Any, fld: str, choices: tuple[str, ...] | None = None) -> str:
    if not isinstance(v, str):
        raise ctx.fail(fld, f"expected a string, got {type(v).__name__} {_short(v)}")
    if choices is not None and v not in choices:
        raise ctx.fail(fld, f"must be one of {', '.join(choices)}; got {_short(v)}")
    return v


def _name(ctx: _Ctx, v: Any, fld: str) -> str:
    s = _str(ctx, v, fld)
    if not NAME_PATTERN.fullmatch(s):
        raise ctx.fail(
            fld,
            "must be 1-64 characters of letters, digits, '.', '_' or '-', starting with a "
            f"letter or digit; got {_short(s)}",
        )
    return s


def _interval(ctx: _Ctx, v: Any, fld: str) -> tuple[float, float]:
    lo, hi = _vec(ctx, v, fld, 2, lo=-MAX_COORD, hi=MAX_COORD)
    if not lo <= hi:
        raise ctx.fail(fld, f"expected [lower, upper] with lower <= upper, got {_short(v)}")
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
        q = np.array(_vec(ctx, d["quaternion"], f"{fld}.quaternion", 4, lo=-2.0, hi=2.0))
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
        if "p" in d and _real(ctx, d["p"], f"{fld}.p") != 2.0:
            raise ctx.fail(f"{fld}.p", f"a {kind} is the Lp body with p = 2; omit p")
        if "model" in d:
            _str(ctx, d["model"], f"{fld}.model", MODELS)  # exact shapes: either is the same
        return ShapeSpec(kind, hl, 2.0, "lp")  # type: ignore[arg-type]
    p = _real(ctx, d.get("p", 200.0), f"{fld}.p", 1.0, MAX_P)
    model = _str(ctx, d.get("model", "lp"), f"{fld}.model", MODELS)
    return ShapeSpec(kind, hl, p, model)  # type: ignore[arg-type]


#: PlannerSpec fields that parse_scenario validates with field-specific ranges.
_PLANNER_PARSED = frozenset(
    {
        "collocation",
        "degree",
        "control_points",
        "p_schedule",
        "constraint_form",
        "dense_samples",
        "max_iterations",
        "time_limit",
        "tolerance",
    }
)


def _generic_fields(
    ctx: _Ctx, d: dict[str, Any], default: Any, parsed: frozenset[str], table: str
) -> dict[str, Any]:
    """Validate the fields of ``default``'s dataclass that have no dedicated parser.

    A field added to the dataclass (e.g. a new PlannerSpec option) is accepted from
    the file only with the type of its default value (bool, int, finite float,
    string, or list of finite numbers), never ignored silently. Give it a
    dedicated parser with a range when one is known.
    """
    out: dict[str, Any] = {}
    for f in default.__dataclass_fields__:
        if f in parsed or f not in d:
            continue
        v, dv, fld = d[f], getattr(default, f), f"{table}.{f}"
        if isinstance(dv, bool):
            if not isinstance(v, bool):
                raise ctx.fail(fld, f"expected true or false, got {_short(v)}")
            out[f] = v
        elif isinstance(dv, int):
            out[f] = _int(ctx, v, fld, -1_000_000, 1_000_000)
        elif isinstance(dv, float):
            out[f] = _real(ctx, v, fld, -MAX_COORD, MAX_COORD)
        elif isinstance(dv, str):
            out[f] = _str(ctx, v, fld)
        elif isinstance(dv, tuple):
            if not isinstance(v, list) or len(v) > 1000:
                raise ctx.fail(fld, f"expected a list of at most 1000 numbers, got {_short(v)}")
            out[f] = tuple(
                _real(ctx, x, f"{fld}[{i}]", -MAX_COORD, MAX_COORD) for i, x in enumerate(v)
            )
        else:  # pragma: no cover - a field type the loader does not know yet
            raise ctx.fail(fld, "cannot be set from a scenario file")
    return out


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
    name = _name(ctx, data["name"], "name")
    desc = _str(ctx, data.get("description", ""), "description")
    if len(desc) > MAX_DESCRIPTION:
        raise ctx.fail("description", f"at most {MAX_DESCRIPTION} characters, got {len(desc)}")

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
    e0 = _vec(
        ctx,
        rd.get("velocity_direction", [1.0, 0.0, 0.0]),
        "robot.velocity_direction",
        3,
        lo=-2.0,
        hi=2.0,
    )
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
        oname = _name(ctx, od.get("name", f"obstacle{i}"), f"{fld}.name")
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
        ctx, data.get("cost", {}), "cost", {f: False for f in CostSpec.__dataclass_fields__}
    )
    cost = CostSpec(
        _real(ctx, cd.get("curvature_weight", 0.0), "cost.curvature_weight", 0.0, 1e6),
        _real(ctx, cd.get("rotation_weight", 0.01), "cost.rotation_weight", 0.0, 1e6),
        **{
            f: _real(ctx, cd[f], f"cost.{f}", 0.0, 1e6)
            for f in (
                "translation_weight",
                "curvature_rate_weight",
                "time_weight",
                "length_smoothing",
                "curvature_smoothing",
                "quaternion_weight",
            )
            if f in cd
        },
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
        **_generic_fields(ctx, pdd, default, _PLANNER_PARSED, "planner"),
    )
    if planner.control_points <= planner.degree:
        raise ctx.fail(
            "planner.control_points",
            f"must exceed planner.degree = {planner.degree}, got {planner.control_points}",
        )
    n_obs = len(obstacles)
    if planner.collocation * n_obs > MAX_COLLISION_PAIRS:
        raise ctx.fail(
            "planner.collocation",
            f"collocation x obstacles = {planner.collocation} x {n_obs} exceeds "
            f"{MAX_COLLISION_PAIRS} closest-point blocks; use fewer points or obstacles",
        )
    dense = planner.collocation * planner.dense_samples * n_obs
    if dense > MAX_DENSE_CHECKS:
        raise ctx.fail(
            "planner.dense_samples",
            f"collocation x dense_samples x obstacles = {dense} exceeds {MAX_DENSE_CHECKS} "
            "clearance evaluations; lower dense_samples",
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
        try:
            if path.stat().st_size > MAX_FILE_BYTES:
                raise ScenarioError(f"{s}: file larger than 4 MiB; not a scenario")
            text = path.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            raise ScenarioError(f"{s}: not a UTF-8 text file; a scenario is TOML text") from None
        except OSError as e:
            raise ScenarioError(f"{s}: cannot read: {e.strerror}") from None
        source = s
    else:
        raise ScenarioError(
            f"{s}: no such file and not a built-in scenario; "
            f"built-ins: {', '.join(builtin_names())}"
        )
    try:
        data = tomllib.loads(text)
    except ValueError as e:  # TOMLDecodeError, or e.g. an integer of > 4300 digits
        raise ScenarioError(" ".join(f"{source}: not valid TOML: {e}".split())) from None
    except RecursionError:  # arrays nested thousands deep
        raise ScenarioError(f"{source}: not valid TOML: nesting too deep") from None
    return parse_scenario(data, source)


_SAMPLED_JIT: Any = None


def _sampled_min_level(
    robot: Any, robot_pose: Any, obstacle: Any, obstacle_pose: Any, n: int
) -> tuple[float, float]:
    """Brute-force evidence of contact between two posed bodies.

    Returns the minimum of the obstacle's body function over robot surface samples
    and the robot's centre, and the minimum of the robot's body function over
    obstacle surface samples and the obstacle's centre (DESIGN.md item 6: a body
    swallowed whole has no surface point inside the other). A value <= 1 is a
    certificate of contact; a value > 1 is evidence, not proof, of separation.
    Compiled once per pair of shape types (sizes, p and poses are traced).
    """
    import jax

    global _SAMPLED_JIT
    if _SAMPLED_JIT is None:
        _SAMPLED_JIT = jax.jit(_sampled_min_level_impl, static_argnums=4)
    lo_obs, lo_rob = _SAMPLED_JIT(robot, robot_pose, obstacle, obstacle_pose, n)
    return float(lo_obs), float(lo_rob)


def _sampled_min_level_impl(robot: Any, robot_pose: Any, obstacle: Any, obstacle_pose: Any, n: int):
    import jax.numpy as jnp

    rpts = jnp.concatenate([robot.surface_points(n), jnp.zeros((1, 3))])
    opts = jnp.concatenate([obstacle.surface_points(n), jnp.zeros((1, 3))])
    in_obs = obstacle_pose.apply_inverse(robot_pose.apply(rpts))
    in_rob = robot_pose.apply_inverse(obstacle_pose.apply(opts))
    return jnp.min(obstacle.level(in_obs)), jnp.min(robot.level(in_rob))


def check_start_goal(scenario: Scenario, samples: int = 16, exact: bool = True) -> None:
    """Reject a scenario whose robot already touches an obstacle at the start or goal.

    For the robot at the start pose (curvature ``curvature_start``) and at the goal
    pose (``curvature_goal``), with the shape models of the file, each obstacle is
    tested first by brute force (``6 * samples**2`` surface points of each body and
    both centres: a sample inside the other body is a certificate of contact),
    then, with ``exact``, by :func:`lpjax.clearance` (the minimum of the
    obstacle's body function over the robot body; > 1 means no contact). Either
    kind of evidence of contact rejects the scenario.

    Args:
        scenario: a parsed scenario.
        samples: surface grid size per face for the brute-force test.
        exact: also run :func:`lpjax.clearance` (compiled on first use: seconds).
            Shapes with p < 2, which clearance does not support, get the
            brute-force test only.

    Raises:
        ScenarioError: one line naming the scenario file, ``start`` or ``goal``, the
            obstacle and the clearance found.
    """
    _clearance = None
    if exact:
        try:
            from ..collision.clearance import clearance as _clearance
        except ImportError:  # the collision layer is optional for this check
            _clearance = None
    obstacles = scenario.build_obstacles()
    for which, pose_spec, kappa in (
        ("start", scenario.start, scenario.robot.curvature_start),
        ("goal", scenario.goal, scenario.robot.curvature_goal),
    ):
        robot = scenario.build_robot(curvature=kappa)
        rpose = pose_spec.build()

        def reject(name: str, value: float, which: str = which) -> ScenarioError:
            return ScenarioError(
                f"{scenario.source}: {which}: the robot at the {which} pose touches "
                f"obstacle {name!r} (clearance {value:.4g}; must be > 1); "
                f"move {which}.position or the obstacle"
            )

        for spec, (shape, opose) in zip(scenario.obstacles, obstacles, strict=True):
            lo_obs, lo_rob = _sampled_min_level(robot, rpose, shape, opose, samples)
            if min(lo_obs, lo_rob) <= 1.0:
                raise reject(spec.name, lo_obs)
            if _clearance is None or min(float(robot.p), float(shape.p)) < 2.0:
                continue
            c = _clearance(robot, rpose, shape, opose)
            value = float(np.asarray(c.value))
            # value is the body function at an actual robot point, converged or not
            if value <= 1.0:
                raise reject(spec.name, value)
