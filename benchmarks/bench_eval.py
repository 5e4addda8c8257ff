"""Evaluation time for a folder of synthetic scene pairs (goal: 1 000 pairs in under a minute), and
for one huge scene pair (goal: 10^5 entities in under 30 s, issue 14: matching is sparse there).

Scenes are generated deterministically into a temporary ASE-style folder: a few rectangular rooms
of walls with doors and windows, and boxes; each prediction is a perturbed copy (coordinates
moved a few centimetres, some entities lost, a few added, every box given a confidence comment).
"""

from __future__ import annotations

import random
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sslang import Entity, Scene, load_language, write_scene
from sslang.metrics import evaluate_paths

CLASSES = ("chair", "table", "sofa", "bed", "lamp", "cabinet", "shelf", "picture_frame")
GOAL_S = 60.0


def _scene(lang, rng: random.Random) -> list[Entity]:
    out: list[Entity] = []
    x0 = 0.0
    for r in range(rng.randint(2, 4)):
        w, d = rng.uniform(2.5, 6.0), rng.uniform(2.5, 5.0)
        c = [(x0, 0.0), (x0 + w, 0.0), (x0 + w, d), (x0, d)]
        first = len([e for e in out if e.command == "make_wall"])
        for k in range(4):
            (ax, ay), (bx, by) = c[k], c[(k + 1) % 4]
            out.append(
                Entity.make(
                    lang,
                    "make_wall",
                    id=first + k,
                    a_x=ax,
                    a_y=ay,
                    a_z=0.0,
                    b_x=bx,
                    b_y=by,
                    b_z=0.0,
                    height=2.7,
                    thickness=0.0,
                )
            )
        out.append(
            Entity.make(
                lang,
                "make_door",
                id=1000 + r,
                wall0_id=first,
                wall1_id=-1,
                position_x=x0 + rng.uniform(0.6, w - 0.6),
                position_y=0.0,
                position_z=1.0,
                width=0.9,
                height=2.0,
            )
        )
        for k in range(rng.randint(1, 2)):
            out.append(
                Entity.make(
                    lang,
                    "make_window",
                    id=2000 + 2 * r + k,
                    wall0_id=first + 1,
                    wall1_id=-1,
                    position_x=x0 + w,
                    position_y=rng.uniform(0.7, d - 0.7),
                    position_z=1.5,
                    width=1.0,
                    height=1.0,
                )
            )
        for _ in range(rng.randint(3, 6)):
            n = len([e for e in out if e.command == "make_bbox"])
            sx, sy, sz = rng.uniform(0.3, 1.5), rng.uniform(0.3, 1.5), rng.uniform(0.3, 1.5)
            out.append(
                Entity.make(
                    lang,
                    "make_bbox",
                    id=3000 + n,
                    **{"class": rng.choice(CLASSES)},
                    position_x=x0 + rng.uniform(0.5, w - 0.5),
                    position_y=rng.uniform(0.5, d - 0.5),
                    position_z=sz / 2,
                    angle_z=rng.uniform(-3.14, 3.14),
                    scale_x=sx,
                    scale_y=sy,
                    scale_z=sz,
                )
            )
        x0 += w
    return out


def _perturb(entities: list[Entity], rng: random.Random) -> list[Entity]:
    out = []
    for e in entities:
        if e.command != "make_wall" and rng.random() < 0.1:
            continue  # lost
        ch = {k: v + rng.gauss(0, 0.03) for k, v in e.params.items() if k[-2:] in ("_x", "_y") and isinstance(v, float)}
        if e.command == "make_bbox":
            ch["angle_z"] = e["angle_z"] + rng.gauss(0, 0.05)
        out.append(e.replace(**ch))
    return out


def _write(root: Path, n: int) -> tuple[Path, Path]:
    lang = load_language()
    rng = random.Random(20240917)
    gt_root, pred_root = root / "gt", root / "pred"
    for i in range(n):
        gt = _scene(lang, rng)
        pred = _perturb(gt, rng)
        for side, ents in ((gt_root, gt), (pred_root, pred)):
            (side / f"{i:04d}").mkdir(parents=True)
            text = write_scene(Scene(ents, lang))
            if side is pred_root:  # a confidence per box, as the decoder will write
                text = (
                    "\n".join(
                        ln + f"  # conf={rng.random():.3f}" if ln.startswith("make_bbox") else ln
                        for ln in text.splitlines()
                    )
                    + "\n"
                )
            (side / f"{i:04d}" / "ase_scene_language.txt").write_text(text)
    return pred_root, gt_root


BIG_GOAL_S = 30.0


