"""Scenario files: the built-ins are geometrically sensible, the loader survives hostile input.

Oracles: coal (exact distances between the real boxes, spheres and ellipsoids)
and brute-force surface sampling of the Lp models, both independent of the
loader and of lpjax.clearance.
"""

from __future__ import annotations

import builtins
import copy
import math
import pickle
import sys
import time

import coal
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from lpjax.scenarios import ScenarioError, builtin_names, load_scenario, parse_scenario
from lpjax.scenarios import loader as L
from lpjax.scenarios.loader import check_start_goal

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

NEW_SCENARIOS = ("cluttered-room", "spheres-ellipsoids", "narrow-slot", "curved-passage")


def _raw(name: str) -> dict:
    from importlib import resources

    return tomllib.loads((resources.files("lpjax.scenarios") / f"{name}.toml").read_text())


def _text(name: str) -> str:
    from importlib import resources

    return (resources.files("lpjax.scenarios") / f"{name}.toml").read_text()


def _one_line_error(e: ScenarioError, source: str) -> str:
    msg = str(e)
    assert "\n" not in msg, msg
    assert msg.isprintable(), msg  # no raw control characters reach the terminal
    assert msg.startswith(f"{source}: "), msg
    assert len(msg) < 400, msg
    return msg


# --------------------------------------------------------------------------- oracles


def _rot(q):
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def _coal_geometry(shape_spec):
    hl = np.asarray(shape_spec.half_lengths)  # the real body, not the Lp model
    if shape_spec.kind == "sphere":
        return coal.Sphere(float(hl[0]))
    if shape_spec.kind == "ellipsoid":
        return coal.Ellipsoid(*map(float, hl))
    return coal.Box(*map(float, 2 * hl))


def coal_distance(spec_a, pose_a, spec_b, pose_b) -> float:
    """Signed distance between the real bodies (negative: penetration), by coal."""
    ta = coal.Transform3s(_rot(pose_a.quaternion), np.asarray(pose_a.position, float))
    tb = coal.Transform3s(_rot(pose_b.quaternion), np.asarray(pose_b.position, float))
    req, res = coal.DistanceRequest(), coal.DistanceResult()
    return coal.distance(_coal_geometry(spec_a), ta, _coal_geometry(spec_b), tb, req, res)


@jax.jit
def _min_level(obstacle, local):
    return jnp.min(obstacle.level(local), axis=-1)


def sampled_min_level(robot, positions, quaternions, obstacles) -> np.ndarray:
    """min over obstacles and robot surface samples of the obstacle body function, (B,)."""
    pos = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    quat = np.asarray(quaternions, dtype=np.float64).reshape(-1, 4)
    pts = np.asarray(robot.surface_points(12))  # (M, 3) body frame
    rot = np.stack([_rot(q) for q in quat])
    world = np.einsum("bij,mj->bmi", rot, pts) + pos[:, None, :]
    out = np.full(pos.shape[0], np.inf)
    for shape, pose in obstacles:
        ro = _rot(np.asarray(pose.quaternion))
        local = np.einsum("ji,bmj->bmi", ro, world - np.asarray(pose.position))
        out = np.minimum(out, np.asarray(_min_level(shape, jnp.asarray(local))))
    return out


def _yaw_quat(deg):
    a = np.radians(deg) / 2
    return np.stack([np.cos(a), 0 * a, 0 * a, np.sin(a)], axis=-1)


def _roll_quat(deg):
    a = np.radians(deg) / 2
    return np.stack([np.cos(a), np.sin(a), 0 * a, 0 * a], axis=-1)


# --------------------------------------------------------------------------- built-ins


def test_builtins_listed_and_load():
    names = builtin_names()
    for n in ("paper-rigid", "paper-bendable", *NEW_SCENARIOS):
        assert n in names
    for n in names:
        sc = load_scenario(n)
        assert sc.name == n
        assert sc.description and "\n" not in sc.description


