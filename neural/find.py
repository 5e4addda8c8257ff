"""The finder: openings the decoder missed, searched for along the walls it wrote.

Why: on held-out scenes, a third of the true doors and windows have no decoded opening within 2 m,
even where the scan covers them with hundreds of points, and a fifth of the decoded ones are 2 m
from any true one (``neural/shipped/HISTORY.md``, "Why openings are missed"). The decoder counts
openings better than it places them. The refiner's reading of the tokens around a point
(:class:`~neural.refine.Refiner`) tells a window's width to 16 cm: asked at points along a wall,
it can tell whether an opening is there.

So, for each command the refiner knows whose frame is its host wall (a door's or a window's
``wall0_id``: :func:`findables`, from the declarations alone), the refiner gets a second query and
head per command, the finder's (``[model] finder = true``). Along each wall, at anchors every
:data:`SPACING` at :data:`HEIGHT` above its base, it gives the probability that an opening of that
command is centred within :data:`RADIUS` along the wall, and where its centre is. Training draws
anchors along the true walls (near each true opening, between openings, anywhere), with the walls'
own error (:func:`find_examples`). After decoding, :func:`find_scenes` drops each decoded opening
the finder does not see along its wall (its probability within :data:`RADIUS` of it below
:data:`DROP`; one whose centre lies beyond its wall's ends is on no wall, and goes too), and
adds an opening at each peak above :data:`THRESHOLD` that no opening stands near; the refiner
then writes its sizes and polishes its centre, as for every opening. An added opening's
``# logp=`` is the log of its probability.

>>> from sslang import load_language
>>> [(r.command, r.host) for r in findables(load_language())]
[('make_door', ('wall0_id', 'make_wall')), ('make_window', ('wall0_id', 'make_wall'))]
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch

from sslang.language import Language
from sslang.scene import Entity, Scene
from sslang.values import Ident, Real, Ref

from .refine import Refinable, RefineExamples, Refiner, refinables, refine_scenes, rehost, segment

__all__ = [
    "ACROSS",
    "DROP",
    "GAP",
    "HEIGHT",
    "RADIUS",
    "SEPARATION",
    "SPACING",
    "THRESHOLD",
    "find_errors",
    "find_examples",
    "find_scenes",
    "findables",
    "finish_scenes",
]

#: Anchors stand this far (m) above their wall's base: about the middle of a door or a window.
HEIGHT = 1.2
#: An anchor is a positive example when an opening's centre is within this distance (m) along the wall.
RADIUS = 0.15
#: Training anchors between RADIUS and GAP (m) of an opening are left out: neither clearly there nor not.
GAP = 0.3
#: An opening belongs to a wall when its centre is within this distance (m) of the wall's line.
ACROSS = 0.3
#: Spacing (m) of the anchors along a decoded wall (10 cm found as much on the tuning set, at
#: twice the cost).
SPACING = 0.2
#: Two found openings (or a found one and a decoded one) closer than this (m) are the same one.
SEPARATION = 0.5
#: A peak of the finder's probability above this adds an opening (chosen on a tuning set,
#: ``sslang synth --scenes 150 --seed 21``: door and window F1@20 cm flat from 0.8 to 0.95).
THRESHOLD = 0.9
#: A decoded opening whose support (the finder's probability along its wall near it) is below
#: this goes; 0: none goes (chosen likewise: flat from 0.3 to 0.7).
DROP = 0.5
#: Standard deviation (m) of a training anchor's offset across the wall and up: a decoded wall's error.
_WALL_JITTER = (0.04, 0.05)
#: A training wall gets one anchor anywhere along it per this many metres.
_ANYWHERE = 0.5


def findables(language: Language) -> tuple[Refinable, ...]:
    """The refinable commands the finder searches for along their host walls: those whose frame is
    a reference to a two-point command, and whose every other parameter can be written from what the
    finder knows (the id, the point, sizes, the host, references that may be "none", defaults)."""
    cached = language._cache.get("findables")
    if cached is not None:
        return cached
    out = []
    for r in refinables(language):
        if r.host is None:
            continue
        known = {*r.points[0], *r.sizes, r.host[0]}
        decl = language.commands[r.command]
        if all(
            p.key in known
            or isinstance(p.type, Ident)
            or p.optional
            or (isinstance(p.type, Ref) and p.type.none is not None)
            for p in decl.params
        ):
            out.append(r)
    result = tuple(out)
    language._cache["findables"] = result
    return result


def _walls(scene: Scene, host: str, base: np.ndarray) -> list[tuple[int, np.ndarray, np.ndarray]]:
    """(entity index, first point, second point) of every entity of ``host``, in the model's frame."""
    out = []
    for k, e in enumerate(scene):
        if e.command == host:
            a, b = segment(e)
            out.append((k, a - base, b - base))
    return out


