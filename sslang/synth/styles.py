"""Styles of synthetic scenes: named, documented sets of distributions for layouts, walks and scans.

A :class:`Style` bundles what ``sslang synth --style NAME`` draws from: the floor plans
(:class:`~sslang.synth.plan.PlanOptions`), the walk (:class:`~sslang.synth.walk.WalkOptions`),
the simulated scan (:class:`~sslang.synth.simulate.SimOptions`) and the conventions of the
target file (object boxes, open wall loops, wall order). Five are shipped:

- ``ase`` (the default): calibrated on real Aria Synthetic Environments scenes
  (figures in the README): 1-5 rooms skewed to 1-3, large rooms, one wall height
  U(2.8, 4.0), axis-aligned plans with rare exceptions, L and T rooms, partitions
  0.114-0.169 m, doors 1.0-1.95 m wide and about 1.98 m high, large windows; an
  occasional open wall loop and wall lines out of id order; no object boxes in the
  target (the furniture stays in the scan as clutter); closed exterior doors,
  window frames, per-pixel density and an ASE-like walk. 60 % of the doors and windows sit
  against an end of their wall (their edge 0.1-0.2 m from it), as 4 of real scene 0's 7 do,
  and a fifth of the windows sit high (sills 1.0-2.4 m; real ASE sills reach 2.40 m).
- ``ase-v1``: the ``ase`` style before both (every opening at least 0.2 m from a wall's end,
  anywhere along it; sills up to 1.0 m): the data of the shipped model's stages 12 to 19, which
  ``--style ase-v1`` makes again scene for scene.
- ``ase-v2``: the ``ase`` style before high sills: stage 20's data, likewise.
- ``room``: the ``ase`` style with one room per scene (4-10 walls, about 60 layout tokens):
  the first stage of a training curriculum, where a model learns to read walls off the cloud
  before it meets whole floors.
- ``apartment``: the generator before the ``ase`` style: grids of 1-10 small rooms,
  some diagonal walls, object boxes in the target, holes for openings, a loop walk.

Scene ``k`` of a dataset depends only on (seed, k, language, style).

>>> from sslang import load_language
>>> lang = load_language()
>>> s = get_style("ase")
>>> full = s.sample(lang, seed=1, index=0)
>>> target = s.target(full, seed=1, index=0)
>>> len(full.of("make_bbox")) > 0, len(target.of("make_bbox")), target == s.target(full, seed=1, index=0)
(True, 0, True)
>>> sorted(STYLES)
['apartment', 'ase', 'ase-v1', 'ase-v2', 'room']
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np

from ..errors import SslangError
from ..scene import Entity, Scene
from ..values import Ref
from .draft import SampleOptions, scene_rng
from .plan import APARTMENT_PLAN, PlanOptions
from .sampler import sample_scene
from .simulate import APARTMENT_SIM, SimOptions, simulate_points
from .walk import APARTMENT_WALK, WalkOptions, walkthrough

if TYPE_CHECKING:
    from ..ase import PointCloud
    from ..language import Language
    from ..trajectory import Trajectory

__all__ = ["DEFAULT_STYLE", "OBJECTS", "STYLES", "Made", "Style", "get_style", "make_scene"]

#: What the target file holds of the furniture: "none" (ASE layout ground truth) or "boxes" (make_bbox).
OBJECTS = ("none", "boxes")


@dataclass(frozen=True)
class Style:
    """A named set of distributions for scenes, walks, scans and target conventions."""

    name: str
    description: str
    plan: PlanOptions = field(default_factory=PlanOptions)
    walk: WalkOptions = field(default_factory=WalkOptions)
    sim: SimOptions = field(default_factory=SimOptions)
    objects: str = "none"  # see OBJECTS
    p_open_loop: float = 0.11  # a scene's target has one wall loop left open (one end 0.1-0.2 m short)
    p_shuffled_walls: float = 0.44  # a scene's target lists its walls out of id order

    def __post_init__(self) -> None:
        if self.objects not in OBJECTS:
            raise SslangError(f"objects must be one of {', '.join(OBJECTS)} (got {self.objects!r})")

    def sample(self, language: Language, seed: int, index: int, max_tokens: int = 2048) -> Scene:
        """Scene ``index`` of the dataset seeded ``seed``, with its furniture (what is scanned)."""
        return sample_scene(language, seed, index, SampleOptions(max_tokens=max_tokens, plan=self.plan))

    def target(self, scene: Scene, seed: int, index: int) -> Scene:
        """What the dataset's language file holds for ``scene``: the style's conventions applied
        (random stream 5 of the scene)."""
        rng = scene_rng(seed, index, 5)
        ents = list(scene.entities)
        if self.objects == "none":
            ents = _without_boxes(ents)
        if rng.random() < self.p_open_loop:
            ents = _open_one_loop(ents, rng, scene.language)
        if rng.random() < self.p_shuffled_walls:
            ents = _shuffle_walls(ents, rng)
        return Scene(ents, scene.language, filename=scene.filename)


def _without_boxes(ents: list[Entity]) -> list[Entity]:
    """No make_bbox, nor anything that refers to one."""
    out = []
    for e in ents:
        if e.command == "make_bbox":
            continue
        refs = [
            v
            for p, v in zip(e.decl.params, e.values, strict=True)
            if isinstance(p.type, Ref) and p.type.command == "make_bbox" and v != getattr(p.type, "none", None)
        ]
        if not refs:
            out.append(e)
    return out


def _open_one_loop(ents: list[Entity], rng: np.random.Generator, language: Language) -> list[Entity]:
    """One outside wall without openings ends 0.1-0.2 m short of its corner (as 1 of 9 ASE scenes)."""
    hosts = set()
    for e in ents:
        for key in ("wall0_id", "wall1_id"):
            if e.get(key) is not None:
                hosts.add(int(e[key]))  # type: ignore[call-overload]
    cands = [k for k, e in enumerate(ents) if e.command == "make_wall" and int(e.id) not in hosts]  # type: ignore[arg-type]
    cands = [k for k in cands if np.hypot(ents[k]["b_x"] - ents[k]["a_x"], ents[k]["b_y"] - ents[k]["a_y"]) > 1.0]
    if not cands:
        return ents
    k = cands[int(rng.integers(len(cands)))]
    w = ents[k]
    a = np.array([w["a_x"], w["a_y"]], dtype=float)
    b = np.array([w["b_x"], w["b_y"]], dtype=float)
    short = float(rng.uniform(0.1, 0.2))
    nb = b - (b - a) / np.hypot(*(b - a)) * short
    values = dict(zip([p.key for p in w.decl.params], w.values, strict=True))
    values.update(b_x=round(float(nb[0]), 6) + 0.0, b_y=round(float(nb[1]), 6) + 0.0)
    out = list(ents)
    out[k] = Entity.make(language, w.command, **values)
    return out


def _shuffle_walls(ents: list[Entity], rng: np.random.Generator) -> list[Entity]:
    """The walls' lines in another order (their ids unchanged), as 4 of 9 ASE files have them."""
    idx = [k for k, e in enumerate(ents) if e.command == "make_wall"]
    order = [idx[int(i)] for i in rng.permutation(len(idx))]
    out = list(ents)
    for k, src in zip(idx, order, strict=True):
        out[k] = ents[src]
    return out


