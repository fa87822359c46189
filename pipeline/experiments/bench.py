"""`dist-bench`: what accuracy costs in time.

    dist-bench renderer [--prior DIR] [--size N] [--rows R,...] [--out DIR] [--repeats K] [--threads T]

    dist-bench silhouette [--prior DIR] [--size N] [--out DIR] [--repeats K] [--threads T]

    dist-bench backward [--prior DIR] [--size N] [--out DIR] [--repeats K] [--threads T]

    dist-bench meshing [--prior DIR] [--size N] [--out DIR] [--repeats K] [--threads T]

``renderer`` reproduces DIST's feedforward table with our tracer: one row per schedule (naive, parallel,
+dynamic, +aggressive, +coarse-to-fine at 50 and 100 steps, our ``fast`` preset and its ``fast-secant`` trade-off), with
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

``backward`` prices the gradient of the optimisation's render (``optimize``'s ``Problem.loss``):
4 views, 1,024 pixels each (half of them in a band around the mask's outline), the ``fast``
preset with the implicit gradient, silhouette (``background=``) and depth losses, gradients to
the code and a similarity; the seconds of the forward alone (no graph), of the forward with
its graph, of forward plus backward, and of forward plus backward with optimize's occupancy
grid (empty-space skipping, ``dist_core.occupancy``), side by side.

``meshing`` prices marching cubes of the scene's bf16 marching copy (as the export stage
meshes a prior: ``lipschitz=2, trust=0.1``) at 256^3 and 128^3: the dense grid and the sparse one, their
queries and seconds, and whether the meshes are identical.
"""
from __future__ import annotations

import argparse
import csv
import dataclasses
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

import dist_core as dc

from ..config import OptimConfig
from ..console import Bars, error, say

ROWS = [  # (row name in the table, tracer preset, overrides); --rows takes names or presets
    ("naive", "naive", {}),
    ("parallel", "parallel", {}),
    ("dynamic", "dynamic", {}),
    ("aggressive", "aggressive", {}),
    ("c2f50", "dist", {}),
    ("c2f100", "dist100", {}),
    ("fast", "fast", {}),
    ("fast-secant", "fast-secant", {}),  # a trade-off row: see the preset's comment
]
COLUMNS = ["row", "size", "steps", "queries", "queries_per_pixel", "seconds_median",
           "depth_err_mean", "depth_err_p99", "iou", "vs_dist"]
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
    """One frame: depth, normals and the silhouette value, without a graph."""
    with torch.no_grad():
        return dc.render(field, cams, cfg)


def select_rows(spec: str | None) -> list[tuple[str, str, dict]]:
    """The ROWS named in ``spec`` ("dist,fast": row names or their presets), in table order."""
    if not spec:
        return ROWS
    want = {w.strip() for w in spec.split(",") if w.strip()}
    known = {n for n, _, _ in ROWS} | {p for _, p, _ in ROWS}
    if want - known:
        raise ValueError(f"unknown rows {sorted(want - known)}; known: {', '.join(sorted(known))}")
    return [r for r in ROWS if r[0] in want or r[1] in want]


def measure(field, size: int, repeats: int, rows_spec: str | None = None) -> list[dict]:
    """The rows at one image size (naive at NAIVE_SIZE), each against its size's reference."""
    refs = {}
    rows = []
    for name, preset, over in select_rows(rows_spec):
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
    base = {r["size"]: r["seconds_median"] for r in rows if r["row"] == "c2f50"}
    for r in rows:  # seconds against the dist preset's (float32) at the same size, same run
        r["vs_dist"] = round(r["seconds_median"] / base[r["size"]], 3) if r["size"] in base else float("nan")
    return rows


