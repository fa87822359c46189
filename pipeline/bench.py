"""`dist-bench`: what accuracy costs in time.

    dist-bench renderer [--prior DIR] [--size N] [--out DIR] [--repeats K]

reproduces DIST's feedforward table with our tracer: one row per schedule (naive, parallel,
+dynamic, +aggressive, +coarse-to-fine at 50 and 100 steps, and our ``fast`` preset), with
queries (points the march evaluated: DIST's #query), seconds (median over repeats, one
process, rows timed side by side), and the depth error and silhouette IoU against a
converged reference render (1000 plain steps, threshold 1e-6). The scene is a DeepSDF
decoder of the paper's size (8x512, code 256) fitted to the analytic chair (cached after the
first run), or a prior given with --prior.
"""
from __future__ import annotations

import argparse
import csv
import math
import os
import statistics
import sys
import time
from pathlib import Path

import torch

import dist_core as dc

ROWS = [  # (row name in the table, tracer preset, overrides)
    ("naive", "naive", {}),
    ("parallel", "parallel", {}),
    ("dynamic", "dynamic", {}),
    ("aggressive", "aggressive", {}),
    ("c2f50", "dist", {}),
    ("c2f100", "dist100", {}),
    ("fast", "fast", {}),
]
COLUMNS = ["row", "size", "steps", "queries", "queries_per_pixel", "seconds_median",
           "depth_err_mean", "depth_err_p99", "iou"]
NAIVE_SIZE = 32  # the per-ray Python loop is for tiny images only
LONG_RENDER = 30.0  # seconds
CACHE = Path(os.environ.get("DIST_RECON_CACHE", Path.home() / ".cache" / "dist-recon"))


def scene_camera(size: int, view: int = 0) -> dc.Camera:
    """A three-quarter view of the unit sphere filling the frame (the paper renders one view)."""
    az = math.radians(35 + 60 * view)
    el = math.radians(20)
    dist = 2.2
    eye = [dist * math.cos(el) * math.sin(az), dist * math.sin(el), dist * math.cos(el) * math.cos(az)]
    half = math.asin(1.0 / dist)  # the bounding sphere just fits
    f = 0.5 * size / math.tan(half)
    return dc.Camera.look_at([eye], [0, 0, 0], [0, 1, 0], (f, f, size / 2, size / 2), (size, size))


def load_scene(prior: str | None, console) -> tuple[dc.Field, str]:
    if prior:
        dec = dc.Decoder.load(prior)
        code = dec.codes[0] if dec.codes is not None else torch.zeros(dec.spec.code_size)
        return dec.bind(code), f"prior {prior} (code 0 of its training set)"
    from .fieldfit import FitConfig, cached_fit

    cfg = FitConfig()
    cache = CACHE / f"bench-chair-8x512-{cfg.iters}it-seed{cfg.seed}"
    if not (cache / "specs.json").exists():
        console.print(f"fitting the 8x512 DeepSDF decoder to the analytic chair (once; cached in {cache})")
    with _progress(console, "fitting decoder", FitConfig().iters) as step:
        dec, code, info = cached_fit(dc.analytic.chair(), dc.DecoderSpec.preset("deepsdf"), cfg, cache, step)
    return dec.bind(code), "DeepSDF 8x512/256 decoder fitted to the analytic chair"


class _progress:
    def __init__(self, console, label, total):
        self.console, self.label, self.total = console, label, total

    def __enter__(self):
        from rich.progress import Progress

        self.p = Progress(console=self.console, transient=True)
        self.p.start()
        self.task = self.p.add_task(self.label, total=self.total)
        return lambda it, loss: self.p.update(self.task, completed=it + 1, description=f"{self.label} loss {loss:.4f}")

    def __exit__(self, *exc):
        self.p.stop()


def _render(field, cams, cfg):
    with torch.no_grad():
        return dc.render(field, cams, cfg, silhouette=False)


