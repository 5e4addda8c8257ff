"""Completeness: every sequence the tokenizers emit is accepted, at the tightest cap, with the same slots.

Scenes come from golden files (tests/golden, examples, ../shared/fixtures) and from a Hypothesis
strategy that derives valid scenes from the declarations, for every extension and both profiles.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sslang import Entity, Language, Scene, TokenizeError, available_extensions, load_language
from sslang.automaton import Automaton, build_automaton
from sslang.tokenizer import Tokenizer
from sslang.values import Boolean, Enum, Ident, Integer, Label, Real, Ref

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"
FULL = load_language(tuple(available_extensions()))
PROFILES = ("native", "ase")


def golden_files() -> list[Path]:
    files = sorted((ROOT / "tests" / "golden").glob("*.ssl")) + sorted((ROOT / "examples").glob("*.ssl"))
    if SHARED.is_dir():
        files += sorted((SHARED / "fixtures").rglob("*.txt"))
    return files


def check_accepted(auto: Automaton, tokens: np.ndarray, slots: np.ndarray) -> None:
    """Teacher-force with the cursor and with a numpy batch at the tightest cap; compare slots."""
    states = auto.trace(tokens, max_length=len(tokens))  # raises, with an explanation, on rejection
    assert auto.done[states[-1]]
    assert (auto.slot[states] == slots).all()
    batch = auto.start(1, len(tokens), backend="numpy")
    for t in tokens[1:]:
        assert batch.mask()[0, t], auto.explain(int(batch.state[0]), int(t))
        batch.advance(np.array([t]))
    assert batch.finished.all() and not batch.rejected.any()


@pytest.mark.parametrize("profile", PROFILES)
@pytest.mark.parametrize("path", golden_files(), ids=lambda p: p.name)
def test_golden_scenes_are_accepted(path: Path, profile: str) -> None:
    scene = FULL.read_file(path)
    tok = FULL.tokenizer(profile)
    try:
        seq = tok.tokenize(scene)
    except TokenizeError as e:
        pytest.skip(f"does not fit the {profile} profile: {e}")
    check_accepted(build_automaton(FULL, profile), seq.tokens, seq.slots)


def test_golden_files_exist_or_skip() -> None:
    if not golden_files():
        pytest.skip("no golden scenes here (../shared absent, no examples yet)")
    assert all(p.is_file() for p in golden_files())


# -- scenes derived from the declarations ------------------------------------------


def _real_range(tok: Tokenizer, t: Real) -> tuple[float, float]:
    """Values the profile can represent: the declaration, intersected with the ase ranges."""
    if tok.profile == "native":
        return t.min, t.max
    if t.axis:
        return -6.0, 25.0  # the origin is the scene's minimum corner: the extent stays under 32 m
    lo, hi = tok.ranges.get(t.name, (t.min, t.max))  # type: ignore[attr-defined]
    lo, hi = max(lo, t.min), min(hi, t.max)
    return lo, hi - (hi - lo) * 1e-3  # the ase bins are half-open


def values(tok: Tokenizer, p, have: dict[str, list[int]]) -> st.SearchStrategy:
    t = p.type
    if isinstance(t, Real):
        lo, hi = _real_range(tok, t)
        edges = st.sampled_from([lo, hi])
        return st.one_of(edges, st.floats(lo, hi, allow_nan=False, allow_infinity=False)).map(float)
    if isinstance(t, Boolean):
        return st.booleans()
    if isinstance(t, Enum):
        return st.sampled_from(t.values)
    if isinstance(t, Label):
        return st.sampled_from(tok.classes if tok.profile == "ase" else t.vocabulary)  # type: ignore[attr-defined]
    if isinstance(t, Ref):
        ids = have.get(t.command, [])
        options = ids + ([t.none] if t.none is not None else [])
        return st.sampled_from(options)
    if isinstance(t, Integer) and not isinstance(t, Ident):
        lo, hi = t.min, t.max
        if tok.profile == "ase":
            lo, hi = max(lo, 0), min(hi, tok.num_bins - 1)  # type: ignore[attr-defined]
        return st.integers(lo, hi)
    raise AssertionError(f"no strategy for {t}")


@st.composite
def scenes(draw: st.DrawFn, lang: Language, profile: str) -> Scene:
    """A valid scene of ``lang`` that fits ``profile``: commands in dependency order, so every
    required reference has a target; entities shuffled in the file."""
    tok = lang.tokenizer(profile)
    have: dict[str, list[int]] = {}
    entities: list[Entity] = []
    for name in lang.order:
        decl = lang.commands[name]
        if any(isinstance(p.type, Ref) and p.type.none is None and not have.get(p.type.command) for p in decl.params):
            continue
        for _ in range(draw(st.integers(0, 5))):
            out = []
            for p in decl.params:
                if isinstance(p.type, Ident):
                    out.append(p.type.first + len(have.setdefault(name, [])))
                else:
                    out.append(draw(values(tok, p, have)))
            if decl.ident is not None:
                have.setdefault(name, []).append(out[decl.index(decl.ident.key)])
            entities.append(Entity(decl, out))
    order = draw(st.permutations(range(len(entities))))
    return Scene([entities[i] for i in order], lang)


EXTENSION_SETS = [(), *[(e,) for e in available_extensions()], tuple(available_extensions())]


@pytest.mark.parametrize("profile", PROFILES)
@pytest.mark.parametrize("extensions", EXTENSION_SETS, ids=lambda e: "+".join(e) or "base")
@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_generated_scenes_are_accepted(extensions: tuple[str, ...], profile: str, data: st.DataObject) -> None:
    lang = load_language(extensions)
    scene = data.draw(scenes(lang, profile))
    assert lang.read(scene.write()) == scene  # the generator makes valid scenes
    tok = lang.tokenizer(profile)
    seq = tok.tokenize(scene)
    check_accepted(build_automaton(lang, profile), seq.tokens, seq.slots)


def test_a_scene_that_fills_the_whole_cap_is_accepted() -> None:
    lang = load_language()
    tok = lang.tokenizer("native")
    assert (tok.entity_length("make_wall"), tok.entity_length("make_door"), tok.max_length) == (10, 9, 2048)
    wall = dict(a_x=0.0, a_y=0.0, a_z=0.0, b_x=1.0, b_y=0.0, b_z=0.0, height=2.0, thickness=0.0)
    door = dict(wall1_id=-1, position_x=0.5, position_y=0.0, position_z=1.0, width=0.9, height=2.0)
    # 2 + 201 * 10 + 4 * 9 = 2048: exactly the cap.
    entities = [Entity.make(lang, "make_wall", id=i, **wall) for i in range(201)]
    entities += [Entity.make(lang, "make_door", id=1000 + i, wall0_id=200, **door) for i in range(4)]
    seq = tok.tokenize(Scene(entities, lang))
    assert len(seq) == tok.max_length
    check_accepted(build_automaton(lang, "native"), seq.tokens, seq.slots)
