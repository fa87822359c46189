"""`dist-bench`: what accuracy costs in time.

    dist-bench renderer [--prior DIR] [--size N] [--out DIR] [--repeats K]

    dist-bench silhouette [--prior DIR] [--size N] [--out DIR] [--repeats K]

``renderer`` reproduces DIST's feedforward table with our tracer: one row per schedule (naive, parallel,
+dynamic, +aggressive, +coarse-to-fine at 50 and 100 steps, and our ``fast`` preset), with
queries (points the march evaluated: DIST's #query), seconds (median over repeats, one
process, rows timed side by side), and the depth error and silhouette IoU against a
converged reference render (1000 plain steps, threshold 1e-6). The scene is a DeepSDF
decoder of the paper's size (8x512, code 256) fitted to the analytic chair (cached after the
first run), or a prior given with --prior.

``silhouette`` prices the silhouette loss's deepest-f samples: the scene rendered with the
``fast`` preset (optimize's) against masks of the same scene 8% smaller and shifted, as in a
fit in progress; per number of interior samples (0: the surface value at background hits),
the field queries, the seconds of a forward and backward pass (median), and the share of
pixels that are background hits.
"""
from __future__ import annotations

import argparse
import csv
import os
import statistics
import sys
import time
from pathlib import Path

import torch

import dist_core as dc

from ..console import Bars, error, say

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


def scene_camera(size: int, views: tuple[int, ...] = (0,)) -> dc.Camera:
    """Three-quarter views (60 degrees apart) of the unit sphere filling the frame; the
    feedforward table renders one, as the paper does."""
    return dc.Camera.unit_sphere_views(size, [35.0 + 60.0 * v for v in views])


def load_scene(prior: str | None, bars: Bars) -> tuple[dc.Field, str]:
    if prior:
        dec = dc.Decoder.load(prior)
        code = dec.codes[0] if dec.codes is not None else torch.zeros(dec.spec.code_size)
        return dec.bind(code), f"prior {prior} (code 0 of its training set)"
    from .fieldfit import FitConfig, cached_fit

    cfg = FitConfig()
    cache = CACHE / f"bench-chair-8x512-{cfg.iters}it-seed{cfg.seed}"
    if not (cache / "specs.json").exists():
        say(f"fitting the 8x512 DeepSDF decoder to the analytic chair (once; cached in {cache})")
    step = lambda it, loss: bars.update("fitting decoder", it + 1, cfg.iters, f"loss {loss:.4f}")  # noqa: E731
    dec, code, info = cached_fit(dc.analytic.chair(), dc.DecoderSpec.preset("deepsdf"), cfg, cache, step)
    return dec.bind(code), "DeepSDF 8x512/256 decoder fitted to the analytic chair"


def _render(field, cams, cfg):
    with torch.no_grad():
        return dc.render(field, cams, cfg, silhouette=False)


def measure(field, size: int, repeats: int) -> list[dict]:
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
        say(f"  {name:<10} {s:>4}px  {rows[-1]['queries']:>9,} queries  {rows[-1]['seconds_median']:8.3f} s  "
                      f"err mean {rows[-1]['depth_err_mean']:.2e}  p99 {rows[-1]['depth_err_p99']:.2e}  IoU {rows[-1]['iou']:.4f}")
    return rows


