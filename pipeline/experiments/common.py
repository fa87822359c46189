"""What the experiment commands share: running a CLI into a log, medians, number formatting,
and the prior's own figures (``models/<cat>/report.json``)."""
from __future__ import annotations

import json
import statistics
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path


def run_logged(cmd: list[str], log: Path) -> int:
    """Run ``cmd`` with its output appended to ``log`` after a ``$ cmd`` line; its exit code."""
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "a") as f:
        f.write("$ " + " ".join(cmd) + "\n")
        f.flush()
        return subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT).returncode


def split_overrides(argv: list[str]) -> tuple[list[str], list[str]]:
    """An experiment's own arguments and, after ``--``, the dist-recon overrides for its runs."""
    cut = argv.index("--") if "--" in argv else len(argv)
    return list(argv[:cut]), list(argv[cut + 1:])


def tool(name: str) -> str:
    """The path of one of our command-line tools (dist-sim, dist-recon, ...) in this environment."""
    return str(Path(sys.executable).parent / name)


def median(v) -> float | None:
    """The median of the values that are not None; None when there are none."""
    v = [x for x in v if x is not None]
    return statistics.median(v) if v else None


def fmt(v, d: int = 3) -> str:
    return "n/a" if v is None else f"{v:.{d}f}"


def prior_figures(prior: str) -> dict:
    """The prior's own evaluation per shape name (``prior``: a shipped prior's name or a prior
    folder with its ``report.json``): its dense-SDF fit (``ceiling``), code 0 (``mean_shape``),
    test and validation shapes alike, and its seconds per fit."""
    from ..priors.load import prior_path

    rep = json.loads((prior_path(prior) / "report.json").read_text())
    c = rep["chamfer_x1000"]
    return {"ceiling": {**c["test"]["per_shape"], **c.get("validation", {}).get("per_shape", {})},
            "mean_shape": {**c["mean shape"]["per_shape"], **c.get("mean shape (validation)", {}).get("per_shape", {})},
            "seconds": rep.get("fit_seconds_per_shape")}


@dataclass
class Shape:
    """A held-out shape of the prior ``prior`` (a shipped prior's name, ``models/<prior>``, or a
    prior folder; ``chair_real`` holds chairs): ``name`` as the prior's report names it, and how
    dist-sim makes it."""

    prior: str
    category: str  # the shape generator's (chair, table, ...)
    name: str
    sim: list[str]
    source: object = field(default=None, repr=False)  # the priors' shape object (SDF samples)

    @property
    def prior_name(self) -> str:
        """The prior's name in tables and run folders: a folder's own name (``runs/table5``: ``table5``)."""
        return Path(self.prior).name

    def prior_override(self) -> str:
        """The dist-recon override that picks the prior: ``prior=<name>`` for a shipped one,
        ``prior_dir=<folder>`` (absolute: runs start elsewhere) for any other."""
        from ..priors.load import MODELS, prior_path

        p = prior_path(self.prior)
        shipped = p.parent == MODELS and p.name == self.prior  # a name, not a path that leads there
        return f"prior={self.prior}" if shipped else f"prior_dir={p.resolve()}"

    @property
    def real(self) -> bool:
        """A real mesh (a validation mesh file), not a procedural seed."""
        return hasattr(self.source, "path")

    @property
    def tag(self) -> str:
        return self.name.replace("/", "-")


def held_out(prior: str, n: int, work: Path, real: bool = True) -> list[Shape]:
    """The first ``n`` test seeds of the prior ``prior`` (a shipped name or a prior folder: its
    ``config.yaml``) and, with ``real``, its real validation meshes (written once, normalised as
    the prior saw them, to ``work``)."""
    from omegaconf import OmegaConf

    from ..priors.config import TrainApp, mesh_folder
    from ..priors.load import prior_path
    from ..priors.shapes import list_meshes, load_shape, make

    app = OmegaConf.merge(OmegaConf.structured(TrainApp), OmegaConf.load(prior_path(prior) / "config.yaml"))
    src = app.prior.source
    category = src.category  # the shape generator's: a prior's name need not be one
    lo, hi = src.test_seeds
    out = [Shape(prior, category, f"{category}-{s:05d}", [f"shape.category={category}", f"shape.seed={s}"],
                 source=make(category, s)) for s in range(lo, hi)[:n]]
    if not real:
        return out
    for m in src.meshes:
        folder = mesh_folder(m.folder)
        if not folder.is_dir():
            continue
        for p in list_meshes(folder):
            if p.stem not in set(m.validation):
                continue
            shape = load_shape(p, category, m.rotate_y_deg, m.long_axis_x)
            path = work / "shapes" / f"{category}-{shape.name.replace('/', '-')}.ply"
            if not path.exists():
                from ..formats import write_mesh

                path.parent.mkdir(parents=True, exist_ok=True)
                write_mesh(path, *shape.mesh())
            out.append(Shape(prior, category, shape.name, [f"shape.mesh={path}", f"shape.category={category}"], shape))
    return out