@pytest.mark.parametrize("name", NEW_SCENARIOS + ("paper-rigid",))
def test_start_goal_clear_of_real_bodies_by_coal(name):
    """Real boxes/spheres/ellipsoids (coal) do not touch at the start and goal."""
    sc = load_scenario(name)
    if sc.robot.bendable:
        pytest.skip("coal has no bent box; covered by the sampled test")
    for pose in (sc.start, sc.goal):
        for o in sc.obstacles:
            d = coal_distance(sc.robot.shape, pose, o.shape, o.pose)
            assert d > 0.05, (name, o.name, d)


@pytest.mark.parametrize("name", NEW_SCENARIOS)
def test_start_goal_clear_of_models_at_every_stage_p(name):
    """The Lp models (as the planner builds them) are apart at every continuation p."""
    sc = load_scenario(name)
    for p in sorted(set(sc.planner.p_schedule) | {sc.robot.shape.p}):
        for pose, k in ((sc.start, sc.robot.curvature_start), (sc.goal, sc.robot.curvature_goal)):
            robot = sc.build_robot(curvature=k, p=p)
            lv = sampled_min_level(robot, pose.position, pose.quaternion, sc.build_obstacles(p=p))
            assert lv[0] > 1.02, (name, p, lv)
    # the loader's own check agrees (with lpjax.clearance for rigid robots; the bent
    # solver's compile is paid in the slow test below)
    check_start_goal(sc, exact=not sc.robot.bendable)


@pytest.mark.slow  # compiles the bent-robot clearance solver (~30 s on 2 busy cores)
@pytest.mark.parametrize("name", ["curved-passage", "paper-bendable"])
def test_bent_builtins_pass_the_exact_check(name):
    pytest.importorskip("lpjax.collision.clearance")
    check_start_goal(load_scenario(name), exact=True)


def test_narrow_slot_forces_a_roll():
    sc = load_scenario("narrow-slot")
    for p in (10.0, 20.0):
        robot, obs = sc.build_robot(p=p), sc.build_obstacles(p=p)
        at_slot = np.zeros((1, 3))
        flat = sampled_min_level(robot, at_slot, _roll_quat(0.0)[None], obs)
        assert flat[0] > 1.05, flat
        # as it starts (rolled 90 deg) and rolled 45 deg it does not fit through
        for deg in (90.0, 45.0):
            assert sampled_min_level(robot, at_slot, _roll_quat(deg)[None], obs)[0] < 0.95
        # nor does it fit turned sideways (yaw 90 deg)
        assert sampled_min_level(robot, at_slot, _yaw_quat(90.0)[None], obs)[0] < 0.9
    # the same with the real bodies: a rolled real box touches the wall (coal)
    rolled = type(sc.start)((0.0, 0.0, 0.0), tuple(_roll_quat(90.0)))
    assert min(coal_distance(sc.robot.shape, rolled, o.shape, o.pose) for o in sc.obstacles) < 0


def test_curved_passage_needs_bending():
    sc = load_scenario("curved-passage")
    rng = np.random.default_rng(0)
    for p in (10.0, 20.0):
        obs = sc.build_obstacles(p=p)
        # bent with kappa = 0.25 (centre of curvature on the pillar axis) it fits all round
        th = np.radians(np.linspace(-90, 90, 13))
        pos = np.stack([4 * np.cos(th), 4 * np.sin(th), 0 * th], -1)
        bent = sampled_min_level(
            sc.build_robot(curvature=0.25, p=p), pos, _yaw_quat(np.degrees(th) - 90), obs
        )
        assert bent.min() > 1.03, bent
        # straight, at random places and headings inside the U, it never fits
        m = 300
        th = np.radians(rng.uniform(-60, 60, m))
        r = rng.uniform(2.6, 5.4, m)
        pos = np.stack([r * np.cos(th), r * np.sin(th), np.zeros(m)], -1)
        straight = sampled_min_level(
            sc.build_robot(curvature=0.0, p=p), pos, _yaw_quat(rng.uniform(-180, 180, m)), obs
        )
        assert straight.max() < 0.95, straight.max()


