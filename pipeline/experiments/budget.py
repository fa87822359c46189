"""What the optimisation's budget buys: Chamfer against steps and rays on one input, by one command:

    python -m pipeline.experiments.budget [INPUT] [--grid 1024x150 2048x150 ...] [--seeds 0 1]
                                          [--threads 1] [--work outputs/budget] [--out docs/budget]
                                          [-- DIST-RECON OVERRIDES]

INPUT (default ``examples/demo``, the demo) runs once up to align, so that every cell starts
from the same poses, masks and similarity; each cell (``rays``x``steps``: ``optim.rays_per_view``
and ``optim.iters``, and a seed) is then a plain ``dist-recon`` run in a copy of that work
dir. Writes ``<out>.csv`` (rays, steps, seed, chamfer_x1000, mean_iou, queries,
optimize_seconds), ``<out>.md`` (every run and the mean over seeds per cell), ``<out>.json``
and ``<out>.png`` (Chamfer against the optimisation's field queries, exact on any machine,
and its seconds). Resumable: a cell with a ``report.json`` is read back, not run again.
"""
from __future__ import annotations

import argparse
import csv
import json
import shutil
import statistics
import sys
from pathlib import Path

from ..pictures import save_figure
from .common import fmt, run_logged, split_overrides, tool

COLUMNS = ["rays", "steps", "seed", "chamfer_x1000", "mean_iou", "queries", "optimize_seconds"]
GRID = ["1024x100", "1024x150", "1024x200", "1024x300", "2048x100", "2048x150", "2048x200", "2048x300", "4096x150"]


def _recon(inp: Path, work: Path, args: list[str], log: Path) -> None:
    rc = run_logged([tool("dist-recon"), str(inp), f"workdir={work}", *args], log)
    if rc:
        raise SystemExit(f"dist-recon failed (exit {rc}) in {work}: see {log}")


def cell(inp: Path, base: Path, work: Path, rays: int, steps: int, seed: int, extra: list[str]) -> dict:
    """One run's row: the fit of ``rays`` pixels a view for ``steps`` steps from ``base``'s align
    (``extra``: the overrides every run gets)."""
    run = work / "runs" / f"r{rays}-i{steps}-s{seed}"
    if not (run / "report.json").exists():
        shutil.rmtree(run, ignore_errors=True)
        shutil.copytree(base, run)
        _recon(inp, run, [*extra, f"optim.rays_per_view={rays}", f"optim.iters={steps}", f"seed={seed}",
                          "evaluate.pictures=false"], work / "logs" / f"{run.name}.log")
    rep = json.loads((run / "report.json").read_text())
    res = json.loads((run / "optim" / "result.json").read_text())
    with open(run / "optim" / "log.csv") as f:
        queries = sum(int(r["queries"]) for r in csv.DictReader(f))
    return {"rays": rays, "steps": steps, "seed": seed, "chamfer_x1000": rep["chamfer_x1000"],
            "mean_iou": res["mean_iou_all_views"], "queries": queries,
            "optimize_seconds": rep["stages"]["optimize"]["seconds"], "run": str(run)}


def markdown(rows: list[dict], cmd: str) -> str:
    lines = [f"`{cmd}`", "",
             "| rays a view | steps | seed | Chamfer x1000 | mean IoU | queries (millions) | optimize seconds |",
             "|---|---|---|---|---|---|---|"]
    lines += [f"| {r['rays']} | {r['steps']} | {r['seed']} | {fmt(r['chamfer_x1000'])} | {fmt(r['mean_iou'], 4)} | "
              f"{r['queries'] / 1e6:.2f} | {fmt(r['optimize_seconds'], 1)} |" for r in rows]
    lines += ["", "Mean over seeds:", "",
              "| rays a view | steps | runs | Chamfer x1000 | mean IoU | optimize seconds |", "|---|---|---|---|---|---|"]
    for (rays, steps), rs in _cells(rows).items():
        lines.append(f"| {rays} | {steps} | {len(rs)} | {fmt(statistics.mean(r['chamfer_x1000'] for r in rs))} | "
                     f"{fmt(statistics.mean(r['mean_iou'] for r in rs), 4)} | "
                     f"{fmt(statistics.mean(r['optimize_seconds'] for r in rs), 1)} |")
    return "\n".join(lines) + "\n"


