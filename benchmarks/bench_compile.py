"""Compile + GLB time (manifold3d) for an ASE-size scene and a 25-room building, against build123d.

The ASE-size scene is ``examples/apartment.ssl`` (4 rooms in ASE conventions:
16 walls, 9 openings, 10 boxes). The building is generated here, deterministic:
5 × 5 rooms of 4 zero-thickness walls each, a door through every partition,
windows on the outside, four boxes per room. The build123d route evaluates the
same parts as exact B-rep solids (what ``sslang compile -o x.step`` does, less
the file writing).
"""

from __future__ import annotations

import statistics
import time
from pathlib import Path

import sslang
from sslang.mesh.compiler import compile_scene

ROOT = Path(__file__).resolve().parents[1]


def building(rows: int = 5, cols: int = 5, size: float = 4.0, gap: float = 0.15) -> str:
    """A rows × cols grid of rooms in ASE conventions, as scene text."""
    lines = []
    walls: dict[tuple[int, int, str], int] = {}
    n = 0
    for r in range(rows):
        for c in range(cols):
            x0, y0 = c * (size + gap), r * (size + gap)
            x1, y1 = x0 + size, y0 + size
            sides = {
                "N": ((x0, y1), (x1, y1)),
                "E": ((x1, y1), (x1, y0)),
                "S": ((x1, y0), (x0, y0)),
                "W": ((x0, y0), (x0, y1)),
            }
            for side, (a, b) in sides.items():
                lines.append(
                    f"make_wall, id={n}, a_x={a[0]!r}, a_y={a[1]!r}, a_z=0.0, b_x={b[0]!r}, b_y={b[1]!r}, "
                    f"b_z=0.0, height=2.7, thickness=0.0"
                )
                walls[r, c, side] = n
                n += 1
    door, win, box = 1000, 2000, 3000
    for r in range(rows):
        for c in range(cols):
            x0, y0 = c * (size + gap), r * (size + gap)
            if c + 1 < cols:
                lines.append(
                    f"make_door, id={door}, wall0_id={walls[r, c, 'E']}, wall1_id={walls[r, c + 1, 'W']}, "
                    f"position_x={x0 + size + gap / 2!r}, position_y={y0 + 1.5!r}, position_z=1.0, "
                    f"width=0.9, height=2.0"
                )
                door += 1
            if r + 1 < rows:
                lines.append(
                    f"make_door, id={door}, wall0_id={walls[r, c, 'N']}, wall1_id={walls[r + 1, c, 'S']}, "
                    f"position_x={x0 + 2.5!r}, position_y={y0 + size + gap / 2!r}, position_z=1.0, "
                    f"width=0.9, height=2.0"
                )
                door += 1
            if r == 0:
                lines.append(
                    f"make_window, id={win}, wall0_id={walls[r, c, 'S']}, wall1_id=-1, "
                    f"position_x={x0 + 2.0!r}, position_y={y0!r}, position_z=1.5, width=1.2, height=1.2"
                )
                win += 1
            for k, (cls, dx, dy, sx, sy, sz) in enumerate(
                [
                    ("bed", 1.2, 1.5, 2.0, 1.6, 0.6),
                    ("table", 3.0, 3.0, 1.0, 0.8, 0.75),
                    ("chair", 3.0, 2.2, 0.45, 0.45, 0.9),
                    ("lamp", 0.5, 3.5, 0.3, 0.3, 1.5),
                ]
            ):
                lines.append(
                    f"make_bbox, id={box}, class={cls}, position_x={x0 + dx!r}, position_y={y0 + dy!r}, "
                    f"position_z={sz / 2!r}, angle_z={0.1 * k!r}, scale_x={sx}, scale_y={sy}, scale_z={sz}"
                )
                box += 1
    return "\n".join(lines) + "\n"


def _median_ms(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t) * 1000)
    return statistics.median(times)


def run(quick: bool = False) -> list[dict]:
    lang = sslang.load_language()
    scenes = {
        "ase_size_apartment": lang.read_file(ROOT / "examples" / "apartment.ssl"),
        "building_25_rooms": lang.read(building(), "building_25_rooms.ssl"),
    }
    rows = []
    try:
        from sslang.mesh.cad import brep_nodes
    except ImportError:
        brep_nodes = None
    for name, scene in scenes.items():
        compile_scene(scene).to_trimesh().export(file_type="glb")  # warm up imports
        fast = _median_ms(lambda s=scene: compile_scene(s).to_trimesh().export(file_type="glb"), 5 if quick else 30)
        csg = _median_ms(lambda s=scene: compile_scene(s), 5 if quick else 30)
        model = compile_scene(scene)
        n_tri = sum(len(n.faces) for n in model.nodes.values())
        rows.append({"benchmark": name, "metric": "compile_ms", "value": csg, "unit": "ms"})
        rows.append(
            {
                "benchmark": name,
                "metric": "compile_glb_ms",
                "value": fast,
                "unit": "ms",
                "baseline": "goal 30 ms" if name.startswith("ase") else None,
                "ratio": fast / 30 if name.startswith("ase") else None,
            }
        )
        rows.append({"benchmark": name, "metric": "triangles", "value": n_tri, "unit": "tri"})
        if brep_nodes is not None:
            slow = _median_ms(lambda m=model: brep_nodes(m), 1 if quick else 3)
            rows.append({"benchmark": name, "metric": "build123d_ms", "value": slow, "unit": "ms"})
            rows.append(
                {
                    "benchmark": name,
                    "metric": "speedup_vs_build123d",
                    "value": slow / csg,
                    "unit": "x",
                    "baseline": "build123d B-rep, same parts",
                    "ratio": slow / csg,
                }
            )
    return rows