def test_paper_bendable_start_curvature_vs_low_stage_p():
    """Documents a constraint the planner must respect: with enclosing models, the
    bent robot's valid curvature shrinks at low stage p; kappa = 0.5 is invalid at p = 4."""
    sc = load_scenario("paper-bendable")
    kmax4 = L.max_valid_curvature(np.asarray(sc.robot.shape.half_lengths) * 3 ** (1 / 4))
    assert kmax4 < 0.5 < L.max_valid_curvature(sc.robot.shape.effective_half_lengths())


# --------------------------------------------------------------------------- loader: cases


def _set(d, path, value):
    d = copy.deepcopy(d)
    cur = d
    for k in path[:-1]:
        cur = cur[k]
    if value is _DELETE:
        del cur[path[-1]]
    else:
        cur[path[-1]] = value
    return d


_DELETE = object()

BAD_CASES = [
    # (base, path, value, field named in the message)
    ("paper-rigid", ("robot", "colour"), "red", "robot.colour"),
    ("paper-rigid", ("typo",), 1, "typo"),
    ("paper-rigid", ("planner",), {"colocation": 40}, "planner.colocation"),
    ("paper-rigid", ("robot", "half_lengths"), [2, 1], "robot.half_lengths"),
    ("paper-rigid", ("robot", "half_lengths"), [2, 0, 1], "robot.half_lengths[1]"),
    ("paper-rigid", ("robot", "half_lengths"), [2, -1, 1], "robot.half_lengths[1]"),
    ("paper-rigid", ("robot", "half_lengths"), [2, "1", 1], "robot.half_lengths[1]"),
    ("paper-rigid", ("robot", "half_lengths"), [2, float("nan"), 1], "robot.half_lengths[1]"),
    ("paper-rigid", ("robot", "half_lengths"), [2, float("inf"), 1], "robot.half_lengths[1]"),
    ("paper-rigid", ("robot", "half_lengths"), [2, 1e7, 1], "robot.half_lengths[1]"),
    ("paper-rigid", ("robot", "p"), 0.5, "robot.p"),
    ("paper-rigid", ("robot", "p"), True, "robot.p"),
    ("paper-rigid", ("robot", "p"), 10**400, "robot.p"),
    ("paper-rigid", ("robot", "kind"), "sphere", "robot.kind"),
    ("paper-rigid", ("robot", "model"), "real", "robot.model"),
    ("paper-rigid", ("robot", "curvature_start"), 0.1, "robot.curvature_start"),
    ("paper-rigid", ("robot",), _DELETE, "robot"),
    ("paper-rigid", ("start", "position"), _DELETE, "start.position"),
    ("paper-rigid", ("start", "quaternion"), [1, 0, 0, 0], "start"),
    ("paper-rigid", ("goal", "axis"), [0, 0, 0], "goal.axis"),
    ("paper-rigid", ("goal", "angle"), 1.0, "goal"),
    ("paper-rigid", ("goal", "position"), [0, 0, float("nan")], "goal.position[2]"),
    ("paper-rigid", ("name",), "../../etc", "name"),
    ("paper-rigid", ("name",), "", "name"),
    ("paper-rigid", ("name",), 7, "name"),
    ("paper-rigid", ("description",), "x" * 501, "description"),
    ("paper-rigid", ("obstacles",), {"kind": "cuboid"}, "obstacles"),
    ("paper-rigid", ("obstacles",), [{"kind": "cuboid"}], "obstacles[0].position"),
    (
        "paper-rigid",
        ("obstacles",),
        [{"kind": "sphere", "radius": -1.0, "position": [9, 9, 9]}],
        "obstacles[0].radius",
    ),
    (
        "paper-rigid",
        ("obstacles",),
        [{"kind": "sphere", "radius": 1.0, "p": "2", "position": [9, 9, 9]}],
        "obstacles[0].p",
    ),
    (
        "paper-rigid",
        ("obstacles",),
        [{"kind": "sphere", "radius": 1.0, "p": 4.0, "position": [9, 9, 9]}],
        "obstacles[0].p",
    ),
    (
        "paper-rigid",
        ("obstacles",),
        [{"kind": "ellipsoid", "half_lengths": [1, 2, 3], "model": 3, "position": [9, 9, 9]}],
        "obstacles[0].model",
    ),
    (
        "paper-rigid",
        ("obstacles",),
        [{"kind": "torus", "position": [9, 9, 9]}],
        "obstacles[0].kind",
    ),
    (
        "paper-rigid",
        ("obstacles",),
        [{"kind": "sphere", "radius": 1.0, "position": [9, 9, 9], "name": "robot"}],
        "obstacles[0].name",
    ),
    ("paper-rigid", ("bounds",), {"speed": [0, 30]}, "bounds.speed"),
    ("paper-rigid", ("bounds",), {"omega": [1, -1]}, "bounds.omega"),
    ("paper-rigid", ("cost",), {"curvature_weight": -1.0}, "cost.curvature_weight"),
    ("paper-rigid", ("planner",), {"collocation": 10**9}, "planner.collocation"),
    ("paper-rigid", ("planner",), {"collocation": 40.0}, "planner.collocation"),
    ("paper-rigid", ("planner",), {"p_schedule": []}, "planner.p_schedule"),
    ("paper-rigid", ("planner",), {"p_schedule": [4, 2]}, "planner.p_schedule"),
    ("paper-rigid", ("planner",), {"p_schedule": [0.5, 2]}, "planner.p_schedule[0]"),
    ("paper-rigid", ("planner",), {"degree": 5, "control_points": 5}, "planner.control_points"),
    ("paper-rigid", ("planner",), {"time_limit": 0.0}, "planner.time_limit"),
    (
        "cluttered-room",
        ("planner",),
        {"dense_samples": 1000, "collocation": 400},
        "planner.dense_samples",
    ),
    ("paper-bendable", ("robot", "curvature_start"), 0.7, "robot.curvature_start"),
    ("paper-bendable", ("robot", "curvature_goal"), -2.0, "robot.curvature_goal"),
    ("paper-bendable", ("robot", "curvature_bounds"), [1, -1], "robot.curvature_bounds"),
    ("paper-bendable", ("robot", "curvature_bounds"), _DELETE, "robot.curvature_bounds"),
    ("paper-bendable", ("robot", "velocity_direction"), [1, 1, 0], "robot.velocity_direction"),
    (
        "paper-bendable",
        ("robot", "velocity_direction"),
        [1e300, 0, 0],
        "robot.velocity_direction[0]",
    ),
    (
        "paper-bendable",
        ("start",),
        {"position": [0, 0, 0], "quaternion": [1e300, 0, 0, 0]},
        "start.quaternion[0]",
    ),
]