def _building(lang, rng: random.Random, entities: int) -> list[Entity]:
    """One huge scene: square rooms on a grid, each with 4 walls, a door, a window and 4 boxes."""
    out: list[Entity] = []
    side = 3.5
    k = 0
    while len(out) < entities:
        x0, y0 = (k % 200) * side, (k // 200) * side
        c = [(x0, y0), (x0 + side, y0), (x0 + side, y0 + side), (x0, y0 + side)]
        for j in range(4):
            (ax, ay), (bx, by) = c[j], c[(j + 1) % 4]
            out.append(
                Entity.make(
                    lang,
                    "make_wall",
                    id=4 * k + j,
                    a_x=ax,
                    a_y=ay,
                    a_z=0.0,
                    b_x=bx,
                    b_y=by,
                    b_z=0.0,
                    height=2.7,
                    thickness=0.0,
                )
            )
        common = dict(wall1_id=-1, position_y=y0, width=0.9)
        out.append(
            Entity.make(
                lang,
                "make_door",
                id=1000 + k,
                wall0_id=4 * k,
                position_x=x0 + 1.0,
                position_z=1.0,
                height=2.0,
                **common,
            )
        )
        out.append(
            Entity.make(
                lang,
                "make_window",
                id=2000 + k,
                wall0_id=4 * k,
                position_x=x0 + 2.5,
                position_z=1.5,
                height=1.0,
                **common,
            )
        )
        for b in range(4):
            sx, sy, sz = rng.uniform(0.3, 1.2), rng.uniform(0.3, 1.2), rng.uniform(0.3, 1.5)
            out.append(
                Entity.make(
                    lang,
                    "make_bbox",
                    id=3000 + 4 * k + b,
                    **{"class": rng.choice(CLASSES)},
                    position_x=x0 + 0.6 + 0.8 * b,
                    position_y=y0 + rng.uniform(0.7, side - 0.7),
                    position_z=sz / 2,
                    angle_z=rng.uniform(-3.14, 3.14),
                    scale_x=sx,
                    scale_y=sy,
                    scale_z=sz,
                )
            )
        k += 1
    return out


def run_big(quick: bool) -> list[dict]:
    """One scene pair of 10^5 entities (both sides together; 10^4 with --quick) against the goal."""
    from sslang.metrics import evaluate, evaluate_scene

    lang = load_language()
    rng = random.Random(5)
    n = 5_300 if quick else 53_000
    gt = _building(lang, rng, n)
    pred = _perturb(gt, rng)
    t0 = time.perf_counter()
    s = evaluate([evaluate_scene(pred, gt)]).summary()
    t = time.perf_counter() - t0
    name = f"eval one scene pair of {len(gt) + len(pred):,} entities"
    return [
        {
            "benchmark": name,
            "metric": "wall time",
            "value": t,
            "unit": "s",
            "baseline": BIG_GOAL_S,
            "ratio": t / BIG_GOAL_S,
        },
        {
            "benchmark": name,
            "metric": "layout F1 @ 5 cm (sanity)",
            "value": s["layout"]["mean"]["f1"][4],
            "unit": "",
            "baseline": None,
            "ratio": None,
        },
    ]


def run(quick: bool) -> list[dict]:
    return _run_pairs(quick) + run_big(quick)


def _run_pairs(quick: bool) -> list[dict]:
    n = 100 if quick else 1000
    with tempfile.TemporaryDirectory() as tmp:
        pred, gt = _write(Path(tmp), n)
        lang = load_language()
        t0 = time.perf_counter()
        for p in sorted(gt.glob("*/ase_scene_language.txt")) + sorted(pred.glob("*/ase_scene_language.txt")):
            lang.read_file(p)
        t_read = time.perf_counter() - t0
        t0 = time.perf_counter()
        ev = evaluate_paths(pred, gt, lang)
        s = ev.summary()
        t_eval = time.perf_counter() - t0
    assert s["scenes"] == n
    return [
        {
            "benchmark": f"eval {n} scene pairs",
            "metric": "wall time",
            "value": t_eval,
            "unit": "s",
            "baseline": GOAL_S,
            "ratio": t_eval / GOAL_S,
        },
        {
            "benchmark": f"eval {n} scene pairs",
            "metric": "of which reading both sides",
            "value": t_read,
            "unit": "s",
            "baseline": t_eval,
            "ratio": t_read / t_eval,
        },
        {
            "benchmark": f"eval {n} scene pairs",
            "metric": "per scene pair",
            "value": 1000 * t_eval / n,
            "unit": "ms",
            "baseline": None,
            "ratio": None,
        },
        {
            "benchmark": f"eval {n} scene pairs",
            "metric": "layout avg F1 (sanity)",
            "value": s["layout"]["mean"]["avg_f1"],
            "unit": "",
            "baseline": None,
            "ratio": None,
        },
        {
            "benchmark": f"eval {n} scene pairs",
            "metric": "object mAP@0.25 (sanity)",
            "value": s["objects"]["ap"]["map"][0],
            "unit": "",
            "baseline": None,
            "ratio": None,
        },
    ]
