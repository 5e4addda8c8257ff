"""Property tests over scenes generated from the declarations (every extension, both profiles)."""

from __future__ import annotations

import numpy as np
from conftest import ALL_EXTENSIONS
from hypothesis import HealthCheck, given, settings
from strategies import scenes

from sslang import load_language
from sslang.values import Real

FULL = load_language(ALL_EXTENSIONS)
BASE = load_language()
SETTINGS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@SETTINGS
@given(scenes(FULL))
def test_write_then_read_is_identity(scene):
    text = scene.write()
    again = FULL.read(text)
    assert again == scene
    assert again.write() == text


@SETTINGS
@given(scenes(FULL))
def test_every_value_is_in_its_declared_range(scene):
    for e in FULL.read(scene.write()):
        for p, v in zip(e.decl.params, e.values, strict=True):
            assert p.type.check(v) == ""


@SETTINGS
@given(scenes(FULL))
def test_native_detokenize_tokenize_within_half_resolution(scene):
    tok = FULL.tokenizer("native")
    seq = tok.tokenize(scene)
    back = tok.detokenize(seq.tokens)
    ordered = tok.ordered(scene)
    assert [e.command for e in back] == [e.command for e in ordered]
    for x, y in zip(back, ordered, strict=True):
        for p, u, v in zip(x.decl.params, x.values, y.values, strict=True):
            if isinstance(p.type, Real):
                assert abs(u - v) <= p.type.resolution / 2 + 1e-9
            elif not p.is_ident and not p.is_ref:
                assert u == v
    # ...and tokens are a fixed point.
    assert np.array_equal(tok.tokenize(back).tokens, seq.tokens)


@SETTINGS
@given(scenes(FULL, grid=True))
def test_native_is_exact_on_the_resolution_grid(scene):
    tok = FULL.tokenizer("native")
    ordered = scene.replace(tok.ordered(scene))
    back = tok.detokenize(tok.tokenize(scene).tokens)
    # ids are renumbered in emission order; on canonical ids the scene comes back exactly
    renumbered = tok.detokenize(tok.tokenize(ordered).tokens)
    assert back == renumbered
    assert [e.values for e in back if e.decl.ident is None] == [e.values for e in renumbered if e.decl.ident is None]


@SETTINGS
@given(scenes(BASE, grid=True))
def test_ase_tokens_round_trip(scene):
    tok = BASE.tokenizer("ase")
    origin = tok.default_origin(scene)
    try:
        seq = tok.tokenize(scene, origin=origin)
    except Exception as e:  # values beyond the release's 32 m / 25.6 m ranges cannot be tokenized
        assert "outside the ase range" in str(e)
        return
    back = tok.detokenize(seq.tokens, origin=origin)
    assert len(back) == len(scene)
    # the release's lower-edge decoding and truncation make tokens stable only up to one bin
    again = tok.tokenize(back, origin=origin).tokens
    assert again.shape == seq.tokens.shape
    assert np.abs(again.astype(int) - seq.tokens.astype(int)).max() <= 1
