"""The layout's promises: the stages in order with the contract, no module importing a
command-line module, dist_core free of pipeline, config mistakes as one line."""
import ast
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from pipeline import stages

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


def _module(path: Path) -> str:
    return ".".join(path.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__")


def _imports(path: Path) -> set[str]:
    """Absolute names of the modules ``path`` imports (relative imports resolved)."""
    pkg = _module(path).split(".")
    if path.name != "__init__.py":
        pkg = pkg[:-1]
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = pkg[: len(pkg) - node.level + 1] if node.level else []
            mod = ".".join(base + ([node.module] if node.module else []))
            out.add(mod)
            out |= {f"{mod}.{a.name}" for a in node.names}
    return out


def test_stages_run_in_order_and_follow_the_contract():
    assert stages.NAMES == ("ingest", "poses", "observe", "align", "optimize", "export", "evaluate")
    files = {p.stem for p in (ROOT / "pipeline" / "stages").glob("*.py")}
    assert set(stages.NAMES) <= files
    for st in stages.REGISTRY:
        assert st.KEY_FIGURE and st.run.__doc__ and "Reads" in st.run.__doc__ and "writes" in st.run.__doc__


def test_no_module_imports_a_command_line_module():
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"].values()
    cli = {s.split(":")[0] for s in scripts}
    cli |= {_module(p) for p in (ROOT / "pipeline").rglob("*.py") if '__name__ == "__main__"' in p.read_text()}
    assert "pipeline.cli" in cli and "pipeline.priors.train" in cli
    for p in (ROOT / "pipeline").rglob("*.py"):
        bad = _imports(p) & (cli - {_module(p)})
        assert not bad, f"{p.relative_to(ROOT)} imports the command-line module(s) {sorted(bad)}"


def test_dist_core_imports_nothing_from_pipeline():
    for p in (ROOT / "dist_core").rglob("*.py"):
        assert not any(m == "pipeline" or m.startswith("pipeline.") for m in _imports(p)), p


def test_nothing_refers_outside_the_repository():
    words = ("shared/" + "docs", "DESIGN" + ".md", "REFERENCE" + ".md")
    for p in ROOT.rglob("*"):
        if p.is_file() and p.suffix in (".py", ".md", ".yaml", ".toml", ".cfg") and ".venv" not in p.parts \
                and "egg-info" not in str(p) and p.name != "test_layout.py":
            text = p.read_text(errors="ignore")
            assert not any(w in text for w in words), p.relative_to(ROOT)


@pytest.mark.parametrize("override, needle", [
    ("optim.itres=5", "optim.itres"),
    ("prior=bogus", "prior=bogus: unknown prior"),
    ("optim.iters=abc", "optim.iters"),
    ("optim.tracer.preset=bogus", "unknown tracer preset 'bogus'"),
    ("optim.ckpt_every=0", "optim.ckpt_every"),
    ("observe.depth_keep=200%", "observe.depth_keep"),
    ("observe.depth_keep=abc", "observe.depth_keep"),
    ("optim.iters=-5", "optim.iters: must be at least 0"),
    ("ingest.max_frames=-1", "ingest.max_frames"),
])
def test_config_mistakes_are_one_line_and_exit_code_2(tmp_path, override, needle):
    r = subprocess.run([str(BIN / "dist-recon"), str(ROOT / "examples" / "demo"), override,
                        f"workdir={tmp_path / 'w'}"], capture_output=True, text=True, timeout=120)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 2 and len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    assert needle in lines[0], lines[0]
    assert not (tmp_path / "w" / "frames.json").exists()  # nothing ran


def test_missing_mesh_folder_is_one_line_naming_it(tmp_path):
    r = subprocess.run([str(BIN / "dist-train"), "prior=chair", f"out={tmp_path / 'o'}", "prior.source.procedural=false",
                        "prior.source.meshes=[{folder: no/such/folder}]"], capture_output=True, text=True, timeout=120)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 2 and len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    assert str(ROOT / "no" / "such" / "folder") in lines[0] and "prior.source.meshes=[]" in lines[0]


def test_threads_default_to_what_the_job_is_given(monkeypatch):
    """threads: the setting, else a launcher's OMP_NUM_THREADS, else every core this process may use."""
    import os

    from omegaconf import OmegaConf

    from pipeline.config import compose

    cfg = OmegaConf.to_object(compose("recon", ["input=x", "workdir=w"]))
    assert cfg.threads is None
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    assert cfg.torch_threads() == len(os.sched_getaffinity(0))
    monkeypatch.setenv("OMP_NUM_THREADS", "3")
    assert cfg.torch_threads() == 3
    cfg.threads = 1
    assert cfg.torch_threads() == 1
