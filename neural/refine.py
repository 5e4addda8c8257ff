"""The refiner: each opening's and object's centre and sizes, and each wall endpoint, read again
from the encoder tokens around them after the decoder has written them.

Why: the decoder places openings well but writes typical sizes (a door's width is off by what
writing the median would be; ``neural/shipped/HISTORY.md``, "Why openings lagged"), while a probe
on the same encoder tokens reads a window's width four times better. The refiner is that probe,
made part of the model: for a point the decoder wrote, it takes the ``neighbours`` encoder tokens
nearest it, each with its features and its position in the entity's frame, pools them with
attention, and regresses a correction of the point (in the frame: along, across, up) and every size.

Which commands it refines, and in which frame, follows from the declarations alone
(:func:`refinables`), so a user's command gets it without code:

- a command with exactly one point (``coord{axis}`` parameters sharing a prefix, x, y and z:
  ``position_x, position_y, position_z``) and at least one size (a ``real`` in metres that is not a
  coordinate: ``width``, ``scale_x``): its point and its sizes;
- a command with exactly two points (a segment: a wall's ``a`` and ``b``): each distinct endpoint,
  once for every entity that ends there (walls that meet keep meeting), in the world's frame;
- its frame: the yaw of its ``angle`` parameter (a box's ``angle_z``), else the plan direction of
  the entity its first reference names, when that command has two points (a door's wall: from its
  ``a`` to its ``b`` corner), else the world's axes (also for sizes along the world's axes,
  ``size_x`` and ``size_y`` with no yaw).

A one-point command with a yaw of its own (a box's, a flight of stairs') also has its yaw read
again: a head per command reads the tokens around its point in the world's frame, and says in which
of :data:`TURN_BINS` bins (and where within it) its yaw lies, so that a decoder that writes a prior
yaw for a command it is learning (0° for every flight, whichever way it climbs) is turned to what
the scan shows.

A command with more points (a Bezier wall: its control points need not lie on the scan) is not
refined; nor is a one-point command with no size. With a view (``[model] view``, :mod:`neural.view`),
a door or window (on its wall) and a wall's end (from above) are also read from a picture of the
scan's 5 cm voxels around them, by a head per command whose correction adds to the refiner's.

Training (``sslang train`` with ``[model] refiner = H``; ``refiner_only = true`` to train it alone
on a frozen model) draws each true point off by a random offset in its frame (about the decoder's
own error: :data:`JITTER`, :data:`CORNER_JITTER`), and a yaw's frame turned by a uniform draw,
and asks for the offset back and the true sizes (smooth L1, metres), and the true yaw (its bin's
cross-entropy and its residual's smooth L1). A head that never saw an example is never applied
(:meth:`Refiner.is_trained`).

>>> from sslang import load_language
>>> for r in refinables(load_language()):
...     print(r.command, r.points[0], r.sizes, r.yaw or r.host or "world")
make_wall ('a_x', 'a_y', 'a_z') () world
make_door ('position_x', 'position_y', 'position_z') ('width', 'height') ('wall0_id', 'make_wall')
make_window ('position_x', 'position_y', 'position_z') ('width', 'height') ('wall0_id', 'make_wall')
make_bbox ('position_x', 'position_y', 'position_z') ('scale_x', 'scale_y', 'scale_z') angle_z
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from sslang.language import Language
from sslang.scene import Entity, Scene
from sslang.transform import YAW_TYPE, command_transform
from sslang.values import Real, Ref

from .view import ELEVATION, PLAN, Picture, WallView, rasterise

#: The view's networks (``neural.view``), by attribute name, and the picture each reads.
_VIEWS = {"view": ELEVATION, "plan": PLAN}

__all__ = [
    "CORNER_JITTER",
    "JITTER",
    "PARTNER",
    "TURN_BINS",
    "Refinable",
    "RefineExamples",
    "Refiner",
    "answers",
    "examples_from_scene",
    "refinables",
    "refine_errors",
    "refine_scene",
    "refine_scenes",
    "rehost",
]

#: Standard deviation (m) of the training draws of an entity's point, along / across / up its frame:
#: about the free-running decoder's error on held-out windows (median 0.12 m in 3D).
JITTER = (0.12, 0.04, 0.08)
#: The same for a segment's endpoints (x, y, z): about the decoder's error at wall corners.
CORNER_JITTER = (0.05, 0.05, 0.03)
#: An opening's second host (a door's ``wall1_id``: the other side of a partition) lies within this
#: (m) of it in plan, or it names none (synthetic ground truth: 0.084 m at most, 249 openings).
PARTNER = 0.3
#: Bins of the refiner's yaw turn (30° each, centred on multiples of 30°: quarter turns at their
#: centres), read as a bin and a residual within it, as detectors read a box's heading (VoteNet's 12).
TURN_BINS = 12
#: Axes a point's keys end with.
_AXES = ("x", "y", "z")


@dataclass(frozen=True)
class Refinable:
    """One command the refiner corrects: its points' keys, its sizes, and where its frame comes from.

    With one point, the point and the sizes are refined in the entity's frame; with two (a segment:
    a wall), each endpoint is refined where it lies, once for all the entities that share it (walls
    that meet keep meeting), in the world's frame, and no size is."""

    command: str
    points: tuple[tuple[str, str, str], ...]
    sizes: tuple[str, ...]
    yaw: str | None = None
    host: tuple[str, str] | None = None  # (reference key, referenced command with two points)

    @property
    def segment(self) -> bool:
        """Two points: its examples are its endpoints, not its entities."""
        return len(self.points) == 2

    def point(self, entity: Entity) -> np.ndarray:
        """The entity's (first) point, x, y and z."""
        return np.array([float(entity[key]) for key in self.points[0]])

    @property
    def outputs(self) -> tuple[str, ...]:
        """What the refiner writes for it: the point's correction in the frame, then each size."""
        if self.segment:
            return ("x", "y", "z")
        return ("along", "across", "up", *self.sizes, *(("yaw",) if self.turns else ()))

    @property
    def turns(self) -> bool:
        """One point and a yaw of its own: the refiner also reads which way it faces (a flight of
        stairs: which end is the top), as a turn of the written yaw (:data:`TURN_BINS`)."""
        return self.yaw is not None and not self.segment


