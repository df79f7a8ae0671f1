"""`deformus bench --quick`: every section runs and reports numbers a reader can trust the shape of."""
import json

import pytest

from deformus_ros.bench import run_bench


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench")
    assert run_bench(quick=True, out_dir=out) == 0
    return out, json.loads((out / "results.json").read_text())


def test_writes_report_results_and_plot(report):
    out, results = report
    text = (out / "report.md").read_text()
    assert results["machine"]["cores"] >= 1 and results["quick"] is True
    for name in results["sections"]:
        assert f"## {name}" in text
    assert (out / "accuracy_vs_time.png").stat().st_size > 10_000
    assert (out / "imaging_scaling.png").stat().st_size > 10_000


def test_every_section_has_rows_with_times(report):
    _, results = report
    for name, section in results["sections"].items():
        assert section["rows"], name
    presets = {r["preset"]: r for r in results["sections"]["Imaging presets"]["rows"]}
    assert presets["reference"]["envelope corr. to reference"] == pytest.approx(1.0)
    assert presets["fast"]["envelope corr. to reference"] >= 0.9
    assert presets["preview"]["s/frame"] < presets["fast"]["s/frame"] < presets["reference"]["s/frame"]
    pymust = results["sections"]["pymust side by side"]["rows"]
    assert pymust[1]["speed-up"] > 1 and pymust[1]["envelope corr. to pymust"] > 0.99
    scaling = {(r["preset"], r["axis"]): r for r in results["sections"]["Imaging cost scaling"]["rows"]}
    assert scaling[("reference", "scatterers")]["fitted exponent"] > 0.5  # its cost is per scatterer
    effects = {r["variant"]: r for r in results["sections"]["Effects"]["rows"]}
    assert "contact" not in effects["deformation off"]["stages"].split()
    assert "friction" not in effects["friction off"]["stages"].split()