def find_examples(
    scene: Scene,
    language: Language,
    origin: Sequence[float] = (0.0, 0.0, 0.0),
    rng: np.random.Generator | None = None,
    commands: Sequence[str] | None = None,
    limit: int = 64,
) -> RefineExamples:
    """Anchors along the host walls of ``scene``, for every findable command (or ``commands``).

    With ``rng`` (training): per wall, one anchor anywhere per half metre, and two near each of its
    openings (within :data:`RADIUS` along: positive) and two beside it (beyond :data:`GAP`), each off
    the wall by a decoded wall's error, ``limit`` of them at most (at most half positive);
    ``target`` = (presence, the centre's offset along and up),
    the offsets ``valid`` where present. Without (inference), one anchor every :data:`SPACING` and
    zero targets. ``uses[j]`` = ((wall entity index, 0),).

    >>> from sslang import load_language
    >>> lang = load_language()
    >>> s = lang.read("make_wall, id=0, a_x=0.0, a_y=0.0, a_z=0.0, b_x=0.0, b_y=1.0, b_z=0.0, height=2.5, "
    ...               "thickness=0.0\\nmake_door, id=1000, wall0_id=0, wall1_id=-1, position_x=0.0, "
    ...               "position_y=0.5, position_z=1.0, width=0.9, height=2.0")
    >>> ex = find_examples(s, lang, commands=["make_door"])
    >>> len(ex), [round(x, 3) for x in ex.anchor[0].tolist()], round(float(ex.angle[0]), 4), ex.uses[0]
    (5, [0.0, 0.1, 1.2], 1.5708, ((0, 0),))
    >>> ex = find_examples(s, lang, rng=np.random.default_rng(0), commands=["make_door"])
    >>> sorted(set(ex.target[:, 0].tolist()))
    [0.0, 1.0]
    """
    table = refinables(language)
    index = {r.command: i for i, r in enumerate(table)}
    base = np.asarray(origin, dtype=np.float64)
    want = [r for r in findables(language) if commands is None or r.command in commands]
    cmd, anchor, angle, target, valid, uses = [], [], [], [], [], []
    for r in want:
        centres = np.array([r.point(e) for e in scene if e.command == r.command]).reshape(-1, 3) - base
        for k, a, b in _walls(scene, r.host[1], base):
            d = b[:2] - a[:2]
            length = float(np.hypot(*d))
            if length < 2 * SPACING:
                continue
            u = d / length
            n = np.array([-u[1], u[0]])
            rel = centres[:, :2] - a[:2]
            along, across = rel @ u, np.abs(rel @ n)
            mine = (across <= ACROSS) & (along >= -RADIUS) & (along <= length + RADIUS)
            on, z_of = along[mine], centres[mine, 2]
            bottom = min(a[2], b[2]) + HEIGHT
            if rng is None:
                ts = np.arange(SPACING / 2, length, SPACING)
            else:
                near = on[:, None] + rng.uniform(-RADIUS, RADIUS, (len(on), 2))
                side = on[:, None] + rng.choice([-1.0, 1.0], (len(on), 2)) * rng.uniform(GAP, 1.0, (len(on), 2))
                anywhere = rng.uniform(0.0, length, math.ceil(length / _ANYWHERE))
                ts = np.concatenate([near.ravel(), side.ravel(), anywhere])
                ts = ts[(ts >= 0.0) & (ts <= length)]
            for t in ts:
                dist = np.abs(on - t)
                j = int(dist.argmin()) if len(on) else -1
                present = j >= 0 and dist[j] <= RADIUS
                if rng is not None and not present and j >= 0 and dist[j] < GAP:
                    continue  # neither clearly there nor clearly not
                off = np.zeros(2) if rng is None else rng.normal(0.0, 1.0, 2) * np.asarray(_WALL_JITTER)
                p = np.array([*(a[:2] + u * t + n * off[0]), bottom + off[1]])
                cmd.append(index[r.command])
                anchor.append(p)
                angle.append(math.atan2(u[1], u[0]))
                if present and rng is not None:
                    target.append((1.0, float(on[j] - t), float(z_of[j] - p[2])))
                    valid.append((True, True, True))
                else:
                    target.append((0.0, 0.0, 0.0))
                    valid.append((True, False, False))
                uses.append(((k, 0),))
    if rng is not None and len(cmd) > limit:
        # A fixed budget per scene, half of it (at most) positive: a large scene's walls would
        # otherwise fill the batch with easy negatives.
        pos = [j for j, t in enumerate(target) if t[0] > 0.5]
        neg = [j for j, t in enumerate(target) if t[0] <= 0.5]
        take_pos = rng.permutation(pos)[: limit // 2].tolist()
        take = sorted(take_pos + rng.permutation(neg)[: limit - len(take_pos)].tolist())
        cmd, anchor, angle = [cmd[j] for j in take], [anchor[j] for j in take], [angle[j] for j in take]
        target, valid, uses = [target[j] for j in take], [valid[j] for j in take], [uses[j] for j in take]
    return RefineExamples.from_lists(cmd, anchor, angle, target, valid, uses, 3)


def _peaks(prob: np.ndarray, threshold: float) -> list[int]:
    """Indices of the local maxima of ``prob`` (anchors in order along one wall) at or above ``threshold``."""
    out = []
    for i, p in enumerate(prob):
        if p >= threshold and (i == 0 or p >= prob[i - 1]) and (i == len(prob) - 1 or p > prob[i + 1]):
            out.append(i)
    return out


def _new_entity(language: Language, r: Refinable, scene: list[Entity], wall: Entity, centre: np.ndarray) -> Entity:
    """An entity of ``r.command`` on ``wall`` at ``centre`` (world): the next free id, sizes as the
    scene's others of its command have them (median; else 1 m, in range), every
    other parameter its default or "none". The refiner then writes its sizes."""
    decl = language.commands[r.command]
    same = [e for e in scene if e.command == r.command]
    values: dict[str, object] = {}
    for p in decl.params:
        t = p.type
        if isinstance(t, Ident):
            values[p.key] = max([int(e[p.key]) for e in same], default=t.first - 1) + 1
        elif p.key in r.points[0]:
            values[p.key] = float(centre[r.points[0].index(p.key)])
        elif p.key in r.sizes:
            typical = float(np.median([float(e[p.key]) for e in same])) if same else 1.0
            values[p.key] = float(min(max(typical, t.min), t.max)) if isinstance(t, Real) else typical
        elif p.key == r.host[0]:
            values[p.key] = wall.id
        elif isinstance(t, Ref) and t.none is not None and not p.optional:
            values[p.key] = t.none
    return Entity.make(language, r.command, **values)


@torch.no_grad()
def find_scenes(
    refiner: Refiner,
    scenes: Sequence[Scene],
    logprobs: Sequence[np.ndarray],
    language: Language,
    memory: torch.Tensor,
    mask: torch.Tensor,
    centres: torch.Tensor,
    origins: Sequence[Sequence[float]],
    keep: Sequence[int] | None = None,
    threshold: float = THRESHOLD,
    drop: float = DROP,
) -> tuple[list[Scene], list[np.ndarray]]:
    """Decoded ``scenes`` with the openings the finder sees and the decoder did not write (each
    added where the decoder would have written it: after the last entity of its command or of one
    before it in the language's order; with ``log(probability)`` in its scene's ``logprobs`` at the
    same place). Only commands whose finder and refiner heads both trained are searched for; an
    opening is added at a peak along a wall at or above ``threshold`` with no opening (decoded,
    given, or found) of a findable command within :data:`SEPARATION`. With ``drop`` > 0, a decoded
    opening goes where the finder's probability along its wall within :data:`RADIUS` of it stays
    below ``drop`` (or where it stands more than :data:`ACROSS` off its wall, or its centre beyond
    the wall's ends), and of two decoded
    openings of a command within :data:`SEPARATION`, the one with the lower probability goes. The
    first ``keep[i]`` entities of scene ``i`` (a given prefix) stay, first."""
    table = refinables(language)
    want = [r.command for r in findables(language) if refiner.is_found(r.command) and refiner.is_trained(r.command)]
    if not want:
        return list(scenes), list(logprobs)
    parts = [find_examples(s, language, origins[i], commands=want) for i, s in enumerate(scenes)]
    batch = RefineExamples.concat(parts).to(memory.device)
    pred = refiner.find(memory, mask, centres, batch).cpu().double().numpy()
    found_cmds = {r.command for r in findables(language)}
    index = {r.command: i for i, r in enumerate(table)}
    out_scenes, out_lps, start = [], [], 0
    for i, (scene, ex) in enumerate(zip(scenes, parts, strict=True)):
        p = pred[start : start + len(ex)]
        start += len(ex)
        walls = list(scene)
        base = np.asarray(origins[i], dtype=np.float64)
        first = 0 if keep is None else int(keep[i])
        # Per (command, wall): the anchors (world, plan), the wall's direction, the probabilities.
        groups: dict[tuple[int, int], list[int]] = {}
        for j in range(len(ex)):
            groups.setdefault((int(ex.command[j]), ex.uses[j][0][0]), []).append(j)
        along_walls: dict[tuple[int, int], tuple[np.ndarray, np.ndarray, np.ndarray, list[int]]] = {}
        for key, rows in groups.items():
            theta = float(ex.angle[rows[0]])
            xy = ex.anchor[rows, :2].double().numpy() + base[:2]
            along_walls[key] = (xy, np.array([math.cos(theta), math.sin(theta)]), _sigmoid(p[rows, 0]), rows)
        entities, lps = list(walls), list(np.asarray(logprobs[i], dtype=np.float64))
        if drop > 0:
            # Decoded openings the finder does not see go, and so do repeats: of two of a command
            # within SEPARATION, the one the finder sees less.
            support = {
                k: _support(e, table[index[e.command]], walls, along_walls, index)
                for k, e in enumerate(walls)
                if k >= first and e.command in want
            }
            kept: list[int] = []
            for k in sorted(range(len(walls)), key=lambda k: -support.get(k, 2.0)):
                if k not in support:
                    kept.append(k)
                    continue
                e = walls[k]
                c = table[index[e.command]].point(e)
                if support[k] < drop or any(
                    walls[j].command == e.command
                    and np.linalg.norm(table[index[e.command]].point(walls[j])[:2] - c[:2]) < SEPARATION
                    for j in kept
                ):
                    continue
                kept.append(k)
            kept.sort()
            entities, lps = [walls[k] for k in kept], [lps[k] for k in kept]
        taken = [table[index[e.command]].point(e) for e in entities if e.command in found_cmds]
        candidates = []
        for key, (_, u, prob, rows) in along_walls.items():
            for q in _peaks(prob, threshold):
                j = rows[q]
                along, up = p[j, 1], p[j, 2]
                centre = ex.anchor[j].double().numpy() + base + np.array([u[0] * along, u[1] * along, up])
                candidates.append((float(prob[q]), key, centre))
        for prob, (c, wall_k), centre in sorted(candidates, key=lambda x: -x[0]):
            if not np.isfinite(centre).all() or any(np.linalg.norm(centre[:2] - t[:2]) < SEPARATION for t in taken):
                continue
            r = table[c]
            e = _new_entity(language, r, entities, walls[wall_k], centre)
            # After the last entity of its command or of one before it in the language's order (where
            # the decoder would have written it), and after a given prefix.
            rank = language.order.index(r.command)
            at = max((k + 1 for k, x in enumerate(entities) if language.order.index(x.command) <= rank), default=0)
            at = max(at, first)
            entities.insert(at, e)
            lps.insert(at, math.log(max(prob, 1e-12)))
            taken.append(centre)
        out_scenes.append(scene.replace(entities))
        out_lps.append(np.asarray(lps, dtype=np.float64))
    return out_scenes, out_lps


def finish_scenes(
    refiner: Refiner,
    scenes: Sequence[Scene],
    logprobs: Sequence[np.ndarray],
    language: Language,
    memory: torch.Tensor,
    mask: torch.Tensor,
    centres: torch.Tensor,
    origins: Sequence[Sequence[float]],
    keep: Sequence[int] | None = None,
    find: bool = True,
    voxels: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> tuple[list[Scene], list[np.ndarray]]:
    """What follows decoding, in order: each opening attached to its nearest wall (:func:`rehost`),
    the finder (:func:`find_scenes`; ``find`` False skips it) and the refiner (:func:`refine_scenes`).
    ``sslang predict`` and training's validation both run this; the first ``keep[i]`` entities of
    scene ``i`` stay as given; ``voxels`` (``model.voxel_positions``) for the refiner's view."""
    keep = [0] * len(scenes) if keep is None else list(keep)
    scenes = [rehost(s, language, k) for s, k in zip(scenes, keep, strict=True)]
    logprobs = list(logprobs)
    if find:
        scenes, logprobs = find_scenes(refiner, scenes, logprobs, language, memory, mask, centres, origins, keep)
    return refine_scenes(refiner, scenes, language, memory, mask, centres, origins, keep, voxels), logprobs


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-x))


