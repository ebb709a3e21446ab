"""lpjax.viz on a synthetic, straight-line plan result (no planner needed).

The synthetic result below mimics lpjax.planner.PlanResult (the fields the
figures read) and its ``save`` layout; tests/test_cli.py reuses it.
"""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from mpl_toolkits.mplot3d.art3d import Line3DCollection, Poly3DCollection  # noqa: E402
from PIL import Image  # noqa: E402
from scipy.spatial.transform import Rotation, Slerp  # noqa: E402

from lpjax import io as lio  # noqa: E402
from lpjax import viz  # noqa: E402
from lpjax.scenarios import load_scenario  # noqa: E402


def _slerp(a, b, s):
    a, b = np.asarray(a, float), np.asarray(b, float)
    if a @ b < 0:
        b = -b
    th = np.arccos(np.clip(a @ b, -1, 1))
    s = s[:, None]
    out = (np.sin((1 - s) * th) * a + np.sin(s * th) * b) / np.sin(th) if th > 1e-9 else a + 0 * s
    return out / np.linalg.norm(out, axis=1, keepdims=True)


class SyntheticResult(SimpleNamespace):
    """A PlanResult look-alike: straight line from start to goal, slerped rotation."""

    def to_json_dict(self):
        keys = (
            "status",
            "message",
            "cost",
            "path_length",
            "final_time",
            "iterations",
            "kkt_residual",
            "max_violation",
            "solve_seconds",
            "compile_seconds",
            "dense_min_clearance",
            "shape_models",
            "history",
        )
        d = {k: getattr(self, k) for k in keys}
        d["scenario"] = self.scenario.name  # as lpjax.planner.PlanResult writes it
        d["scenario_source"] = self.scenario.source
        return d

    def save(self, out_dir):
        out = Path(out_dir)
        lio.atomic_write_json(out / "result.json", self.to_json_dict())
        tr, co = self.trajectory, self.collocation
        lio.atomic_savez(
            out / "trajectory.npz",
            t=tr.t,
            position=tr.position,
            quaternion=tr.quaternion,
            curvature=tr.curvature,
            speed=tr.speed,
            omega=tr.omega,
            collocation_t=co.t,
            collocation_closest_points=co.closest_points,
            collocation_multipliers=co.multipliers,
            collocation_clearance=co.clearance,
            collocation_normals_robot=co.normals_robot,
            collocation_normals_obstacle=co.normals_obstacle,
        )


def synthetic_result(name="paper-rigid", k=60, n=8, t_f=2.0, status="solved"):
    sc = load_scenario(name)
    s = np.linspace(0.0, 1.0, k)
    a, b = np.array(sc.start.position), np.array(sc.goal.position)
    t = s * t_f
    traj = SimpleNamespace(
        t=t,
        position=a + s[:, None] * (b - a),
        quaternion=_slerp(sc.start.quaternion, sc.goal.quaternion, s),
        curvature=sc.robot.curvature_start
        + s * (sc.robot.curvature_goal - sc.robot.curvature_start),
        speed=np.full(k, np.linalg.norm(b - a) / t_f),
        omega=np.stack([np.sin(3 * t), np.cos(2 * t), 0.3 * t], -1),
    )
    m = len(sc.obstacles)
    rng = np.random.default_rng(0)
    nr = rng.normal(size=(n, m, 3))
    colloc = SimpleNamespace(
        t=np.linspace(0, t_f, n),
        closest_points=np.broadcast_to([0.5, 1.0, 0.2], (n, m, 3)).copy(),
        multipliers=np.ones((n, m)),
        clearance=1.0 + np.abs(np.linspace(-1, 1, n))[:, None] + np.arange(m)[None, :],
        normals_robot=nr,
        normals_obstacle=-nr,
    )
    stages = [4.0] * 4 + [10.0] * 3 + [20.0] * 3
    hist = [
        dict(
            iter=i,
            stage_p=p,
            objective=20 - 0.1 * i,
            inf_pr=10.0 ** (-i / 2),
            inf_du=10.0 ** (-i / 3),
            step=1.0,
            alpha=1.0,
            qp_status="solved",
            time=0.1 * i,
        )
        for i, p in enumerate(stages)
    ]
    return SyntheticResult(
        status=status,
        message="synthetic straight line",
        cost=float(np.linalg.norm(b - a)),
        path_length=float(np.linalg.norm(b - a)),
        final_time=t_f,
        iterations=len(hist),
        kkt_residual=1e-7,
        max_violation=0.0,
        solve_seconds=1.0,
        compile_seconds=2.0,
        dense_min_clearance=1.01,
        shape_models=sc.shape_models(),
        scenario=sc,
        trajectory=traj,
        collocation=colloc,
        history=hist,
    )