def _points(decl) -> dict[str, dict[str, str]]:
    """A command's ``coord{axis}`` parameters grouped by prefix: {prefix: {axis: key}}."""
    groups: dict[str, dict[str, str]] = {}
    for p in decl.params:
        t = p.type
        if isinstance(t, Real) and t.axis in _AXES and p.key.endswith(t.axis):
            groups.setdefault(p.key[: -len(t.axis)], {})[t.axis] = p.key
    return groups


def segment(entity: Entity) -> tuple[np.ndarray, np.ndarray]:
    """The first two points (x, y, z) of a command with two or more: a wall's ``a`` and ``b``."""
    (a, b) = list(_points(entity.decl).values())[:2]
    return (np.array([float(entity[a[x]]) for x in _AXES]), np.array([float(entity[b[x]]) for x in _AXES]))


def refinables(language: Language) -> tuple[Refinable, ...]:
    """The commands of ``language`` the refiner corrects, in the language's order (computed once)."""
    cached = language._cache.get("refinables")
    if cached is not None:
        return cached
    out = []
    for name in language.order:
        decl = language.commands[name]
        groups = list(_points(decl).values())
        if not groups or any(set(g) != set(_AXES) for g in groups):
            continue  # no point, or a coordinate without its x, y and z
        points = tuple((g["x"], g["y"], g["z"]) for g in groups)
        if len(points) == 2:  # a segment (a wall): its endpoints
            out.append(Refinable(name, points, ()))
            continue
        if len(points) != 1:  # control points (a Bezier wall's) need not lie on what the scan sees
            continue
        sizes = tuple(
            p.key
            for p in decl.params
            if isinstance(p.type, Real) and not p.type.axis and p.type.unit == "m" and p.type.min >= 0.0
        )
        if not sizes:
            continue
        yaw = next((p.key for p in decl.params if p.type.name == YAW_TYPE and not p.key.endswith(("_x", "_y"))), None)
        host = None
        # Sizes along the world's axes (size_x, size_y with no yaw: quarter turns swap them) are
        # read in the world's frame, whatever the entity is attached to.
        if yaw is None and not command_transform(decl).swaps:
            for p in decl.params:
                if isinstance(p.type, Ref) and p.type.command in language.commands:
                    if len(_points(language.commands[p.type.command])) >= 2:
                        host = (p.key, p.type.command)
                    break
        out.append(Refinable(name, points, sizes, yaw, host))
    result = tuple(out)
    language._cache["refinables"] = result
    return result


def _frame_angle(r: Refinable, entity: Entity, scene: Scene) -> float:
    """The yaw of the entity's frame: its own yaw, its host's direction, or 0."""
    if r.yaw is not None:
        return float(entity[r.yaw])
    if r.host is not None:
        host = scene.find(r.host[1], int(entity[r.host[0]]))
        if host is not None:
            a, b = segment(host)
            dx, dy = b[0] - a[0], b[1] - a[1]
            if dx * dx + dy * dy > 1e-12:
                return math.atan2(dy, dx)
    return 0.0


@dataclass
class RefineExamples:
    """What to refine, as arrays: which scene of the batch, which refinable command, the point
    (the model's frame: metres from the cloud's minimum corner), the frame's yaw, and the targets
    (the point's correction in the frame, then the sizes; ``valid`` marks the real ones). ``uses``:
    for each example, the (entity index, point index) pairs its correction moves: one for an
    opening or a box, every wall that ends there for a wall endpoint."""

    scene: torch.Tensor  # [E] int64
    command: torch.Tensor  # [E] int64, index into refinables()
    anchor: torch.Tensor  # [E, 3]
    angle: torch.Tensor  # [E]
    target: torch.Tensor  # [E, 3 + S]
    valid: torch.Tensor  # [E, 3 + S] bool
    uses: list[tuple[tuple[int, int], ...]]

    def __len__(self) -> int:
        return len(self.command)

    @staticmethod
    def concat(parts: Sequence[RefineExamples]) -> RefineExamples:
        """One batch's examples; part ``i``'s examples get scene index ``i``."""
        cat = torch.cat
        return RefineExamples(
            cat([torch.full((len(p),), i, dtype=torch.int64) for i, p in enumerate(parts)]),
            cat([p.command for p in parts]),
            cat([p.anchor for p in parts]),
            cat([p.angle for p in parts]),
            cat([p.target for p in parts]),
            cat([p.valid for p in parts]),
            [u for p in parts for u in p.uses],
        )

    @staticmethod
    def from_lists(cmd, anchor, angle, target, valid, uses, width: int) -> RefineExamples:
        """One scene's examples (scene index 0) from per-example lists; ``target`` and ``valid``
        rows of ``width``."""
        n = len(cmd)
        return RefineExamples(
            torch.zeros(n, dtype=torch.int64),
            torch.tensor(cmd, dtype=torch.int64),
            torch.tensor(np.array(anchor).reshape(n, 3), dtype=torch.float32),
            torch.tensor(angle, dtype=torch.float32),
            torch.tensor(np.array(target).reshape(n, width), dtype=torch.float32),
            torch.tensor(np.array(valid).reshape(n, width), dtype=torch.bool),
            list(uses),
        )

    def _map(self, f, uses: list[tuple[tuple[int, int], ...]]) -> RefineExamples:
        """The same examples with ``f`` applied to every tensor, and ``uses``."""
        return RefineExamples(*(f(getattr(self, k)) for k in _TENSORS), uses)

    def to(self, device) -> RefineExamples:
        return self._map(lambda t: t.to(device), self.uses)

    def select(self, rows: Sequence[int]) -> RefineExamples:
        """The examples ``rows``, in that order."""
        rows = list(rows)
        return self._map(lambda t: t[rows], [self.uses[j] for j in rows])