def write_outputs(rows: list[dict], out: Path, scene: str) -> None:
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "renderer.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{r[k]:.3e}" if k.startswith("depth_err") else r[k]) for k in COLUMNS})
    lines = ["# Renderer: DIST's feedforward table\n", f"Scene: {scene}. CPU threads: {torch.get_num_threads()}; "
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


def renderer_main(args, field, scene: str) -> int:
    sizes = [args.size] if args.size else [512, 128]
    _render(field, scene_camera(16), dc.TracerConfig.preset("dist"))  # first-call warm-up
    rows = []
    for s in sizes:
        say(f"size {s}x{s}")
        rows += measure(field, s, args.repeats)
    write_outputs(rows, Path(args.out), scene)
    say(f"wrote {Path(args.out) / 'renderer.csv'}, renderer.md, renderer.png")
    return 0


SIL_SAMPLES = (0, 8, 16, 32)  # interior samples per background hit; 32 is the shipped default


def silhouette_rows(field, size: int, repeats: int) -> list[dict]:
    """Queries and seconds of one silhouette-loss step per ``SIL_SAMPLES`` setting, on three
    views of ``field`` against the masks of its 0.92x copy moved 0.04 along x."""
    from dist_core import losses

    cams = scene_camera(size, (0, 1, 2))
    target = dc.SimilarityField(field, dc.Sim3.from_matrix(0.92, torch.eye(3), torch.tensor([0.04, 0.0, 0.0])))
    mask = _render(target, cams, dc.TracerConfig.preset("fast")).hit
    params = [p for p in field.parameters() if p.requires_grad]
    dc.render(field, cams, dc.TracerConfig.preset("fast"), normals=False, background=~mask)  # warm-up, untimed
    rows = []
    for k in SIL_SAMPLES:
        cfg = dc.TracerConfig.preset("fast", interior_samples=k)
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            out = dc.render(field, cams, cfg, normals=False, background=~mask)
            loss = losses.silhouette_loss(out, mask)
            if params:  # the backward pass a fitting step pays for
                torch.autograd.grad(loss, params, allow_unused=True)
            times.append(time.perf_counter() - t0)
        false_hits = int((out.hit & ~mask).sum())
        rows.append({"interior_samples": k, "size": size, "views": cams.B, "queries": out.stats.queries,
                     "seconds_median": round(statistics.median(times), 4), "background_hits": false_hits,
                     "false_hit_share": round(false_hits / mask.numel(), 4)})
    base = rows[0]["queries"]
    for r in rows:
        r["queries_vs_surface"] = round(r["queries"] / base, 3)
        say(f"  interior samples {r['interior_samples']:>2}: {r['queries']:>9,} queries "
                      f"({r['queries_vs_surface']:.3f}x)  {r['seconds_median']:.3f} s  false hits {r['false_hit_share']:.3f}")
    return rows


def silhouette_main(args, field, scene: str) -> int:
    rows = silhouette_rows(field, args.size or 128, args.repeats)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cols = list(rows[0])
    with open(out / "silhouette.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols)
        w.writeheader()
        w.writerows(rows)
    lines = ["# Silhouette loss: what the deepest-f samples cost\n",
             f"Scene: {scene}; {rows[0]['views']} views at {rows[0]['size']} px, `fast` preset, against masks of the "
             f"scene 0.92x smaller and shifted 0.04 (a fit in progress). CPU threads: {torch.get_num_threads()}; "
             "seconds: median forward + backward of the loss. 0 interior samples: background hits score "
             "their surface value (DIST's loss as written).\n",
             "| interior samples | queries | vs surface value | seconds | background hits (share of pixels) |",
             "|---|---|---|---|---|"]
    lines += [f"| {r['interior_samples']} | {r['queries']:,} | {r['queries_vs_surface']:.3f}x | {r['seconds_median']} | "
              f"{r['false_hit_share']:.3f} |" for r in rows]
    (out / "silhouette.md").write_text("\n".join(lines) + "\n")
    say(f"wrote {out / 'silhouette.csv'}, silhouette.md")
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="dist-bench", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--prior", help="a prior folder in DeepSDF's layout (default: the fitted chair decoder)")
    common.add_argument("--out", default="bench_out", help="output folder (default: bench_out)")
    common.add_argument("--repeats", type=int, default=3, help="timed runs per row (median reported)")
    common.add_argument("--threads", type=int, help="torch CPU threads (default: all cores; on a busy machine use 1: "
                                                    "spinning intra-op threads slow down many times under contention)")
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("renderer", parents=[common], help="DIST's feedforward table: queries, seconds and accuracy per schedule")
    r.add_argument("--size", type=int, help="one image size (default: 512 and 128)")
    sl = sub.add_parser("silhouette", parents=[common], help="the silhouette loss's deepest-f samples: queries and seconds")
    sl.add_argument("--size", type=int, help="image size (default: 128)")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads or os.cpu_count() or 1)
    if args.prior and not (Path(args.prior) / "specs.json").exists():
        error("dist-bench", f"{args.prior}: not a prior folder (no specs.json)")
        return 2
    with Bars() as bars:
        field, scene = load_scene(args.prior, bars)
    return (renderer_main if args.cmd == "renderer" else silhouette_main)(args, field, scene)


if __name__ == "__main__":
    sys.exit(main())
