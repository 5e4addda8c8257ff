"""Hypothesis strategies derived from the declarations: valid scenes of any Language.

Nothing here names a command or a parameter: values come from each parameter's
declared type (range, resolution, enumeration, vocabulary, reference target),
so a new extension is covered the moment it is declared.
"""

from __future__ import annotations

import math

from hypothesis import strategies as st

from sslang import Entity, Language, Scene
from sslang.values import Boolean, Enum, Ident, Integer, Label, Real, Ref


def real_values(t: Real, grid: bool) -> st.SearchStrategy[float]:
    """Floats of a Real type: anywhere in range, or on its resolution grid (what tokenizers reproduce)."""
    if grid:
        steps = math.floor((t.max - t.min) / t.resolution + 0.5)
        return st.integers(0, steps).map(lambda k: round(t.min + k * t.resolution, 10) + 0.0)
    return st.floats(t.min, t.max, allow_nan=False, allow_infinity=False).map(lambda v: v + 0.0)


@st.composite
def scenes(draw, language: Language, *, max_per_command: int = 4, grid: bool = False) -> Scene:
    """A valid scene: ids numbered from each command's first id, references to existing entities."""
    ids: dict[str, list[int]] = {}
    entities: list[Entity] = []
    for name in language.order:
        decl = language.commands[name]
        refs = [p for p in decl.params if isinstance(p.type, Ref)]
        # A command whose required reference has no target entity cannot appear.
        if any(p.type.none is None and not ids.get(p.type.command) for p in refs):
            continue
        for _ in range(draw(st.integers(0, max_per_command))):
            values = []
            for p in decl.params:
                t = p.type
                if isinstance(t, Ident):
                    mine = ids.setdefault(name, [])
                    values.append(t.first + len(mine))
                    mine.append(values[-1])
                elif isinstance(t, Ref):
                    choices = list(ids.get(t.command, []))
                    if t.none is not None:
                        choices.append(t.none)
                    values.append(draw(st.sampled_from(choices)))
                elif isinstance(t, Real):
                    values.append(draw(real_values(t, grid)))
                elif isinstance(t, Boolean):
                    values.append(draw(st.booleans()))
                elif isinstance(t, Enum):
                    values.append(draw(st.sampled_from(t.values)))
                elif isinstance(t, Label):
                    values.append(draw(st.sampled_from(t.vocabulary)))
                elif isinstance(t, Integer):
                    values.append(draw(st.integers(t.min, t.max)))
                else:  # pragma: no cover - a new kind of type must be added here
                    raise AssertionError(f"no strategy for {t!r}")
            entities.append(Entity(decl, values))
    return Scene(entities, language, final_newline=draw(st.booleans()))
