"""The lpjax command line, through main(argv) and as a subprocess.

The planner and the clearance solver are replaced by stand-ins where a test is
about the command line itself (files, exit codes, messages, atomicity): a
straight-line synthetic result (tests/test_viz.py) and a brute-force sampled
clearance. A real ``lpjax solve`` is tested by the planner's tests.
"""

from __future__ import annotations

import functools
import json
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest
from test_viz import synthetic_result

from lpjax import cli
from lpjax import io as lio
from lpjax.geometry import BentCuboid, Cuboid
from lpjax.scenarios import builtin_names, load_scenario

ROOT = Path(__file__).resolve().parents[1]
LPJAX = [sys.executable, "-m", "lpjax.cli"]


@pytest.fixture(autouse=True)
def _no_persistent_cache(monkeypatch):
    # the CLI turns on JAX's compilation cache in ~/.cache; not from the test suite
    monkeypatch.setenv("LPJAX_CACHE_DIR", "")


def run(argv, capsys):
    code = cli.main(argv)
    out, err = capsys.readouterr()
    return code, out, err


def one_line(err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


# --------------------------------------------------------------------------- stand-ins


class FakePlanner:
    """plan() stand-in: records its arguments, returns a synthetic result."""

    def __init__(self, status="solved", fail_in_save=None):
        self.calls = []
        self.status = status
        self.fail_in_save = fail_in_save

    def __call__(self, scenario, *, p=None, collocation=None, verbose=True, time_limit=None):
        self.calls.append(
            dict(
                name=scenario.name,
                p=p,
                collocation=collocation,
                verbose=verbose,
                time_limit=time_limit,
            )
        )
        r = synthetic_result(scenario.name, status=self.status)
        if self.fail_in_save is not None:
            exc = self.fail_in_save
            real_save = r.save

            def save(out_dir):
                # an interruption while result.json is being written
                with lio.atomic_writer(Path(out_dir) / "result.json", "w") as f:
                    f.write('{"status": "solved", "cost": 1')
                    raise exc
                real_save(out_dir)  # pragma: no cover

            r.save = save
        return r


@pytest.fixture
def fast_figures(monkeypatch):
    """Placeholder figure files (same names), for tests about files, not pictures."""
    from lpjax import viz

    def stub(result, out_dir, *, animation=True, frames=30):
        names = [v for k, v in viz.FIGURE_FILES.items() if animation or k != "animation"]
        for n in names:
            lio.atomic_write_bytes(Path(out_dir) / n, b"placeholder")
        return [Path(out_dir) / n for n in names]

    monkeypatch.setattr(viz, "save_result_figures", stub)


@pytest.fixture
def fast_check(monkeypatch):
    """The start/goal check without lpjax.clearance (its compile is paid elsewhere)."""
    from lpjax.scenarios import loader

    monkeypatch.setattr(
        loader, "check_start_goal", functools.partial(loader.check_start_goal, exact=False)
    )


@pytest.fixture
def fake_plan(monkeypatch):
    planner = FakePlanner()
    monkeypatch.setattr(cli, "_get_plan", lambda: planner)
    return planner


def sampled_clearance(robot, robot_pose, obstacle, obstacle_pose):
    """Brute-force clearance: min of the obstacle's body function over robot surface samples."""
    pts = robot.surface_points(10)  # (M, 3)
    rr = robot_pose.rotation_matrix()  # (C, 3, 3)
    ro = obstacle_pose.rotation_matrix()
    world = jnp.einsum("cij,mj->cmi", rr, pts) + robot_pose.position[:, None, :]
    local = jnp.einsum("cji,cmj->cmi", ro, world - obstacle_pose.position[:, None, :])
    lv = obstacle.level(local)
    i = jnp.argmin(lv, axis=1)
    c = lv.shape[0]
    return type(
        "C",
        (),
        {
            "value": jnp.min(lv, axis=1),
            "point": pts[i],
            "converged": jnp.ones(c, dtype=bool),
            "multiplier": jnp.ones(c),
        },
    )


@pytest.fixture
def fake_clearance(monkeypatch):
    monkeypatch.setattr(cli, "_get_clearance", lambda: sampled_clearance)


# --------------------------------------------------------------------------- help


def test_help_lists_every_command(capsys):
    code, out, _ = run(["--help"], capsys)
    assert code == 0
    for c in ("solve", "check", "validate", "scenarios", "plot", "bench"):
        assert f"\n    {c} " in out
    assert "exit codes: 0 success; 1 not solved" in out


@pytest.mark.parametrize("command", ["solve", "check", "validate", "scenarios", "plot", "bench"])
def test_subcommand_help_is_complete(command, capsys):
    code, out, _ = run([command, "--help"], capsys)
    assert code == 0
    parser = cli.build_parser()
    sub = next(a for a in parser._actions if a.dest == "command").choices[command]
    for action in sub._actions:
        for flag in action.option_strings:
            assert flag in out, (command, flag)
        if not action.option_strings and action.metavar:
            assert action.metavar in out
    assert "exit codes" in out or command == "scenarios"


def test_solve_help_names_the_files_it_writes(capsys):
    _, out, _ = run(["solve", "--help"], capsys)
    from lpjax import viz

    for name in ("result.json", "trajectory.npz", "scenario.toml", *viz.FIGURE_FILES.values()):
        assert name in out


def test_check_help_documents_the_grammar(capsys):
    _, out, _ = run(["check", "--help"], capsys)
    for s in (
        "cuboid:2,1,1:p=200",
        "bent:5,1,1:k=0.3:p=200",
        "model=lp|enclosing",
        "x y z qw qx qy qz",
    ):
        assert s in out


def test_version(capsys):
    code, out, _ = run(["--version"], capsys)
    assert code == 0 and out.startswith("lpjax ")


def test_usage_errors_are_one_line(capsys):
    for argv in (
        [],
        ["solve"],
        ["solve", "paper-rigid"],
        ["solve", "paper-rigid", "--out", "x", "--p", "0.5"],
        ["solve", "paper-rigid", "--out", "x", "--p", "nan"],
        ["solve", "paper-rigid", "--out", "x", "--collocation", "1000000000"],
        ["solve", "paper-rigid", "--out", "x", "--time-limit", "0"],
        ["frobnicate"],
    ):
        code, _, err = run(argv, capsys)
        assert code == 2, argv
        line = one_line(err)
        assert "error:" in line and "--help" in line


# --------------------------------------------------------------------------- validate, scenarios


def test_scenarios_one_line_each(capsys):
    code, out, _ = run(["scenarios"], capsys)
    assert code == 0
    lines = out.strip().splitlines()
    assert [ln.split()[0] for ln in lines] == builtin_names()
    for ln, name in zip(lines, builtin_names(), strict=True):
        assert load_scenario(name).description in ln


@pytest.mark.parametrize("name", ["paper-rigid", "narrow-slot"])
def test_validate_builtin(name, capsys):
    code, out, err = run(["validate", name], capsys)
    assert code == 0 and "valid" in out and not err


def _write(tmp_path, name, text):
    f = tmp_path / name
    f.write_text(textwrap.dedent(text))
    return f


def _paper_text(**replace):
    from importlib import resources

    text = (resources.files("lpjax.scenarios") / "paper-rigid.toml").read_text()
    for a, b in replace.items():
        assert a in text
        text = text.replace(a, b)
    return text


@pytest.mark.parametrize(
    "text, field",
    [
        (_paper_text(**{"p = 20.0\nmodel": "p = 0.5\nmodel"}), "robot.p"),
        (_paper_text(**{'name = "paper-rigid"': 'name = "x"\ncolour = 1'}), "colour"),
        (
            _paper_text(**{"position = [4.0, 4.0, 4.0]": "position = [4.0, nan, 4.0]"}),
            "goal.position[1]",
        ),
        (_paper_text(**{"position = [4.0, 4.0, 4.0]": "position = [0.0, 0.0, 0.0]"}), "goal"),
        ("name = [", "not valid TOML"),
    ],
)
def test_validate_bad_files(tmp_path, capsys, text, field):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    code, out, err = run(["validate", str(f)], capsys)
    assert code == 2 and not out
    line = one_line(err)
    assert str(f) in line and field in line


# --------------------------------------------------------------------------- solve


def test_solve_writes_everything(tmp_path, capsys, fake_plan):
    out = tmp_path / "run"
    code, stdout, _ = run(
        ["solve", "paper-rigid", "--out", str(out), "--p", "50", "--collocation", "30", "--quiet"],
        capsys,
    )
    assert code == 0
    assert fake_plan.calls == [
        dict(name="paper-rigid", p=50.0, collocation=30, verbose=False, time_limit=None)
    ]
    from lpjax import viz

    expected = {
        "result.json",
        "trajectory.npz",
        "scenario.toml",
        *viz.FIGURE_FILES.values(),
        lio.MARKER,
    }
    assert {p.name for p in out.iterdir()} == expected
    assert json.loads((out / "result.json").read_text())["status"] == "solved"
    assert load_scenario(out / "scenario.toml").name == "paper-rigid"
    assert "paper-rigid: solved" in stdout and "dense_min_clearance" in stdout
    assert [p.name for p in tmp_path.iterdir()] == ["run"]  # no temporary folders left


def test_solve_not_converged_exits_1(tmp_path, capsys, monkeypatch, fast_figures, fast_check):
    planner = FakePlanner(status="max_iterations")
    monkeypatch.setattr(cli, "_get_plan", lambda: planner)
    code, stdout, _ = run(
        ["solve", "paper-rigid", "--out", str(tmp_path / "o"), "--no-animation"], capsys
    )
    assert code == 1 and "max_iterations" in stdout
    assert (tmp_path / "o" / "result.json").is_file()  # the best iterate is kept, labelled


def test_second_run_does_not_mix_files(tmp_path, capsys, fake_plan, fast_figures, fast_check):
    out = tmp_path / "o"
    assert run(["solve", "paper-rigid", "--out", str(out), "--quiet"], capsys)[0] == 0
    assert (out / "animation.gif").is_file()
    (out / "stale-from-run-1.txt").write_text("old")
    assert (
        run(["solve", "cluttered-room", "--out", str(out), "--quiet", "--no-animation"], capsys)[0]
        == 0
    )
    names = {p.name for p in out.iterdir()}
    assert "stale-from-run-1.txt" not in names and "animation.gif" not in names
    assert json.loads((out / "result.json").read_text())["scenario"] == "cluttered-room"


@pytest.mark.parametrize(
    "exc, code", [(KeyboardInterrupt(), 130), (OSError(28, "No space left on device"), 2)]
)
def test_interrupted_write_leaves_no_truncated_result(
    tmp_path, capsys, monkeypatch, exc, code, fast_figures, fast_check
):
    out = tmp_path / "o"
    good = FakePlanner()
    monkeypatch.setattr(cli, "_get_plan", lambda: good)
    assert (
        run(["solve", "paper-rigid", "--out", str(out), "--quiet", "--no-animation"], capsys)[0]
        == 0
    )
    before = (out / "result.json").read_text()
    bad = FakePlanner(fail_in_save=exc)
    monkeypatch.setattr(cli, "_get_plan", lambda: bad)
    got, _, err = run(["solve", "cluttered-room", "--out", str(out), "--quiet"], capsys)
    assert got == code
    # the earlier complete result is untouched and nothing half-written exists anywhere
    assert (out / "result.json").read_text() == before
    json.loads(before)
    assert [p.name for p in tmp_path.iterdir()] == ["o"]
    assert not [p for p in out.iterdir() if p.name.endswith(".tmp")]
    assert ("interrupted" if code == 130 else "No space left on device") in one_line(err)


def test_solve_refuses_foreign_out_dir(tmp_path, capsys, fake_plan):
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep me")
    code, _, err = run(["solve", "paper-rigid", "--out", str(mine)], capsys)
    assert code == 2 and "not written by lpjax" in one_line(err)
    assert (mine / "notes.txt").read_text() == "keep me" and not fake_plan.calls


def test_solve_rejects_start_in_collision_before_planning(tmp_path, capsys, fake_plan):
    f = tmp_path / "c.toml"
    f.write_text(_paper_text(**{"position = [-4.0, -4.0, -4.0]": "position = [0.0, 0.0, 0.0]"}))
    code, _, err = run(["solve", str(f), "--out", str(tmp_path / "o")], capsys)
    assert code == 2 and not fake_plan.calls
    line = one_line(err)
    assert str(f) in line and "start" in line and "'box'" in line
    assert not (tmp_path / "o").exists()


def test_solve_bad_scenario_and_planner_value_error(tmp_path, capsys, monkeypatch, fast_check):
    code, _, err = run(["solve", "no-such-scenario", "--out", str(tmp_path / "o")], capsys)
    assert code == 2 and "no-such-scenario: no such file and not a built-in" in one_line(err)

    def plan(*a, **k):
        raise ValueError("collocation: too few points for degree 3")

    monkeypatch.setattr(cli, "_get_plan", lambda: plan)
    code, _, err = run(["solve", "paper-rigid", "--out", str(tmp_path / "o")], capsys)
    assert code == 2 and "paper-rigid.toml (built-in): collocation: too few" in one_line(err)
    assert not (tmp_path / "o").exists()


def test_internal_error_prints_traceback_and_exits_3(tmp_path, capsys, monkeypatch, fast_check):
    def plan(*a, **k):
        raise ZeroDivisionError("bug")

    monkeypatch.setattr(cli, "_get_plan", lambda: plan)
    code, _, err = run(["solve", "paper-rigid", "--out", str(tmp_path / "o")], capsys)
    assert code == 3 and "Traceback" in err and "internal error" in err


# --------------------------------------------------------------------------- plot


def test_plot_redraws_a_result_folder(tmp_path, capsys, fake_plan, fast_check):
    out = tmp_path / "o"
    assert (
        run(["solve", "paper-rigid", "--out", str(out), "--quiet", "--no-animation"], capsys)[0]
        == 0
    )
    (out / "snapshots.png").unlink()
    code, stdout, _ = run(["plot", str(out), "--no-animation"], capsys)
    assert code == 0 and (out / "snapshots.png").stat().st_size > 10_000
    assert "snapshots.png" in stdout
    code, _, err = run(["plot", str(tmp_path / "missing")], capsys)
    assert code == 2 and "no such folder" in one_line(err)
    (out / "trajectory.npz").write_bytes(b"not a zip")
    code, _, err = run(["plot", str(out)], capsys)
    assert code == 2 and "trajectory.npz: not a readable .npz" in one_line(err)


# --------------------------------------------------------------------------- check


def test_parse_robot_spec():
    r, d = cli.parse_robot_spec("cuboid:2,1,1:p=200")
    assert isinstance(r, Cuboid) and float(r.p) == 200.0
    np.testing.assert_array_equal(r.half_lengths, [2, 1, 1])
    r, d = cli.parse_robot_spec("bent:5,1,1:k=0.3:p=20:model=enclosing")
    assert isinstance(r, BentCuboid) and float(r.curvature) == 0.3
    np.testing.assert_allclose(r.half_lengths, np.array([5, 1, 1]) * 3 ** (1 / 20))
    assert d["model"] == "enclosing" and d["curvature"] == 0.3
    r, _ = cli.parse_robot_spec("sphere:1.5")
    np.testing.assert_array_equal(r.half_lengths, [1.5] * 3)
    assert float(r.p) == 2.0
    r, _ = cli.parse_robot_spec("ellipsoid:3,2,1")
    assert float(r.p) == 2.0


@pytest.mark.parametrize(
    "spec, match",
    [
        ("box:1,1,1", "kind must be one of"),
        ("cuboid", "missing sizes"),
        ("cuboid:1,1", "three half-lengths"),
        ("cuboid:1,x,1", "numbers separated by commas"),
        ("cuboid:1,-1,1", r"in \(0, 1e6\]"),
        ("cuboid:1,inf,1", r"in \(0, 1e6\]"),
        ("cuboid:1,1,1:p=0.5", "p must satisfy 2 <= p <= 1000"),
        ("cuboid:1,1,1:p=1.5", "p must satisfy 2 <= p <= 1000"),
        ("cuboid:1,1,1:p=nan", "p must be finite"),
        ("cuboid:1,1,1:k=0.1", "option 'k' not allowed for a cuboid"),
        ("cuboid:1,1,1:p", "key=value"),
        ("cuboid:1,1,1:p=2:p=3", "given twice"),
        ("bent:5,1,1:k=0.7", r"\|k\| must be < 0.628319"),
        ("bent:5,1,1:model=real", "model must be lp or enclosing"),
        ("sphere:1,2", "one radius"),
        ("sphere:1:p=3", "not allowed for a sphere"),
    ],
)
def test_bad_robot_spec(tmp_path, capsys, spec, match):
    with pytest.raises(cli.UsageError, match=match):
        cli.parse_robot_spec(spec)
    np.save(tmp_path / "p.npy", np.array([[0, 0, 0, 1, 0, 0, 0.0]]))
    code, _, err = run(
        [
            "check",
            spec,
            "--poses",
            str(tmp_path / "p.npy"),
            "--obstacles",
            "paper-rigid",
            "--out",
            str(tmp_path / "o"),
        ],
        capsys,
    )
    assert code == 2 and f"ROBOT_SPEC {spec!r}" in one_line(err)


def _poses(n, seed=0, spread=8.0):
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return np.concatenate([rng.uniform(-spread, spread, size=(n, 3)), q], axis=1)


def test_check_chunks_match_unchunked(tmp_path, capsys, fake_clearance):
    poses = _poses(11)
    poses[0, :3] = 0.0  # inside the box obstacle: certainly unsafe
    f = tmp_path / "p.csv"
    f.write_text(
        "x,y,z,qw,qx,qy,qz\n"
        + "\n".join(",".join(format(float(v), ".17g") for v in row) for row in poses)
    )
    out = tmp_path / "o"
    code, stdout, err = run(
        [
            "check",
            "cuboid:2,1,1:p=20",
            "--poses",
            str(f),
            "--obstacles",
            "cluttered-room",
            "--out",
            str(out),
            "--chunk",
            "4",
        ],
        capsys,
    )
    z = lio.load_npz(out / "check.npz")
    summary = json.loads((out / "check.json").read_text())
    sc = load_scenario("cluttered-room")
    assert z["value"].shape == (11, 6) and z["point"].shape == (11, 6, 3)
    # the same numbers pose by pose, without chunks or padding
    robot = Cuboid((2, 1, 1), 20)
    from lpjax.se3 import Pose

    rp = Pose(poses[:, :3], poses[:, 3:])
    for j, (shape, opose) in enumerate(sc.build_obstacles()):
        op = Pose(np.tile(opose.position, (11, 1)), np.tile(opose.quaternion, (11, 1)))
        v = np.asarray(sampled_clearance(robot, rp, shape, op).value)
        np.testing.assert_allclose(z["value"][:, j], v, rtol=1e-12)
    unsafe = z["value"].min(axis=1) <= 1
    assert unsafe[0] and summary["n_unsafe"] == int(unsafe.sum()) and summary["n_poses"] == 11
    assert list(z["obstacle_names"]) == [o.name for o in sc.obstacles]
    assert code == 1  # some pose is unsafe
    assert "clearance [" in err  # progress bar for a multi-chunk file
    assert f"{summary['n_unsafe']} unsafe" in stdout


def test_check_all_safe_exits_0(tmp_path, capsys, fake_clearance):
    poses = _poses(3, spread=0.5)
    poses[:, :3] += 40.0  # far from everything
    np.save(tmp_path / "p.npy", poses)
    code, _, err = run(
        [
            "check",
            "bent:5,1,1:k=0.3:p=20",
            "--poses",
            str(tmp_path / "p.npy"),
            "--obstacles",
            "paper-rigid",
            "--out",
            str(tmp_path / "o"),
        ],
        capsys,
    )
    assert code == 0 and not err  # a single chunk: no progress bar
    assert json.loads((tmp_path / "o" / "check.json").read_text())["n_unsafe"] == 0


def test_check_unconverged_pairs_pass_only_when_the_lower_bound_certifies_them(
    tmp_path, capsys, monkeypatch
):
    # A clearance that never converges and reports 2.0 everywhere (an "achieved value"
    # that means nothing): poses far from every obstacle are certified clear by the
    # separating-plane bound, a pose inside an obstacle is not, whatever the value says.
    def unconverged(robot, robot_pose, obstacle, obstacle_pose):
        c = robot_pose.position.shape[0]
        return type(
            "C",
            (),
            {
                "value": jnp.full(c, 2.0),
                "point": jnp.zeros((c, 3)),
                "converged": jnp.zeros(c, dtype=bool),
                "multiplier": jnp.ones(c),
            },
        )

    monkeypatch.setattr(cli, "_get_clearance", lambda: unconverged)
    poses = _poses(3, spread=0.5)
    poses[:, :3] += 40.0  # far from everything
    np.save(tmp_path / "far.npy", poses)
    args = ["check", "bent:5,1,1:k=0.3:p=20", "--obstacles", "paper-rigid"]
    code, stdout, _ = run(
        args + ["--poses", str(tmp_path / "far.npy"), "--out", str(tmp_path / "a")], capsys
    )
    summary = json.loads((tmp_path / "a" / "check.json").read_text())
    assert code == 0, stdout
    assert summary["n_not_converged"] == 3 and summary["n_uncertified"] == 0
    z = lio.load_npz(tmp_path / "a" / "check.npz")
    assert np.all(z["certified"]) and np.all(z["lower"] > 1.0) and not np.any(z["converged"])
    sc = load_scenario("paper-rigid")
    poses[0, :3] = np.asarray(sc.build_obstacles()[0][1].position)  # centred in the obstacle
    np.save(tmp_path / "in.npy", poses)
    code, stdout, _ = run(
        args + ["--poses", str(tmp_path / "in.npy"), "--out", str(tmp_path / "b")], capsys
    )
    summary = json.loads((tmp_path / "b" / "check.json").read_text())
    z = lio.load_npz(tmp_path / "b" / "check.npz")
    assert code == 1 and summary["n_unsafe"] == 0 and summary["n_uncertified"] == 1
    assert z["lower"][0].min() < 1.0 and not z["certified"][0].all() and z["certified"][1:].all()


def test_check_bad_pose_file(tmp_path, capsys, fake_clearance):
    np.save(tmp_path / "p.npy", np.zeros((3, 6)))
    code, _, err = run(
        [
            "check",
            "sphere:1",
            "--poses",
            str(tmp_path / "p.npy"),
            "--obstacles",
            "paper-rigid",
            "--out",
            str(tmp_path / "o"),
        ],
        capsys,
    )
    assert code == 2 and "expected shape (N, 7)" in one_line(err)
    code, _, err = run(
        [
            "check",
            "sphere:1",
            "--poses",
            str(tmp_path / "nope.npy"),
            "--obstacles",
            "paper-rigid",
            "--out",
            str(tmp_path / "o"),
        ],
        capsys,
    )
    assert code == 2 and "no such file" in one_line(err)


def test_check_with_the_real_clearance(tmp_path, capsys):
    """lpjax.clearance through the CLI vs brute force: the exact minimum over the body
    is at most the sampled minimum over surface points, and close to it."""
    try:
        cli._get_clearance()
    except RuntimeError:
        pytest.skip("lpjax.collision.clearance not available yet")
    poses = _poses(16, seed=3)
    np.save(tmp_path / "p.npy", poses)
    code, _, _ = run(
        [
            "check",
            "cuboid:2,1,1:p=20",
            "--poses",
            str(tmp_path / "p.npy"),
            "--obstacles",
            "spheres-ellipsoids",
            "--out",
            str(tmp_path / "o"),
            "--chunk",
            "5",
        ],
        capsys,
    )
    assert code in (0, 1)
    z = lio.load_npz(tmp_path / "o" / "check.npz")
    assert np.isfinite(z["value"]).all()
    robot = Cuboid((2, 1, 1), 20)
    from lpjax.se3 import Pose

    sc = load_scenario("spheres-ellipsoids")
    rp = Pose(poses[:, :3], poses[:, 3:])
    for j, (shape, opose) in enumerate(sc.build_obstacles()):
        op = Pose(
            jnp.broadcast_to(opose.position, (16, 3)), jnp.broadcast_to(opose.quaternion, (16, 4))
        )
        brute = np.asarray(sampled_clearance(robot, rp, shape, op).value)
        ok = z["converged"][:, j]
        assert ok.mean() > 0.9
        assert np.all(z["value"][ok, j] <= brute[ok] + 1e-9)
        np.testing.assert_allclose(z["value"][ok, j], brute[ok], rtol=0.05)


# --------------------------------------------------------------------------- bench


GOOD_BENCH = """
import json
print("some log line")
for n in (10, 100):
    rec = {"name": "clearance", "params": {"batch_size": n}, "median_s": n * 1e-4}
    print(json.dumps(rec))
for c in (40, 80):
    print(json.dumps({"name": "sqp", "collocation": c, "median_s": c * 1e-3}))
rec = {"name": "planner", "scenario": "paper-rigid", "solver": "ipopt", "wall_s": 2.0}
print(json.dumps(rec))
"""

BROKEN_BENCH = """
import json
rec = {"name": "x", "solver": "sqp", "scenario": "paper-rigid", "wall_s": 1.0}
print(json.dumps(rec))
raise SystemExit(4)
"""


def _bench_dir(tmp_path):
    b = tmp_path / "benchmarks"
    b.mkdir()
    (b / "good.py").write_text(GOOD_BENCH)
    (b / "broken.py").write_text(BROKEN_BENCH)
    return b


def test_bench_runs_scripts_and_plots(tmp_path, capsys):
    b = _bench_dir(tmp_path)
    out = tmp_path / "bench-out"
    code, stdout, _ = run(["bench", "--benchmarks", str(b), "--out", str(out)], capsys)
    assert code == 1 and "broken.py (exit code 4)" in stdout
    recs = [json.loads(ln) for ln in (out / "bench.jsonl").read_text().splitlines()]
    assert len(recs) == 6 and {r["script"] for r in recs} == {"good", "broken"}
    for k in ("throughput", "collocation", "solvers"):
        assert (out / f"bench_{k}.png").stat().st_size > 5_000
    (out / "bench_solvers.png").unlink()
    code, _, _ = run(["bench", "--out", str(out), "--plot-only"], capsys)
    assert code == 0 and (out / "bench_solvers.png").is_file()
    code, _, _ = run(
        ["bench", "--benchmarks", str(b), "--out", str(tmp_path / "o2"), "--only", "good"], capsys
    )
    assert code == 0 and {p.stem for p in (tmp_path / "o2").glob("*.jsonl")} == {"good", "bench"}


def test_bench_bad_input(tmp_path, capsys):
    code, _, err = run(["bench", "--benchmarks", str(tmp_path / "none")], capsys)
    assert code == 2 and "no such folder" in one_line(err)
    b = _bench_dir(tmp_path)
    code, _, err = run(["bench", "--benchmarks", str(b), "--only", "nope"], capsys)
    assert code == 2 and "have: broken, good" in one_line(err)
    code, _, err = run(["bench", "--out", str(tmp_path / "empty"), "--plot-only"], capsys)
    assert code == 2 and "no *.jsonl" in one_line(err)


# --------------------------------------------------------------------------- demo


def test_demo_with_a_planner(tmp_path, capsys, monkeypatch, fake_plan, fast_figures):
    from lpjax import demo, viz

    monkeypatch.setattr(demo, "_planner_available", lambda: (True, ""))
    # the real gallery code, with coarse surfaces (the pictures are tested in test_viz)
    monkeypatch.setattr(viz, "plot_scenario", functools.partial(viz.plot_scenario, n=4))
    monkeypatch.setattr(viz, "plot_shapes", functools.partial(viz.plot_shapes, n=4))
    code = demo.run(tmp_path / "out", animation=False)
    stdout = capsys.readouterr().out
    assert code == 0
    assert [c["name"] for c in fake_plan.calls] == ["paper-rigid", "paper-bendable"]
    for name in ("paper-rigid", "paper-bendable"):
        assert (tmp_path / "out" / name / "result.json").is_file()
        assert (tmp_path / "out" / name / "snapshots.png").is_file()
    gallery = {p.name for p in (tmp_path / "out" / "gallery").iterdir()}
    assert "shapes.png" in gallery and {f"scenario-{n}.png" for n in builtin_names()} <= gallery
    table = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert [r["scenario"] for r in table["rows"]] == ["paper-rigid", "paper-bendable"]
    header = "scenario        status  cost"
    assert header in stdout and "dense_min_clearance" in stdout and "wall time" in stdout


def test_stream_processes_prefixes_live_lines_and_returns_codes(capsys):
    from lpjax.demo import stream_processes

    called = []
    codes = stream_processes(
        {
            "a": [sys.executable, "-c", "print('one'); print('two')"],
            "b": [sys.executable, "-c", "import sys; print('err', file=sys.stderr); sys.exit(3)"],
        },
        meanwhile=lambda: called.append(True),
    )
    out = capsys.readouterr().out.splitlines()
    assert codes == {"a": 0, "b": 3} and called == [True]
    assert out.count("[a] one") == 1 and "[a] two" in out and "[b] err" in out
    assert out.index("[a] one") < out.index("[a] two")


def test_parallel_demo_builds_the_table_from_the_workers_folders(tmp_path, monkeypatch, capsys):
    """The parent's side of the parallel demo: one worker solved, one ended unsolved, a
    stale folder from an earlier run is not mistaken for a result."""
    from lpjax import demo

    out = tmp_path / "out"
    (out / "c").mkdir(parents=True)
    (out / "c" / "result.json").write_text(json.dumps({"status": "solved", "cost": 9.0}))
    old = time.time() - 3600
    os.utime(out / "c" / "result.json", (old, old))
    seen = {}

    def fake_stream(commands, meanwhile=None):
        seen.update(commands)
        for name, status in (("a", "solved"), ("b", "max_iterations")):
            (out / name).mkdir(parents=True, exist_ok=True)
            d = {"status": status, "cost": 1.5, "iterations": 7, "final_time": 2.0}
            (out / name / "result.json").write_text(json.dumps(d))
        if meanwhile is not None:
            meanwhile()
        return {"a": 0, "b": 1, "c": 1}

    monkeypatch.setattr(demo, "_planner_available", lambda: (True, ""))
    monkeypatch.setattr(demo, "stream_processes", fake_stream)
    monkeypatch.setattr(demo, "draw_gallery", lambda g: [g / "shapes.png"])
    code = demo.run(out, ["a", "b", "c"], animation=False, parallel=True)
    assert code == 1
    assert all(cmd[1:4] == ["-m", "lpjax.demo", "--worker"] for cmd in seen.values())
    assert all("--no-animation" in cmd for cmd in seen.values())
    rows = json.loads((out / "summary.json").read_text())["rows"]
    assert [(r["scenario"], r["status"]) for r in rows] == [
        ("a", "solved"),
        ("b", "max_iterations"),
        ("c", "error (exit code 1)"),
    ]
    assert rows[0]["iterations"] == 7 and rows[0]["cost"] == 1.5
    assert "in parallel" in capsys.readouterr().out


def test_demo_worker_solves_one_scenario(tmp_path, fake_plan, fast_figures):
    from lpjax import demo

    argv = ["--worker", "paper-rigid", "--out", str(tmp_path / "w"), "--no-animation"]
    assert demo.main(argv) == 0
    assert [c["name"] for c in fake_plan.calls] == ["paper-rigid"]
    assert json.loads((tmp_path / "w" / "result.json").read_text())["status"] == "solved"


def test_demo_without_planner_draws_gallery(tmp_path, capsys, monkeypatch):
    from lpjax import demo

    monkeypatch.setattr(demo, "_planner_available", lambda: (False, "ImportError: none"))
    monkeypatch.setattr(demo, "draw_gallery", lambda out: [out / "shapes.png"])
    assert demo.run(tmp_path / "out") == 0
    assert "geometry gallery only" in capsys.readouterr().out


def test_format_table():
    from lpjax.demo import format_table

    text = format_table(
        [
            {
                "scenario": "a",
                "status": "solved",
                "cost": 1.23456,
                "final_time": None,
                "iterations": 7,
            }
        ]
    )
    lines = text.splitlines()
    assert lines[0].split()[:3] == ["scenario", "status", "cost"] and set(lines[1]) <= {"-", " "}
    assert lines[2].split()[:5] == ["a", "solved", "1.2346", "-", "7"]


# --------------------------------------------------------------------------- subprocess


def test_subprocess_help_and_exit_codes(tmp_path):
    env = dict(os.environ, MPLBACKEND="Agg")
    p = subprocess.run(
        [*LPJAX, "--help"], capture_output=True, text=True, env=env, cwd=tmp_path, timeout=120
    )
    assert p.returncode == 0 and "usage: lpjax" in p.stdout
    bad = tmp_path / "bad.toml"
    bad.write_text(
        _paper_text(**{"half_lengths = [2.0, 1.0, 1.0]": "half_lengths = [2.0, -1.0, 1.0]"})
    )
    p = subprocess.run(
        [*LPJAX, "validate", str(bad)],
        capture_output=True,
        text=True,
        env=env,
        cwd=tmp_path,
        timeout=120,
    )
    assert p.returncode == 2 and not p.stdout
    expect = "robot.half_lengths[1]: must satisfy 0 < value <= 1e+06, got -1.0"
    assert one_line(p.stderr) == f"lpjax validate: error: {bad}: {expect}"


def test_console_script_entry_point(tmp_path):
    exe = Path(sys.executable).with_name("lpjax")
    if not exe.exists():
        pytest.skip("console script not installed in this environment")
    p = subprocess.run(
        [str(exe), "scenarios"], capture_output=True, text=True, cwd=tmp_path, timeout=120
    )
    assert p.returncode == 0 and p.stdout.split()[0] == builtin_names()[0]


@pytest.mark.slow  # a real (time-limited) plan: compiles the planner, ~1-2 min on 2 cores
def test_real_solve_then_plot(tmp_path, capsys):
    """The real planner through the CLI: whatever the status, the folder is complete,
    result.json is honest about it, and 'lpjax plot' reads the real file layout."""
    pytest.importorskip("lpjax.planner")
    out = tmp_path / "rigid"
    argv = ["solve", "paper-rigid", "--out", str(out), "--quiet", "--collocation", "12"]
    code, stdout, err = run([*argv, "--time-limit", "20", "--no-animation"], capsys)
    assert code in (0, 1), err
    summary = json.loads((out / "result.json").read_text())
    assert (code == 0) == (summary["status"] == "solved")
    z = lio.load_npz(out / "trajectory.npz")
    assert z["position"].shape[0] >= 10 * 12 and z["quaternion"].shape[1] == 4
    assert f"paper-rigid: {summary['status']}" in stdout
    (out / "controls.png").unlink()
    assert run(["plot", str(out), "--no-animation"], capsys)[0] == 0
    assert (out / "controls.png").stat().st_size > 10_000


def test_check_uses_one_cpu_device_per_core():
    """`lpjax check` makes one XLA CPU device per available core (clearance runs one
    loop per device), unless XLA_FLAGS chooses a count or JAX has already started."""
    code = textwrap.dedent(
        """
        import os, jax
        from lpjax import cli
        set_ = cli.use_all_cores()
        cores = len(os.sched_getaffinity(0))
        print(set_, jax.device_count(), cores, cli.use_all_cores())
        """
    )
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["JAX_PLATFORMS"] = "cpu"
    out = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300
    )
    assert out.returncode == 0, out.stderr[-2000:]
    set_, count, cores, again = out.stdout.split()
    if int(cores) >= 2:
        assert set_ == str(cores) and count == cores
    else:
        assert set_ == "None" and count == "1"
    assert again == "None"  # JAX has started: the device count can no longer change
    env["XLA_FLAGS"] = "--xla_force_host_platform_device_count=1"
    out = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split()[:2] == ["None", "1"]  # the user's choice wins
