"""``python -m lpjax.demo --out out``: what ``make demo`` runs.

Solves the paper's two experiments (``paper-rigid``, ``paper-bendable``) with the
iteration table printed live, writes one folder per scenario (result.json,
trajectory.npz, scenario.toml, the figure PNGs and animation.gif, see
``lpjax solve --help``), prints a summary table and writes it to
``OUT/summary.json``. The scenarios are solved in parallel worker processes (one
each, their progress lines prefixed with the scenario name; ``--sequential`` for one
after the other). It also draws a gallery of the Lp shape models and of every
built-in scenario into ``OUT/gallery/``. If the planner is not available in this
installation, only the gallery is drawn, and the demo says so.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

DEMO_SCENARIOS = ("paper-rigid", "paper-bendable")

_COLUMNS = (
    ("scenario", "scenario", "{}"),
    ("status", "status", "{}"),
    ("cost", "cost", "{:.4f}"),
    ("T_f", "final_time", "{:.4f}"),
    ("iters", "iterations", "{}"),
    ("solve s", "solve_seconds", "{:.2f}"),
    ("compile s", "compile_seconds", "{:.2f}"),
    ("dense_min_clearance", "dense_min_clearance", "{:.5f}"),
)


def format_table(rows: Sequence[dict[str, Any]]) -> str:
    """The summary table as aligned text, one row per scenario."""
    cells = [[title for title, _, _ in _COLUMNS]]
    for r in rows:
        line = []
        for _, key, fmt in _COLUMNS:
            v = r.get(key)
            try:
                line.append("-" if v is None else fmt.format(v))
            except (TypeError, ValueError):
                line.append(str(v))
        cells.append(line)
    widths = [max(len(c[i]) for c in cells) for i in range(len(_COLUMNS))]
    out = []
    for k, c in enumerate(cells):
        out.append("  ".join(x.ljust(w) for x, w in zip(c, widths, strict=True)).rstrip())
        if k == 0:
            out.append("  ".join("-" * w for w in widths))
    return "\n".join(out)


def draw_gallery(out: Path) -> list[Path]:
    """Shape models at several p, and a preview of every built-in scenario."""
    import matplotlib.pyplot as plt

    from . import io as lio
    from . import viz
    from .scenarios import builtin_names, load_scenario

    names = []
    with lio.staged_dir(out) as tmp:
        fig = viz.plot_shapes(path=tmp / "shapes.png")
        plt.close(fig)
        names.append("shapes.png")
        for name in builtin_names():
            fig = viz.plot_scenario(load_scenario(name), path=tmp / f"scenario-{name}.png")
            plt.close(fig)
            names.append(f"scenario-{name}.png")
    return [out / n for n in names]


def _planner_available() -> tuple[bool, str]:
    try:
        from .planner import plan  # noqa: F401
    except Exception as e:  # ImportError, or a planner module that fails to import
        return False, f"{type(e).__name__}: {e}"
    return True, ""


def _row_from_folder(name: str, folder: Path) -> dict[str, Any]:
    """The summary row of a result folder written by a worker (its result.json)."""
    d = json.loads((folder / "result.json").read_text())
    row: dict[str, Any] = {"scenario": name}
    for _, key, _ in _COLUMNS[1:]:
        row[key] = d.get(key)
    return row


def stream_processes(
    commands: dict[str, list[str]], meanwhile: Callable[[], Any] | None = None
) -> dict[str, int]:
    """Run the commands at once, printing each output line live as ``[name] line``.

    ``meanwhile`` is called in this thread once they have started. Returns the exit
    code of each. Output is unbuffered in Python children (``PYTHONUNBUFFERED``), so
    progress tables appear as they are printed.
    """
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    lock = threading.Lock()
    procs = {
        name: subprocess.Popen(
            argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env
        )
        for name, argv in commands.items()
    }

    def pump(name: str, proc: subprocess.Popen) -> None:
        assert proc.stdout is not None
        with proc.stdout:
            for line in proc.stdout:
                with lock:
                    print(f"[{name}] {line}", end="", flush=True)

    threads = [threading.Thread(target=pump, args=kv, daemon=True) for kv in procs.items()]
    for t in threads:
        t.start()
    if meanwhile is not None:
        meanwhile()
    codes = {name: proc.wait() for name, proc in procs.items()}
    for t in threads:
        t.join()
    return codes


def _solve_parallel(
    out: Path, scenarios: Sequence[str], animation: bool
) -> tuple[list[dict[str, Any]], dict[str, list[Path]], int, list[Path]]:
    """Every scenario in its own worker process (both cores busy), the gallery drawn
    meanwhile; returns (rows, files written, exit code, gallery files)."""
    commands = {
        name: [sys.executable, "-m", "lpjax.demo", "--worker", name, "--out", str(out / name)]
        + ([] if animation else ["--no-animation"])
        for name in scenarios
    }
    print(f"solving {', '.join(scenarios)} in parallel (one process each)", flush=True)
    gallery: list[Path] = []
    launched = time.time()
    codes = stream_processes(commands, lambda: gallery.extend(draw_gallery(out / "gallery")))
    rows, written, code = [], {}, 0
    for name in scenarios:
        folder = out / name
        res = folder / "result.json"
        # written by this worker (not left over from an earlier demo in the same OUT)
        if codes[name] in (0, 1) and res.is_file() and res.stat().st_mtime >= launched - 1.0:
            row = _row_from_folder(name, folder)
            written[name] = sorted(f for f in folder.iterdir() if f.is_file())
        else:
            row = {"scenario": name, "status": f"error (exit code {codes[name]})"}
        rows.append(row)
        if row["status"] != "solved":
            code = 1
    return rows, written, code, gallery


def run(
    out: Path,
    scenarios: Sequence[str] = DEMO_SCENARIOS,
    animation: bool = True,
    parallel: bool = False,
) -> int:
    """Run the demo into ``out``; returns the exit code (0 when every scenario solved).

    ``parallel``: solve the scenarios in concurrent worker processes (what ``make
    demo`` does; their progress lines are prefixed with the scenario name), else one
    after the other in this process.
    """
    from . import io as lio
    from .cli import solve_to_dir

    t0 = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    ok, why = _planner_available()
    rows: list[dict[str, Any]] = []
    written: dict[str, list[Path]] = {}
    code = 0
    gallery: list[Path] | None = None
    if ok and parallel and len(scenarios) > 1:
        rows, written, code, gallery = _solve_parallel(out, scenarios, animation)
    elif ok:
        for name in scenarios:
            print(f"\n=== lpjax solve {name} --out {out / name} ===", flush=True)
            try:
                # built-ins: start/goal verified with clearance by the test suite
                result, files = solve_to_dir(
                    name, out / name, animation=animation, exact_check=False
                )
            except Exception as e:  # keep going: the other scenario and the gallery
                print(f"{name}: failed: {type(e).__name__}: {e}", file=sys.stderr)
                rows.append({"scenario": name, "status": f"error ({type(e).__name__})"})
                code = 1
                continue
            row = {"scenario": name}
            for _, key, _ in _COLUMNS[1:]:
                row[key] = getattr(result, key, None)
            rows.append(row)
            written[name] = files
            if row["status"] != "solved":
                code = 1
    else:
        print(f"lpjax.planner is not available ({why}); drawing the geometry gallery only.")
    if gallery is None:
        print("\n=== gallery ===", flush=True)
        gallery = draw_gallery(out / "gallery")
    written["gallery"] = gallery
    wall = time.perf_counter() - t0
    if rows:
        table = format_table(rows)
        print("\n" + table)
        lio.atomic_write_json(
            out / "summary.json", {"rows": rows, "wall_seconds": wall, "table": table}
        )
    print(f"\nwall time {wall:.1f} s; files written:")
    for group, files in written.items():
        print(f"  {out / group}/: {', '.join(f.name for f in files)}")
    if rows:
        print(f"  {out / 'summary.json'}")
    return code


def main(argv: Sequence[str] | None = None) -> int:
    import matplotlib

    matplotlib.use("Agg")
    ap = argparse.ArgumentParser(
        prog="python -m lpjax.demo",
        description="Solve the paper's two experiments and draw every figure into OUT.",
    )
    ap.add_argument("--out", default="out", metavar="OUT", help="output folder (default out)")
    ap.add_argument(
        "--scenario",
        action="append",
        metavar="NAME",
        help=f"scenario to solve (repeatable; default {' '.join(DEMO_SCENARIOS)})",
    )
    ap.add_argument("--no-animation", action="store_true", help="skip the GIFs")
    ap.add_argument(
        "--sequential",
        action="store_true",
        help="solve the scenarios one after the other in this process (default: in "
        "parallel worker processes)",
    )
    ap.add_argument("--worker", metavar="NAME", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    from .cli import EXIT_BAD_INPUT, enable_compilation_cache, solve_to_dir
    from .io import InputError

    enable_compilation_cache()

    try:
        if args.worker:  # one scenario into --out (a child of the parallel demo)
            result, _ = solve_to_dir(
                args.worker, Path(args.out), animation=not args.no_animation, exact_check=False
            )
            return 0 if result.status == "solved" else 1
        return run(
            Path(args.out),
            args.scenario or DEMO_SCENARIOS,
            not args.no_animation,
            parallel=not args.sequential,
        )
    except InputError as e:
        print(f"lpjax.demo: error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT


if __name__ == "__main__":
    sys.exit(main())