def _polys(fig):
    return [c for ax in fig.axes for c in ax.collections if isinstance(c, Poly3DCollection)]


def _png_ok(path: Path, min_bytes=10_000):
    assert path.is_file() and path.stat().st_size > min_bytes
    with Image.open(path) as img:
        im = np.asarray(img.convert("L"), dtype=float)
    assert im.std() > 10.0  # not a blank canvas


@pytest.fixture(autouse=True)
def _close():
    yield
    plt.close("all")


def test_snapshots_bodies_colours_and_path(tmp_path):
    r = synthetic_result("paper-rigid")
    fig = viz.plot_snapshots(r, n_snapshots=4, n=6, path=tmp_path / "s.png")
    (poly,) = _polys(fig)
    # obstacle + 4 robot bodies, 6 faces of (n-1)^2 quads each, in one depth-sorted collection
    assert len(poly.get_paths()) == (1 + 4) * 6 * 25
    rgb = poly.get_facecolor()[:, :3]
    hue = rgb / np.maximum(rgb.max(axis=1, keepdims=True), 1e-9)
    for colour in (viz.START_COLOR, viz.GOAL_COLOR, viz.OBSTACLE_COLOR):
        ref = np.asarray(matplotlib.colors.to_rgb(colour))
        assert np.any(np.all(np.abs(hue - ref / ref.max()) < 0.02, axis=1)), colour
    ax = fig.axes[0]
    (line,) = [ln for ln in ax.lines if ln.get_color() == viz.PATH_COLOR]
    x, y, z = line.get_data_3d()
    np.testing.assert_allclose(np.stack([x, y, z], -1), r.trajectory.position)
    # equal scale on all axes
    spans = np.array([np.ptp(ax.get_xlim()), np.ptp(ax.get_ylim()), np.ptp(ax.get_zlim())])
    np.testing.assert_allclose(
        ax.get_box_aspect() / ax.get_box_aspect().max(), spans / spans.max(), rtol=1e-6
    )
    _png_ok(tmp_path / "s.png")


def _vertices(poly):
    faces = getattr(poly, "_faces", None)  # matplotlib's 3-D vertex store (faces, 4, 3)
    if faces is None:
        pytest.skip("this matplotlib keeps 3-D vertices elsewhere")
    return np.asarray(faces).reshape(-1, 3)


def test_snapshot_bodies_are_where_the_pose_puts_them():
    """The start body drawn is the robot's Lp surface moved by the start pose (scipy)."""
    r = synthetic_result("paper-bendable")
    n = 6
    fig = viz.plot_snapshots(r, n_snapshots=2, n=n)
    verts = _vertices(_polys(fig)[0])
    sc = r.scenario
    body = np.array(sc.build_robot(curvature=sc.robot.curvature_start).surface_points(n))
    q = np.asarray(sc.start.quaternion)
    world = Rotation.from_quat([q[1], q[2], q[3], q[0]]).apply(body) + sc.start.position
    # every sample point of the start body is a vertex of the drawing
    d = np.min(np.linalg.norm(world[:, None, :] - verts[None, :, :], axis=-1), axis=1)
    assert d.max() < 1e-9


def test_normals_at_world_closest_points(tmp_path):
    r = synthetic_result("paper-rigid", n=6)
    fig = viz.plot_normals(r, n=6, n_bodies=2, path=tmp_path / "n.png")
    ax = fig.axes[0]
    quivers = [c for c in ax.collections if isinstance(c, Line3DCollection)]
    assert len(quivers) == 2  # robot normals and obstacle normals
    colours = {tuple(np.round(q.get_color()[0][:3], 3)) for q in quivers}
    assert colours == {
        tuple(np.round(matplotlib.colors.to_rgb(c), 3))
        for c in (viz.ROBOT_NORMAL_COLOR, viz.OBSTACLE_NORMAL_COLOR)
    }
    # the closest points are drawn in the world: R(q(t_i)) v_i + p(t_i), checked with scipy
    pts = [c for c in ax.collections if type(c).__name__ == "Path3DCollection"][0]
    drawn = np.stack(pts._offsets3d, -1)
    sc, co = r.scenario, r.collocation
    q0, q1 = np.asarray(sc.start.quaternion), np.asarray(sc.goal.quaternion)
    if q0 @ q1 < 0:
        q1 = -q1
    rots = Slerp([0.0, r.final_time], Rotation.from_quat([[*q0[1:], q0[0]], [*q1[1:], q1[0]]]))
    s = co.t / r.final_time
    centre = np.asarray(sc.start.position) + s[:, None] * (
        np.subtract(sc.goal.position, sc.start.position)
    )
    expect = rots(co.t).apply(co.closest_points[:, 0]) + centre
    np.testing.assert_allclose(drawn, expect, atol=1e-3)
    _png_ok(tmp_path / "n.png")


