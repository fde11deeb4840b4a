"""The README's Python API example runs as written and produces what it says."""

import json
import math
import re
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"
MARKER = "<!-- api-example -->"


def readme_example() -> str:
    """The ```python block that follows the api-example marker in README.md."""
    text = README.read_text(encoding="utf-8")
    assert text.count(MARKER) == 1, f"README.md must hold exactly one {MARKER}"
    match = re.search(re.escape(MARKER) + r"\s*```python\n(.*?)```", text, re.DOTALL)
    assert match, f"no ```python block right after {MARKER} in README.md"
    return match.group(1)


def test_the_example_is_short():
    assert len(readme_example().strip().splitlines()) <= 25


def test_readme_api_example_runs(tmp_path, monkeypatch, capsys):
    """1.3-1.4 s on 2 quiet-ish cores (2.7 s on loaded ones): short enough to stay in the quick subset."""
    monkeypatch.chdir(tmp_path)
    namespace = {"__name__": "readme_example"}
    exec(compile(readme_example(), "README.md:api-example", "exec"), namespace)

    for name in ("dataset.json", "transforms_train.json", "test/r_0.png", "test/r_0_depth.exr"):
        assert (tmp_path / "data/sphere" / name).is_file(), name
    for name in ("config.json", "metrics.jsonl", "checkpoint.npz", "test/metrics.json",
                 "test/r_0.png", "test/r_0_depth.exr"):
        assert (tmp_path / "runs/sphere" / name).is_file(), name

    mean = namespace["scores"]["mean"]
    for key in ("psnr", "abs_rel", "delta_1.01", "opacity_in_mask"):
        assert isinstance(mean[key], float) and math.isfinite(mean[key]), (key, mean.get(key))
    assert mean["psnr"] > 10.0
    assert 0.0 <= mean["delta_1.01"] <= 1.0 and 0.0 <= mean["opacity_in_mask"] <= 1.0
    stored = json.loads((tmp_path / "runs/sphere/test/metrics.json").read_text())
    assert stored["mean"]["psnr"] == pytest.approx(mean["psnr"])
    assert "PSNR" in capsys.readouterr().out
