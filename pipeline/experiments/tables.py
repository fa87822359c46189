"""``dist-tables NAME``: DIST's evaluation tables, reproduced by one command each.

    dist-tables sparse_depth|camera|renderer|video|all [--quick] [--jobs N] [--out DIR]
                [--work DIR] [-- dist-recon overrides ...]
    dist-tables collect SWEEP_DIR     (a dist-recon -m sweep's jobs as one table)

``sparse_depth``: DIST's Chamfer x1000 against depth sparsity. Held-out shapes of the sofa,
plane and table priors (their test seeds; for tables also the prior's real validation
meshes), one view (``sparse_depth`` scene) with depth at the levels dense, 50%, 10%, 100, 50
and 20 points and its mask; the camera and the object's placement known. Methods:
``deepsdf`` (DeepSDF's code fit to the back-projected points, ``method=deepsdf``), ``dist``
(DIST on the depth, ``observation=depth``), ``dist_mask`` (depth and silhouette,
``observation=silhouette_depth``), and per shape the prior's ``ceiling`` (its code fitted to
dense SDF samples) and ``mean_shape`` (code 0), from the prior's own evaluation
(``models/<cat>/report.json``).

``camera``: the shape fixed (the code fitted to the shape's dense SDF samples), the cameras of
an 8-view ``camera`` scene perturbed by ``pose_noise`` at 5, 10 and 20 degrees (translation
0.01 per degree: 5% of the camera distance at 10 degrees), each camera optimised from the
silhouette, the depth, both, or the photometric warp (``observation=...``,
``optim.refine_cameras``, ``freeze_code``, ``freeze_sim``): rotation and translation errors
before and after, per camera.

``video``: DIST against the Lin et al.-style baseline on Lin's protocol. Held-out shapes of the
chair, plane and car priors (their test seeds), each as a 72-view ``pmo`` scene (textured
object over rotating photo panoramas) with its true cameras, and as the ``pmo_ground`` scene
(the same orbit over a textured ground, which COLMAP can register) with COLMAP's. Methods,
every one a plain ``dist-recon`` run with the same alignment start (align.source=search on
the masks: deterministic, so every method starts from the same similarity): ``lin``
(``method=lin``, colour only), ``lin_mask`` (and a silhouette term), ``dist_photo`` (DIST's
warp alone, ``observation=photometric``), ``dist_mask`` (the silhouette alone,
``observation=silhouette``), ``dist_mask_photo`` (silhouette and warp at 0.1), and the
prior's ``ceiling``. Chamfer x1000 as the sum and each direction (accuracy: reconstruction to
truth; completeness: truth to reconstruction), seconds per video.

``renderer``: ``dist-bench renderer`` (DIST's feedforward table).

Every cell runs through the ordinary CLIs: ``dist-sim`` makes each scene (deterministic),
``dist-recon SCENE -m ...`` runs the scene's cells as one Hydra multirun (``-- hydra/launcher=
joblib`` or ``submitit_slurm`` scale a run out). A killed run, rerun, finishes only what is
missing (finished stages are skipped). Writes ``<out>/<name>.csv``, ``.md``, ``.json`` (every
run's figures and the command that made it) and ``.png``. ``--quick``: 3 shapes a category,
levels dense, 100 and 20, noise 10 degrees; for ``video`` one shape a category, COLMAP's
cameras for ``dist_mask`` alone.
"""
from __future__ import annotations

import argparse
import csv
import hashlib
import json
import shutil
import sys
import time
import zlib
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from ..stages.contract import done_summary
from .common import Shape, fmt as _f, held_out, median as _median, prior_figures, run_logged as _run, split_overrides, tool as _bin

NAMES = ("sparse_depth", "camera", "renderer", "video")
LEVELS, QUICK_LEVELS = ["dense", "50%", "10%", "100", "50", "20"], ["dense", "100", "20"]
NOISES, QUICK_NOISES = [5, 10, 20], [10]
CATEGORIES = ["sofa", "plane", "table"]
OBSERVATIONS = ["silhouette", "depth", "silhouette_depth", "photometric"]
# The known-pose single-view fit: the placement is given and stays (DIST's setting); 100 steps
# of 1,024 rays (a quarter from the depth pixels) each.
# The tables skip the pictures a person would look at (2.6 s of overlay render and 2 s of
# report pictures a run); the mesh and every figure stay.
LEAN = ["export.overlays=0", "export.colour_views=0", "evaluate.pictures=false"]
SPARSE_DIST = ["align.source=given", "align.init_file=gt/sim3.json", "optim.freeze_sim=true", "optim.iters=100",
               "optim.rays_per_view=1024", *LEAN]
SPARSE_DEEPSDF = ["method=deepsdf", "align.source=given", "align.init_file=gt/sim3.json", *LEAN]
# Cameras from a fixed shape: every view each step, no pull toward the given (noisy) poses.
CAMERA_FIT = ["align.source=given", "align.init_file=fixed_shape.json", "optim.freeze_code=true",
              "optim.freeze_sim=true", "optim.refine_cameras=true", "optim.w_cam=0",
              "optim.views_per_step=8", "optim.iters=60", "optim.rays_per_view=256", "optim.lr_cam=0.02", "optim.keep_best=false",
              "export.resolution=64", *LEAN]
