"""The ``lpjax`` command line: solve, check, validate, scenarios, plot, bench.

Exit codes (every subcommand):

* 0 success;
* 1 the run finished but the answer is not a success: a plan that did not
  converge or is unsafe (any status other than ``solved``), poses that are in
  contact or whose clearance did not converge, a benchmark script that failed;
* 2 bad input (a scenario file, a pose file, an option, an output folder) or an
  environment error (disk full, no permission): one line on stderr naming the
  file, the field and what is allowed, no traceback;
* 3 internal error (a bug in lpjax: the traceback is printed);
* 130 interrupted (Ctrl-C); nothing half-written is left behind.

JAX's persistent compilation cache is on for ``solve``, ``check`` and
``validate`` (``$LPJAX_CACHE_DIR`` or ``~/.cache/lpjax/jax``; empty to disable),
so that the compile time of the solvers is paid once per machine.

Output folders are written atomically: everything goes into a fresh temporary
folder beside ``--out`` which replaces ``--out`` only when complete (see
:func:`lpjax.io.staged_dir`), so a second run never mixes its files with an
earlier run's and an interrupted run leaves the earlier results untouched.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
import traceback
from collections.abc import Callable, Sequence
from importlib import resources
from pathlib import Path
from typing import Any

EXIT_OK = 0
EXIT_NOT_SOLVED = 1
EXIT_BAD_INPUT = 2
EXIT_INTERNAL = 3
EXIT_INTERRUPTED = 130

#: ``lpjax check`` keeps its outputs in memory: 41 bytes per (pose, obstacle) pair
#: (value, point, converged, multiplier) besides 56 bytes per pose of input; this
#: caps them near 2 GiB. Split larger pose files.
MAX_CHECK_PAIRS = 50_000_000

ROBOT_SPEC_HELP = """\
ROBOT_SPEC grammar:  KIND:SIZES[:OPTION]...
  KIND    cuboid | bent | ellipsoid | sphere
  SIZES   A,B,C  half-lengths (sphere: R, the radius), each > 0
  OPTION  p=P            Lp exponent, 2 <= P <= 1000 (cuboid, bent; default 200)
          k=K            curvature (bent only; default 0; |K| < min(1/B, pi/A))
          model=lp|enclosing
                         enclosing scales the half-lengths by 3^(1/p) so that
                         the Lp body contains the real box (default lp)
  examples  cuboid:2,1,1:p=200   bent:5,1,1:k=0.3:p=200   sphere:1.5
"""

EXIT_HELP = """\
exit codes: 0 success; 1 not solved / unsafe / not converged; 2 bad input;
            3 internal error; 130 interrupted"""


class UsageError(ValueError):
    """Bad command-line input; the message is printed as one line (exit 2)."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # type: ignore[override]
        # one line, like every other lpjax error, with a pointer to the help
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


class _Formatter(argparse.RawDescriptionHelpFormatter):
    def __init__(self, prog: str) -> None:
        super().__init__(prog, max_help_position=30, width=88)
        # argparse sizes the help column from the top-level options only, so that
        # the indented sub-command names ("scenarios") would wrap; reserve room
        self._action_max_length = 22


def _formatter(prog: str) -> argparse.HelpFormatter:
    return _Formatter(prog)


# --------------------------------------------------------------------------- options


