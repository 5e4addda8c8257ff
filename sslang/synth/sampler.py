"""Random valid scenes, derived from the declarations: the sampler registry and its dispatch.

Every command of a Language must have a sampler, found in ``SAMPLER`` of
:mod:`sslang.synth.floorplan` (the base commands) or of the Python module beside an
extension's ``.lark`` (a later extension overrides an earlier one, as
door_state's ``make_door`` does); a command without one is an error naming it,
never silently nothing — the same rule as the compiler's ``GEOMETRY``.

A sampler entry is a function ``emit(draft)`` that adds the command's entities
to the draft, or a :class:`Sampler` that also has a ``plan(draft)`` hook run
before anything is emitted, to change the layout (curve a wall, place a
pillar where nothing stands, choose door states). A scene is sampled in three
steps: the floor plan and its furniture (:mod:`sslang.synth.floorplan`,
:mod:`sslang.synth.furnish`), the plan hooks in the language's dependency order,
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
from functools import lru_cache
from typing import TYPE_CHECKING

from ..errors import SslangError
from ..language import user_code_failure
from ..scene import Scene
from ..values import Ref
from . import floorplan
from .draft import Draft, SampleOptions, Sampler, rounded, scene_rng
from .floorplan import sample_plan
from .plan import Plan, PlanOptions

if TYPE_CHECKING:
    from ..language import Language

__all__ = ["Draft", "SampleOptions", "Sampler", "rounded", "sample_scene", "sampler_table", "scene_rng"]


@lru_cache(maxsize=64)
def _table(language: Language) -> dict[str, Sampler]:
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
    opts = options or SampleOptions()
    table = sampler_table(language)
    plan = sample_plan(scene_rng(seed, index, 0), opts.plan or PlanOptions())
    hooks = Draft(language, plan, scene_rng(seed, index, 4))
    for command, s in table.items():
        if s.plan is not None:
            _run(s.plan, hooks, command, "plan", seed, index)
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
    for command, s in table.items():
        _run(s.emit, draft, command, "emit", seed, index)
    return draft


def _run(fn: Callable[[Draft], None], draft: Draft, command: str, step: str, seed: int, index: int) -> None:
    """Run one sampler function; what goes wrong in it (user code) is an SslangError naming the
    command, the scene (seed and index) and the function's file and line; the original exception
    is chained (``sslang --debug`` prints it)."""
    try:
        fn(draft)
    except SslangError as e:
        raise SslangError(f"seed {seed} scene {index}: {command}: SAMPLER {step}: {e}") from e
    except Exception as e:
        raise SslangError(f"seed {seed} scene {index}: {command}: SAMPLER {step} raised {user_code_failure(e)}") from e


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