@pytest.mark.parametrize("base, path, value, field", BAD_CASES)
def test_bad_field_gives_one_line_error(base, path, value, field):
    d = _set(_raw(base), path, value)
    with pytest.raises(ScenarioError) as ei:
        parse_scenario(d, "bad.toml")
    msg = _one_line_error(ei.value, "bad.toml")
    assert f"bad.toml: {field}:" in msg, msg


def test_quaternion_and_axis_forms():
    d = _raw("paper-rigid")
    d["start"] = {"position": [-4, -4, -4], "quaternion": [0, 1, 0, 0]}
    sc = parse_scenario(d, "q.toml")
    assert sc.start.quaternion == (0.0, 1.0, 0.0, 0.0)
    d["start"] = {"position": [-4, -4, -4], "axis": [0, 0, 2], "angle": math.pi}
    sc = parse_scenario(d, "q.toml")
    np.testing.assert_allclose(sc.start.quaternion, (0, 0, 0, 1), atol=1e-15)


def test_absurd_sizes_are_refused_fast():
    d = _raw("paper-rigid")
    d["obstacles"] = [d["obstacles"][0]] * 10**6  # one table, a million times
    t0 = time.perf_counter()
    with pytest.raises(ScenarioError, match="at most 256 obstacles"):
        parse_scenario(d, "huge.toml")
    assert time.perf_counter() - t0 < 1.0
    d = _raw("paper-rigid")
    d["obstacles"] = [
        dict(kind="sphere", radius=0.1, position=[50.0 + i, 50, 50], name=f"s{i}")
        for i in range(200)
    ]
    d["planner"] = {"collocation": 200}
    with pytest.raises(ScenarioError, match="planner.collocation: collocation x obstacles"):
        parse_scenario(d, "pairs.toml")


