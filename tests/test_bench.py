"""dist-bench renderer and silhouette end to end on a tiny prior: the contract columns and rows, and sane values."""
import csv

from pipeline.experiments import bench
from test_renderer import _fitted_small_decoder


def _bench(tmp_path, cmd: str):
    """``dist-bench cmd`` on a tiny fitted prior at 24 px; its output folder."""
    dec, code = _fitted_small_decoder()
    dec.save(tmp_path / "prior", codes=code[None])
    out = tmp_path / "out"
    assert bench.main([cmd, "--prior", str(tmp_path / "prior"), "--size", "24", "--repeats", "1",
                       "--out", str(out), "--threads", "1"]) == 0
    return out


def test_renderer_bench_writes_the_table(tmp_path):
    out = _bench(tmp_path, "renderer")
    rows = list(csv.DictReader(open(out / "renderer.csv")))
    assert list(rows[0].keys()) == bench.COLUMNS
    assert [r["row"] for r in rows] == ["naive", "parallel", "dynamic", "aggressive", "c2f50", "c2f100", "fast",
                                      "fast-secant"]
    q = {r["row"]: int(r["queries"]) for r in rows}
    assert q["parallel"] > q["dynamic"] > q["aggressive"] > q["c2f50"]
    for r in rows:
        assert float(r["iou"]) > 0.9 and float(r["depth_err_p99"]) < 1e-2
        assert abs(float(r["queries_per_pixel"]) - int(r["queries"]) / int(r["size"]) ** 2) < 1e-2
    assert (out / "renderer.md").exists() and (out / "renderer.png").stat().st_size > 1000


def test_bench_rejects_a_folder_that_is_not_a_prior(tmp_path):
    assert bench.main(["renderer", "--prior", str(tmp_path), "--out", str(tmp_path / "o")]) == 2


def test_silhouette_bench_counts_the_deepest_f_samples_exactly(tmp_path):
    out = _bench(tmp_path, "silhouette")
    rows = list(csv.DictReader(open(out / "silhouette.csv")))
    assert [int(r["interior_samples"]) for r in rows] == list(bench.SIL_SAMPLES)
    n_bg = int(rows[0]["background_hits"])
    assert n_bg > 0 and all(int(r["background_hits"]) == n_bg for r in rows)  # the march is the same
    q0 = int(rows[0]["queries"])
    for r in rows:  # k samples per background hit plus the differentiable one at the deepest
        k = int(r["interior_samples"])
        assert int(r["queries"]) - q0 == (n_bg * (k + 1) if k else 0)
    assert (out / "silhouette.md").read_text().count("\n|") >= len(rows) + 1


def test_renderer_bench_rows_selects_rows_by_name_or_preset(tmp_path):
    dec, code = _fitted_small_decoder()
    dec.save(tmp_path / "prior", codes=code[None])
    out = tmp_path / "out"
    assert bench.main(["renderer", "--prior", str(tmp_path / "prior"), "--size", "24", "--repeats", "1",
                       "--out", str(out), "--threads", "1", "--rows", "dist,fast"]) == 0
    rows = list(csv.DictReader(open(out / "renderer.csv")))
    assert [r["row"] for r in rows] == ["c2f50", "fast"]
    assert float(rows[0]["vs_dist"]) == 1.0 and float(rows[1]["vs_dist"]) > 0
    assert bench.main(["renderer", "--prior", str(tmp_path / "prior"), "--rows", "nope", "--out", str(out)]) == 2


def test_backward_bench_times_the_four_passes(tmp_path):
    out = _bench(tmp_path, "backward")
    rows = list(csv.DictReader(open(out / "backward.csv")))
    passes, parts = rows[:4], {r["pass"].removeprefix("part: "): r for r in rows[4:]}
    assert [r["pass"] for r in passes] == ["forward (no graph)", "forward (graph)", "forward + backward",
                                           f"forward + backward, {bench.SKIP_CELLS}^3 grid"]
    assert all(int(r["rays"]) == 4 * bench.RAYS_PER_VIEW and float(r["seconds_median"]) > 0 for r in passes)
    assert float(rows[0]["vs_forward"]) == 1.0
    # The breakdown: every query of the forward with its graph is in exactly one part.
    assert {"march", "surface", "misses", "interior", "losses", "backward"} <= set(parts)
    assert sum(int(r["queries"]) for r in parts.values()) == int(passes[1]["queries"])
    assert all(float(r["seconds_median"]) >= 0 for r in parts.values())


def test_meshing_bench_finds_the_sparse_mesh_identical_to_the_dense_one(tmp_path):
    out = _bench(tmp_path, "meshing")
    rows = list(csv.DictReader(open(out / "meshing.csv")))
    assert [r["grid"] for r in rows] == ["dense", "sparse"]
    assert all(r["identical"] == "True" for r in rows) and int(rows[1]["faces"]) > 0
    # At 24^3 a voxel (0.087) is too coarse for the 0.1 clamp to prove much: no fewer, no more.
    assert int(rows[0]["queries"]) == 24**3 >= int(rows[1]["queries"])