# Lin's protocol (pmo scenes) with the pipeline's own defaults; no overlays, colours or pictures.
VIDEO_CATEGORIES = ["chair", "plane", "car"]
VIDEO_METHODS = {"lin": ["method=lin"], "lin_mask": ["method=lin", "lin.w_mask=1"],
                 "dist_photo": ["observation=photometric", "observe.masks=given"],  # masks place it, the fit ignores them
                 # the masks alone, and the warp at the weight the record was made with: pinned,
                 # since by default the warp joins the masks at 0.03 (optim.w_photo: None)
                 "dist_mask": ["observation=silhouette"],
                 "dist_mask_photo": ["observation=silhouette_photometric", "optim.w_photo=0.1"]}
VIDEO_BASE = [*LEAN]
VIDEO_COLUMNS = ["category", "shape", "method", "cameras", "chamfer_x1000", "chamfer_acc", "chamfer_comp", "seconds"]
SPARSE_COLUMNS = ["category", "shape", "method", "level", "chamfer_x1000", "seconds"]
CAMERA_COLUMNS = ["category", "shape", "observation", "noise_deg", "rot_err_before", "rot_err_after",
                  "trans_err_before", "trans_err_after", "seconds"]


def simulate(shape: Shape, scene: Path, preset: str, extra: list[str], log: Path) -> None:
    """dist-sim the scene once (deterministic: a rerun finds it)."""
    if (scene / "meta.json").exists():
        return
    if scene.exists():
        shutil.rmtree(scene)  # cut short before meta.json, the last file written
    rc = _run([_bin("dist-sim"), f"scene={preset}", f"out={scene}", *shape.sim, *extra], log)
    if rc:
        raise RuntimeError(f"dist-sim exited {rc} (see {log})")


def sweep(scene: Path, runs: Path, sweeps: list[str], fixed: list[str], expected: int, log: Path) -> list[Path]:
    """The cells of one scene as one ``dist-recon -m`` multirun into ``runs``; the job folders
    holding a report. Skipped when all ``expected`` jobs have one."""
    def finished():
        return sorted(p.parent for p in runs.glob("*/report.json"))

    if len(finished()) < expected:
        rc = _run([_bin("dist-recon"), str(scene), "-m", *sweeps, *fixed, f"hydra.sweep.dir={runs}"], log)
        if rc:
            raise RuntimeError(f"dist-recon exited {rc} (see {log})")
    return finished()


def job_seconds(job: Path) -> float:
    """Seconds of a job's reconstruction: its stages' own times when they ran (done markers,
    so a resumed sweep keeps them), evaluation excluded."""
    from ..stages import REGISTRY

    return round(sum((done_summary(job, s.NAME) or {}).get("seconds", 0.0) for s in REGISTRY if s.NAME != "evaluate"), 2)


# -- sparse depth ---------------------------------------------------------------------------

def recorded(out: Path, name: str, key: str, method_keys: dict[str, str] | None = None) -> dict[tuple[str, str], list[dict]]:
    """The rows of ``<out>/<name>.json`` by (category, shape) when it was made with the same
    settings (``key``): cells a run on another machine or in another session finished (the
    committed tables are the record), so they are not run again. With ``method_keys`` (the
    video table's, one a method), a record made with other settings still gives the rows of
    each method whose own key it recorded unchanged."""
    path = out / f"{name}.json"
    if not path.exists():
        return {}
    doc = json.loads(path.read_text())
    if doc.get("settings_key") == key:
        rows = doc.get("rows", [])
    elif method_keys and isinstance(doc.get("method_keys"), dict):
        had = doc["method_keys"]
        rows = [r for r in doc.get("rows", []) if had.get(r["method"]) is not None
                and had.get(r["method"]) == method_keys.get(r["method"])]
    else:
        return {}
    by: dict[tuple[str, str], list[dict]] = {}
    for r in rows:
        by.setdefault((r["category"], r["shape"]), []).append(r)
    return by


def settings_key(*parts) -> str:
    return hashlib.sha1(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:12]


# Settings added after a table's record was made: where a method's values do what the code
# did before they existed, they are left out of its key, so that a new option, off by default,
# does not make every recorded row stale (the video table: about 5 h to make again here).
# (section, its fields, "at these values the fields change nothing")
NEUTRAL = [("optim", ("start_trials", "start_trial_steps"), lambda s: s["start_trials"] <= 1),
           ("align", ("hull_dilate",), lambda s: not s["hull_dilate"])]


def without_neutral(settings: dict) -> dict:
    """``settings`` (composed, as a dict) less the NEUTRAL fields at their neutral values."""
    out = dict(settings)
    for section, fields, neutral in NEUTRAL:
        if isinstance(out.get(section), dict) and neutral(out[section]):
            out[section] = {k: v for k, v in out[section].items() if k not in fields}
    return out


def resolved_runs(base: list[str], methods: dict[str, list[str]], overrides: list[str],
                  categories: list[str]) -> dict:
    """What a table's runs are, beyond the overrides it passes: each method's composed
    ``dist-recon`` settings (defaults and config groups included) and each category's prior
    weights, so that a changed default (``observation=photometric``'s code rate) or a
    retrained prior makes the recorded rows stale instead of mixing with new ones."""
    from omegaconf import OmegaConf

    from ..config import compose
    from ..priors.load import MODELS

    plain = [o for o in overrides if not o.startswith(("hydra.", "hydra/", "-"))]
    runs = {}
    for m, ov in methods.items():
        cfg = OmegaConf.to_container(compose("recon", ["input=x", *base, *ov, *plain]), resolve=False)
        runs[m] = without_neutral({k: v for k, v in cfg.items() if k not in ("input", "workdir", "prior")})
    weights = {c: hashlib.sha1((MODELS / c / "ModelParameters" / "latest.pth").read_bytes()).hexdigest()[:12]
               for c in categories if (MODELS / c / "ModelParameters" / "latest.pth").exists()}
    return {"runs": runs, "priors": weights}