def test_toml_text_level_errors(tmp_path):
    cases = {
        "syntax.toml": "name = \n",
        "nan.toml": "name = nan\n",
        "table-deep.toml": "a = " + "{b=" * 3000 + "1" + "}" * 3000 + "\n",
        "deep.toml": "a = " + "[" * 50_000 + "]" * 50_000 + "\n",
        "binary.toml": None,
        "bigint.toml": _text("paper-rigid") + "\n[planner]\ncollocation = " + "9" * 5000 + "\n",
        "bigint2.toml": _text("paper-rigid") + "\n[planner]\ncollocation = " + "9" * 400 + "\n",
    }
    for fname, text in cases.items():
        f = tmp_path / fname
        if text is None:
            f.write_bytes(b"\xff\xfe\x00\x00garbage")
        else:
            f.write_text(text)
        with pytest.raises(ScenarioError) as ei:
            load_scenario(f)
        _one_line_error(ei.value, str(f))
    big = tmp_path / "big.toml"
    big.write_text("# " + "x" * (4 * 1024 * 1024) + "\n")
    with pytest.raises(ScenarioError, match="larger than 4 MiB"):
        load_scenario(big)
    with pytest.raises(ScenarioError, match="no such file and not a built-in"):
        load_scenario(tmp_path / "missing.toml")
    with pytest.raises(ScenarioError, match="no such file"):
        load_scenario(tmp_path)  # a folder


def test_nan_and_inf_literals_in_files(tmp_path):
    text = _text("paper-rigid")
    for lit in ("nan", "inf", "-inf", "+nan"):
        f = tmp_path / "n.toml"
        f.write_text(
            text.replace("half_lengths = [2.0, 1.0, 1.0]", f"half_lengths = [2.0, {lit}, 1.0]")
        )
        with pytest.raises(ScenarioError, match=r"robot.half_lengths\[1\]: must be finite"):
            load_scenario(f)


def test_loading_never_executes_code(monkeypatch, tmp_path):
    def forbidden(*a, **k):
        raise AssertionError("code execution during scenario loading")

    for mod, name in ((builtins, "eval"), (builtins, "exec"), (pickle, "loads"), (pickle, "load")):
        monkeypatch.setattr(mod, name, forbidden)
    for n in builtin_names():
        load_scenario(n)
    f = tmp_path / "inj.toml"
    text = _text("paper-rigid").replace(
        'name = "paper-rigid"', "name = \"__import__('os').system('touch pwned')\""
    )
    assert "pwned" in text
    f.write_text(text)
    with pytest.raises(ScenarioError, match="name: must be 1-64"):
        load_scenario(f)
    assert not (tmp_path / "pwned").exists()


# --------------------------------------------------------------------------- start/goal check


def test_start_in_collision_rejected():
    d = _raw("paper-rigid")
    d["obstacles"].append(
        {"name": "on-start", "kind": "sphere", "radius": 0.5, "position": [-4.0, -4.0, -4.0]}
    )
    sc = parse_scenario(d, "s.toml")
    with pytest.raises(ScenarioError) as ei:
        check_start_goal(sc)
    msg = _one_line_error(ei.value, "s.toml")
    assert "s.toml: start:" in msg and "'on-start'" in msg