#: RefineExamples' tensor fields, in order.
_TENSORS = ("scene", "command", "anchor", "angle", "target", "valid")


def _width(commands: Sequence[Refinable]) -> int:
    """The width of the refiner's corrections: 3 for the point, then the most sizes of any command."""
    return 3 + max((len(r.sizes) for r in commands), default=0)


def _turning(commands: Sequence[Refinable]) -> bool:
    """Whether any command's yaw is read (:attr:`Refinable.turns`): then the targets have one more
    column, the turn (rad) from the written yaw to the true one."""
    return any(r.turns for r in commands)


def _wrap(angle):
    """An angle (rad; a float, an array or a tensor: ``%`` is the floored remainder in all three) in
    [-π, π)."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def examples_from_scene(
    scene: Scene,
    language: Language,
    origin: Sequence[float] = (0.0, 0.0, 0.0),
    rng: np.random.Generator | None = None,
    jitter: Sequence[float] = JITTER,
) -> RefineExamples:
    """Every refinable entity of ``scene`` (and every distinct endpoint of its walls). With ``rng``,
    each point is drawn off by a normal offset of ``jitter`` (m) in its frame (``CORNER_JITTER`` for
    an endpoint) and the target asks for it back (training); without, the points are as written and
    the targets are the written sizes (what the refiner is applied to). A command with a yaw of its
    own (:attr:`Refinable.turns`) has one more target, the turn from its frame to its true yaw: in
    training its frame is its yaw turned by a uniform draw (a decoder learning a new command writes
    any yaw; its sizes stay those along its true axes), else 0.

    >>> from sslang import load_language
    >>> lang = load_language()
    >>> s = lang.read("make_wall, id=0, a_x=0.0, a_y=0.0, a_z=0.0, b_x=0.0, b_y=4.0, b_z=0.0, height=2.5, "
    ...               "thickness=0.0\\nmake_door, id=1000, wall0_id=0, wall1_id=-1, position_x=0.0, "
    ...               "position_y=2.0, position_z=1.0, width=0.9, height=2.0")
    >>> ex = examples_from_scene(s, lang, origin=(-1.0, 0.0, 0.0))
    >>> ex.uses, ex.anchor.tolist()
    ([((0, 0),), ((0, 1),), ((1, 0),)], [[1.0, 0.0, 0.0], [1.0, 4.0, 0.0], [1.0, 2.0, 1.0]])
    >>> round(float(ex.angle[2]), 4), [round(float(x), 6) for x in ex.target[2, 3:5]]
    (1.5708, [0.9, 2.0])
    """
    table = refinables(language)
    index = {r.command: i for i, r in enumerate(table)}
    width = _width(table)
    columns = width + _turning(table)
    base = np.asarray(origin, dtype=np.float64)
    cmd, anchor, angle, target, valid, uses = [], [], [], [], [], []

    def add(i: int, point: np.ndarray, theta: float, sizes: Sequence[float], spread: Sequence[float], used) -> None:
        t = np.zeros(columns)
        v = np.zeros(columns, dtype=bool)
        v[: 3 + len(sizes)] = True
        t[3 : 3 + len(sizes)] = sizes
        if table[i].turns:
            v[width] = True
            if rng is not None:
                t[width] = rng.uniform(-math.pi, math.pi)
                theta = theta - t[width]
        p = point - base
        if rng is not None:
            off = rng.normal(0.0, 1.0, 3) * np.asarray(spread)
            c, s = math.cos(theta), math.sin(theta)
            p = p + np.array([c * off[0] - s * off[1], s * off[0] + c * off[1], off[2]])
            t[:3] = -off
        cmd.append(i)
        anchor.append(p)
        angle.append(theta)
        target.append(t)
        valid.append(v)
        uses.append(tuple(used))

    corners: dict[tuple[int, tuple[float, ...]], list[tuple[int, int]]] = {}
    for k, e in enumerate(scene):
        i = index.get(e.command)
        if i is None:
            continue
        r = table[i]
        if r.segment:  # gathered first: walls that meet share the endpoint's one example
            for j, keys in enumerate(r.points):
                corners.setdefault((i, tuple(float(e[key]) for key in keys)), []).append((k, j))
            continue
        point = r.point(e)
        add(i, point, _frame_angle(r, e, scene), [float(e[key]) for key in r.sizes], jitter, [(k, 0)])
    openings = len(cmd)
    for (i, point), used in corners.items():
        add(i, np.array(point), 0.0, (), CORNER_JITTER, used)
    order = list(range(openings, len(cmd))) + list(range(openings))  # endpoints first, as walls come first
    return RefineExamples.from_lists(cmd, anchor, angle, target, valid, uses, columns).select(order)


_BANDS = 6


def _offset_features(r: torch.Tensor, bands: int = _BANDS) -> torch.Tensor:
    """Offsets [..., 3] (m, in the frame) → themselves, their magnitudes, and sines and cosines at
    wavelengths from 0.25 m to 8 m: an MLP then resolves an edge within a token's 80 cm cell."""
    freqs = (2.0 * math.pi / 8.0) * (2.0 ** torch.arange(bands, device=r.device, dtype=r.dtype))
    x = r[..., None] * freqs  # [..., 3, bands]
    return torch.cat([r, r.abs(), torch.sin(x).flatten(-2), torch.cos(x).flatten(-2)], dim=-1)