def method_keys(base: list[str], methods: dict[str, list[str]], overrides: list[str], sim: list[str],
                resolved: dict) -> dict[str, str]:
    """One key a method (its overrides and composed settings, the table's overrides and
    dist-sim settings, the priors' weights) and one for ``ceiling`` (the priors): a default
    only one method composes (``configs/observation/photometric.yaml``) makes that method's
    recorded rows stale, not the whole table's."""
    keys = {m: settings_key(base, ov, overrides, sim, resolved["runs"][m], resolved["priors"]) for m, ov in methods.items()}
    keys["ceiling"] = settings_key(resolved["priors"])
    return keys


def sparse_scene(shape: Shape, work: Path, levels: list[str], overrides: list[str], sim: list[str],
                 known: dict | None = None) -> list[dict]:
    have = (known or {}).get((shape.prior, shape.name), [])
    if {(r["method"], r["level"]) for r in have} >= {(m, lv) for m in ("deepsdf", "dist", "dist_mask") for lv in levels}:
        return [r for r in have if r["level"] in levels or r["method"] in ("ceiling", "mean_shape")]
    scene = work / "scenes" / shape.prior / shape.tag
    log = work / "logs" / f"{shape.prior}-{shape.tag}.log"
    simulate(shape, scene, "sparse_depth", ["scene.params.depth_sparsity.keep=dense", *sim], log)
    keep = "observe.depth_keep=" + ",".join(levels)
    fixed = [f"prior={shape.prior}", "threads=1", *overrides]
    rows = []
    runs = work / "runs" / shape.prior / shape.tag
    for method, sweeps, base in (("dist", ["observation=depth,silhouette_depth", keep], SPARSE_DIST),
                                 ("deepsdf", [keep], SPARSE_DEEPSDF)):
        n = len(levels) * (2 if method == "dist" else 1)
        for job in sweep(scene, runs / method, sweeps, base + fixed, n, log):
            rep = json.loads((job / "report.json").read_text())
            st = rep["settings"]
            name = method if method == "deepsdf" else ("dist" if st["observe"]["masks"] == "none" else "dist_mask")
            rows.append({"category": shape.prior, "shape": shape.name, "method": name,
                         "level": str(st["observe"]["depth_keep"]), "chamfer_x1000": rep["chamfer_x1000"],
                         "seconds": job_seconds(job), "run": str(job)})
    prior = prior_figures(shape.prior)
    for m in ("ceiling", "mean_shape"):
        rows.append({"category": shape.prior, "shape": shape.name, "method": m, "level": "dense",
                     "chamfer_x1000": prior[m].get(shape.name), "seconds": prior["seconds"] if m == "ceiling" else 0.0,
                     "run": f"models/{shape.prior}/report.json"})
    return rows


def sparse_markdown(rows: list[dict], levels: list[str], cmd: str) -> str:
    methods = ["deepsdf", "dist", "dist_mask"]
    lines = [f"<!-- made by: {cmd} -->", "# Sparse depth: Chamfer x1000 (median over shapes; lower is better)", "",
             "One view, the camera and the placement known. Each cell: the median Chamfer x1000 and, in brackets, "
             "the median seconds of one reconstruction (one thread); the ceiling's seconds are the prior's fit.", "",
             "| category | shapes | method | " + " | ".join(levels) + " |", "|---" * (len(levels) + 3) + "|"]

    def cell(cat, m, lv):
        sel = [r for r in rows if r["category"] == cat and r["method"] == m and r["level"] == lv]
        v, sec = _median([r["chamfer_x1000"] for r in sel]), _median([r["seconds"] for r in sel])
        return "n/a" if v is None else f"{v:.3f} ({sec:.0f} s)" if sec else f"{v:.3f}"

    for cat in dict.fromkeys(r["category"] for r in rows):
        shapes = len({r["shape"] for r in rows if r["category"] == cat})
        for m in methods:
            lines.append(f"| {cat} | {shapes} | {m} | " + " | ".join(cell(cat, m, lv) for lv in levels) + " |")
        for m in ("ceiling", "mean_shape"):
            lines.append(f"| {cat} | {shapes} | {m} (dense SDF) | {cell(cat, m, 'dense')} |" + " |" * (len(levels) - 1))
    lines += ["", "## Targets", "", "| category | dist_mask 20 / deepsdf 20 (target <= 0.5) | "
              "dist_mask 20 / dist_mask dense (target <= 1.5) |", "|---|---|---|"]
    for cat in dict.fromkeys(r["category"] for r in rows):
        med = lambda m, lv: _median([r["chamfer_x1000"] for r in rows  # noqa: E731
                                     if r["category"] == cat and r["method"] == m and r["level"] == lv])
        a, b, c = med("dist_mask", "20"), med("deepsdf", "20"), med("dist_mask", "dense")
        lines.append(f"| {cat} | {_f(a / b if a and b else None, 2)} | {_f(a / c if a and c else None, 2)} |")
    return "\n".join(lines) + "\n"


