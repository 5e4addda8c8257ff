"""Synthetic data throughput: scenes per second per core with point clouds, and where the time goes.

Scenes of ``sslang synth`` (seed 0, base language), made one after another in
one process (one core's worth; ``--workers`` multiplies it by the cores), after
one warm-up scene so imports are not counted. The goal is at least one scene
per second per core: 100 000 scenes in a day on a 2-core machine. The breakdown
is seconds per scene: sampling (layout, furniture, trajectory), compile (the
observed solid), ray casting (candidate points and their visibility), writing
(language, trajectory, gzipped points).
"""

from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path

from sslang.synth.dataset import MARKER, generate_scene, scene_dir

GOAL = 1.0  # scenes per second per core


def run(quick: bool = False) -> list[dict]:
    n = 4 if quick else 20
    rows: list[dict] = []
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        generate_scene(root, 10_000, 0)  # warm-up: imports, caches
        stages: dict[str, float] = {}
        clock = time.perf_counter()
        for k in range(n):
            for key, v in generate_scene(root, k, 0)["timings"].items():
                stages[key] = stages.get(key, 0.0) + v
        wall = time.perf_counter() - clock
        infos = [json.loads((scene_dir(root, k) / MARKER).read_text()) for k in range(n)]
    rate = n / wall
    rows.append(
        {
            "benchmark": "synth",
            "metric": "scenes per second per core (with point clouds)",
            "value": rate,
            "unit": "scene/s",
            "baseline": f"goal {GOAL:g} scene/s",
            "ratio": rate / GOAL,
        }
    )
    for key in ("sampling", "compile", "raycast", "writing"):
        rows.append(
            {
                "benchmark": "synth breakdown",
                "metric": key,
                "value": stages.get(key, 0.0) / n,
                "unit": "s/scene",
                "baseline": "",
                "ratio": None,
            }
        )
    for label, key in (("points per scene", "points"), ("confident points per scene", "points_confident")):
        rows.append(
            {
                "benchmark": "synth output",
                "metric": label,
                "value": sum(i[key] for i in infos) / n,
                "unit": "points",
                "baseline": "",
                "ratio": None,
            }
        )
    rows.append(
        {
            "benchmark": "synth output",
            "metric": "rooms per scene",
            "value": sum(i["rooms"] for i in infos) / n,
            "unit": "rooms",
            "baseline": "",
            "ratio": None,
        }
    )
    return rows
