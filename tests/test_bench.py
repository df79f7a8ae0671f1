"""`deformus bench --quick`: every section runs and reports numbers a reader can trust the shape of."""
import json

import numpy as np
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
    assert (out / "cost_scaling.png").stat().st_size > 10_000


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
    scaling = {(r["preset"], r["axis"]): r for r in results["sections"]["Cost scaling"]["rows"]}
    assert scaling[("reference", "scatterers")]["fitted exponent"] > 0.5  # its cost is per scatterer
    # a preview frame's cost is mostly its mechanics, which grows with the mesh (measured: 0.59-0.67)
    assert scaling[("preview", "mesh DOFs")]["fitted exponent"] > 0.3
    assert len(scaling[("preview", "mesh DOFs")]["sizes"].split()) == 2  # coarse and default in --quick
    effects = {r["variant"]: r for r in results["sections"]["Effects"]["rows"]}
    assert "contact" not in effects["deformation off"]["stages"].split()
    assert "friction" not in effects["friction off"]["stages"].split()


def test_the_bench_reports_how_busy_the_machine_was():
    from deformus_ros.bench import cpu_counters, cpu_note

    # 60 busy, 10 idle, 30 stolen ticks: 60 / 10 / 30 %, times inflated by 1 / 0.7
    note = cpu_note(np.array([100.0, 100.0, 100.0]), np.array([160.0, 110.0, 130.0]))
    assert note == ["CPU during this section: 60 % busy, 10 % idle, 30 % stolen by the hypervisor (ready to run "
                    "while the host ran other machines: times grow by about 1.43x)."]
    assert cpu_note(None, None) == [] and cpu_note(np.ones(3), np.ones(3)) == []
    counters = cpu_counters()
    assert counters is None or (counters.shape == (3,) and np.all(counters >= 0))