def test_normals_without_collocation_data():
    r = synthetic_result("paper-rigid")
    r.collocation = None
    fig = viz.plot_normals(r, n=5)
    assert any("no collocation data" in t.get_text() for t in fig.axes[0].texts)


def test_controls_panels_and_bounds(tmp_path):
    r = synthetic_result("paper-bendable")
    fig = viz.plot_controls(r, path=tmp_path / "c.png")
    titles = [ax.get_title() for ax in fig.axes if ax.get_visible()]
    assert titles[:5] == [
        "speed $u$",
        "$\\omega_1$",
        "$\\omega_2$",
        "$\\omega_3$",
        "curvature $\\kappa$",
    ]
    assert titles[5].startswith("min clearance")

    def hlines(ax):
        return sorted(
            ln.get_ydata()[0]
            for ln in ax.lines
            if np.ptp(ln.get_ydata()) == 0 and len(ln.get_ydata()) == 2
        )

    sc = r.scenario
    assert hlines(fig.axes[0]) == pytest.approx(sorted(sc.bounds.speed))
    assert hlines(fig.axes[1]) == pytest.approx(sorted(sc.bounds.omega))
    # the bound the planner enforced: 0.98 x the valid range pi / sigma_1 of the
    # enclosing (5,1,1) model at the smallest p solved at (no stages: the file's p = 20)
    kmax = 0.98 * np.pi / (5.0 * 3 ** (1 / 20))
    assert hlines(fig.axes[4]) == pytest.approx([-kmax, kmax])
    r.stages = [{"p": 9.0, "status": "solved"}, {"p": 20.0, "status": "solved"}]
    k9 = 0.98 * np.pi / (5.0 * 3 ** (1 / 9))  # the ladder started at p = 9: tighter
    staged = viz.plot_controls(r)
    assert hlines(staged.axes[4]) == pytest.approx([-k9, k9])
    np.testing.assert_allclose(fig.axes[4].lines[0].get_ydata(), r.trajectory.curvature)
    np.testing.assert_allclose(
        fig.axes[5].lines[0].get_ydata(), r.collocation.clearance.min(axis=1)
    )
    _png_ok(tmp_path / "c.png")
    rigid = viz.plot_controls(synthetic_result("paper-rigid"))
    assert not any("curvature" in ax.get_title() for ax in rigid.axes)


def test_convergence_marks_stages(tmp_path):
    r = synthetic_result()
    fig = viz.plot_convergence(r, path=tmp_path / "h.png")
    a1, a2 = fig.axes
    assert a1.get_yscale() == "log"
    vlines = sorted({ln.get_xdata()[0] for ln in a2.lines if np.ptp(ln.get_xdata()) == 0})
    assert vlines == [0, 4, 7]  # stage p = 4, 10, 20 start at these iterations
    assert [t.get_text() for t in a2.texts] == ["p=4", "p=10", "p=20"]
    np.testing.assert_allclose(a2.lines[0].get_ydata(), [h["objective"] for h in r.history])
    _png_ok(tmp_path / "h.png")
    empty = synthetic_result()
    empty.history = []
    fig = viz.plot_convergence(empty)
    assert any("no iteration history" in t.get_text() for t in fig.axes[0].texts)


def test_animation_gif(tmp_path):
    r = synthetic_result("paper-bendable")
    gif = tmp_path / "a.gif"
    viz.animate(r, gif, frames=4, n=5, dpi=50)
    with Image.open(gif) as im:
        assert im.n_frames == 4
        first = np.asarray(im.convert("L"), dtype=float)
        im.seek(3)
        last = np.asarray(im.convert("L"), dtype=float)
    assert first.std() > 10 and np.abs(first - last).mean() > 0.5  # the robot moved
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.gif"]  # no temp file left


