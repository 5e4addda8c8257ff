"""Random valid scenes, derived from the declarations: the sampler registry and its dispatch.

Every command of a Language must have a sampler, found in ``SAMPLER`` of
:mod:`sslang.floorplan` (the base commands) or of the Python module beside an
extension's ``.lark`` (a later extension overrides an earlier one, as
door_state's ``make_door`` does); a command without one is an error naming it,
never silently nothing — the same rule as the compiler's ``GEOMETRY``.

A sampler entry is a function ``emit(draft)`` that adds the command's entities
to the draft, or a :class:`Sampler` that also has a ``plan(draft)`` hook run
before anything is emitted, to change the layout (curve a wall, place a
pillar where nothing stands, choose door states). A scene is sampled in three
steps: the floor plan and its furniture (:mod:`sslang.floorplan`,
:mod:`sslang.furnish`), the plan hooks in the language's dependency order,
then the emitters in that order. A scene that would not fit the native
tokenizer's length loses its least important objects (with everything that
refers to them) until it does.

The scene depends only on (seed, index, language): ``sample_scene(lang, 7, 3)``
is the same scene on every run and in every process.

>>> from sslang import load_language
>>> lang = load_language()
>>> scene = sample_scene(lang, seed=7, index=0)
>>> scene == sample_scene(lang, seed=7, index=0), len(scene.of("make_wall")) >= 4
(True, True)
>>> lang.read(scene.write()) == scene
True
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from functools import lru_cache
from typing import TYPE_CHECKING

import numpy as np

from .errors import SslangError
from .scene import Entity, Scene
from .values import Ref

if TYPE_CHECKING:
    from .floorplan import Plan, PlanOptions
    from .language import Language

__all__ = ["Draft", "SampleOptions", "Sampler", "rounded", "sample_scene", "sampler_table", "scene_rng"]


@dataclass(frozen=True)
class Sampler:
    """A command's sampler: ``emit`` adds its entities; ``plan`` (optional) edits the layout first."""

    emit: Callable[[Draft], None]
    plan: Callable[[Draft], None] | None = None


@dataclass(frozen=True)
class SampleOptions:
    """How scenes are sampled."""

    max_tokens: int = 2048  # the native tokenizer's length a scene must fit
    plan: PlanOptions | None = None  # layout options (default: PlanOptions())


class Draft:
    """A scene being sampled: its language, layout, random stream and the entities emitted so far."""

    def __init__(self, language: Language, plan: Plan, rng: np.random.Generator):
        self.language = language
        self.plan = plan
        self.rng = rng
        self.entities: list[Entity] = []
        self._ids: dict[str, dict[object, int]] = {}
        self._next: dict[str, int] = {}

    def add(self, command: str, key: object = None, **values: object) -> Entity:
        """Add an entity of ``command``; its own id (if it has one) is the command's next.

        ``key`` names the plan element it comes from, so other commands find its id
        (:meth:`id_of`). Optional parameters left out take their defaults.
        """
        decl = self.language.command(command)
        ident = decl.ident
        if ident is not None and ident.key not in values:
            n = self._next.get(command, ident.type.first)  # type: ignore[attr-defined]
            self._next[command] = n + 1
            values[ident.key] = n
            if key is not None:
                self._ids.setdefault(command, {})[key] = n
        e = Entity.make(self.language, command, **values)
        self.entities.append(e)
        return e

    def id_of(self, command: str, key: object) -> int:
        """The id given to the entity of ``command`` made from plan element ``key``."""
        try:
            return self._ids[command][key]
        except KeyError:
            raise SslangError(f"sampler: no {command} was emitted for {key!r}") from None

    def emitted(self, command: str) -> list[Entity]:
        return [e for e in self.entities if e.command == command]


def rounded(x: float) -> float:
    """A sampled value as emitters write it: rounded to micrometres, ``-0.0`` made ``0.0``.

    Short lines, and sums such as "on top of the table" touch exactly.

    >>> rounded(1.23456789), rounded(-1e-9)
    (1.234568, 0.0)
    """
    return round(float(x), 6) + 0.0


