"""The scripts: reports in scripts/reports, benchmarks in scripts/bench; each one's usage names
its own path, --help runs from anywhere, and no script shares a name with a library module."""

import ast

import pytest

from support import REPOSITORY, SCRIPTS, load_script, run_script

SCRIPT_PATHS = sorted(path.relative_to(SCRIPTS).as_posix() for path in SCRIPTS.glob("*/*.py"))


def test_the_scripts_are_in_reports_and_bench():
    assert sorted(path.name for path in SCRIPTS.glob("*.py")) == []
    assert {path.split("/")[0] for path in SCRIPT_PATHS} == {"reports", "bench"}


def test_no_script_shares_a_name_with_a_library_module():
    modules = {path.stem for path in (REPOSITORY / "mi_nerf").rglob("*.py")}
    assert {path.split("/")[1][:-3] for path in SCRIPT_PATHS} & modules == set()


@pytest.mark.parametrize("name", SCRIPT_PATHS)
def test_the_usage_names_the_script_and_help_runs(name, tmp_path, monkeypatch):
    docstring = ast.get_docstring(ast.parse((SCRIPTS / name).read_text()))
    assert f".venv/bin/python scripts/{name} " in docstring
    monkeypatch.chdir(tmp_path)  # the scripts do not depend on the working folder to start
    assert "usage:" in run_script(name, "--help", timeout=60).stdout


def test_the_step_profile_finds_every_function_it_wraps_and_names_a_missing_one(monkeypatch):
    from mi_nerf.rendering import sampling

    profile_step = load_script("bench/profile_step.py")
    wrapped = profile_step.stage_functions()
    assert len(wrapped) == len(profile_step.STAGE_FUNCTIONS) and all(callable(entry[2]) for entry in wrapped)
    monkeypatch.delattr(sampling, "merge_sorted")
    with pytest.raises(profile_step.MissingFunction, match=r"mi_nerf\.rendering\.sampling\.merge_sorted"):
        profile_step.stage_functions()


def test_the_step_profile_recognises_scalar_and_packet_scatter_adds():
    """The adjoint of a gather of one float and of a packet of two (the hash table's rows):
    Dr.Jit writes the first's scatter-add as ``reduce_add``, the second's as a
    ``scatter_add_2xf32`` call; the profile counts both kernels as scatter-adds."""
    import drjit as dr

    from mi_nerf import backend

    profile_step = load_script("bench/profile_step.py")
    found = []
    for packet in (backend.Float, dr.llvm.ad.Array2f):
        table = dr.zeros(backend.Float, 64)
        dr.enable_grad(table)
        values = dr.gather(packet, table, dr.arange(backend.UInt32, 4096) % 32)
        dr.backward(dr.sum(values if packet is backend.Float else values.x + values.y))
        with dr.scoped_set_flag(dr.JitFlag.KernelHistory, True):
            dr.kernel_history_clear()
            dr.eval(dr.grad(table))
            irs = [kernel["ir"].getvalue() for kernel in dr.kernel_history() if "ir" in kernel]
        assert len(irs) == 1
        found.append(("reduce_add" in irs[0], profile_step.scatters(irs[0])))
    assert found == [(True, True), (False, True)]


def test_compile_cost_counts_the_kernels_a_first_run_compiles(sphere_dataset, tmp_path):
    """scripts/bench/compile_cost.py: with an empty kernel cache (a fresh HOME) the run
    compiles kernels; run again with the cache it left, it compiles fewer."""
    import json

    def cost():
        completed = run_script("bench/compile_cost.py", sphere_dataset, "--preset", "tiny", "--steps", "4",
                               "--warmup", "2", "--count-compiles", "--threads", "1", HOME=str(tmp_path))
        return json.loads(completed.stdout.splitlines()[-1])

    first, again = cost(), cost()
    assert first["steps"] == 4 and first["preset"] == "tiny"
    assert first["total_seconds"] == pytest.approx(first["warmup_seconds"] + first["after_seconds"], abs=0.02)
    assert first["kernels_compiled"] > 0 and first["compile_seconds"] > 0
    assert again["kernels_compiled"] < first["kernels_compiled"]


def test_the_grid_refresh_cost_times_every_position_of_the_cycle(sphere_dataset):
    """scripts/bench/grid_refresh_cost.py on a few steps of a small grid: one median per
    position in the refresh cycle, and the refreshing step takes at least its refresh."""
    import json

    completed = run_script("bench/grid_refresh_cost.py", "--data", sphere_dataset, "--steps", "20", "--after", "4",
                           "--set", "sampling.rays_per_step=64", "--set", "sampling.grid_resolution=16",
                           "--set", "sampling.grid_warmup=2", "--set", "sampling.grid_update_every=4",
                           "--set", "field.levels=4", "--threads", "1", timeout=300)
    summary = json.loads(completed.stdout.strip().splitlines()[-1])
    assert sorted(summary["by_position_ms"]) == ["0", "1", "2", "3"] and summary["grid_update_every"] == 4
    assert 0 < summary["refresh_alone_ms"] <= summary["refresh_step_ms"]
    assert summary["ordinary_step_ms"] > 0 and 0 < summary["occupied_fraction"] <= 1