def _support(e: Entity, r: Refinable, walls: list[Entity], along_walls: dict, index: dict[str, int]) -> float:
    """The finder's highest probability for ``e``'s command along its host wall, within RADIUS of
    it; 1 where it cannot say (no such wall, or too short to search)."""
    host = next((k for k, w in enumerate(walls) if w.command == r.host[1] and w.id == e[r.host[0]]), None)
    found = along_walls.get((index[e.command], host))
    if found is None:
        return 1.0
    xy, u, prob, _ = found
    c = r.point(e)[:2]
    off = c - xy[0]
    if abs(off[0] * u[1] - off[1] * u[0]) > ACROSS:
        return 0.0  # not on its wall (nor on any: it names the nearest one): the finder sees none there
    a, b = segment(walls[host])
    length = float(np.linalg.norm(b[:2] - a[:2]))
    along = float((c - a[:2]) @ (b[:2] - a[:2])) / max(length, 1e-12)
    if along < 0.0 or along > length:
        return 0.0  # beyond its wall's ends, and so on no wall (it names the nearest): nothing to cut
    near = np.abs((xy - c) @ u) <= RADIUS
    return float(prob[near].max()) if near.any() else 1.0


def find_errors(pred: torch.Tensor, ex: RefineExamples, table: Sequence[Refinable]) -> dict[str, dict[str, float]]:
    """Per command: the finder's precision and recall at probability 0.5 on anchors ``ex`` (the share
    of them that are positive beside), and the median error (m) of the centre along the wall and up
    where an opening is, beside that of the anchor itself.

    >>> from sslang import load_language
    >>> lang = load_language()
    >>> s = lang.read("make_wall, id=0, a_x=0.0, a_y=0.0, a_z=0.0, b_x=4.0, b_y=0.0, b_z=0.0, height=2.5, "
    ...               "thickness=0.0\\nmake_door, id=1000, wall0_id=0, wall1_id=-1, position_x=1.0, "
    ...               "position_y=0.0, position_z=1.0, width=0.9, height=2.0")
    >>> ex = find_examples(s, lang, rng=np.random.default_rng(0), commands=["make_door"])
    >>> perfect = torch.cat([ex.target[:, :1] * 20 - 10, ex.target[:, 1:]], 1)
    >>> e = find_errors(perfect, ex, refinables(lang))["make_door"]
    >>> e["precision"], e["recall"], e["along"]
    (1.0, 1.0, 0.0)
    """
    out: dict[str, dict[str, float]] = {}
    for i, r in enumerate(table):
        rows = ex.command == i
        if not rows.any():
            continue
        t, p = ex.target[rows], pred[rows]
        truth, said = t[:, 0] > 0.5, p[:, 0] > 0.0
        hit = int((truth & said).sum())
        pos = truth.nonzero().flatten()
        out[r.command] = {
            "precision": round(hit / max(1, int(said.sum())), 6),
            "recall": round(hit / max(1, int(truth.sum())), 6),
            "positive": round(float(truth.float().mean()), 6),
            "along": round(float((p[pos, 1] - t[pos, 1]).abs().median()), 6) if len(pos) else float("nan"),
            "along_anchor": round(float(t[pos, 1].abs().median()), 6) if len(pos) else float("nan"),
            "up": round(float((p[pos, 2] - t[pos, 2]).abs().median()), 6) if len(pos) else float("nan"),
            "up_anchor": round(float(t[pos, 2].abs().median()), 6) if len(pos) else float("nan"),
            "anchors": int(rows.sum()),
        }
    return out