def _cells(rows: list[dict]) -> dict[tuple[int, int], list[dict]]:
    out: dict[tuple[int, int], list[dict]] = {}
    for r in rows:
        out.setdefault((r["rays"], r["steps"]), []).append(r)
    return out


def figure(rows: list[dict], path: Path) -> None:
    """Chamfer x1000 against queries and against seconds: each run a small marker, each cell's
    mean over seeds a large one (labelled with its steps), the cells of one ray count joined."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4), sharey=True)
    cells = _cells(rows)
    for i, rays in enumerate(sorted({r for r, _ in cells})):
        mine = sorted((steps, rs) for (r, steps), rs in cells.items() if r == rays)
        for ax, key, scale in ((axes[0], "queries", 1e6), (axes[1], "optimize_seconds", 1)):
            ax.plot([r[key] / scale for _, rs in mine for r in rs], [r["chamfer_x1000"] for _, rs in mine for r in rs],
                    ".", color=f"C{i}", alpha=0.5)
            mx = [statistics.mean(r[key] / scale for r in rs) for _, rs in mine]
            my = [statistics.mean(r["chamfer_x1000"] for r in rs) for _, rs in mine]
            ax.plot(mx, my, "o-", color=f"C{i}", label=f"{rays} rays a view" if ax is axes[0] else None)
            for (steps, _), x, y in zip(mine, mx, my):
                ax.annotate(str(steps), (x, y), fontsize=6, xytext=(3, 3), textcoords="offset points")
    axes[0].set(xlabel="optimisation queries (millions; labels: steps)", ylabel="Chamfer x1000 (dots: runs; o: mean)")
    axes[1].set(xlabel="optimize seconds (one thread)")
    axes[0].legend(fontsize=7)
    save_figure(fig, axes, path, dpi=110)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m pipeline.experiments.budget", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("input", nargs="?", default="examples/demo")
    ap.add_argument("--grid", nargs="+", default=GRID, help="cells RAYSxSTEPS (default: %(default)s)")
    ap.add_argument("--seeds", nargs="+", type=int, default=[0])
    ap.add_argument("--threads", type=int, default=1, help="torch threads a run (default 1)")
    ap.add_argument("--work", default="outputs/budget")
    ap.add_argument("--out", default="docs/budget")
    argv = sys.argv[1:] if argv is None else list(argv)
    own, overrides = split_overrides(argv)
    a = ap.parse_args(own)
    cells = []
    for g in a.grid:
        try:
            rays, steps = (int(v) for v in g.lower().split("x"))
        except ValueError:
            ap.error(f"--grid {g}: expected RAYSxSTEPS, e.g. 2048x150")
        cells.append((rays, steps))
    inp, work, out = Path(a.input), Path(a.work), Path(a.out)
    extra = [f"threads={a.threads}", *overrides]
    base = work / "base"
    for stage in ("ingest", "poses", "observe", "align"):
        _recon(inp, base, [*extra, f"only={stage}"], work / "logs" / "base.log")
    cmd = "python -m pipeline.experiments.budget " + " ".join(argv)
    rows = []
    for rays, steps in cells:
        for seed in a.seeds:
            row = cell(inp, base, work, rays, steps, seed, extra)
            rows.append(row)
            rows.sort(key=lambda r: (r["rays"], r["steps"], r["seed"]))
            out.parent.mkdir(parents=True, exist_ok=True)
            with open(out.with_suffix(".csv"), "w", newline="") as f:
                w = csv.DictWriter(f, fieldnames=COLUMNS, extrasaction="ignore")
                w.writeheader()
                w.writerows(rows)
            out.with_suffix(".md").write_text(markdown(rows, cmd))
            out.with_suffix(".json").write_text(json.dumps({"command": cmd, "rows": rows}, indent=1))
            figure(rows, out.with_suffix(".png"))
            print(f"{rays}x{steps} seed {seed}: Chamfer x1000 {fmt(row['chamfer_x1000'])}, {row['queries']:,} queries, "
                  f"optimize {fmt(row['optimize_seconds'], 1)} s", flush=True)


if __name__ == "__main__":
    main()