def sparse_plot(rows: list[dict], levels: list[str], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cats = list(dict.fromkeys(r["category"] for r in rows))
    fig, axes = plt.subplots(1, len(cats), figsize=(4.2 * len(cats), 3.4), squeeze=False)
    for ax, cat in zip(axes[0], cats):
        for m, style in (("deepsdf", "s--"), ("dist", "^-"), ("dist_mask", "o-")):
            ys = [_median([r["chamfer_x1000"] for r in rows if r["category"] == cat and r["method"] == m
                           and r["level"] == lv]) for lv in levels]
            ax.plot(range(len(levels)), [float("nan") if y is None else y for y in ys], style, label=m)
        c = _median([r["chamfer_x1000"] for r in rows if r["category"] == cat and r["method"] == "ceiling"])
        if c:
            ax.axhline(c, color="grey", lw=0.8, ls=":", label="ceiling (dense SDF)")
        ax.set(xticks=range(len(levels)), xticklabels=levels, title=cat, xlabel="depth kept", ylabel="Chamfer x1000 (median)")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# -- cameras --------------------------------------------------------------------------------

def fixed_shape(shape: Shape, scene: Path, work: Path) -> dict:
    """``fixed_shape.json`` in the scene: the true similarity and the prior's code fitted to
    the shape's dense SDF samples (DeepSDF's protocol, shortened to 400 steps of 4,000
    samples: the cameras need a good code, not the ceiling), and the code's own Chamfer."""
    import dist_core as dc

    from ..formats import read_json, read_mesh, read_similarity, write_json
    from ..priors import samples as sdf_samples
    from ..priors.config import EvalConfig
    from ..priors.fit import name_seed, reconstruct
    from ..priors.load import decoder_mesh, load_prior

    path, once = scene / "fixed_shape.json", work / "fixed_shapes" / f"{shape.prior}-{shape.tag}.json"
    if not path.exists() and once.exists():  # fitted for this shape's scene at another noise
        doc = read_json(once)
        write_json(path, {**doc, "sim3": read_similarity(scene / "gt" / "sim3.json").to_dict()})
    if path.exists():
        return read_json(path)
    t0 = time.perf_counter()
    dec = load_prior(shape.prior)
    pos, neg = sdf_samples.load(sdf_samples.cached(shape.source, sdf_samples.SamplingConfig(n=100000, seed=1),
                                                   work / "sdf_samples"))
    cfg = EvalConfig(iters=400, samples_per_iter=4000)
    code, _ = reconstruct(dec, pos, neg, cfg, seed=name_seed(shape.name))
    v, f = decoder_mesh(dec, code, 128)
    gv, gf = read_mesh(scene / "gt" / "mesh_canonical.ply")
    cd = 1000 * dc.chamfer_meshes(v, f, gv, gf, n_points=30000, seed=0) if len(f) else None
    doc = {"sim3": read_similarity(scene / "gt" / "sim3.json").to_dict(), "code": code.tolist(),
           "chamfer_x1000": cd, "seconds": round(time.perf_counter() - t0, 1)}
    write_json(path, doc)
    once.parent.mkdir(parents=True, exist_ok=True)
    write_json(once, doc)
    return doc


def camera_scene(shape: Shape, noise: float, work: Path, overrides: list[str], sim: list[str],
                 known: dict | None = None) -> list[dict]:
    have = [r for r in (known or {}).get((shape.prior, shape.name), []) if r["noise_deg"] == noise]
    if {r["observation"] for r in have} >= set(OBSERVATIONS):
        return have
    scene = work / "scenes" / shape.prior / f"{shape.tag}-noise{noise:g}"
    log = work / "logs" / f"{shape.prior}-{shape.tag}-noise{noise:g}.log"
    simulate(shape, scene, "camera", [f"scene.params.pose_noise.rotation_deg={noise}",
                                      f"scene.params.pose_noise.translation={0.01 * noise}",
                                      f"scene.seed={zlib.crc32(shape.name.encode()) % 10000}", *sim], log)
    fixed = fixed_shape(shape, scene, work)
    rows = []
    runs = work / "runs" / shape.prior / f"{shape.tag}-noise{noise:g}"
    jobs = sweep(scene, runs, ["observation=" + ",".join(OBSERVATIONS)],
                 CAMERA_FIT + [f"prior={shape.prior}", "threads=1", *overrides], len(OBSERVATIONS), log)
    for job in jobs:
        rep = json.loads((job / "report.json").read_text())
        cams = rep["cameras"]
        obs = next(o for o in OBSERVATIONS if job.name == f"observation={o}")
        for i, name in enumerate(cams["names"]):
            rows.append({"category": shape.prior, "shape": shape.name, "observation": obs, "noise_deg": noise,
                         "camera": name, **{k: round(cams[k][i], 5) for k in ("rot_err_before", "rot_err_after",
                                                                              "trans_err_before", "trans_err_after")},
                         "seconds": round(job_seconds(job) / len(cams["names"]), 2), "run": str(job),
                         "shape_chamfer_x1000": fixed["chamfer_x1000"]})
    return rows


def _p90(v):
    v = sorted(x for x in v if x is not None)
    return v[min(len(v) - 1, int(round(0.9 * (len(v) - 1))))] if v else None


def camera_markdown(rows: list[dict], cmd: str) -> str:
    lines = [f"<!-- made by: {cmd} -->", "# Camera estimation from a fixed shape", "",
             "Rotation error in degrees, translation error as a share of the camera's distance from the object; "
             "median and 90th percentile over cameras; `converged`: share of cameras within 1 degree after; "
             "`seconds`: per camera (a run fits 8 together).", "",
             "| category | noise (deg) | observation | cameras | rotation before | rotation after (median / p90) | "
             "translation before | translation after (median / p90) | converged < 1 deg | seconds |",
             "|---" * 10 + "|"]
    keyset = dict.fromkeys((r["category"], r["noise_deg"], r["observation"]) for r in rows)
    for cat, noise, obs in sorted(keyset, key=lambda k: (k[0], k[1], OBSERVATIONS.index(k[2]))):
        sel = [r for r in rows if (r["category"], r["noise_deg"], r["observation"]) == (cat, noise, obs)]
        ra = [r["rot_err_after"] for r in sel]
        lines.append(f"| {cat} | {noise:g} | {obs} | {len(sel)} | {_f(_median([r['rot_err_before'] for r in sel]), 2)} | "
                     f"{_f(_median(ra), 2)} / {_f(_p90(ra), 2)} | {_f(_median([r['trans_err_before'] for r in sel]), 4)} | "
                     f"{_f(_median([r['trans_err_after'] for r in sel]), 4)} / {_f(_p90([r['trans_err_after'] for r in sel]), 4)} | "
                     f"{sum(a < 1 for a in ra) / max(1, len(ra)):.0%} | {_f(_median([r['seconds'] for r in sel]), 2)} |")
    return "\n".join(lines) + "\n"


def camera_plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cats = list(dict.fromkeys(r["category"] for r in rows))
    fig, axes = plt.subplots(1, len(cats), figsize=(4.2 * len(cats), 3.4), squeeze=False)
    noises = sorted({r["noise_deg"] for r in rows})
    for ax, cat in zip(axes[0], cats):
        before = [_median([r["rot_err_before"] for r in rows if r["category"] == cat and r["noise_deg"] == n]) for n in noises]
        ax.plot(noises, before, "k*:", label="before")
        for obs in OBSERVATIONS:
            ax.plot(noises, [_median([r["rot_err_after"] for r in rows if r["category"] == cat and r["noise_deg"] == n
                                      and r["observation"] == obs]) for n in noises], "o-", label=obs)
        ax.set(xlabel="pose noise (degrees)", ylabel="rotation error (median, degrees)", title=cat)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# -- video --------------------------------------------------------------------------------

def single_run(scene: Path, workdir: Path, overrides: list[str], log: Path) -> Path:
    """One ``dist-recon`` run into ``workdir``, always invoked: its stages skip what they
    finished under the same settings (a rerun resumes in seconds) and redo what a changed
    setting or default touches, which a report left from other settings would hide."""
    rc = _run([_bin("dist-recon"), str(scene), f"workdir={workdir}", *overrides], log)
    if rc:
        raise RuntimeError(f"dist-recon exited {rc} (see {log})")
    return workdir


def video_scene(shape: Shape, work: Path, methods: dict[str, list[str]], colmap: list[str], overrides: list[str],
                sim: list[str], known: dict | None = None) -> list[dict]:
    want = {(m, "true") for m in methods} | {(m, "colmap") for m in colmap}
    have = {(r["method"], r["cameras"]): r for r in (known or {}).get((shape.prior, shape.name), [])}
    if set(have) >= want:
        return [r for k, r in have.items() if k in want or r["method"] == "ceiling"]
    log = work / "logs" / f"{shape.prior}-{shape.tag}.log"
    scenes = {"true": work / "scenes" / shape.prior / shape.tag,
              "colmap": work / "scenes" / shape.prior / f"{shape.tag}-ground"}
    missing = {cams for _, cams in want - set(have)}  # the scenes a cell still needs
    if "true" in missing:
        simulate(shape, scenes["true"], "pmo", sim, log)
    if "colmap" in missing:
        simulate(shape, scenes["colmap"], "pmo_ground", ["scene.cameras=intrinsics", *sim], log)
    rows = []
    for cams, names in (("true", list(methods)), ("colmap", colmap)):
        for m in names:
            if (m, cams) in have:  # recorded with this method's settings: kept, not run again
                rows.append(have[(m, cams)])
                continue
            job = single_run(scenes[cams], work / "runs" / shape.prior / shape.tag / f"{m}-{cams}",
                             [f"prior={shape.prior}", "threads=1", *VIDEO_BASE, *VIDEO_METHODS[m], *overrides], log)
            rep = json.loads((job / "report.json").read_text())
            rows.append({"category": shape.prior, "shape": shape.name, "method": m, "cameras": cams,
                         "chamfer_x1000": rep["chamfer_x1000"], "chamfer_acc": rep.get("chamfer_acc_x1000"),
                         "chamfer_comp": rep.get("chamfer_comp_x1000"), "seconds": job_seconds(job), "run": str(job)})
    prior = prior_figures(shape.prior)
    rows.append({"category": shape.prior, "shape": shape.name, "method": "ceiling", "cameras": "true",
                 "chamfer_x1000": prior["ceiling"].get(shape.name), "chamfer_acc": None, "chamfer_comp": None,
                 "seconds": prior["seconds"], "run": f"models/{shape.prior}/report.json"})
    return rows


def video_markdown(rows: list[dict], cmd: str) -> str:
    methods = [*VIDEO_METHODS, "ceiling"]
    lines = [f"<!-- made by: {cmd} -->", "# Video: DIST against a Lin et al.-style baseline (Chamfer x1000, median)", "",
             "pmo scenes (Lin's protocol, 72 views over photo panoramas) with the true cameras; the ground-plane "
             "variant with COLMAP's. Each cell: the median Chamfer x1000 = accuracy (reconstruction to truth) + "
             "completeness (truth to reconstruction), and the median seconds of one video (one thread); the "
             "ceiling's seconds are the prior's fit.", "",
             "| category | cameras | method | shapes | Chamfer x1000 | accuracy | completeness | seconds |",
             "|---|---|---|---|---|---|---|---|"]
    keys = dict.fromkeys((r["category"], r["cameras"], r["method"]) for r in rows)
    for cat, cams, m in sorted(keys, key=lambda k: (VIDEO_CATEGORIES.index(k[0]) if k[0] in VIDEO_CATEGORIES else 9,
                                                    k[1] != "true", methods.index(k[2]))):
        sel = [r for r in rows if (r["category"], r["cameras"], r["method"]) == (cat, cams, m)]
        lines.append(f"| {cat} | {cams} | {m} | {len(sel)} | {_f(_median([r['chamfer_x1000'] for r in sel]))} | "
                     f"{_f(_median([r['chamfer_acc'] for r in sel]))} | {_f(_median([r['chamfer_comp'] for r in sel]))} | "
                     f"{_f(_median([r['seconds'] for r in sel]), 0)} |")
    lines += ["", "## Targets (true cameras)", "",
              "| category | dist_mask / lin (<= 0.6) | dist_mask / lin_mask (<= 0.8) | dist_photo / lin (< 1) | "
              "dist_mask colmap / true (<= 1.1) |", "|---|---|---|---|---|"]
    for cat in dict.fromkeys(r["category"] for r in rows):
        med = lambda m, c="true": _median([r["chamfer_x1000"] for r in rows  # noqa: E731
                                           if (r["category"], r["method"], r["cameras"]) == (cat, m, c)])
        ratio = lambda a, b: _f(a / b if a and b else None, 2)  # noqa: E731
        lines.append(f"| {cat} | {ratio(med('dist_mask'), med('lin'))} | {ratio(med('dist_mask'), med('lin_mask'))} | "
                     f"{ratio(med('dist_photo'), med('lin'))} | {ratio(med('dist_mask', 'colmap'), med('dist_mask'))} |")
    return "\n".join(lines) + "\n"


def video_figure(rows: list[dict], path: Path, per_category: int = 1) -> None:
    """Shaded canonical meshes side by side: the truth, Lin-style, DIST's three modes (true
    cameras), for the first ``per_category`` shapes of each category."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..formats import read_mesh
    from ..pictures import shade

    cols = [("truth", None), ("lin", "lin"), ("lin_mask", "lin_mask"), ("dist_photo", "dist_photo"),
            ("dist_mask", "dist_mask"), ("dist_mask_photo", "dist_mask_photo")]
    def fitted(runs, m):  # a recorded row's mesh is gone once its work dir is
        return m in runs and (Path(runs[m]["run"]) / "mesh_canonical.ply").exists()

    picks = []
    for cat in dict.fromkeys(r["category"] for r in rows):
        shown = 0
        for shape in dict.fromkeys(r["shape"] for r in rows if r["category"] == cat):
            runs = {r["method"]: r for r in rows if r["shape"] == shape and r["category"] == cat and r["cameras"] == "true"}
            if shown < per_category and any(fitted(runs, m) for _, m in cols[1:]):
                picks.append((cat, shape, runs))
                shown += 1
    if not picks:  # no meshes at hand: the figure on disk stays, rather than a blank one
        return
    fig, axes = plt.subplots(len(picks), len(cols), figsize=(1.9 * len(cols), 1.9 * len(picks)), squeeze=False)
    for row, (cat, shape, runs) in zip(axes, picks):
        run = Path(next(r["run"] for m, r in runs.items() if m != "ceiling"))  # <work>/runs/<cat>/<tag>/<cell>
        truth = run.parents[3] / "scenes" / cat / run.parent.name / "gt" / "mesh_canonical.ply"
        for ax, (title, m) in zip(row, cols):
            ax.axis("off")
            mesh = truth if m is None else Path(runs[m]["run"]) / "mesh_canonical.ply" if m in runs else None
            if mesh is None or not mesh.exists():
                continue
            ax.imshow(shade(*read_mesh(mesh), size=140), cmap="gray", vmin=0, vmax=1)
            chamfer = "" if m is None else f"\n{runs[m]['chamfer_x1000']:.2f}" if runs[m]["chamfer_x1000"] else ""
            ax.set_title(f"{title}{chamfer}" if title != "truth" else f"{shape}\ntruth", fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run_video(a, overrides: list[str], cmd: str) -> list[str]:
    work = Path(a.work) / "video"
    methods = {m: VIDEO_METHODS[m] for m in (a.methods or VIDEO_METHODS)}
    colmap = a.colmap_methods if a.colmap_methods is not None else ["dist_mask"] if a.quick else list(methods)
    cats = [c for c in (a.categories or VIDEO_CATEGORIES) if c in VIDEO_CATEGORIES]
    resolved = resolved_runs(VIDEO_BASE, methods, overrides, VIDEO_CATEGORIES)
    key = settings_key(VIDEO_BASE, methods, overrides, a.sim, resolved)
    mkeys = method_keys(VIDEO_BASE, methods, overrides, a.sim, resolved)
    known = recorded(Path(a.out), "video", key, mkeys)
    per = [held_out(cat, 1 if a.quick else a.n, work, real=False) for cat in cats]
    jobs = [(s, work, methods, colmap, overrides, a.sim, known) for s in _interleaved(per)]
    ours = {(j[0].prior, j[0].name) for j in jobs}
    others = [r for k, rs in known.items() if k not in ours for r in rs]

    def write(rows, errors):
        rows = rows + others
        _write(Path(a.out), "video", rows, VIDEO_COLUMNS, video_markdown(rows, cmd), cmd,
               {"errors": errors, "methods": methods, "colmap_methods": colmap, "base": VIDEO_BASE, "settings_key": key,
                "method_keys": mkeys})
        video_figure(rows, Path(a.out) / "video.png")

    return _cells(jobs, video_scene, a.jobs, "video", write)[1]


# -- the command ----------------------------------------------------------------------------

def _write(out: Path, name: str, rows: list[dict], columns: list[str], md: str, cmd: str, extra: dict) -> None:
    out.mkdir(parents=True, exist_ok=True)
    with open(out / f"{name}.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=columns, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    (out / f"{name}.md").write_text(md)
    (out / f"{name}.json").write_text(json.dumps({"command": cmd, **extra, "rows": rows}, indent=1))


def _interleaved(per_category: list[list[Shape]]) -> list[Shape]:
    """One shape of each category in turn, so that a run cut short has some of every one."""
    out = []
    for i in range(max(map(len, per_category), default=0)):
        out += [shapes[i] for shapes in per_category if i < len(shapes)]
    return out


def _cells(jobs, fn, n_jobs: int, label: str, write) -> tuple[list[dict], list[str]]:
    """Run ``fn(*job)`` for every job, ``n_jobs`` side by side; rows in job order, and errors.
    ``write(rows, errors)`` after each job, so a killed run leaves the table of what finished."""
    from ..console import Bars, say

    rows, errors = [], []
    with Bars(transient=False) as bars, ThreadPoolExecutor(max(1, n_jobs)) as pool:
        futures = [pool.submit(fn, *j) for j in jobs]
        for j, fut in zip(jobs, futures):
            try:
                rows += fut.result()
            except RuntimeError as e:
                errors.append(f"{j[0].name}: {e}")
                say(f"{j[0].name}: {e}")
            write(rows, errors)
            bars.advance(label, total=len(jobs))
    return rows, errors


def run_sparse(a, overrides: list[str], cmd: str) -> list[str]:
    work, levels = Path(a.work) / "sparse_depth", a.levels or (QUICK_LEVELS if a.quick else LEVELS)
    key = settings_key(SPARSE_DIST, SPARSE_DEEPSDF, overrides, a.sim)
    known = recorded(Path(a.out), "sparse_depth", key)
    per = [held_out(cat, 3 if a.quick else a.n, work, real=not a.quick) for cat in a.categories or CATEGORIES if cat in CATEGORIES]
    jobs = [(s, work, levels, overrides, a.sim, known) for s in _interleaved(per)]
    ours = {(j[0].prior, j[0].name) for j in jobs}
    others = [r for k, rs in known.items() if k not in ours for r in rs]  # kept: shapes this run does not touch

    def write(rows, errors):
        rows = rows + others
        _write(Path(a.out), "sparse_depth", rows, SPARSE_COLUMNS, sparse_markdown(rows, levels, cmd), cmd,
               {"levels": levels, "errors": errors, "dist_settings": SPARSE_DIST, "deepsdf_settings": SPARSE_DEEPSDF,
                "settings_key": key})
        sparse_plot(rows, levels, Path(a.out) / "sparse_depth.png")

    return _cells(jobs, sparse_scene, a.jobs, "sparse_depth", write)[1]


def run_camera(a, overrides: list[str], cmd: str) -> list[str]:
    work, noises = Path(a.work) / "camera", a.noises or (QUICK_NOISES if a.quick else NOISES)
    key = settings_key(CAMERA_FIT, overrides, a.sim)
    known = recorded(Path(a.out), "camera", key)
    per = [held_out(cat, 3 if a.quick else a.n_camera, work, real=False) for cat in a.categories or CATEGORIES if cat in CATEGORIES]
    jobs = [(s, n, work, overrides, a.sim, known) for s in _interleaved(per) for n in noises]
    ours = {(j[0].prior, j[0].name) for j in jobs}
    others = [r for k, rs in known.items() if k not in ours for r in rs]  # kept: shapes this run does not touch

    def write(rows, errors):
        rows = rows + others
        _write(Path(a.out), "camera", rows, CAMERA_COLUMNS, camera_markdown(rows, cmd), cmd,
               {"noises": noises, "errors": errors, "settings": CAMERA_FIT, "settings_key": key})
        camera_plot(rows, Path(a.out) / "camera.png")

    return _cells(jobs, camera_scene, a.jobs, "camera", write)[1]


def run_renderer(a, overrides: list[str], cmd: str) -> list[str]:
    work = Path(a.work) / "renderer"
    args = [_bin("dist-bench"), "renderer", "--out", str(work)] + (["--size", "128", "--repeats", "1"] if a.quick else [])
    rc = _run(args, Path(a.work) / "logs" / "renderer.log")
    if rc:
        return [f"dist-bench exited {rc} (see {Path(a.work) / 'logs' / 'renderer.log'})"]
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    for ext in ("csv", "png"):
        if (work / f"renderer.{ext}").exists():
            shutil.copy(work / f"renderer.{ext}", out / f"renderer.{ext}")
    (out / "renderer.md").write_text(f"<!-- made by: {cmd} -->\n" + (work / "renderer.md").read_text())
    with open(work / "renderer.csv") as f:
        rows = list(csv.DictReader(f))
    (out / "renderer.json").write_text(json.dumps({"command": cmd, "bench": " ".join(args), "rows": rows}, indent=1))
    return []


def collect(sweep_dir: Path) -> list[dict]:
    """A finished (or half-finished) ``dist-recon -m`` sweep's jobs, one row each: the job
    folder (named by the swept overrides), Chamfer, IoU and seconds; written to
    ``<sweep_dir>/summary.csv`` and ``summary.md``."""
    rows = []
    for rep_path in sorted(Path(sweep_dir).glob("*/report.json")):
        job = rep_path.parent
        rep = json.loads(rep_path.read_text())
        opt = rep.get("stages", {}).get("optimize", {})
        rows.append({"job": job.name, "chamfer_x1000": rep.get("chamfer_x1000"), "mean_iou": opt.get("mean_iou"),
                     "seconds": job_seconds(job), "run": str(job)})
    with open(Path(sweep_dir) / "summary.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["job", "chamfer_x1000", "mean_iou", "seconds", "run"])
        w.writeheader()
        w.writerows(rows)
    lines = ["| job | Chamfer x1000 | mean IoU | seconds |", "|---|---|---|---|"]
    lines += [f"| {r['job']} | {_f(r['chamfer_x1000'])} | {_f(r['mean_iou'])} | {_f(r['seconds'], 1)} |" for r in rows]
    (Path(sweep_dir) / "summary.md").write_text("\n".join(lines) + "\n")
    return rows


def main(argv: list[str] | None = None) -> int:
    from ..console import error, say

    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["collect"]:  # dist-tables collect SWEEP_DIR: tabulate a user's own sweep
        if len(argv) != 2 or not Path(argv[1]).is_dir():
            error("dist-tables", "collect takes one folder: a dist-recon -m sweep's (outputs/<input>-multirun)")
            return 2
        rows = collect(Path(argv[1]))
        print((Path(argv[1]) / "summary.md").read_text(), end="")
        say(f"{len(rows)} jobs: {Path(argv[1]) / 'summary.csv'}")
        return 0
    own, overrides = split_overrides(argv)
    ap = argparse.ArgumentParser(prog="dist-tables", description=__doc__.split("\n")[0],
                                 epilog="Details: docs/tables.md", formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("name", choices=[*NAMES, "all"])
    ap.add_argument("--quick", action="store_true", help="3 shapes a category, levels dense/100/20, noise 10 degrees; "
                                                         "video: 1 shape a category, COLMAP for dist_mask only")
    ap.add_argument("--jobs", type=int, default=2, help="scenes reconstructed side by side (one thread each)")
    ap.add_argument("--out", help="where the tables go (default: docs/tables; --quick: docs/tables/quick)")
    ap.add_argument("--work", default="outputs/tables", help="scenes and runs (resumable; default: outputs/tables)")
    ap.add_argument("--categories", nargs="+", choices=list(dict.fromkeys(CATEGORIES + VIDEO_CATEGORIES)),
                    help="a subset of sofa, plane, table (video: chair, plane, car)")
    ap.add_argument("--n", type=int, default=10,
                    help="sparse depth and video: held-out procedural shapes a category (default 10)")
    ap.add_argument("--n-camera", type=int, default=5, help="camera: held-out shapes a category (default 5)")
    ap.add_argument("--levels", nargs="+", help="sparse depth: these levels only (e.g. dense 20)")
    ap.add_argument("--noises", nargs="+", type=float, help="camera: these pose noises only (degrees)")
    ap.add_argument("--methods", nargs="+", choices=list(VIDEO_METHODS), help="video: these methods only")
    ap.add_argument("--colmap-methods", nargs="*", choices=list(VIDEO_METHODS),
                    help="video: the methods also run on COLMAP's cameras (default: all; --quick: dist_mask; none: true only)")
    ap.add_argument("--sim", nargs="+", default=[], metavar="KEY=VALUE", help="dist-sim overrides for every scene")
    a = ap.parse_args(own)
    a.out = a.out or ("docs/tables/quick" if a.quick else "docs/tables")
    cmd = "dist-tables " + " ".join(argv)
    names = ["renderer", "sparse_depth", "camera", "video"] if a.name == "all" else [a.name]
    runners = {"sparse_depth": run_sparse, "camera": run_camera, "renderer": run_renderer, "video": run_video}
    errors = []
    t0 = time.perf_counter()
    for name in names:
        errors += runners[name](a, overrides, cmd)
        say(f"{name}: {Path(a.out) / name}.md ({(time.perf_counter() - t0) / 60:.1f} min so far)")
    for e in errors:
        error("dist-tables", e)
    return 1 if errors else 0


if __name__ == "__main__":
    sys.exit(main())