def _positive_float(name: str, lo: float, hi: float, lo_open: bool = False) -> Callable:
    def conv(s: str) -> float:
        try:
            x = float(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a number, got {s!r}") from None
        if not math.isfinite(x) or x < lo or x > hi or (lo_open and x == lo):
            op = "<" if lo_open else "<="
            raise argparse.ArgumentTypeError(
                f"{name} must satisfy {lo:g} {op} {name} <= {hi:g}, got {s}"
            )
        return x

    return conv


def _bounded_int(name: str, lo: int, hi: int) -> Callable:
    def conv(s: str) -> int:
        try:
            x = int(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be an integer, got {s!r}") from None
        if not lo <= x <= hi:
            raise argparse.ArgumentTypeError(f"{name} must satisfy {lo} <= {name} <= {hi}, got {x}")
        return x

    return conv


def parse_robot_spec(spec: str) -> tuple[Any, dict[str, Any]]:
    """Build a robot shape from a ROBOT_SPEC string (grammar in ``lpjax check --help``).

    Returns:
        (shape, description dict for the summary).

    Raises:
        UsageError: one line naming the part of the spec that is wrong and what is
            allowed.
    """
    from .geometry import BentCuboid, Cuboid, Ellipsoid, Sphere
    from .geometry.shapes import max_valid_curvature

    def bad(msg: str) -> UsageError:
        return UsageError(f"ROBOT_SPEC {spec!r}: {msg}")

    parts = spec.strip().split(":")
    kinds = {"cuboid": "cuboid", "bent": "bent", "bent_cuboid": "bent", "ellipsoid": "ellipsoid"}
    kinds["sphere"] = "sphere"
    kind = kinds.get(parts[0].strip().lower())
    if kind is None:
        raise bad(f"kind must be one of cuboid, bent, ellipsoid, sphere; got {parts[0]!r}")
    if len(parts) < 2 or not parts[1].strip():
        raise bad("missing sizes after the kind, e.g. cuboid:2,1,1")
    try:
        sizes = [float(x) for x in parts[1].split(",")]
    except ValueError:
        raise bad(f"sizes must be numbers separated by commas, got {parts[1]!r}") from None
    n_sizes = 1 if kind == "sphere" else 3
    if len(sizes) != n_sizes:
        what = "one radius" if kind == "sphere" else "three half-lengths A,B,C"
        raise bad(f"a {kind} takes {what}; got {len(sizes)} number(s)")
    if not all(math.isfinite(x) and 0 < x <= 1e6 for x in sizes):
        raise bad(f"sizes must be finite and in (0, 1e6], got {parts[1]!r}")
    allowed = {"cuboid": {"p", "model"}, "bent": {"p", "k", "model"}}.get(kind, set())
    opts: dict[str, str] = {}
    for part in parts[2:]:
        key, eq, val = part.partition("=")
        key = key.strip().lower()
        if not eq or not val.strip():
            raise bad(f"option {part!r} must look like key=value")
        if key not in allowed:
            ok = ", ".join(sorted(allowed)) or "none"
            raise bad(f"option {key!r} not allowed for a {kind}; allowed: {ok}")
        if key in opts:
            raise bad(f"option {key!r} given twice")
        opts[key] = val.strip()

    def num(key: str, default: float) -> float:
        if key not in opts:
            return default
        try:
            x = float(opts[key])
        except ValueError:
            raise bad(f"{key} must be a number, got {opts[key]!r}") from None
        if not math.isfinite(x):
            raise bad(f"{key} must be finite, got {opts[key]!r}")
        return x

    p = num("p", 200.0)
    if not 2.0 <= p <= 1000.0:  # lpjax.clearance needs p >= 2
        raise bad(f"p must satisfy 2 <= p <= 1000, got {p:g}")
    model = opts.get("model", "lp")
    if model not in ("lp", "enclosing"):
        raise bad(f"model must be lp or enclosing, got {model!r}")
    k = num("k", 0.0)
    desc: dict[str, Any] = {"kind": kind, "spec": spec}
    if kind == "sphere":
        desc.update(radius=sizes[0], p=2.0)
        return Sphere(sizes[0]), desc
    if kind == "ellipsoid":
        desc.update(half_lengths=sizes, p=2.0)
        return Ellipsoid(sizes), desc
    hl = sizes
    if model == "enclosing":
        hl = [h * 3.0 ** (1.0 / p) for h in sizes]
    desc.update(half_lengths=sizes, p=p, model=model)
    if kind == "cuboid":
        return Cuboid(hl, p), desc
    kmax = max_valid_curvature(hl)
    if abs(k) >= kmax:
        raise bad(
            f"|k| must be < {kmax:.6g} for these half-lengths (inner radius > 0, bend "
            f"angle < 2 pi), got {k:g}"
        )
    desc.update(curvature=k)
    return BentCuboid(hl, k, p), desc


# --------------------------------------------------------------------------- helpers


def _err(msg: str) -> None:
    print(" ".join(str(msg).split()), file=sys.stderr)


def _info(msg: str = "", quiet: bool = False) -> None:
    if not quiet:
        print(msg, flush=True)


def _scenario_text(name_or_path: str) -> str | None:
    """The TOML text of a scenario (built-in or file), for the copy in the result folder."""
    from .scenarios import builtin_names

    try:
        if name_or_path in builtin_names():
            return (resources.files("lpjax.scenarios") / f"{name_or_path}.toml").read_text()
        return Path(name_or_path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError):
        return None


def _get_plan() -> Callable[..., Any]:
    """lpjax.planner.plan (imported late: it is the heavy part of lpjax)."""
    try:
        from .planner import plan
    except ImportError as e:  # pragma: no cover - until the planner is installed
        raise RuntimeError(f"lpjax.planner is not available: {e}") from e
    return plan


def _get_clearance() -> Callable[..., Any]:
    try:
        from .collision.clearance import clearance
    except ImportError as e:  # pragma: no cover - until the collision layer is installed
        raise RuntimeError(f"lpjax.collision.clearance is not available: {e}") from e
    return clearance


def _fmt(x: Any, spec: str = ".6g") -> str:
    if isinstance(x, bool) or x is None:
        return str(x)
    if isinstance(x, (int, float)):
        return format(x, spec)
    return str(x)


class Progress:
    """A progress bar on stderr (redrawn in place on a terminal, else every 10%)."""

    def __init__(
        self, total: int, label: str, enabled: bool = True, stream: Any = None, unit: str = ""
    ):
        self.total, self.label, self.enabled, self.unit = total, label, enabled, unit
        self.stream = sys.stderr if stream is None else stream
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.t0 = time.perf_counter()
        self._last_decile = -1

    def update(self, done: int) -> None:
        if not self.enabled:
            return
        frac = done / max(self.total, 1)
        rate = done / max(time.perf_counter() - self.t0, 1e-9)
        width = 30
        bar = "#" * int(frac * width) + "." * (width - int(frac * width))
        unit = f" {self.unit}" if self.unit else ""
        line = f"{self.label} [{bar}] {frac:6.1%} {done}/{self.total}{unit} ({rate:,.0f}/s)"
        if self.tty:
            self.stream.write("\r" + line)
            if done >= self.total:
                self.stream.write("\n")
            self.stream.flush()
        else:
            decile = int(frac * 10)
            if decile != self._last_decile:
                self._last_decile = decile
                self.stream.write(line + "\n")
                self.stream.flush()


# --------------------------------------------------------------------------- solve


def solve_to_dir(
    scenario_arg: str,
    out: str | os.PathLike[str],
    *,
    p: float | None = None,
    collocation: int | None = None,
    time_limit: float | None = None,
    quiet: bool = False,
    animation: bool = True,
    exact_check: bool = True,
) -> tuple[Any, list[Path]]:
    """Load, check, plan and write one result folder (used by ``lpjax solve`` and the demo).

    ``exact_check`` runs :func:`lpjax.clearance` in the start/goal check
    (:func:`~lpjax.scenarios.loader.check_start_goal`); it costs one compilation of
    the clearance solver. The demo skips it for the built-in scenarios, whose start
    and goal the test suite verifies with clearance.

    Returns:
        (PlanResult, the files written, relative to the final folder).

    Raises:
        ScenarioError, InputError, UsageError: bad input (nothing written).
    """
    from . import io as lio
    from . import viz
    from .scenarios import load_scenario
    from .scenarios.loader import MAX_COLLISION_PAIRS, check_start_goal

    scenario = load_scenario(scenario_arg)
    if collocation is not None and collocation * len(scenario.obstacles) > MAX_COLLISION_PAIRS:
        raise UsageError(
            f"--collocation {collocation}: collocation x obstacles = "
            f"{collocation * len(scenario.obstacles)} exceeds {MAX_COLLISION_PAIRS}"
        )
    plan = _get_plan()
    out = Path(out)
    with lio.staged_dir(out) as tmp:  # refuses a foreign --out before any work
        check_start_goal(scenario, exact=exact_check)
        try:
            result = plan(
                scenario, p=p, collocation=collocation, verbose=not quiet, time_limit=time_limit
            )
        except ValueError as e:  # the planner's own input checks
            raise UsageError(f"{scenario.source}: {e}") from None
        result.save(tmp)
        text = _scenario_text(scenario_arg)
        if text is not None:
            lio.atomic_write_text(tmp / "scenario.toml", text)
        viz.save_result_figures(result, tmp, animation=animation)
        names = sorted(f.name for f in tmp.iterdir() if not f.name.startswith("."))
    return result, [out / n for n in names]


def _summary_lines(result: Any) -> list[str]:
    keys = (
        "status",
        "cost",
        "path_length",
        "final_time",
        "iterations",
        "kkt_residual",
        "max_violation",
        "dense_min_clearance",
        "solve_seconds",
        "compile_seconds",
    )
    lines = [f"  {k:<20} {_fmt(getattr(result, k, None))}" for k in keys]
    msg = getattr(result, "message", "")
    if msg:
        lines.append(f"  {'message':<20} {msg}")
    return lines


def cmd_solve(args: argparse.Namespace) -> int:
    result, files = solve_to_dir(
        args.scenario,
        args.out,
        p=args.p,
        collocation=args.collocation,
        time_limit=args.time_limit,
        quiet=args.quiet,
        animation=not args.no_animation,
    )
    status = getattr(result, "status", "?")
    print(f"{result.scenario.name}: {status}")
    for ln in _summary_lines(result):
        print(ln)
    print(f"wrote {len(files)} files to {Path(args.out)}/: {', '.join(f.name for f in files)}")
    return EXIT_OK if status == "solved" else EXIT_NOT_SOLVED


# --------------------------------------------------------------------------- check


def batch_clearance(
    robot: Any,
    poses: Any,
    obstacles: Sequence[tuple[Any, Any]],
    *,
    chunk: int = 4096,
    progress: Progress | None = None,
) -> dict[str, Any]:
    """Clearance of ``robot`` at each pose (N, 7) against each obstacle, in chunks.

    Chunks have a fixed size (the last one is padded) so the jitted clearance
    compiles once; memory is O(chunk x obstacles), whatever N is.

    Returns:
        dict of NumPy arrays: ``value`` (N, M), ``point`` (N, M, 3) robot frame,
        ``converged`` (N, M), ``multiplier`` (N, M).
    """
    import jax.numpy as jnp
    import numpy as np

    from .se3 import Pose

    clearance = _get_clearance()
    for shape, _ in obstacles:
        if float(shape.p) < 2.0:
            raise UsageError(f"obstacle with p = {float(shape.p):g}: lpjax.clearance needs p >= 2")
    poses = np.asarray(poses, dtype=np.float64)
    n, m = poses.shape[0], len(obstacles)
    c = max(1, min(chunk, n))

    def one(rob, pos, quat, obs, opos, oquat):
        rp = Pose(pos, quat)
        op = Pose(jnp.broadcast_to(opos, pos.shape), jnp.broadcast_to(oquat, quat.shape))
        r = clearance(rob, rp, obs, op)
        return r.value, r.point, r.converged, r.multiplier

    # Eager, not jitted: an eager clearance call spreads the chunk over every
    # device (one loop per core, see use_all_cores); its kernel is jitted inside.
    fn = one
    out = {
        "value": np.empty((n, m)),
        "point": np.empty((n, m, 3)),
        "converged": np.empty((n, m), dtype=bool),
        "multiplier": np.empty((n, m)),
    }
    done = 0
    for j, (shape, opose) in enumerate(obstacles):
        opos, oquat = jnp.asarray(opose.position), jnp.asarray(opose.quaternion)
        for s in range(0, n, c):
            blk = poses[s : s + c]
            k = blk.shape[0]
            if k < c:  # pad to the compiled chunk size
                blk = np.concatenate([blk, np.repeat(blk[-1:], c - k, axis=0)])
            v, pt, conv, lam = fn(
                robot, jnp.asarray(blk[:, :3]), jnp.asarray(blk[:, 3:]), shape, opos, oquat
            )
            out["value"][s : s + k, j] = np.asarray(v)[:k]
            out["point"][s : s + k, j] = np.asarray(pt)[:k]
            out["converged"][s : s + k, j] = np.asarray(conv)[:k]
            out["multiplier"][s : s + k, j] = np.asarray(lam)[:k]
            done += k
            if progress is not None:
                progress.update(done)
    return out


def cmd_check(args: argparse.Namespace) -> int:
    import numpy as np

    from . import io as lio
    from .scenarios import load_scenario

    robot, desc = parse_robot_spec(args.robot)
    poses = lio.load_poses(args.poses)
    scenario = load_scenario(args.obstacles)
    if not scenario.obstacles:
        raise UsageError(f"{scenario.source}: obstacles: the scenario has no obstacles to check")
    obstacles = scenario.build_obstacles()
    n, m = poses.shape[0], len(obstacles)
    if n * m > MAX_CHECK_PAIRS:
        raise UsageError(
            f"{args.poses}: {n} poses x {m} obstacles = {n * m} pairs exceeds {MAX_CHECK_PAIRS} "
            "(about 2 GiB of results); split the pose file"
        )
    progress = Progress(
        n * m, "clearance", enabled=not args.quiet and n > args.chunk, unit="pose-obstacle pairs"
    )
    t0 = time.perf_counter()
    with lio.staged_dir(args.out) as tmp:
        res = batch_clearance(robot, poses, obstacles, chunk=args.chunk, progress=progress)
        seconds = time.perf_counter() - t0
        value = res["value"]
        finite = np.isfinite(value)
        min_value = np.where(finite, value, -np.inf).min(axis=1)
        nearest = np.argmin(np.where(finite, value, -np.inf), axis=1)
        lower = _lower_bounds(robot, poses, obstacles, res, chunk=args.chunk)
        certified_pair = res["converged"] | (lower > 1.0)
        converged = res["converged"].all(axis=1)
        certified = certified_pair.all(axis=1)
        unsafe = min_value <= 1.0
        names = [o.name for o in scenario.obstacles]
        lio.atomic_savez(
            tmp / "check.npz",
            value=value,
            point=res["point"],
            converged=res["converged"],
            lower=lower,
            certified=certified_pair,
            multiplier=res["multiplier"],
            min_value=min_value,
            nearest=nearest,
            unsafe=unsafe,
            obstacle_names=np.asarray(names),
        )
        i_min = int(np.argmin(min_value))
        summary = {
            "robot": desc,
            "poses_file": str(args.poses),
            "scenario": scenario.name,
            "obstacles": names,
            "n_poses": n,
            "n_obstacles": m,
            "n_unsafe": int(unsafe.sum()),
            "n_not_converged": int((~converged).sum()),
            "n_uncertified": int((~certified).sum()),
            "n_non_finite": int((~finite).sum()),
            "unsafe_per_obstacle": {
                nm: int((value[:, j] <= 1.0).sum()) for j, nm in enumerate(names)
            },
            "min_clearance": float(min_value[i_min]),
            "min_clearance_pose": i_min,
            "min_clearance_obstacle": names[int(nearest[i_min])],
            "seconds": seconds,
            "pose_obstacle_pairs_per_second": n * m / max(seconds, 1e-12),
            "safe_means": "clearance value > 1 for every obstacle",
        }
        lio.atomic_write_json(tmp / "check.json", summary)
    print(
        f"{n} poses x {m} obstacles: {summary['n_unsafe']} unsafe (clearance <= 1), "
        f"{summary['n_not_converged']} not converged ({summary['n_uncertified']} of them "
        "not certified clear by the lower bound); min clearance "
        f"{summary['min_clearance']:.6g} at pose {i_min} ({summary['min_clearance_obstacle']}); "
        f"{seconds:.2f} s"
    )
    print(f"wrote {Path(args.out) / 'check.npz'} and {Path(args.out) / 'check.json'}")
    ok = summary["n_unsafe"] == 0 and summary["n_uncertified"] == 0
    return EXIT_OK if ok else EXIT_NOT_SOLVED


def _lower_bounds(robot, poses, obstacles, res, *, chunk: int):
    """(N, M) certified lower bounds (:func:`lpjax.collision.clearance_lower_bound`) of
    the pairs whose clearance solve did not converge, at their returned points (the
    value itself where it did: it is then exact)."""
    import jax.numpy as jnp
    import numpy as np

    from .collision.bounds import clearance_lower_bound
    from .se3 import Pose

    lower = np.array(res["value"], dtype=np.float64, copy=True)
    for j, (shape, opose) in enumerate(obstacles):
        idx = np.nonzero(~res["converged"][:, j])[0]
        for s in range(0, idx.size, chunk):
            sel = idx[s : s + chunk]
            k = sel.size
            pad = np.concatenate([sel, np.repeat(sel[-1:], chunk - k)])  # one compiled size
            blk = poses[pad]
            lo = clearance_lower_bound(
                robot,
                Pose(jnp.asarray(blk[:, :3]), jnp.asarray(blk[:, 3:])),
                shape,
                opose,
                jnp.asarray(res["point"][pad, j]),
            )
            lower[sel, j] = np.asarray(lo)[:k]
    return lower


# --------------------------------------------------------------------------- validate etc.


def cmd_validate(args: argparse.Namespace) -> int:
    from .scenarios import load_scenario
    from .scenarios.loader import check_start_goal

    sc = load_scenario(args.file)
    check_start_goal(sc)
    robot = sc.robot.shape.describe()
    print(
        f"{sc.source}: valid: scenario {sc.name!r}, robot {robot}, {len(sc.obstacles)} obstacle(s)"
    )
    return EXIT_OK


def cmd_scenarios(args: argparse.Namespace) -> int:
    from .scenarios import builtin_names, load_scenario

    names = builtin_names()
    width = max(len(n) for n in names)
    for name in names:
        sc = load_scenario(name)
        desc = " ".join(sc.description.split()) or "(no description)"
        print(f"{name:<{width}}  {desc}")
    return EXIT_OK


def cmd_plot(args: argparse.Namespace) -> int:
    from . import viz
    from .scenarios import load_scenario

    scenario = load_scenario(args.scenario) if args.scenario else None
    result = viz.load_result(args.dir, scenario=scenario)
    files = viz.save_result_figures(result, args.dir, animation=not args.no_animation)
    print(f"wrote {len(files)} figures to {Path(args.dir)}/: {', '.join(f.name for f in files)}")
    return EXIT_OK


# --------------------------------------------------------------------------- bench


def _parse_json_lines(text: str) -> tuple[list[dict[str, Any]], list[str]]:
    records, other = [], []
    for ln in text.splitlines():
        s = ln.strip()
        if not s:
            continue
        try:
            obj = json.loads(s)
        except json.JSONDecodeError:
            other.append(ln)
            continue
        if isinstance(obj, dict):
            records.append(obj)
        else:
            other.append(ln)
    return records, other


def cmd_bench(args: argparse.Namespace) -> int:
    from . import io as lio
    from . import viz

    out = Path(args.out)
    if args.plot_only:
        files = sorted(out.glob("*.jsonl")) if out.is_dir() else []
        files = [f for f in files if f.name != "bench.jsonl"] or [f for f in files]
        if not files:
            raise lio.InputError(f"{out}: no *.jsonl benchmark records to plot")
        records = []
        for f in files:
            recs, _ = _parse_json_lines(f.read_text(encoding="utf-8"))
            records.extend(recs)
        figs = viz.plot_bench(records, out)
        made = ", ".join(f"bench_{k}.png" for k in figs) or "nothing"
        print(f"plotted {len(records)} records: {made}")
        return EXIT_OK
    bdir = Path(args.benchmarks)
    if not bdir.is_dir():
        raise UsageError(
            f"{bdir}: no such folder; run from a source checkout or pass --benchmarks DIR"
        )
    scripts = sorted(bdir.glob("*.py"))
    if args.only:
        wanted = set(args.only)
        unknown = wanted - {s.stem for s in scripts}
        if unknown:
            have = ", ".join(s.stem for s in scripts) or "none"
            raise UsageError(
                f"--only {sorted(unknown)[0]}: no such benchmark in {bdir}; have: {have}"
            )
        scripts = [s for s in scripts if s.stem in wanted]
    if not scripts:
        raise UsageError(f"{bdir}: no benchmark scripts (*.py) found")
    failed: list[str] = []
    all_records: list[dict[str, Any]] = []
    with lio.staged_dir(out) as tmp:
        for script in scripts:
            print(f"running {script} ...", flush=True)
            t0 = time.perf_counter()
            try:
                proc = subprocess.run(
                    [sys.executable, str(script)],
                    cwd=bdir.resolve().parent,
                    stdout=subprocess.PIPE,
                    text=True,
                    timeout=args.timeout,
                )
                stdout, rc = proc.stdout, proc.returncode
            except subprocess.TimeoutExpired as e:
                raw = e.stdout or ""
                stdout = raw.decode(errors="replace") if isinstance(raw, bytes) else raw
                rc = None
            recs, _ = _parse_json_lines(stdout)
            for r in recs:
                r.setdefault("script", script.stem)
            all_records.extend(recs)
            lio.atomic_write_text(
                tmp / f"{script.stem}.jsonl", "".join(json.dumps(r) + "\n" for r in recs)
            )
            dt = time.perf_counter() - t0
            if rc != 0:
                why = f"timed out after {args.timeout:g} s" if rc is None else f"exit code {rc}"
                failed.append(f"{script.name} ({why})")
            print(f"  {len(recs)} records, {dt:.1f} s{'' if rc == 0 else ', FAILED'}", flush=True)
        lio.atomic_write_text(
            tmp / "bench.jsonl", "".join(json.dumps(r) + "\n" for r in all_records)
        )
        figs = viz.plot_bench(all_records, tmp)
    print(
        f"wrote {len(all_records)} records and {len(figs)} plots to {out}/"
        + (f"; failed: {', '.join(failed)}" if failed else "")
    )
    return EXIT_NOT_SOLVED if failed else EXIT_OK


# --------------------------------------------------------------------------- parser


def build_parser() -> argparse.ArgumentParser:
    from . import __version__

    parser = _Parser(
        prog="lpjax",
        formatter_class=_formatter,
        description=(
            "Analytic Lp-norm collision constraints and SE(3) path planning for rigid and\n"
            "bendable cuboid robots (Hyun, Vela, Verriest)."
        ),
        epilog=EXIT_HELP + "\n\nRun 'lpjax COMMAND --help' for the options of each command.",
    )
    parser.add_argument("--version", action="version", version=f"lpjax {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True

    s = sub.add_parser(
        "solve",
        help="plan a path for a scenario and write results and figures",
        formatter_class=_formatter,
        description=(
            "Plan a collision-free path for a scenario (a built-in name or a TOML file),\n"
            "then write to DIR:\n"
            "  result.json        status, cost, final time, iterations, KKT residual,\n"
            "                     timings, dense_min_clearance, shape models used\n"
            "  trajectory.npz     t, position, quaternion (wxyz), curvature, speed, omega\n"
            "                     (dense) and the collocation data\n"
            "  scenario.toml      a copy of the scenario that was solved\n"
            "  snapshots.png normals.png controls.png convergence.png animation.gif\n"
            "The start and goal poses are checked for contact first (exit 2 if touching).\n"
            "DIR is replaced as a whole when the run completes: files are written to a\n"
            "temporary folder beside it first, so an interrupted run leaves DIR as it was\n"
            "and a second run never mixes old and new files. DIR must be new, empty, or\n"
            "an earlier lpjax output folder."
        ),
        epilog="exit codes: 0 solved; 1 any other status (max_iterations, infeasible, ...);\n"
        "            2 bad input; 3 internal error; 130 interrupted",
    )
    s.add_argument("scenario", metavar="NAME_OR_PATH", help="built-in scenario name or TOML file")
    s.add_argument("--out", required=True, metavar="DIR", help="output folder (required)")
    s.add_argument(
        "--p",
        type=_positive_float("P", 1.0, 1000.0),
        metavar="P",
        help="final Lp exponent of the shape models (1 <= P <= 1000; default: the file's)",
    )
    s.add_argument(
        "--collocation",
        type=_bounded_int("N", 4, 2000),
        metavar="N",
        help="number of collocation points (4 <= N <= 2000; default: the file's)",
    )
    s.add_argument(
        "--time-limit",
        type=_positive_float("S", 0.0, 86400.0, lo_open=True),
        metavar="S",
        help="wall-clock limit in seconds, compilation excluded (default: the file's)",
    )
    s.add_argument("--quiet", action="store_true", help="do not print the iteration table")
    s.add_argument("--no-animation", action="store_true", help="skip animation.gif (faster)")
    s.set_defaults(func=cmd_solve)

    c = sub.add_parser(
        "check",
        help="batch clearance of a robot at many poses against a scenario's obstacles",
        formatter_class=_formatter,
        description=(
            "Evaluate lpjax.clearance (the minimum over the robot body of each obstacle's\n"
            "body function; > 1 means no contact) for every pose in a file against every\n"
            "obstacle of a scenario, in chunks (bounded memory), with a progress bar on\n"
            "stderr for large files. Memory: 56 bytes per pose plus 41 bytes per\n"
            "(pose, obstacle) pair, at most 5e7 pairs. Writes to DIR:\n"
            "  check.npz   value (N, M), point (N, M, 3) robot-frame closest points,\n"
            "              converged (N, M), lower (N, M) certified lower bounds of the\n"
            "              unconverged pairs (the value where converged), certified (N, M)\n"
            "              = converged or lower > 1, multiplier (N, M), min_value (N,),\n"
            "              nearest (N,) obstacle index, unsafe (N,), obstacle_names (M,)\n"
            "  check.json  summary: counts of unsafe / not converged / uncertified\n"
            "              poses, the minimum clearance and where, timing\n"
            "Pose file: N rows of  x y z qw qx qy qz  (.npy array of shape (N, 7), or .csv\n"
            "with commas or spaces, '#' comments and one optional header line);\n"
            "quaternions scalar first, unit norm within 1e-6.\n"
            "Cores: XLA:CPU runs one clearance loop per device, so unless XLA_FLAGS\n"
            "already sets --xla_force_host_platform_device_count, check makes one CPU\n"
            "device per available core and spreads every chunk over them.\n\n" + ROBOT_SPEC_HELP
        ),
        epilog="exit codes: 0 every pose safe, each pair converged or certified clear by the\n"
        "            lower bound; 1 some pose unsafe or uncertain; 2 bad input; 3 internal\n"
        "            error; 130 interrupted",
    )
    c.add_argument("robot", metavar="ROBOT_SPEC", help="robot shape, e.g. cuboid:2,1,1:p=200")
    c.add_argument("--poses", required=True, metavar="FILE", help="poses, .npy (N, 7) or .csv")
    c.add_argument(
        "--obstacles", required=True, metavar="SCENARIO", help="scenario name or TOML file"
    )
    c.add_argument("--out", required=True, metavar="DIR", help="output folder (required)")
    c.add_argument(
        "--chunk",
        type=_bounded_int("C", 1, 1_000_000),
        default=4096,
        metavar="C",
        help="poses per chunk (default 4096)",
    )
    c.add_argument("--quiet", action="store_true", help="no progress bar")
    c.set_defaults(func=cmd_check)

    v = sub.add_parser(
        "validate",
        help="check a scenario file without solving",
        formatter_class=_formatter,
        description=(
            "Parse and validate a scenario (TOML file or built-in name) without solving:\n"
            "schema, types, ranges and sizes (lpjax/scenarios/SCHEMA.md), and that the\n"
            "robot touches no obstacle at the start and goal poses."
        ),
        epilog="exit codes: 0 valid; 2 invalid (one line naming file, field and allowed values)",
    )
    v.add_argument("file", metavar="FILE", help="scenario TOML file (or built-in name)")
    v.set_defaults(func=cmd_validate)

    ls = sub.add_parser(
        "scenarios",
        help="list the built-in scenarios",
        formatter_class=_formatter,
        description="List the built-in scenarios, one line each: name and description.",
    )
    ls.set_defaults(func=cmd_scenarios)

    pl = sub.add_parser(
        "plot",
        help="redraw the figures of a saved result folder",
        formatter_class=_formatter,
        description=(
            "Redraw the figures (snapshots, normals, controls, convergence, animation) of\n"
            "a result folder written by 'lpjax solve' from its result.json,\n"
            "trajectory.npz and scenario.toml, into the same folder (each file replaced\n"
            "atomically)."
        ),
        epilog="exit codes: 0 done; 2 missing or malformed files; 3 internal error",
    )
    pl.add_argument("dir", metavar="DIR", help="a folder written by lpjax solve")
    pl.add_argument(
        "--scenario",
        metavar="NAME_OR_PATH",
        help="scenario to draw with (default: DIR/scenario.toml, else the name in result.json)",
    )
    pl.add_argument("--no-animation", action="store_true", help="skip animation.gif")
    pl.set_defaults(func=cmd_plot)

    b = sub.add_parser(
        "bench",
        help="run the benchmark scripts and plot their JSON output",
        formatter_class=_formatter,
        description=(
            "Run every benchmarks/*.py script (each prints one JSON object per line),\n"
            "collect the records into DIR/<script>.jsonl and DIR/bench.jsonl, and plot\n"
            "from them:\n"
            "  bench_throughput.png   throughput vs batch size (records with batch_size)\n"
            "  bench_collocation.png  time vs collocation points (records with collocation)\n"
            "  bench_solvers.png      SQP vs IPOPT (records with solver and scenario)\n"
            "Times are read from median_s / median / seconds / wall_s / time_s (unit s,\n"
            "ms, us or ns in 'unit'); a 'params' object is merged into the record.\n"
            "Benchmarks take minutes; they are never run by the test suite."
        ),
        epilog="exit codes: 0 all scripts succeeded; 1 some script failed or timed out;\n"
        "            2 no benchmarks folder or unknown --only name",
    )
    b.add_argument(
        "--benchmarks",
        default="benchmarks",
        metavar="DIR",
        help="folder of benchmark scripts (default ./benchmarks)",
    )
    b.add_argument(
        "--out", default="out/bench", metavar="DIR", help="output folder (default out/bench)"
    )
    b.add_argument(
        "--only", action="append", metavar="NAME", help="run only this script (repeatable)"
    )
    b.add_argument(
        "--timeout",
        type=_positive_float("S", 0.0, 86400.0, lo_open=True),
        default=1800.0,
        metavar="S",
        help="time limit per script in seconds (default 1800)",
    )
    b.add_argument(
        "--plot-only", action="store_true", help="only redraw the plots from DIR/*.jsonl"
    )
    b.set_defaults(func=cmd_bench)
    return parser


def enable_compilation_cache() -> str | None:
    """Turn on JAX's persistent compilation cache for command-line runs.

    The clearance solver and the planner take tens of seconds to compile; the
    cache makes the second ``lpjax validate`` / ``solve`` / ``check`` much faster.
    Location: ``$LPJAX_CACHE_DIR``, else ``~/.cache/lpjax/jax``; set
    ``LPJAX_CACHE_DIR=`` (empty) to turn it off. Returns the folder used, or None.
    """
    import jax

    path = os.environ.get("LPJAX_CACHE_DIR")
    if path is None:
        path = os.path.join(os.path.expanduser("~"), ".cache", "lpjax", "jax")
    if not path:
        return None
    try:
        os.makedirs(path, exist_ok=True)
        jax.config.update("jax_compilation_cache_dir", path)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    except (OSError, AttributeError, ValueError):  # unwritable home, older jax: no cache
        return None
    return path


def use_all_cores() -> int | None:
    """One XLA CPU device per available core, for ``lpjax check``.

    XLA:CPU runs a loop on one core; :func:`lpjax.clearance` runs one loop per
    device and spreads eager batches over all devices, so this is what lets a
    check use every core. Only before JAX has started (the flag is read once) and
    only when ``XLA_FLAGS`` does not already choose a device count. Returns the
    device count set, or None.
    """
    from jax._src import xla_bridge

    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" in flags or xla_bridge.backends_are_initialized():
        return None
    try:
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not Linux
        cores = os.cpu_count() or 1
    if cores < 2:
        return None
    os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={cores}".strip()
    return cores


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``lpjax`` command; returns the exit code."""
    import matplotlib

    matplotlib.use("Agg")  # files only; never open a window
    from .io import InputError
    from .scenarios import ScenarioError

    parser = build_parser()
    try:
        args = parser.parse_args(list(sys.argv[1:] if argv is None else argv))
    except SystemExit as e:  # --help, --version, usage errors
        return int(e.code) if isinstance(e.code, int) else EXIT_BAD_INPUT
    if args.command == "check":
        use_all_cores()
    if args.command in ("solve", "check", "validate"):
        enable_compilation_cache()
    try:
        return int(args.func(args))
    except (ScenarioError, InputError, UsageError) as e:
        _err(f"lpjax {args.command}: error: {e}")
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        _err(f"lpjax {args.command}: interrupted; no partial output was left behind")
        return EXIT_INTERRUPTED
    except BrokenPipeError:  # e.g. 'lpjax scenarios | head'
        return EXIT_OK
    except OSError as e:  # disk full, permissions: about the environment, not a bug
        where = f"{e.filename}: " if e.filename else ""
        _err(f"lpjax {args.command}: error: {where}{e.strerror or e}; no partial output was left")
        return EXIT_BAD_INPUT
    except Exception:  # a bug: show it in full
        traceback.print_exc()
        _err(f"lpjax {args.command}: internal error (a bug in lpjax; please report it)")
        return EXIT_INTERNAL


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
