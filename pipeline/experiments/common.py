"""What the experiment commands share: running a CLI into a log, medians, number formatting,
and the prior's own figures (``models/<cat>/report.json``)."""
from __future__ import annotations

import json
import statistics
import subprocess
import sys
from pathlib import Path


def run_logged(cmd: list[str], log: Path) -> int:
    """Run ``cmd`` with its output appended to ``log`` after a ``$ cmd`` line; its exit code."""
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "a") as f:
        f.write("$ " + " ".join(cmd) + "\n")
        f.flush()
        return subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT).returncode


def tool(name: str) -> str:
    """The path of one of our command-line tools (dist-sim, dist-recon, ...) in this environment."""
    return str(Path(sys.executable).parent / name)


def median(v) -> float | None:
    """The median of the values that are not None; None when there are none."""
    v = [x for x in v if x is not None]
    return statistics.median(v) if v else None


def fmt(v, d: int = 3) -> str:
    return "n/a" if v is None else f"{v:.{d}f}"


def prior_figures(category: str) -> dict:
    """The prior's own evaluation per shape name: its dense-SDF fit (``ceiling``), code 0
    (``mean_shape``), test and validation shapes alike, and its seconds per fit."""
    from ..priors.load import MODELS

    rep = json.loads((MODELS / category / "report.json").read_text())
    c = rep["chamfer_x1000"]
    return {"ceiling": {**c["test"]["per_shape"], **c.get("validation", {}).get("per_shape", {})},
            "mean_shape": {**c["mean shape"]["per_shape"], **c.get("mean shape (validation)", {}).get("per_shape", {})},
            "seconds": rep.get("fit_seconds_per_shape")}
