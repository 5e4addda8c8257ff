"""The sampler API of a command: :class:`Sampler` (``emit`` and an optional ``plan`` hook),
the :class:`Draft` a scene is built in, and the helpers emitters use.

>>> from sslang import load_language
>>> import numpy as np
>>> from sslang.synth.plan import Plan
>>> draft = Draft(load_language(), Plan([], [], [], 2.5), np.random.default_rng(0))
>>> w = draft.add("make_wall", key="w0", a_x=0.0, a_y=0.0, a_z=0.0, b_x=4.0, b_y=0.0, b_z=0.0,
...                height=2.5, thickness=0.0)
>>> w.id, draft.id_of("make_wall", "w0")
(0, 0)
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ..errors import SslangError, suggest
from ..scene import Entity

if TYPE_CHECKING:
    from ..language import Language
    from .plan import Plan, PlanOptions

__all__ = ["Draft", "SampleOptions", "Sampler", "rounded", "scene_rng"]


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
        (:meth:`id_of`). Optional parameters left out take their defaults; aliases
        (``wall_id`` for ``wall0_id``) are accepted. An unknown key is an SslangError naming
        it and the closest key; a missing required one names it too.
        """
        decl = self.language.command(command)
        unknown = [k for k in values if decl.param(k) is None]
        if unknown:
            hint = suggest(unknown[0], list(decl.keys))
            raise SslangError(
                f"draft.add({command!r}, ...): {command} has no parameter '{unknown[0]}'"
                + (f"; {hint}" if hint else "")
                + f" (its parameters: {', '.join(decl.keys)})"
            )
        values = {decl.param(k).key: v for k, v in values.items()}  # type: ignore[union-attr]  # aliases
        missing = [p.key for p in decl.params if not p.optional and p.key not in values and p is not decl.ident]
        if missing:
            raise SslangError(f"draft.add({command!r}, ...): missing {', '.join(k + '=' for k in missing)}")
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
        """The entities of ``command`` emitted so far, in order."""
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

    Streams: 0 layout, 1 emission, 2 trajectory, 3 point cloud, 4 the extensions' plan hooks,
    5 the style's target conventions (:mod:`sslang.synth.styles`).
    Nothing else feeds a scene.

    >>> float(scene_rng(1, 2).random()) == float(scene_rng(1, 2).random())
    True
    """
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(index), int(stream)]))