def test_the_hash_grid_speed_times_both_encodings_forward_and_backward():
    """scripts/bench/hash_grid_speed.py on two small batches: a median for each encoding, role
    and batch (the script itself refuses to time encodings whose features differ)."""
    import json

    completed = run_script("bench/hash_grid_speed.py", "--points", "64,300", "--repeats", "1",
                           "--set", "field.levels=4", "--threads", "1", timeout=300)
    summary = json.loads(completed.stdout.strip().splitlines()[-1])
    assert summary["levels"] == 4 and summary["threads"] == 1
    assert [(row["points"], row["role"]) for row in summary["results"]] == [
        (64, "forward"), (64, "backward"), (300, "forward"), (300, "backward")]
    assert all(row["mi_nerf_ms"] > 0 and row["drjit_ms"] > 0 for row in summary["results"])


def test_tree_throughput_counts_samples_and_seconds_after_the_warm_up():
    """scripts/bench/tree_throughput.py's formula on hand-made records: steps 1-4 of 10, 20,
    30 and 40 samples at cumulative 1, 3, 4 and 8 s, a warm-up of 2 steps."""
    tree_throughput = load_script("bench/tree_throughput.py")
    records = [{"step": step, "samples": 10 * step, "seconds": seconds} for step, seconds in zip((1, 2, 3, 4),
                                                                                              (1.0, 3.0, 4.0, 8.0))]
    measured = tree_throughput.throughput(records, warmup=2)
    assert measured["samples_per_second_after_warmup"] == pytest.approx((30 + 40) / (8.0 - 3.0))
    assert measured["samples_per_second"] == pytest.approx(100 / 8.0)
    assert measured["median_step_ms_after_warmup"] == pytest.approx(1000 * (1.0 + 4.0) / 2)
    assert (measured["steps"], measured["warmup_seconds"]) == (4, 3.0)


def test_tree_throughput_trains_with_each_trees_own_mi_nerf(sphere_dataset, tmp_path):
    """Two rounds over this tree on a few tiny steps give a record per round; a tree whose
    mi_nerf differs (its cli.main exits with a marker) is the one that runs, not the
    installed package; a folder without mi_nerf is refused in one line."""
    import json
    import shutil
    import subprocess
    import sys

    arguments = [sphere_dataset, "--preset", "tiny", "--iters", "6", "--set", "sampling.grid_warmup=3",
                 "--threads", "1"]
    completed = run_script("bench/tree_throughput.py", *arguments, "--tree", REPOSITORY, "--rounds", "2", timeout=300)
    summary = json.loads(completed.stdout.strip().splitlines()[-1])
    runs = summary["runs"][str(REPOSITORY)]
    assert len(runs) == 2 and all(run["steps"] == 6 and run["samples_per_second_after_warmup"] > 0 for run in runs)
    assert summary["warmup_steps"] == 3 and summary["median"][str(REPOSITORY)]["steps"] == 6

    other = tmp_path / "other"
    shutil.copytree(REPOSITORY / "mi_nerf", other / "mi_nerf", ignore=shutil.ignore_patterns("__pycache__"))
    with (other / "mi_nerf" / "cli.py").open("a") as cli:
        cli.write("\n\ndef main(argv=None):\n    raise SystemExit('the other tree ran')\n")
    script = str(SCRIPTS / "bench" / "tree_throughput.py")
    failed = subprocess.run([sys.executable, script, *map(str, arguments), "--tree", str(other), "--rounds", "1"],
                            capture_output=True, text=True, timeout=300)
    assert failed.returncode != 0 and "the other tree ran" in failed.stderr
    refused = subprocess.run([sys.executable, script, *map(str, arguments), "--tree", str(tmp_path)],
                             capture_output=True, text=True, timeout=60)
    assert refused.returncode != 0 and "holds no mi_nerf/cli.py" in refused.stderr
    assert "Traceback" not in refused.stderr


class _Page:
    """A stand-in for a playwright page whose screenshots are ``shots`` in turn (the last
    repeated), or a new picture each time when ``shots`` is empty."""

    def __init__(self, shots=()):
        self.shots, self.taken = list(shots), 0

    def screenshot(self, timeout):
        self.taken += 1
        return self.shots[min(self.taken, len(self.shots)) - 1] if self.shots else str(self.taken).encode()

    def wait_for_timeout(self, milliseconds):
        pass


def test_the_viewer_screenshot_waits_for_the_picture_to_settle():
    """scripts/reports/viewer_screenshot.py's settled_screenshot returns the first picture that
    two shots in a row agree on, and the last one when the page never settles."""
    viewer_screenshot = load_script("reports/viewer_screenshot.py")
    page = _Page([b"text only", b"frame", b"frame", b"other"])
    assert viewer_screenshot.settled_screenshot(page, timeout=60, interval_ms=1) == b"frame" and page.taken == 3
    changing = _Page()
    last = viewer_screenshot.settled_screenshot(changing, timeout=0.05, interval_ms=1)
    assert changing.taken > 2 and last == str(changing.taken).encode()