def test_goal_swallowed_by_obstacle_rejected():
    """A robot entirely inside a big obstacle has no surface contact: the centre guard."""
    d = _raw("paper-rigid")
    d["obstacles"] = [
        {"name": "big", "kind": "sphere", "radius": 30.0, "position": [60.0, 4.0, 4.0]}
    ]
    d["goal"] = {"position": [60.0, 4.0, 4.0]}
    sc = parse_scenario(d, "g.toml")
    with pytest.raises(ScenarioError, match="g.toml: goal: .*'big'"):
        check_start_goal(sc)
    # and an obstacle swallowed by the robot
    d = _raw("paper-rigid")
    d["obstacles"] = [
        {"name": "tiny", "kind": "sphere", "radius": 0.05, "position": [4.0, 4.0, 4.0]}
    ]
    with pytest.raises(ScenarioError, match="goal: .*'tiny'"):
        check_start_goal(parse_scenario(d, "g.toml"))


@settings(derandomize=True, max_examples=60, deadline=None)
@given(
    offset=st.tuples(*[st.floats(-6.0, 6.0)] * 3),
    radius=st.floats(0.1, 3.0),
)
def test_start_check_agrees_with_coal(offset, radius):
    """coal says the real robot box penetrates the sphere -> rejected (the enclosing model
    contains the box); the sphere beyond the model's bounding radius -> accepted."""
    d = _raw("paper-rigid")
    start = np.array(d["start"]["position"], float)
    centre = start + np.array(offset)
    d["obstacles"] = [
        {"name": "s", "kind": "sphere", "radius": radius, "position": centre.tolist()}
    ]
    d["goal"] = {"position": [40.0, 40.0, 40.0]}
    sc = parse_scenario(d, "c.toml")
    dist = coal_distance(sc.robot.shape, sc.start, sc.obstacles[0].shape, sc.obstacles[0].pose)
    bound = float(np.linalg.norm(sc.robot.shape.effective_half_lengths()))
    far = np.linalg.norm(offset) > bound + radius + 1e-6
    try:
        check_start_goal(sc)
        rejected = False
    except ScenarioError as e:
        _one_line_error(e, "c.toml")
        rejected = True
    if dist < -1e-6:
        assert rejected, (offset, radius, dist)
    if far:
        assert not rejected, (offset, radius)


# --------------------------------------------------------------------------- fuzzing

_leaf_values = st.one_of(
    st.integers(min_value=-(10**30), max_value=10**30),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=12),
    st.booleans(),
    st.lists(st.floats(allow_nan=True, allow_infinity=True), max_size=5),
    st.lists(st.integers(-5, 5), min_size=2, max_size=4),
    st.dictionaries(st.text(max_size=6), st.integers(-3, 3), max_size=3),
    st.none(),
    st.sampled_from(
        [
            0,
            1,
            -1,
            0.5,
            1e-300,
            1e300,
            2.0,
            1000.0,
            1001.0,
            "cuboid",
            "sphere",
            "bent_cuboid",
            "enclosing",
        ]
    ),
)


def _paths(d, prefix=()):
    out = []
    if isinstance(d, dict):
        for k, v in d.items():
            out.append((*prefix, k))
            out.extend(_paths(v, (*prefix, k)))
    elif isinstance(d, list):
        for i, v in enumerate(d):
            out.append((*prefix, i))
            out.extend(_paths(v, (*prefix, i)))
    return out


@st.composite
def mutated(draw):
    base = draw(
        st.sampled_from(["paper-rigid", "paper-bendable", "cluttered-room", "curved-passage"])
    )
    d = _raw(base)
    for _ in range(draw(st.integers(1, 3))):
        paths = _paths(d)
        path = draw(st.sampled_from(paths))
        parent = d
        for k in path[:-1]:
            parent = parent[k]
        op = draw(st.sampled_from(["perturb", "perturb", "perturb", "replace", "delete", "add"]))
        leaf = parent[path[-1]]
        if op == "perturb" and isinstance(leaf, (int, float)) and not isinstance(leaf, bool):
            # near-valid values: scaled, shifted, sign-flipped, at the edges of ranges
            f = draw(st.sampled_from([-1.0, 0.0, 0.5, 0.999, 1.001, 2.0, 10.0, 1e-9, 1e6]))
            parent[path[-1]] = type(leaf)(leaf * f) if isinstance(leaf, float) else int(leaf * f)
        elif op == "perturb" and isinstance(leaf, list) and leaf:
            i = draw(st.integers(0, len(leaf) - 1))
            if isinstance(leaf[i], (int, float)) and not isinstance(leaf[i], bool):
                leaf[i] = leaf[i] + draw(st.floats(-3.0, 3.0))
        elif op in ("replace", "perturb"):
            parent[path[-1]] = draw(_leaf_values)
        elif op == "delete":
            del parent[path[-1]]
        elif isinstance(parent, dict):
            parent[draw(st.text(min_size=1, max_size=8))] = draw(_leaf_values)
    return d