def test_save_and_reload_result_figures(tmp_path):
    r = synthetic_result("paper-bendable")
    r.save(tmp_path)
    saved = viz.load_result(tmp_path)  # no scenario.toml: the name in result.json
    assert saved.scenario.name == "paper-bendable" and saved.status == "solved"
    np.testing.assert_array_equal(saved.trajectory.position, r.trajectory.position)
    np.testing.assert_array_equal(saved.collocation.clearance, r.collocation.clearance)
    assert saved.history == r.history
    files = viz.save_result_figures(saved, tmp_path, animation=False)
    assert [f.name for f in files] == [
        "snapshots.png",
        "normals.png",
        "controls.png",
        "convergence.png",
    ]
    for f in files:
        _png_ok(f)


def test_load_result_errors(tmp_path):
    with pytest.raises(lio.InputError, match="no such folder"):
        viz.load_result(tmp_path / "nope")
    (tmp_path / "result.json").write_text(json.dumps({"scenario": {"name": "paper-rigid"}}))
    with pytest.raises(lio.InputError, match="trajectory.npz: no such file"):
        viz.load_result(tmp_path)
    lio.atomic_savez(
        tmp_path / "trajectory.npz",
        t=np.zeros(3),
        position=np.zeros((3, 2)),
        quaternion=np.zeros((3, 4)),
    )
    with pytest.raises(lio.InputError, match="'position' has shape"):
        viz.load_result(tmp_path)
    lio.atomic_savez(tmp_path / "trajectory.npz", t=np.zeros(3))
    with pytest.raises(lio.InputError, match="missing array 'position'"):
        viz.load_result(tmp_path)


def test_shape_gallery_and_scenario_preview(tmp_path):
    fig = viz.plot_shapes(p_values=(2.0, 200.0), n=8, path=tmp_path / "g.png")
    assert len(fig.axes) == 4 and len(_polys(fig)) == 4
    titles = [ax.get_title() for ax in fig.axes]
    assert titles[0] == "cuboid, p = 2" and titles[3].startswith("bent")
    _png_ok(tmp_path / "g.png")
    fig = viz.plot_scenario(load_scenario("curved-passage"), n=6, path=tmp_path / "c.png")
    (poly,) = _polys(fig)
    alpha = poly.get_facecolor()[:, 3]
    # floor and ceiling fill the view: drawn nearly transparent, the rest as usual
    assert np.isclose(alpha, 0.06).sum() == 2 * 6 * 25 and (alpha > 0.3).any()
    assert fig.axes[0].elev == 55.0  # a flat scene is seen from higher up
    _png_ok(tmp_path / "c.png")


def test_set_equal_3d():
    fig = plt.figure()
    ax = fig.add_subplot(projection="3d")
    viz.set_equal_3d(ax, [0, 0, 0], [4, 2, 1])
    a = np.asarray(ax.get_box_aspect())
    np.testing.assert_allclose(a / a[0], [1, 0.5, 0.25])


def test_bench_series_and_plots(tmp_path):
    recs = [
        {
            "name": "clearance",
            "params": {"batch_size": b, "shape": "cuboid"},
            "median_s": 1e-3 * b,
            "unit": "s",
        }
        for b in (10, 100, 1000)
    ]
    recs += [{"name": "clearance", "batch_size": 10, "median": 5.0, "unit": "ms", "shape": "bent"}]
    recs += [{"name": "sqp_iter", "collocation": c, "median_s": 0.01 * c} for c in (40, 80, 160)]
    recs += [
        {"name": "planner", "scenario": "paper-rigid", "solver": s, "wall_s": w}
        for s, w in (("sqp", 1.0), ("ipopt", 3.0))
    ]
    recs += [{"garbage": True}, "not a dict"]
    s = viz.bench_series(recs)
    thr = dict(s["throughput"]["clearance cuboid"])
    assert thr == pytest.approx({10: 1000.0, 100: 1000.0, 1000: 1000.0})
    assert dict(s["throughput"]["clearance bent"]) == pytest.approx({10: 2000.0})  # 10 / 5 ms
    assert sorted(s["collocation"]["sqp_iter"]) == [(40, 0.4), (80, 0.8), (160, 1.6)]
    assert sorted(s["solvers"]["paper-rigid"]) == [("ipopt", 3.0), ("sqp", 1.0)]
    figs = viz.plot_bench(recs, tmp_path)
    assert sorted(figs) == ["collocation", "solvers", "throughput"]
    legend = [t.get_text() for t in figs["collocation"].axes[0].get_legend().get_texts()]
    assert legend == ["sqp_iter (slope 1.00)"]
    for k in figs:
        _png_ok(tmp_path / f"bench_{k}.png", min_bytes=5_000)
