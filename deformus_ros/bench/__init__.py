"""`deformus bench`: what accuracy costs in time.

Each section measures one axis of the trade-off (scatterer density, imaging preset, plane waves, FEM mesh
level, effects) and returns rows of plain numbers; `run_bench` prints them, writes `report.md`,
`results.json` and an accuracy-against-time plot. Timings are medians of repeated runs with JIT compilation
done first and reported apart. A benchmark reports; nothing here asserts a time.
"""
from __future__ import annotations

import datetime
import json
import os
import platform
import time
from pathlib import Path

import numpy as np

PAPER_TABLE_1 = {5: (0.65, 124, 3.2), 15: (0.17, 257, 9.7), 20: (0.10, 346, 12.9), 25: (0.064, 462, 16.1),
                 40: (0.016, 783, 25.8)}  # density -> (KL, seconds per frame, thousand scatterers)


def machine() -> dict:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return {"cpu": cpu, "cores": len(os.sched_getaffinity(0)), "python": platform.python_version(),
            "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")}


def cpu_counters() -> np.ndarray | None:
    """The machine's CPU time so far, (busy, idle, steal) in clock ticks summed over its cores (Linux
    /proc/stat; None elsewhere). Steal is time this virtual machine's cores were ready to run while the host
    ran other machines."""
    try:
        with open("/proc/stat") as f:
            fields = [int(v) for v in f.readline().split()[1:9]]
    except (OSError, ValueError):
        return None
    user, nice, system, idle, iowait, irq, softirq, steal = fields
    return np.array([user + nice + system + irq + softirq, idle + iowait, steal], dtype=float)


def cpu_note(before: np.ndarray | None, after: np.ndarray | None) -> list[str]:
    """How busy the machine was between two `cpu_counters`, so that a slow section on a shared machine
    shows as such: a bench's times grow by about 1 / (1 - steal)."""
    if before is None or after is None or not np.sum(after - before) > 0:
        return []
    busy, idle, steal = (after - before) / np.sum(after - before)
    return [f"CPU during this section: {100 * busy:.0f} % busy, {100 * idle:.0f} % idle, {100 * steal:.0f} % "
            "stolen by the hypervisor (ready to run while the host ran other machines: times grow by about "
            f"{1 / max(1 - steal, 1e-9):.2f}x)."]


def median_seconds(function, repeats: int) -> tuple[float, object]:
    """Median wall time of `repeats` calls (after one untimed call that absorbs compilation and caches)."""
    result = function()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        result = function()
        times.append(time.perf_counter() - start)
    return float(np.median(times)), result


def run_bench(quick: bool, out_dir: Path) -> int:
    from . import sections
    out_dir.mkdir(parents=True, exist_ok=True)
    info = machine()
    started = time.perf_counter()
    results = {"machine": info, "quick": quick, "sections": {}}
    report = [f"# deformus bench{' (quick)' if quick else ''}", "",
              f"Machine: {info['cpu']}, {info['cores']} cores, Python {info['python']}, {info['date']}.",
              "Times are medians of repeated runs, JIT compilation excluded (reported apart).", ""]
    for name, section in sections.SECTIONS:
        print(f"== {name}", flush=True)
        start, counters = time.perf_counter(), cpu_counters()
        rows, notes = section(quick)
        notes = notes + cpu_note(counters, cpu_counters())
        results["sections"][name] = {"rows": rows, "notes": notes, "seconds": time.perf_counter() - start}
        table = markdown_table(rows)
        print(table, flush=True)
        for note in notes:
            print(note)
        report += [f"## {name}", "", table, ""] + [f"- {n}" for n in notes] + [""]
    results["total_seconds"] = time.perf_counter() - started
    report.append(f"Total bench time: {results['total_seconds']:.0f} s.")
    (out_dir / "report.md").write_text("\n".join(report) + "\n")
    (out_dir / "results.json").write_text(json.dumps(results, indent=1, default=float))
    sections.plot_tradeoffs(results, out_dir / "accuracy_vs_time.png")
    print(f"wrote {out_dir / 'report.md'}, {out_dir / 'results.json'}, {out_dir / 'accuracy_vs_time.png'}, "
          f"{out_dir / 'cost_scaling.png'}")
    return 0


def markdown_table(rows: list[dict]) -> str:
    if not rows:
        return "(no rows)"
    columns = list(dict.fromkeys(k for row in rows for k in row))

    def cell(v):
        if isinstance(v, float):
            return f"{v:.3g}" if abs(v) < 1e4 else f"{v:.0f}"
        return "" if v is None else str(v)

    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(cell(row.get(c)) for c in columns) + " |" for row in rows]
    return "\n".join(lines)