STYLES: dict[str, Style] = {
    "ase": Style("ase", "calibrated on real ASE scenes: few large rooms, closed exterior doors, ASE-like walk"),
    "ase-v1": Style(
        "ase-v1",
        "the ase style before openings were placed against wall ends (2026-12-23): stages 12-19's data",
        plan=replace(PlanOptions(), p_at_end=0.0, p_high_sill=0.0),
    ),
    "ase-v2": Style(
        "ase-v2",
        "the ase style before high window sills (2026-12-23): stage 20's data",
        plan=replace(PlanOptions(), p_high_sill=0.0),
    ),
    "room": Style(
        "room",
        "the ase style with one room per scene: a first curriculum stage for training",
        plan=replace(PlanOptions(), min_rooms=1, max_rooms=1, room_weights=None),
    ),
    "apartment": Style(
        "apartment",
        "grids of 1-10 small rooms with object boxes, open holes for openings, a loop walk",
        plan=APARTMENT_PLAN,
        walk=APARTMENT_WALK,
        sim=APARTMENT_SIM,
        objects="boxes",
        p_open_loop=0.0,
        p_shuffled_walls=0.0,
    ),
}
DEFAULT_STYLE = "ase"


def get_style(name: str, *, objects: str | None = None) -> Style:
    """The style called ``name``, its ``objects`` convention replaced if given (SslangError if unknown).

    >>> get_style("apartment").objects, get_style("ase", objects="boxes").objects
    ('boxes', 'boxes')
    """
    try:
        style = STYLES[name]
    except KeyError:
        raise SslangError(f"unknown style {name!r}; styles: {', '.join(sorted(STYLES))}") from None
    if objects is not None and objects != style.objects:
        style = replace(style, objects=objects)
    return style


@dataclass
class Made:
    """One scene of a style: the target file's scene, the scanned scene, the walk and the cloud."""

    target: Scene
    scanned: Scene
    trajectory: Trajectory
    cloud: PointCloud | None


def make_scene(
    style: Style,
    language: Language,
    seed: int,
    index: int,
    *,
    points: bool = True,
    timings: dict[str, float] | None = None,
) -> Made:
    """Scene ``index`` of the dataset seeded ``seed`` in ``style``: sampled (stream 0, 1, 4), walked
    (stream 2), scanned (stream 3) with its furniture, and its target file's conventions (stream 5).

    >>> from sslang import load_language
    >>> m = make_scene(get_style("ase"), load_language(), 2, 0, points=False)
    >>> m.cloud is None, len(m.trajectory) >= 300, len(m.target.of("make_bbox"))
    (True, True, 0)
    """
    clock = time.perf_counter()
    full = style.sample(language, seed, index)
    traj = walkthrough(full, scene_rng(seed, index, 2), style.walk)
    target = style.target(full, seed, index)
    if timings is not None:
        timings["sampling"] = timings.get("sampling", 0.0) + time.perf_counter() - clock
    cloud = simulate_points(full, traj, scene_rng(seed, index, 3), style.sim, timings=timings) if points else None
    return Made(target, full, traj, cloud)