def measure(field, size: int, repeats: int, console) -> list[dict]:
    """All rows at one image size (naive at NAIVE_SIZE), each against its size's reference."""
    refs = {}
    rows = []
    for name, preset, over in ROWS:
        s = min(NAIVE_SIZE, size) if name == "naive" else size
        cams = scene_camera(s)
        if s not in refs:
            refs[s] = _render(field, cams, dc.TracerConfig.preset("reference"))
        ref = refs[s]
        cfg = dc.TracerConfig.preset(preset, **over)
        times, out = [], None
        reps = 1 if name == "naive" else repeats
        for _ in range(reps):
            t0 = time.perf_counter()
            out = _render(field, cams, cfg)
            times.append(time.perf_counter() - t0)
            if times[-1] > LONG_RENDER:
                break  # a render this long is its own median; repeats would only add minutes
        both = out.hit & ref.hit
        err = (out.depth - ref.depth).abs()[both]
        union = (out.hit | ref.hit).sum().item()
        rows.append({
            "row": name, "size": s, "steps": cfg.max_steps,
            "queries": out.stats.march_queries,
            "queries_per_pixel": round(out.stats.march_queries / (s * s), 3),
            "seconds_median": round(statistics.median(times), 4),
            "depth_err_mean": float(err.mean()) if err.numel() else float("nan"),
            "depth_err_p99": float(torch.quantile(err.double(), 0.99)) if err.numel() else float("nan"),
            "iou": round((both.sum().item() / union) if union else 1.0, 5),
            "total_queries": out.stats.queries,
            "march_dtype": str(dc.tracer.resolve_march_dtype(cfg, torch.device("cpu"))).replace("torch.", ""),
        })
        console.print(f"  {name:<10} {s:>4}px  {rows[-1]['queries']:>9,} queries  {rows[-1]['seconds_median']:8.3f} s  "
                      f"err mean {rows[-1]['depth_err_mean']:.2e}  p99 {rows[-1]['depth_err_p99']:.2e}  IoU {rows[-1]['iou']:.4f}")
    return rows


def write_outputs(rows: list[dict], out: Path, scene: str) -> None:
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "renderer.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{r[k]:.3e}" if k.startswith("depth_err") else r[k]) for k in COLUMNS})
    lines = [f"# Renderer: DIST's feedforward table\n", f"Scene: {scene}. CPU threads: {torch.get_num_threads()}; "
             f"seconds are medians in one process. `queries` counts the march (DIST's #query); "
             f"`total` adds the differentiable step (normals at hits).\n",
             "| row | size | steps | queries | q/pixel | total | march dtype | seconds | depth err mean | depth err p99 | IoU |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['row']} | {r['size']} | {r['steps']} | {r['queries']:,} | {r['queries_per_pixel']} | "
                     f"{r['total_queries']:,} | {r['march_dtype']} | {r['seconds_median']} | {r['depth_err_mean']:.2e} | "
                     f"{r['depth_err_p99']:.2e} | {r['iou']:.4f} |")
    (out / "renderer.md").write_text("\n".join(lines) + "\n")
    _plot(rows, out / "renderer.png")


def _plot(rows, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for ax, key, label in [(axes[0], "seconds_median", "seconds (median)"), (axes[1], "queries", "queries (march)")]:
        for size in sorted({r["size"] for r in rows}):
            pts = [r for r in rows if r["size"] == size]
            ax.scatter([r[key] for r in pts], [max(r["depth_err_mean"], 1e-9) for r in pts], label=f"{size}px")
            for r in pts:
                ax.annotate(r["row"], (r[key], max(r["depth_err_mean"], 1e-9)), fontsize=7, xytext=(3, 3), textcoords="offset points")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel(label)
        ax.set_ylabel("mean depth error vs reference")
        ax.grid(alpha=0.3)
        ax.legend()
    fig.suptitle("What accuracy costs: DIST's schedules")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def renderer_main(args) -> int:
    from rich.console import Console

    console = Console(stderr=True)
    torch.set_num_threads(args.threads or os.cpu_count() or 1)
    if args.prior and not (Path(args.prior) / "specs.json").exists():
        console.print(f"[red]error:[/] {args.prior}: not a prior folder (no specs.json)")
        return 2
    field, scene = load_scene(args.prior, console)
    sizes = [args.size] if args.size else [512, 128]
    _render(field, scene_camera(16), dc.TracerConfig.preset("dist"))  # first-call warm-up
    rows = []
    for s in sizes:
        console.print(f"[bold]size {s}x{s}[/]")
        rows += measure(field, s, args.repeats, console)
    write_outputs(rows, Path(args.out), scene)
    console.print(f"wrote {Path(args.out) / 'renderer.csv'}, renderer.md, renderer.png")
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="dist-bench", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("renderer", help="DIST's feedforward table: queries, seconds and accuracy per schedule")
    r.add_argument("--prior", help="a prior folder in DeepSDF's layout (default: the fitted chair decoder)")
    r.add_argument("--size", type=int, help="one image size (default: 512 and 128)")
    r.add_argument("--out", default="bench_out", help="output folder (default: bench_out)")
    r.add_argument("--repeats", type=int, default=3, help="timed renders per row (median reported)")
    r.add_argument("--threads", type=int, help="torch CPU threads (default: all cores; on a busy machine use 1: "
                                               "spinning intra-op threads slow down many times under contention)")
    args = p.parse_args(argv)
    return renderer_main(args)


if __name__ == "__main__":
    sys.exit(main())