def scene_rng(seed: int, index: int, stream: int = 0) -> np.random.Generator:
    """The random stream ``stream`` of scene ``index`` of a dataset seeded ``seed``.

    Streams: 0 layout, 1 emission, 2 trajectory, 3 point cloud, 4 the extensions' plan hooks.
    Nothing else feeds a scene.

    >>> float(scene_rng(1, 2).random()) == float(scene_rng(1, 2).random())
    True
    """
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(index), int(stream)]))


@lru_cache(maxsize=64)
def _table(language: Language) -> dict[str, Sampler]:
    from . import floorplan

    table: dict[str, Sampler] = {k: _as_sampler(v) for k, v in floorplan.SAMPLER.items()}
    for _ext, mod in language.extension_modules():
        table.update({k: _as_sampler(v) for k, v in getattr(mod, "SAMPLER", {}).items()})
    missing = [c for c in language.commands if c not in table]
    if missing:
        lines = []
        for name in missing:
            d = language.commands[name]
            home = f"the module beside {d.file}" if d.extension else "sslang/floorplan.py"
            lines.append(
                f"{d.file}:{d.line}: command '{name}' has no sampler: add SAMPLER = {{'{name}': fn}} to {home}"
            )
        raise SslangError("\n".join(lines))
    return {c: table[c] for c in language.order}


def _as_sampler(v: object) -> Sampler:
    return v if isinstance(v, Sampler) else Sampler(emit=v)  # type: ignore[arg-type]


def sampler_table(language: Language) -> Mapping[str, Sampler]:
    """The sampler of every command of ``language``, in emission order (SslangError naming any that lack one).

    >>> from sslang import load_language
    >>> list(sampler_table(load_language(["pillar"])))
    ['make_wall', 'make_door', 'make_window', 'make_bbox', 'make_pillar']
    """
    return _table(language)


def sample_scene(language: Language, seed: int, index: int = 0, options: SampleOptions | None = None) -> Scene:
    """Scene ``index`` of the dataset seeded ``seed``, in ``language`` (see the module docstring)."""
    from .floorplan import PlanOptions, sample_plan

    opts = options or SampleOptions()
    table = sampler_table(language)
    plan = sample_plan(scene_rng(seed, index, 0), opts.plan or PlanOptions())
    hooks = Draft(language, plan, scene_rng(seed, index, 4))
    for s in table.values():
        if s.plan is not None:
            s.plan(hooks)
    draft = _emit(language, plan, table, seed, index)
    tok = language.tokenizer("native")
    cost = _costs(draft, tok)
    total = 2 + sum(cost.values())
    if total > opts.max_tokens:
        # Least important first; what stands on an object has a lower priority than the object.
        order = sorted(
            (k for k, it in enumerate(plan.items) if not it.dropped),
            key=lambda k: (plan.items[k].priority, -k),
        )
        for k in order:
            if total <= opts.max_tokens:
                break
            total -= cost.get(k, 0)
            plan.items[k].dropped = True
            for j, it in enumerate(plan.items):  # what stood on it goes with it
                if it.support == k and not it.dropped:
                    it.dropped = True
                    total -= cost.get(j, 0)
        draft = _emit(language, plan, table, seed, index)
        if 2 + sum(_costs(draft, tok).values()) > opts.max_tokens:
            raise SslangError(
                f"scene {index} of seed {seed}: its walls and openings alone exceed {opts.max_tokens} tokens"
            )
    return Scene(draft.entities, language, filename=f"<seed {seed} scene {index}>")


def _emit(language: Language, plan: Plan, table: Mapping[str, Sampler], seed: int, index: int) -> Draft:
    draft = Draft(language, plan, scene_rng(seed, index, 1))
    for s in table.values():
        s.emit(draft)
    return draft


def _costs(draft: Draft, tok: object) -> dict[object, int]:
    """Tokens per plan item (its box and every entity that refers to it); other entities under None."""
    box_of = {v: k for k, v in draft._ids.get("make_bbox", {}).items()}
    out: dict[object, int] = {}
    for e in draft.entities:
        n = tok.entity_length(e.command)  # type: ignore[attr-defined]
        key: object = None
        if e.command == "make_bbox":
            key = box_of.get(e.id)
        else:
            for p, v in zip(e.decl.params, e.values, strict=True):
                if isinstance(p.type, Ref) and p.type.command == "make_bbox" and v in box_of:
                    key = box_of[v]
        out[key] = out.get(key, 0) + n
    return out