def _parse_or_error(d):
    try:
        sc = parse_scenario(d, "fuzz.toml")
    except ScenarioError as e:
        _one_line_error(e, "fuzz.toml")
        return None
    # a scenario that parses must build: no ValueError from the geometry later
    sc.build_robot(curvature=sc.robot.curvature_start)
    sc.build_robot(curvature=sc.robot.curvature_goal)
    sc.build_obstacles()
    return sc


@settings(
    derandomize=True, max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)
@given(mutated())
def test_fuzz_mutated_scenarios(d):
    _parse_or_error(d)


@settings(
    derandomize=True, max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)
@given(mutated())
def test_fuzz_start_goal_check(d):
    sc = _parse_or_error(d)
    if sc is None:
        return
    try:
        check_start_goal(sc, exact=False)  # the clearance path is tested on the built-ins
    except ScenarioError as e:
        _one_line_error(e, "fuzz.toml")


@settings(derandomize=True, max_examples=200, deadline=None)
@given(st.text(max_size=200))
def test_fuzz_toml_text(tmp_path_factory, text):
    f = tmp_path_factory.mktemp("t") / "f.toml"
    f.write_text(text, encoding="utf-8")
    try:
        load_scenario(f)
    except ScenarioError as e:
        _one_line_error(e, str(f))


def test_planner_fields_without_a_parser_are_typed(monkeypatch):
    """A PlannerSpec field the loader has no dedicated parser for is still validated."""
    import dataclasses

    from lpjax.scenarios import model

    @dataclasses.dataclass(frozen=True)
    class Spec(model.PlannerSpec):
        elastic: bool = True
        penalty: float = 10.0
        mode: str = "auto"
        extra_steps: int = 3

    monkeypatch.setattr(L, "PlannerSpec", Spec)
    d = _raw("paper-rigid")
    d["planner"] = {"elastic": False, "penalty": 2.5, "mode": "x", "extra_steps": 7}
    sc = parse_scenario(d, "p.toml")
    assert (sc.planner.elastic, sc.planner.penalty, sc.planner.mode, sc.planner.extra_steps) == (
        False,
        2.5,
        "x",
        7,
    )
    for key, bad in (("elastic", 1), ("penalty", float("nan")), ("mode", 3), ("extra_steps", 1.5)):
        d["planner"] = {key: bad}
        with pytest.raises(ScenarioError, match=f"p.toml: planner.{key}:"):
            parse_scenario(d, "p.toml")


def test_exact_check_catches_a_graze_the_samples_miss():
    """A sphere dipping into the middle of the robot's top face: a coarse sample
    grid (2 x 2 per face: corners only) misses it, lpjax.clearance does not."""
    pytest.importorskip("lpjax.collision.clearance")
    d = _raw("paper-rigid")
    d["start"] = {"position": [0.0, 0.0, 0.0]}
    d["goal"] = {"position": [40.0, 40.0, 40.0]}
    # 0.1 into the real box (top face z = 1), 0.156 into its enclosing model
    d["obstacles"] = [{"name": "ball", "kind": "sphere", "radius": 0.5, "position": [0, 0, 1.4]}]
    sc = parse_scenario(d, "graze.toml")
    ball = sc.obstacles[0]
    assert coal_distance(sc.robot.shape, sc.start, ball.shape, ball.pose) < 0  # real overlap
    check_start_goal(sc, samples=2, exact=False)  # the coarse grid sees nothing
    with pytest.raises(ScenarioError, match="graze.toml: start: .*'ball'"):
        check_start_goal(sc, samples=2, exact=True)
