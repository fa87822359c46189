"""Sweeps are Hydra multiruns: each job's folder is named by what it sweeps, a killed sweep
rerun finishes only what is missing, and the submitit launcher runs the same code path."""
import json
import signal
import subprocess
import time

from test_recon import BIN, FAST, scene  # noqa: F401  (scene: the fixture)

SWEEP = ["-m", "optim.iters=2,3", *[f for f in FAST if not f.startswith("optim.iters")], "threads=1"]


def _sweep(src, prior, cwd, *extra, timeout=400):
    return subprocess.run([str(BIN / "dist-recon"), str(src), f"prior_dir={prior}", *SWEEP, *extra], cwd=cwd,
                          capture_output=True, text=True, timeout=timeout)


def _report(cell):
    return json.loads((cell / "report.json").read_text())


def test_killed_sweep_finishes_only_what_is_missing(scene, tmp_path):  # noqa: F811
    src, prior = scene
    out = tmp_path / "outputs" / f"{src.name}-multirun"
    first, second = out / "optim.iters=2", out / "optim.iters=3"
    proc = subprocess.Popen([str(BIN / "dist-recon"), str(src), f"prior_dir={prior}", *SWEEP], cwd=tmp_path,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    t0 = time.time()
    while not (first / "report.json").exists() and time.time() - t0 < 300 and proc.poll() is None:
        time.sleep(0.2)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert (first / "report.json").exists() and not (second / "report.json").exists()
    mesh_time = (first / "mesh.ply").stat().st_mtime_ns
    r = _sweep(src, prior, tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    assert sorted(p.name for p in out.iterdir() if p.is_dir() and not p.name.startswith(".")) == \
        ["optim.iters=2", "optim.iters=3"]  # named by the swept key alone
    assert all(s["skipped"] for s in _report(first)["stages"].values())
    assert (first / "mesh.ply").stat().st_mtime_ns == mesh_time  # finished output untouched
    assert _report(second)["settings"]["optim"]["iters"] == 3 and _report(second)["chamfer_x1000"] is not None


def test_submitit_local_launcher_runs_the_sweep(scene, tmp_path):  # noqa: F811
    src, prior = scene
    r = _sweep(src, prior, tmp_path, "hydra/launcher=submitit_local")
    assert r.returncode == 0, r.stderr[-2000:]
    out = tmp_path / "outputs" / f"{src.name}-multirun"
    assert [_report(out / f"optim.iters={i}")["settings"]["optim"]["iters"] for i in (2, 3)] == [2, 3]


def test_joblib_jobs_split_the_cores(scene, tmp_path):  # noqa: F811
    """threads unset: each of n parallel jobs gets cores / n torch threads (joblib's workers'
    OMP_NUM_THREADS), recorded in its run.json."""
    import os

    src, prior = scene
    r = subprocess.run([str(BIN / "dist-recon"), str(src), f"prior_dir={prior}", "-m", "ingest.max_frames=4,5",
                        "only=ingest", "hydra/launcher=joblib", "hydra.launcher.n_jobs=2"], cwd=tmp_path,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    out = tmp_path / "outputs" / f"{src.name}-multirun"
    want = max(1, len(os.sched_getaffinity(0)) // 2)
    for cell in ("ingest.max_frames=4", "ingest.max_frames=5"):
        assert json.loads((out / cell / "run.json").read_text())["torch_threads"] == want
    one = subprocess.run([str(BIN / "dist-recon"), str(src), f"prior_dir={prior}", f"workdir={tmp_path / 'one'}",
                          "only=ingest"], capture_output=True, text=True, timeout=300, env={
                              k: v for k, v in os.environ.items() if k != "OMP_NUM_THREADS"})
    assert one.returncode == 0, one.stderr[-2000:]
    assert json.loads((tmp_path / "one" / "run.json").read_text())["torch_threads"] == len(os.sched_getaffinity(0))