class Refiner(nn.Module):
    """Corrections of refinable entities from the encoder tokens nearest each one.

    ``forward(memory, mask, positions, ex)``: memory [B, M, d], mask [B, M], token positions
    [B, M, 3] (m, the model's frame), examples → [E, 3 + S]: the point's correction in the frame
    and each size, in metres (S: the most sizes of any command; a command's unused columns are 0).
    Each command has its own query and output head, named by the command (``heads.make_door``), so
    a checkpoint loads into a language with more commands by name (:meth:`complete_state`). With
    ``find`` (command names), :meth:`find` reads anchors along walls with a query and head of its
    own per command (``finders.make_door``: see :mod:`neural.find`). With ``view`` (command → picture,
    :func:`neural.view.viewables`), ``forward`` given the batch's voxels also reads each served
    example's picture (``view_heads.make_door``, added to the head's output).

    >>> from sslang import load_language
    >>> lang = load_language()
    >>> r = Refiner(16, refinables(lang), hidden=32)
    >>> sorted(r.heads)
    ['make_bbox', 'make_door', 'make_wall', 'make_window']
    """

    def __init__(
        self,
        d_model: int,
        commands: Sequence[Refinable],
        hidden: int = 128,
        neighbours: int = 48,
        heads: int = 4,
        find: Sequence[str] = (),
        view: Mapping[str, Picture] | None = None,
    ):
        super().__init__()
        if hidden % heads:
            raise ValueError(f"refiner width {hidden} must be a multiple of its {heads} heads")
        self.names = [r.command for r in commands]
        self.neighbours, self.n_heads = neighbours, heads
        self.n_out = _width(commands)
        self.norm = nn.LayerNorm(d_model)
        offsets = 3 * 2 + 3 * 2 * _BANDS
        self.token = nn.Sequential(
            nn.Linear(d_model + offsets, hidden), nn.GELU(), nn.Linear(hidden, hidden), nn.GELU()
        )
        self.key = nn.Linear(hidden, hidden)
        self.queries = nn.ParameterDict({r.command: nn.Parameter(torch.randn(hidden) * 0.02) for r in commands})
        self.heads = nn.ModuleDict(
            {
                r.command: nn.Sequential(nn.Linear(3 * hidden, hidden), nn.GELU(), nn.Linear(hidden, 3 + len(r.sizes)))
                for r in commands
            }
        )
        # Which heads have trained (1) or not (0): a head that never saw an example (a command the
        # training data lacks, or one added by loading into a wider language) is never applied.
        # Buffers, so that DistributedDataParallel keeps them equal across ranks.
        for r in commands:
            self.register_buffer(f"trained_{r.command}", torch.zeros(()))
        # The finder (``neural.find``): per command it searches for along its host walls, a query and
        # a head of three outputs (presence logit, then the centre's offset along the wall and up),
        # reading the same pooled tokens.
        self.finding = list(find)
        self.find_queries = nn.ParameterDict({c: nn.Parameter(torch.randn(hidden) * 0.02) for c in self.finding})
        self.finders = nn.ModuleDict(
            {c: nn.Sequential(nn.Linear(3 * hidden, hidden), nn.GELU(), nn.Linear(hidden, 3)) for c in self.finding}
        )
        for c in self.finding:
            self.register_buffer(f"found_{c}", torch.zeros(()))
        # The view (``neural.view``): per command it serves, a head reading a picture of the scan
        # around the entity (``view``: an opening's wall; ``plan``: a wall's end from above) beside
        # the pooled tokens, whose output is added to the head's. Its last layer starts at zero, so
        # that switching the view on leaves a trained refiner's output as it was.
        self.viewing = dict(view or {})
        sizes = {r.command: len(r.sizes) for r in commands}
        for name, picture in _VIEWS.items():
            if picture in self.viewing.values():
                setattr(self, name, WallView(hidden, picture))
        if self.viewing:
            self.view_heads = nn.ModuleDict(
                {
                    c: nn.Sequential(nn.Linear(4 * hidden, hidden), nn.GELU(), nn.Linear(hidden, 3 + sizes[c]))
                    for c in self.viewing
                }
            )
            for head in self.view_heads.values():
                nn.init.zeros_(head[-1].weight)
                nn.init.zeros_(head[-1].bias)
        for c in self.viewing:
            self.register_buffer(f"viewed_{c}", torch.zeros(()))
        # The turn (``Refinable.turns``): per command with a yaw of its own, a head reading the
        # tokens around it in the world's frame into TURN_BINS logits of its yaw and a residual
        # (rad) within each bin.
        self.turning = [r.command for r in commands if r.turns]
        if self.turning:
            self.turns = nn.ModuleDict(
                {
                    c: nn.Sequential(nn.Linear(3 * hidden, hidden), nn.GELU(), nn.Linear(hidden, 2 * TURN_BINS))
                    for c in self.turning
                }
            )
        for c in self.turning:
            self.register_buffer(f"turned_{c}", torch.zeros(()))

    def _ran(self, flag: str, command: str) -> bool:
        """Whether the head that :meth:`_heads` marks in buffer ``flag + command`` ever trained."""
        marked = getattr(self, f"{flag}{command}", None)
        return marked is not None and bool(marked > 0)

    def is_trained(self, command: str) -> bool:
        """Whether ``command``'s head has been through training (see :meth:`forward`)."""
        return self._ran("trained_", command)

    def is_viewed(self, command: str) -> bool:
        """Whether the view's head for ``command`` has been through training (see :meth:`forward`)."""
        return self._ran("viewed_", command)

    def is_turned(self, command: str) -> bool:
        """Whether the turn's head for ``command`` has been through training (see :meth:`turn_of`)."""
        return self._ran("turned_", command)

    @property
    def n_turn(self) -> int:
        """The columns :meth:`forward` adds after the corrections: the turn's logits and residuals."""
        return 2 * TURN_BINS if self.turning else 0

    def _served(self, ex: RefineExamples, names: Sequence[str]) -> torch.Tensor:
        """Which examples are of the commands ``names`` (a bool per example)."""
        served = torch.tensor([i for i, n in enumerate(self.names) if n in names], dtype=ex.command.dtype)
        return torch.isin(ex.command, served.to(ex.command.device))

    def turn_of(self, pred: torch.Tensor, ex: RefineExamples) -> torch.Tensor:
        """The turn (rad, in [-π, π)) from each example's written yaw (its frame) to the yaw the
        refiner reads, out of :meth:`forward`'s output ``pred``. The yaw read: around the likeliest
        bin, the circular mean of it and its two neighbours (each bin's centre plus its residual),
        weighed by their probabilities (a yaw on a bins' edge splits its probability between two
        bins, and their mean finds the edge even where the residuals have not learned it). 0 for
        an example of a command with no yaw or whose turn never trained."""
        out = pred.new_zeros(len(pred))
        if not self.turning or not len(pred):
            return out
        n = self.n_out
        logits, residual = pred[:, n : n + TURN_BINS], pred[:, n + TURN_BINS : n + 2 * TURN_BINS]
        p = logits.float().softmax(1)
        k = p.argmax(1)
        near = torch.remainder(k[:, None] + torch.arange(-1, 2, device=k.device), TURN_BINS)  # [E, 3]
        angle = near.to(p.dtype) * (2.0 * math.pi / TURN_BINS) + residual.float().gather(1, near)
        w = p.gather(1, near)
        mean = torch.atan2((w * torch.sin(angle)).sum(1), (w * torch.cos(angle)).sum(1))
        ready = self._served(ex, [c for c in self.turning if self.is_turned(c)])
        return torch.where(ready, _wrap(mean - ex.angle.to(mean.device)).to(pred.dtype), out)

    def is_found(self, command: str) -> bool:
        """Whether the finder's head for ``command`` has been through training (see :meth:`find`)."""
        return self._ran("found_", command)

    def _read(
        self,
        memory: torch.Tensor,
        mask: torch.Tensor,
        positions: torch.Tensor,
        ex: RefineExamples,
        queries: torch.Tensor,
        which: torch.Tensor,
        own: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """The tokens around each example's anchor, in its frame, pooled by its query
        (``queries[which[e]]``, queries [Q, H]): attention pooling, a max-pool and the query itself →
        [E, 3H]. Out of training, examples at the same anchor in the same frame (the finder asks for
        each of its commands at every anchor) read the tokens once. ``own``: :meth:`_own` of
        ``memory``, when a caller reads the same tokens twice."""
        n = len(ex)
        b, m = mask.shape
        scene, anchor, angle, inv = ex.scene, ex.anchor, ex.angle, None
        if n > 1 and not (self.training and torch.is_grad_enabled()):
            rows = torch.cat([scene[:, None].to(anchor.dtype), anchor, angle[:, None]], 1)
            # numpy's row-wise unique: torch's copies row by row (1.7 ms for 1,400 anchors, here).
            first, back = np.unique(rows.cpu().numpy(), axis=0, return_index=True, return_inverse=True)[1:]
            if len(first) < n:
                pick = torch.from_numpy(first).to(rows.device)
                scene, anchor, angle = scene[pick], anchor[pick], angle[pick]
                inv = torch.from_numpy(back.reshape(-1)).to(rows.device)
        d2 = ((positions[scene] - anchor[:, None, :]) ** 2).sum(-1).masked_fill(~mask[scene], float("inf"))
        k = min(self.neighbours, m)
        dist, idx = d2.topk(k, dim=1, largest=False)  # [U, K]
        flat = scene[:, None] * m + idx  # rows of the batch's tokens, not a copy of them per example
        rel = positions.reshape(b * m, 3)[flat] - anchor[:, None, :]
        c, s = torch.cos(angle)[:, None], torch.sin(angle)[:, None]
        local = torch.stack([c * rel[..., 0] + s * rel[..., 1], -s * rel[..., 0] + c * rel[..., 1], rel[..., 2]], -1)
        first = self.token[0]
        own = self._own(memory) if own is None else own
        h = own[flat] + F.linear(_offset_features(local), first.weight[:, memory.shape[-1] :], first.bias)
        h = self.token[1:](h)  # [U, K, H]
        real = torch.isfinite(dist)
        u, hd = len(h), h.shape[-1] // self.n_heads
        peak = h.amax(1) if bool(real.all()) else h.masked_fill(~real[..., None], float("-inf")).amax(1)
        # Every query against every anchor's tokens ([U, Q, K, heads]: a few commands), then each
        # example takes its own: no copy of the tokens per example.
        key = self.key(h).view(u, k, self.n_heads, hd)
        q = queries.view(len(queries), self.n_heads, hd)
        w = torch.einsum("ukhd,qhd->uqkh", key, q) / math.sqrt(hd)
        w = w.masked_fill(~real[:, None, :, None], float("-inf")).softmax(2)
        pooled = torch.einsum("uqkh,ukhd->uqhd", w, h.view(u, k, self.n_heads, hd)).reshape(u, len(q), -1)
        at = torch.arange(n) if inv is None else inv
        return torch.cat([pooled[at, which], peak[at], queries[which]], -1)

    def _own(self, memory: torch.Tensor) -> torch.Tensor:
        """[B·M, H] the features' part of the tokens' first layer. The first layer on [features,
        offsets] is split: its features' part is computed once per token, not once per (example,
        neighbour)."""
        d = memory.shape[-1]
        return F.linear(self.norm(memory).reshape(-1, d), self.token[0].weight[:, :d])

    def _heads(
        self, joined: torch.Tensor, ex: RefineExamples, heads: nn.ModuleDict, flag: str, width: int
    ) -> torch.Tensor:
        """Each example through its command's head (``heads`` by name), marking in training the
        heads that ran (buffers ``flag + command``)."""
        out = joined.new_zeros((len(ex), width))
        training = self.training and torch.is_grad_enabled()
        for i in ex.command.unique().tolist():
            if training:
                getattr(self, f"{flag}{self.names[i]}").fill_(1.0)
            rows = ex.command == i
            out = _put(out, rows, heads[self.names[i]](joined[rows]))
        if training:
            # DistributedDataParallel needs a gradient for every parameter at every step: the heads
            # of commands this batch lacks get zeros (in one process too, so that both train alike).
            out = out + 0.0 * sum(p.sum() for p in self.parameters())
        return out

    def forward(
        self,
        memory: torch.Tensor,
        mask: torch.Tensor,
        positions: torch.Tensor,
        ex: RefineExamples,
        voxels: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> torch.Tensor:
        """With ``voxels`` (the batch's voxel positions [N, 3], m, the model's frame, and their scenes
        [N]) and a view, the examples of the commands it serves also read their picture. With a turn
        (a command with a yaw of its own), :attr:`n_turn` more columns: its logits and residuals
        (:meth:`turn_of` reads them; 0 for the other commands)."""
        if len(ex) == 0:
            return memory.new_zeros((0, self.n_out + self.n_turn))
        queries = torch.stack([self.queries[name] for name in self.names])  # [Q, H]
        own = self._own(memory)
        joined = self._read(memory, mask, positions, ex, queries, ex.command, own)
        out = self._heads(joined, ex, self.heads, "trained_", self.n_out)
        if self.viewing and voxels is not None:
            out = self._view(out, joined, ex, voxels)
        if not self.turning:
            return out
        turn = out.new_zeros((len(ex), self.n_turn))
        rows = self._served(ex, self.turning)
        if bool(rows.any()):
            # Read again in the world's frame: a written yaw that is a prior says nothing of the
            # true one, and turning the tokens by it only hides the direction the scan shows.
            sub = ex.select(rows.nonzero()[:, 0].tolist())
            world = dataclasses.replace(sub, angle=torch.zeros_like(sub.angle))
            seen = self._read(memory, mask, positions, world, queries, sub.command, own)
            turn = _put(turn, rows, self._heads(seen, sub, self.turns, "turned_", self.n_turn))
        return torch.cat([out, turn], 1)

    def _view(
        self, out: torch.Tensor, joined: torch.Tensor, ex: RefineExamples, voxels: tuple[torch.Tensor, torch.Tensor]
    ) -> torch.Tensor:
        """``out`` plus the view's heads' output for the examples of the commands it serves."""
        training = self.training and torch.is_grad_enabled()
        for name, picture in _VIEWS.items():
            rows = self._served(
                ex, [n for n in self.names if self.viewing.get(n) == picture and (training or self.is_viewed(n))]
            )
            if not bool(rows.any()):
                continue
            sub = ex.select(rows.nonzero()[:, 0].tolist())
            seen = getattr(self, name)(rasterise(voxels[0], voxels[1], sub.scene, sub.anchor, sub.angle, picture))
            more = self._heads(torch.cat([joined[rows], seen], 1), sub, self.view_heads, "viewed_", self.n_out)
            out = out + _put(torch.zeros_like(out), rows, more)
        return out

    def find(
        self, memory: torch.Tensor, mask: torch.Tensor, positions: torch.Tensor, ex: RefineExamples
    ) -> torch.Tensor:
        """The finder on anchors along walls (``neural.find.find_examples``): [E, 3], the logit that
        an entity of the example's command is centred within :data:`~neural.find.RADIUS` along the
        wall, and its centre's offset along the wall and up (m)."""
        if len(ex) == 0:
            return memory.new_zeros((0, 3))
        which = torch.tensor([self.finding.index(n) if n in self.finding else -1 for n in self.names])[ex.command]
        if bool((which < 0).any()):
            missing = sorted({self.names[i] for i in ex.command[which < 0].tolist()})
            raise ValueError(f"the finder does not search for {', '.join(missing)} (it finds {self.finding})")
        queries = torch.stack([self.find_queries[c] for c in self.finding])
        return self._heads(self._read(memory, mask, positions, ex, queries, which), ex, self.finders, "found_", 3)

    def loss(self, pred: torch.Tensor, ex: RefineExamples) -> torch.Tensor:
        """Smooth-L1 (β = 2 cm, metres) of each example's real corrections and sizes, averaged over
        them and summed over the examples; with a turn, plus each turning example's cross-entropy of
        its true yaw's bin and the smooth-L1 (β = 0.02 rad) of the residual in that bin."""
        n = self.n_out
        valid = ex.valid[:, :n]
        err = F.smooth_l1_loss(pred[:, :n], ex.target[:, :n], beta=0.02, reduction="none") * valid
        loss = (err.sum(1) / valid.sum(1).clamp(min=1)).sum()
        if not self.turning:
            return loss
        rows = ex.valid[:, n]
        if not bool(rows.any()):
            return loss
        yaw, p = _wrap(ex.angle[rows] + ex.target[rows, n]), pred[rows]  # the true yaw
        width = 2.0 * math.pi / TURN_BINS
        k = torch.remainder(torch.round(yaw / width), TURN_BINS).long()
        residual = _wrap(yaw - k.to(yaw.dtype) * width)
        ce = F.cross_entropy(p[:, n : n + TURN_BINS], k, reduction="sum")
        got = p[:, n + TURN_BINS :].gather(1, k[:, None])[:, 0]
        return loss + ce + F.smooth_l1_loss(got, residual, beta=0.02, reduction="sum")

    def find_loss(self, pred: torch.Tensor, ex: RefineExamples) -> torch.Tensor:
        """The finder's loss summed over its examples: the presence's binary cross-entropy, plus the
        smooth-L1 (β = 2 cm) of the centre's offsets where an entity is present."""
        bce = F.binary_cross_entropy_with_logits(pred[:, 0], ex.target[:, 0], reduction="sum")
        err = F.smooth_l1_loss(pred[:, 1:], ex.target[:, 1:], beta=0.02, reduction="none") * ex.valid[:, 1:]
        return bce + err.sum() / 2

    def complete_state(self, state: dict[str, torch.Tensor], prefix: str = "refiner.") -> dict[str, torch.Tensor]:
        """``state`` with this refiner's rows for commands it lacks (a language with a new command,
        or a command with another number of sizes): a new command's query starts at the mean of the
        others', its head as built (fresh), and it is marked untrained, so it is not applied until a
        training run has given it examples."""
        out = dict(state)
        own = self.state_dict()
        olds = [v for k, v in state.items() if k.startswith(prefix + "queries.")]
        flags = {
            "heads.": "trained_",
            "queries.": "trained_",
            "finders.": "found_",
            "find_queries.": "found_",
            "view_heads.": "viewed_",
            "turns.": "turned_",
        }
        for k, v in own.items():
            key = prefix + k
            if key in out and out[key].shape == v.shape:
                continue
            if k.startswith("queries.") and olds:
                out[key] = torch.stack(olds).mean(0)
            elif k.startswith(("trained_", "found_", "viewed_", "turned_")):
                out[key] = torch.zeros(())
            else:
                out[key] = v.detach().clone()
                flag = next((f for head, f in flags.items() if k.startswith(head)), None)
                if flag is not None:  # a fresh head has not trained
                    out[prefix + flag + k.split(".")[1]] = torch.zeros(())
        return out


def _put(out: torch.Tensor, rows: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """``out`` with ``y`` in its ``rows`` and first ``y.shape[1]`` columns (out of place, for autograd)."""
    pad = torch.zeros((len(y), out.shape[1] - y.shape[1]), dtype=y.dtype, device=y.device)
    return out.masked_scatter(rows[:, None].expand_as(out), torch.cat([y, pad], 1)) if len(y) else out


#: Refined values are written to 0.1 mm: they are regressions, finer than the tokenizer's grid
#: (5 cm for coordinates), whose rounding alone would cost up to 2.5 cm per coordinate.
_DIGITS = 4


def _clamped(value: float, t: Real) -> float:
    """``value`` to 0.1 mm, inside the type's range."""
    return float(min(max(round(value, _DIGITS), t.min), t.max))


def _turned(yaw: float, turn: float, t: Real) -> float:
    """``yaw`` turned by ``turn`` (rad), to 0.1 mrad, written in [0, 2π) (the synthetic data's
    convention) where the type's range holds it (the ``angle`` type's ±2π), else in [-π, π), else
    clamped."""
    full = 2.0 * math.pi
    value = (yaw + turn) % full if t.min <= 0.0 and t.max >= full else _wrap(yaw + turn)
    return _clamped(value, t)


def refine_scene(
    scene: Scene,
    language: Language,
    pred: torch.Tensor,
    ex: RefineExamples,
) -> Scene:
    """``scene`` with the refiner's answers ``pred`` (laid out as ``ex.target``: [E, 3 + S], and the
    turn when a command has one) written where ``ex`` says: each point moved by its correction
    (rotated back to the world; a wall endpoint in every wall that shares it), each size replaced, to
    0.1 mm and inside the declared ranges (a size at least 0.1 mm), and a yaw turned by its turn.
    Entities that are not refinable are unchanged."""
    table = refinables(language)
    entities = list(scene)
    p = pred.detach().double().cpu().numpy()
    width = _width(table)
    for j, used in enumerate(ex.uses):
        r = table[int(ex.command[j])]
        answers = p[j, : 3 + len(r.sizes)]
        if not np.isfinite(answers).all() or (r.turns and not np.isfinite(p[j, width])):
            continue  # a broken refiner (NaN weights) leaves the decoder's values, never NaN in a scene
        theta = float(ex.angle[j])
        c, s = math.cos(theta), math.sin(theta)
        du, dv, dz = p[j, :3]
        move = (c * du - s * dv, s * du + c * dv, dz)
        for k, point in used:
            e = entities[k]
            changes: dict[str, float] = {}
            for key, dm in zip(r.points[point], move, strict=True):
                changes[key] = _clamped(float(e[key]) + dm, e.decl.params[e.decl.index(key)].type)
            for i, key in enumerate(r.sizes):
                t = e.decl.params[e.decl.index(key)].type
                changes[key] = max(_clamped(float(p[j, 3 + i]), t), min(10.0**-_DIGITS, t.max))
            if r.turns and p[j, width] != 0.0:
                changes[r.yaw] = _turned(float(e[r.yaw]), float(p[j, width]), e.decl.params[e.decl.index(r.yaw)].type)
            entities[k] = e.replace(**changes)
    return scene.replace(entities)


def _plan_distance(c: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    """Distance in plan from point ``c`` to the segment from ``a`` to ``b`` (their x and y)."""
    d = b[:2] - a[:2]
    t = float(np.clip((c[:2] - a[:2]) @ d / max(float(d @ d), 1e-12), 0.0, 1.0))
    return float(np.linalg.norm(c[:2] - a[:2] - t * d))


def rehost(scene: Scene, language: Language, keep: int = 0) -> Scene:
    """``scene`` with each entity whose frame is its host (a door's ``wall0_id``: see
    :func:`refinables`) attached to the nearest entity of its host's command, in plan, where the one
    it names is farther by more than 1 cm (or missing). The decoder names a wall far from the
    opening for one opening in ten; its frame, its cut and its score all follow that wall. A
    second reference to the new host (``wall1_id``) takes the old one, and a second reference to
    a host farther than :data:`PARTNER` names none. The first ``keep`` entities (a given prefix)
    stay as they are.

    >>> from sslang import load_language
    >>> lang = load_language()
    >>> s = lang.read("make_wall, id=0, a_x=0.0, a_y=0.0, a_z=0.0, b_x=4.0, b_y=0.0, b_z=0.0, height=2.5, "
    ...               "thickness=0.0\\nmake_wall, id=1, a_x=4.0, a_y=0.0, a_z=0.0, b_x=4.0, b_y=3.0, b_z=0.0, "
    ...               "height=2.5, thickness=0.0\\nmake_door, id=1000, wall0_id=1, wall1_id=-1, position_x=1.0, "
    ...               "position_y=0.0, position_z=1.0, width=0.9, height=2.0")
    >>> rehost(s, lang)[2]["wall0_id"]
    0
    >>> far = s.replace([*s.entities[:2], s[2].replace(wall0_id=0, wall1_id=1)])  # wall 1 is 3 m off
    >>> rehost(far, lang)[2]["wall1_id"]
    -1
    """
    table = {r.command: r for r in refinables(language) if r.host is not None and not r.segment}
    if not any(e.command in table for e in scene):
        return scene
    entities = list(scene)
    for k, e in enumerate(entities):
        r = table.get(e.command)
        if r is None or k < keep:
            continue
        key, command = r.host
        c = r.point(e)
        hosts = []
        for w in entities:
            if w.command == command:
                hosts.append((w.id, _plan_distance(c, *segment(w))))
        if not hosts:
            continue
        named = next((d for i, d in hosts if i == e[key]), math.inf)
        best, dist = min(hosts, key=lambda h: h[1])
        changes: dict[str, object] = {}
        if dist < named - 0.01:
            changes[key] = best
            # A second reference to the new host (a door's wall1_id, the partition's other side)
            # takes the old one: the opening keeps naming both walls.
            for q in e.decl.params:
                if q.key != key and isinstance(q.type, Ref) and q.type.command == command and e[q.key] == best:
                    changes[q.key] = e[key]
        # A second host farther than PARTNER is not the partition's other side: none. (The decoder,
        # or the swap above, names one metres away for a third of the openings that name two.)
        far = dict(hosts)
        for q in e.decl.params:
            t = q.type
            if q.key != key and isinstance(t, Ref) and t.command == command and t.none is not None:
                named2 = changes.get(q.key, e[q.key])
                if named2 != t.none and far.get(named2, math.inf) > PARTNER:
                    changes[q.key] = t.none
        if changes:
            entities[k] = e.replace(**changes)
    return scene.replace(entities)


@torch.no_grad()
def refine_scenes(
    refiner: Refiner,
    scenes: Sequence[Scene],
    language: Language,
    memory: torch.Tensor,
    mask: torch.Tensor,
    centres: torch.Tensor,
    origins: Sequence[Sequence[float]],
    keep: Sequence[int] | None = None,
    voxels: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> list[Scene]:
    """Decoded ``scenes`` (world coordinates; scene ``i`` read from row ``i`` of the encoder's
    ``memory``, ``mask`` and ``centres``, its frame starting at ``origins[i]``), refined. The first
    ``keep[i]`` entities of scene ``i`` (a given prefix: the user's own) stay as they are, and so do
    the entities of a command whose head never trained (:meth:`Refiner.is_trained`). ``voxels``
    (positions and scene rows, ``model.voxel_positions``): what the refiner's view reads."""
    parts = []
    ready = torch.tensor([refiner.is_trained(r.command) for r in refinables(language)], dtype=torch.bool)
    for i, scene in enumerate(scenes):
        ex = examples_from_scene(scene, language, origins[i])
        skip = 0 if keep is None else int(keep[i])
        if skip or not bool(ready.all()):
            # A wall endpoint shared with a given wall stays too: the walls keep meeting there.
            ex = ex.select(
                [j for j, u in enumerate(ex.uses) if bool(ready[ex.command[j]]) and all(k >= skip for k, _ in u)]
            )
        parts.append(ex)
    batch = RefineExamples.concat(parts).to(memory.device)
    pred = answers(refiner, refiner(memory, mask, centres, batch, voxels), batch).cpu()
    out, start = [], 0
    for scene, ex in zip(scenes, parts, strict=True):
        out.append(refine_scene(scene, language, pred[start : start + len(ex)], ex) if len(ex) else scene)
        start += len(ex)
    return out


def answers(refiner: Refiner, pred: torch.Tensor, ex: RefineExamples) -> torch.Tensor:
    """The refiner's output ``pred`` on ``ex`` laid out as ``ex.target``: the corrections and sizes,
    then, with a turn, the turn it reads (:meth:`Refiner.turn_of`; 0 where its head never trained)."""
    if not refiner.turning:
        return pred
    return torch.cat([pred[:, : refiner.n_out], refiner.turn_of(pred, ex)[:, None]], 1)


def refine_errors(pred: torch.Tensor, ex: RefineExamples, table: Sequence[Refinable]) -> dict[str, dict[str, float]]:
    """Per ``command.output``: the refiner's median absolute error (m; rad for a turn, around the
    circle) on examples ``ex`` (``pred`` laid out as their targets: :func:`answers`), beside
    ``constant``: that of making no correction of the point or turn, or of writing the sizes' median
    (the error of a refiner that learned nothing).

    >>> from sslang import load_language
    >>> lang = load_language()
    >>> s = lang.read("make_wall, id=0, a_x=0.0, a_y=0.0, a_z=0.0, b_x=4.0, b_y=0.0, b_z=0.0, height=2.5, "
    ...               "thickness=0.0\\nmake_door, id=1000, wall0_id=0, wall1_id=-1, position_x=1.0, "
    ...               "position_y=0.0, position_z=1.0, width=0.9, height=2.0")
    >>> ex = examples_from_scene(s, lang)
    >>> refine_errors(ex.target, ex, refinables(lang))["make_door.width"]
    {'median': 0.0, 'constant': 0.0, 'values': 1}
    """
    out: dict[str, dict[str, float]] = {}
    turn = _width(table)  # the turn's column, for a command that has one
    for i, r in enumerate(table):
        rows = ex.command == i
        if not rows.any():
            continue
        for j, name in enumerate(r.outputs):
            if name == "yaw" and r.turns:
                t, p = ex.target[rows, turn], pred[rows, turn]
                out[f"{r.command}.{name}"] = {
                    "median": round(float(_wrap(p - t).abs().median()), 6),
                    "constant": round(float(t.abs().median()), 6),
                    "values": int(rows.sum()),
                }
                continue
            t, p = ex.target[rows, j], pred[rows, j]
            base = t.abs() if j < 3 else (t - t.median()).abs()
            out[f"{r.command}.{name}"] = {
                "median": round(float((p - t).abs().median()), 6),
                "constant": round(float(base.median()), 6),
                "values": int(rows.sum()),
            }
    return out
