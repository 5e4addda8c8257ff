"""Every declared command has every derived artifact: no command can silently do nothing."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from conftest import ALL_EXTENSIONS

from sslang import Entity, Scene, load_language
from sslang.values import Boolean, Enum, Ident, Integer, Label, Real, Ref

ROOT = Path(__file__).resolve().parents[1]
LANGUAGES = {
    "base": (),
    "all": ALL_EXTENSIONS,
    "all+stairs": (*ALL_EXTENSIONS, str(ROOT / "examples" / "stairs" / "stairs.lark")),
}


def typical_scene(lang) -> Scene:
    """One entity of every command, with mid-range values, references to the first target."""
    ids: dict[str, int] = {}
    out = []
    for name in lang.order:
        decl = lang.commands[name]
        values = []
        for p in decl.params:
            t = p.type
            if isinstance(t, Ident):
                ids[name] = t.first
                values.append(t.first)
            elif isinstance(t, Ref):
                values.append(ids[t.command])
            elif isinstance(t, Real):
                values.append(round(t.min + (t.max - t.min) * 0.25, 6))
            elif isinstance(t, Boolean):
                values.append(True)
            elif isinstance(t, Enum):
                values.append(t.values[-1])
            elif isinstance(t, Label):
                values.append(t.vocabulary[0])
            elif isinstance(t, Integer):
                values.append(t.min)
        out.append(Entity(decl, values))
    return Scene(out, lang)


@pytest.mark.parametrize("selection", list(LANGUAGES), ids=list(LANGUAGES))
def test_every_command_has_parser_writer_and_tokenizer_entries(selection):
    lang = load_language(LANGUAGES[selection])
    rules = {r.origin.name for r in lang.lark.rules}
    native, ase = lang.tokenizer("native"), lang.tokenizer("ase")
    scene = typical_scene(lang)
    assert [e.command for e in scene] == list(lang.order)
    text = scene.write()
    for name, decl in lang.commands.items():
        assert name in rules, f"{name}: no rule in the Lark grammar"
        assert name in lang.reader._fast, f"{name}: no fast reader entry"
        assert name in native.command_token and name in ase.command_token, f"{name}: no command token"
        tokenized = {f.key for f in native.fields[name]}
        assert tokenized == {p.key for p in decl.params if not p.is_ident}, f"{name}: native fields"
        assert all(f.slot < native.n_slots for f in native.fields[name])
        assert f"{name}," in text
    # ...and each artifact really works on that scene.
    assert lang.read(text) == scene
    assert lang.lark.parse(text)
    back = native.detokenize(native.tokenize(scene).tokens)
    assert [e.command for e in back] == list(lang.order)


@pytest.mark.parametrize("selection", list(LANGUAGES), ids=list(LANGUAGES))
def test_every_command_has_geometry_a_sampler_and_decoding_states(selection):
    from sslang.automaton import build_automaton
    from sslang.mesh.compiler import geometry_table
    from sslang.synth.sampler import sampler_table

    lang = load_language(LANGUAGES[selection])
    geometry, samplers = geometry_table(lang), sampler_table(lang)
    for profile in ("native", "ase"):
        auto = build_automaton(lang, profile)
        tok = auto.tokenizer
        seq = tok.tokenize(typical_scene(lang))
        assert auto.accepts(seq.tokens), f"{profile}: the automaton rejects a scene using every command"
        assert np.array_equal(auto.slot[auto.trace(seq.tokens)], seq.slots)
    for name in lang.commands:
        assert name in geometry, f"{name}: no geometry"
        assert name in samplers, f"{name}: no sampler"


def test_an_unknown_command_never_yields_silent_nothing(base):
    with pytest.raises(Exception, match="unknown command"):
        base.read("make_staircase, id=1")
    with pytest.raises(Exception, match="expected a command token"):
        base.tokenizer("native").detokenize([1, 2, 60, 3])