def write_outputs(rows: list[dict], out: Path, scene: str) -> None:
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "renderer.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{r[k]:.3e}" if k.startswith("depth_err") else r[k]) for k in COLUMNS})
    lines = ["# Renderer: DIST's feedforward table\n", f"Scene: {scene}. CPU threads: {torch.get_num_threads()}; "
             f"seconds are medians in one process of one frame (depth, normals, silhouette value); "
             f"`vs dist`: against the c2f50 row (the `dist` preset, float32) of the same run. `queries` counts "
             f"the march (DIST's #query); `total` adds the rest of the frame (normals at hits, silhouette "
             f"values of misses).\n",
             "| row | size | steps | queries | q/pixel | total | march dtype | seconds | vs dist | depth err mean | depth err p99 | IoU |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['row']} | {r['size']} | {r['steps']} | {r['queries']:,} | {r['queries_per_pixel']} | "
                     f"{r['total_queries']:,} | {r['march_dtype']} | {r['seconds_median']} | {r['vs_dist']} | "
                     f"{r['depth_err_mean']:.2e} | {r['depth_err_p99']:.2e} | {r['iou']:.4f} |")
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
        rows += measure(field, s, args.repeats, args.rows)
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


def _write_table(out: Path, name: str, rows: list[dict], title: str, header: list[tuple[str, str]]) -> None:
    """``name``.csv with every key of ``rows`` and ``name``.md: ``title`` and the columns
    ``header`` lists as (key, heading)."""
    out.mkdir(parents=True, exist_ok=True)
    with open(out / f"{name}.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    fmt = lambda v: f"{v:,}" if isinstance(v, int) and not isinstance(v, bool) else str(v)  # noqa: E731
    lines = [title, "| " + " | ".join(h for _, h in header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(fmt(r[k]) for k, _ in header) + " |" for r in rows]
    (out / f"{name}.md").write_text("\n".join(lines) + "\n")
    say(f"wrote {out / name}.csv, {name}.md")


# optimize's defaults, read from its config so that the bench follows them: 4 views x
# optim.rays_per_view pixels, and its occupancy grid (optim.tracer.skip_cells).
_OPTIM = OptimConfig()
RAYS_PER_VIEW, BACKWARD_VIEWS = _OPTIM.rays_per_view, (0, 1, 2, 3)
SKIP_CELLS = _OPTIM.tracer.skip_cells


def backward_rows(field, size: int, repeats: int, seed: int = 0) -> list[dict]:
    """Seconds of the optimisation's render and losses at ``size`` px: forward alone, forward
    with its graph, and forward plus backward (to the code and a similarity), side by side."""
    from dist_core import losses

    cams = scene_camera(size, BACKWARD_VIEWS)
    target = dc.SimilarityField(field, dc.Sim3.from_matrix(0.92, torch.eye(3), torch.tensor([0.04, 0.0, 0.0])))
    cfg = dc.TracerConfig.preset("fast", gradient="implicit")
    with torch.no_grad():
        ref = dc.render(target, cams, cfg, silhouette=False, normals=False)
    mask, depth = ref.hit, torch.where(ref.hit, ref.depth, torch.zeros_like(ref.depth))
    # Half the pixels uniform, half from the mask's outline, as optimize samples them.
    m = mask.float()[:, None]
    band = (torch.nn.functional.max_pool2d(m, 5, 1, 2) != -torch.nn.functional.max_pool2d(-m, 5, 1, 2))[:, 0]
    gen = torch.Generator().manual_seed(seed)
    pix = []
    for v in range(cams.B):
        b = band[v].flatten().nonzero()[:, 0]
        uni = torch.randint(0, size * size, (RAYS_PER_VIEW // 2,), generator=gen)
        pix.append(torch.cat([uni, b[torch.randint(0, len(b), (RAYS_PER_VIEW - len(uni),), generator=gen)]]))
    pix = torch.stack(pix)
    uv = torch.stack([pix % size, pix // size], -1).to(cams.K.dtype) + 0.5
    take = lambda a: torch.gather(a.flatten(1), 1, pix)  # noqa: E731
    mask_s, depth_s = take(mask), take(depth)
    dec = field.decoder
    code = field.code.detach().clone().requires_grad_(True)
    params = [code, *(torch.zeros(3, requires_grad=True) for _ in range(2))]

    skip = dataclasses.replace(cfg, skip_cells=SKIP_CELLS)

    def step(grad: bool, c=cfg):
        w, t = params[1], params[2]
        sim = dc.Sim3(torch.zeros(1), w, t) if grad else dc.Sim3.identity()
        wf = dc.SimilarityField(dec.bind(code), sim)
        with torch.set_grad_enabled(grad):
            out = dc.render(wf, cams, wf.bounded(c), uv=uv, normals=False, background=~mask_s)
            loss = losses.silhouette_loss(out, mask_s) + losses.depth_loss(out, depth_s)
        return out, loss

    kinds = [("forward (no graph)", lambda: step(False)),
             ("forward (graph)", lambda: step(True)),
             ("forward + backward", lambda: torch.autograd.grad(step(True)[1], params, allow_unused=True)),
             (f"forward + backward, {SKIP_CELLS}^3 grid",
              lambda: torch.autograd.grad(step(True, skip)[1], params, allow_unused=True))]
    step(True)  # warm-up, untimed
    times = {k: [] for k, _ in kinds}
    for _ in range(repeats):  # interleaved: the rows see the same machine load
        for k, fn in kinds:
            t0 = time.perf_counter()
            fn()
            times[k].append(time.perf_counter() - t0)
    out, _ = step(False)
    # Where forward + backward goes: the render's parts (RenderStats.parts), the losses, the
    # backward pass; medians over ``repeats`` passes of their own.
    split: dict[str, list] = {}
    for _ in range(repeats):
        t0 = time.perf_counter()
        out_g, loss = step(True)
        t1 = time.perf_counter()
        torch.autograd.grad(loss, params, allow_unused=True)
        t2 = time.perf_counter()
        for name, (q, sec) in out_g.stats.parts.items():
            split.setdefault(name, []).append((q, sec))
        split.setdefault("losses", []).append((0, t1 - t0 - out_g.stats.seconds))
        split.setdefault("backward", []).append((0, t2 - t1))
    graph_queries = out_g.stats.queries  # misses take differentiable values: more queries
    skip_queries = step(True, skip)[0].stats.queries  # the grid's own queries included
    base = statistics.median(times[kinds[0][0]])
    rows = []
    for k, _ in kinds:
        sec = statistics.median(times[k])
        queries = out.stats.queries if k == kinds[0][0] else skip_queries if "grid" in k else graph_queries
        rows.append({"pass": k, "size": size, "views": cams.B, "rays": int(pix.numel()), "hits": out.stats.hits,
                     "queries": queries, "seconds_median": round(sec, 4), "vs_forward": round(sec / base, 3)})
        say(f"  {k:<20} {sec:8.3f} s  {sec / base:.2f}x")
    for name, vals in split.items():
        sec = statistics.median(v[1] for v in vals)
        rows.append({"pass": f"part: {name}", "size": size, "views": cams.B, "rays": int(pix.numel()), "hits": out.stats.hits,
                     "queries": vals[0][0], "seconds_median": round(sec, 4), "vs_forward": round(sec / base, 3)})
        say(f"  part: {name:<14} {vals[0][0]:>9,} queries {sec:8.3f} s")
    return rows


def backward_main(args, field, scene: str) -> int:
    rows = backward_rows(field, args.size or 512, args.repeats)
    _write_table(Path(args.out), "backward", rows,
                 f"# Backward: the optimisation's render, forward and backward\n\nScene: {scene}; {rows[0]['views']} "
                 f"views at {rows[0]['size']} px, {rows[0]['rays']:,} pixels (half near the mask outline), `fast` preset, "
                 f"implicit gradient, silhouette (`background=`) and depth losses, gradients to the code and a "
                 f"similarity. CPU threads: {torch.get_num_threads()}; seconds: medians, the passes interleaved. "
                 f"`queries`: each pass's forward. `part:` rows split forward + backward (medians of passes of their "
                 f"own): the render's no-grad march, its differentiable step at the hits (surface), the "
                 f"silhouette values of misses, the deepest-f samples of background hits (interior), the "
                 f"losses, and the backward pass.\n",
                 [("pass", "pass"), ("queries", "queries"), ("seconds_median", "seconds"), ("vs_forward", "vs forward")])
    return 0


def meshing_rows(field, resolutions: list[int], repeats: int) -> list[dict]:
    """Dense and sparse marching cubes of ``field``'s bf16 marching copy (the export stage's)."""
    dtype = torch.bfloat16 if dc.bf16_supported("cpu") else torch.float32
    mf = dc.field.marching(field, dtype)
    rows = []
    for res in resolutions:
        meshes = {}
        for kind, skip in (("dense", False), ("sparse", True)):
            times = []
            for _ in range(1 if kind == "dense" else repeats):
                t0 = time.perf_counter()
                v, f, st = dc.marching_cubes(mf, resolution=res, lipschitz=2.0, trust=0.1, skip_empty=skip, return_stats=True)
                times.append(time.perf_counter() - t0)
            meshes[kind] = (v, f)
            rows.append({"grid": kind, "resolution": res, "queries": st["queries"],
                         "share": round(st["queries"] / st["dense_queries"], 4), "seconds_median": round(statistics.median(times), 3),
                         "vertices": len(v), "faces": len(f), "identical": None})
            say(f"  {kind:<6} {res:>4}^3  {st['queries']:>11,} queries ({rows[-1]['share']:.2%})  {rows[-1]['seconds_median']:8.2f} s")
        same = all(np.array_equal(a, b) for a, b in zip(meshes["dense"], meshes["sparse"]))
        rows[-1]["identical"] = rows[-2]["identical"] = same
    return rows


def meshing_main(args, field, scene: str) -> int:
    rows = meshing_rows(field, [args.size] if args.size else [256, 128], args.repeats)
    _write_table(Path(args.out), "meshing", rows,
                 f"# Marching cubes: dense against sparse\n\nScene: {scene}, its bf16 marching copy (float32 where bf16 "
                 f"is not fast), `lipschitz=2, trust=0.1` (the export stage's: DeepSDF's clamp). CPU threads: {torch.get_num_threads()}; seconds: "
                 f"median (the dense grid once). `identical`: the same vertices and faces, array for array.\n",
                 [("grid", "grid"), ("resolution", "resolution"), ("queries", "queries"), ("share", "of dense"),
                  ("seconds_median", "seconds"), ("faces", "faces"), ("identical", "identical")])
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
    r.add_argument("--rows", help="comma-separated rows or presets (e.g. dist,fast; default: all)")
    sl = sub.add_parser("silhouette", parents=[common], help="the silhouette loss's deepest-f samples: queries and seconds")
    sl.add_argument("--size", type=int, help="image size (default: 128)")
    bw = sub.add_parser("backward", parents=[common], help="the optimisation's render: forward against forward + backward")
    bw.add_argument("--size", type=int, help="image size (default: 512)")
    me = sub.add_parser("meshing", parents=[common], help="marching cubes: dense against sparse, queries and seconds")
    me.add_argument("--size", type=int, help="one grid resolution (default: 256 and 128)")
    args = p.parse_args(argv)
    if getattr(args, "rows", None):
        try:
            select_rows(args.rows)
        except ValueError as e:
            error("dist-bench", str(e))
            return 2
    torch.set_num_threads(args.threads or os.cpu_count() or 1)
    if args.prior and not (Path(args.prior) / "specs.json").exists():
        error("dist-bench", f"{args.prior}: not a prior folder (no specs.json)")
        return 2
    with Bars() as bars:
        field, scene = load_scene(args.prior, bars)
    mains = {"renderer": renderer_main, "silhouette": silhouette_main, "backward": backward_main, "meshing": meshing_main}
    return mains[args.cmd](args, field, scene)


if __name__ == "__main__":
    sys.exit(main())
