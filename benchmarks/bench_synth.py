"""Synthetic data throughput: scenes per second per core with point clouds, and where the time goes.

Scenes of ``sslang synth`` (seed 0, base language), in the default ``ase`` style and, as the
baseline run in the same process, the ``apartment`` style (the generator before it), made one
after another in one process (one core's worth; ``--workers`` multiplies it by the cores),
after one warm-up scene per style so imports are not counted. The goal is at least one scene per
second per core: 100 000 scenes in a day on a 2-core machine. The breakdown is seconds per
scene: sampling (layout, furniture, walk, target conventions), compile (the observed solid), ray
casting (candidate points, density and visibility), writing (language, trajectory, gzipped
points), and the process's CPU time per scene (all its threads), a figure that other load on
the machine changes less than the wall-clock ones.
"""

from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path

from sslang.synth.dataset import MARKER, generate_scene, scene_dir

GOAL = 1.0  # scenes per second per core


def _style(style: str, n: int) -> tuple[float, dict[str, float], list[dict]]:
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        generate_scene(root, 10_000, 0, style=style)  # warm-up: imports, caches
        stages: dict[str, float] = {}
        clock, cpu = time.perf_counter(), time.process_time()
        for k in range(n):
            for key, v in generate_scene(root, k, 0, style=style)["timings"].items():
                stages[key] = stages.get(key, 0.0) + v
        wall = time.perf_counter() - clock
        stages["cpu"] = time.process_time() - cpu
        infos = [json.loads((scene_dir(root, k) / MARKER).read_text()) for k in range(n)]
    return n / wall, stages, infos


def run(quick: bool = False) -> list[dict]:
    n = 4 if quick else 20
    rows: list[dict] = []
    measured = {style: _style(style, n) for style in ("ase", "apartment")}
    base_rate = measured["apartment"][0]
    for style, (rate, stages, infos) in measured.items():
        rows.append(
            {
                "benchmark": f"synth {style}",
                "metric": "scenes per second per core (with point clouds)",
                "value": rate,
                "unit": "scene/s",
                "baseline": f"goal {GOAL:g} scene/s",
                "ratio": rate / GOAL,
            }
        )
        if style == "ase":
            rows.append(
                {
                    "benchmark": "synth ase",
                    "metric": "throughput against the apartment style",
                    "value": rate,
                    "unit": "scene/s",
                    "baseline": f"apartment {base_rate:.2f} scene/s",
                    "ratio": rate / base_rate,
                }
            )
        for key in ("sampling", "compile", "raycast", "writing", "cpu"):
            rows.append(
                {
                    "benchmark": f"synth {style} breakdown",
                    "metric": key,
                    "value": stages.get(key, 0.0) / n,
                    "unit": "s/scene",
                    "baseline": "",
                    "ratio": None,
                }
            )
        for label, key in (
            ("points per scene", "points"),
            ("confident points per scene", "points_confident"),
            ("rooms per scene", "rooms"),
        ):
            rows.append(
                {
                    "benchmark": f"synth {style} output",
                    "metric": label,
                    "value": sum(i[key] for i in infos) / n,
                    "unit": key.split("_")[0],
                    "baseline": "",
                    "ratio": None,
                }
            )
    return rows
