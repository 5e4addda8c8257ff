"""The automaton in real model loops: origins, in-place masks, wide ranges, finished rows, size bound,
prefixes, reset and reorder. Each gap the verification found has a regression test here."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from sslang import load_language
from sslang.automaton import Automaton, DecodeError, build_automaton

torch = pytest.importorskip("torch")

FULL = load_language(("prim", "curved_wall", "wall_prim", "door_state", "pillar"))
BACKENDS = ["numpy", "torch"]


def _arr(backend: str, x: np.ndarray):
    return torch.from_numpy(np.ascontiguousarray(x)) if backend == "torch" else x


def _np(x) -> np.ndarray:
    return x.cpu().numpy() if hasattr(x, "cpu") else np.asarray(x)


def _walk(auto: Automaton, rng: np.random.Generator, cap: int, n: int, origin=None) -> list[int]:
    """A valid random prefix of ``n`` tokens (fewer if it ends), STOP rarely chosen."""
    b = auto.start(1, cap, backend="numpy", origin=origin)
    out = [auto.tokenizer.start]
    while len(out) < n and not b.finished[0]:
        score = np.where(b.mask()[0], rng.random(auto.vocab_size), -1.0)
        score[auto.tokenizer.stop] *= 0.02
        t = int(score.argmax())
        out.append(t)
        b.advance(np.array([t]))
    return out


# -- origins ------------------------------------------------------------------------------------


@pytest.mark.parametrize("profile", ["native", "ase"])
@pytest.mark.parametrize("origin", [(0.05, 0.0, 0.0), (-0.05, 30.0, -10.0), (40.0, -60.0, 1.0)])
def test_coordinate_spans_follow_the_origin(profile: str, origin: tuple) -> None:
    """Regression: with origin (0.05, 0, 0) a native position_x decoded to 50.05, which the reader rejects."""
    auto = build_automaton(FULL, profile)
    tok = auto.tokenizer
    for j, f in enumerate(auto.axis_fields):
        lo, hi = auto.value_span(j, origin)
        ok = [tok.decode_value(f, t, origin) for t in range(f.first_token, f.first_token + f.size)]
        want = [f.first_token + i for i, v in enumerate(ok) if f.param.type.check(v) == ""]
        assert (lo, hi) == (want[0], want[-1] + 1)
    # The batched mask at a coordinate state is that span, for every row's own origin.
    rng = np.random.default_rng(1)
    pre = _walk(auto, rng, 200, 3)  # START PART cmd: the next token is a coordinate of most commands
    state = auto.prefix_state(pre, 200)[0]
    j = int(auto.axis_column[state])
    if j < 0:
        pytest.skip("the walk's command starts with a non-coordinate")
    b = auto.start(3, 200, backend="numpy", prefix=pre, origin=[None, origin, (0.0, 0.0, 0.0)])
    m = b.mask()
    lo, hi = auto.value_span(j, origin)
    assert np.flatnonzero(m[1]).tolist() == list(range(lo, hi))
    assert (m[0] == m[2]).all() and (m[0] == auto.rows[auto.row(state, 196)]).all()


def test_an_origin_outside_every_range_is_an_error() -> None:
    auto = build_automaton(FULL, "native")
    with pytest.raises(DecodeError, match=r"origin \(200.0, 0.0, 0.0\): no make_wall.a_x token decodes"):
        auto.start(2, 100, backend="numpy", origin=(200.0, 0.0, 0.0))
    with pytest.raises(DecodeError, match="three finite numbers"):
        auto.start(1, 100, backend="numpy", origin=[(float("nan"), 0.0, 0.0)])


# -- apply --------------------------------------------------------------------------------------


@pytest.mark.parametrize("backend", BACKENDS)
def test_apply_in_place(backend: str) -> None:
    """Regression: apply(x, out=x) silently replaced the logits with zeros."""
    auto = build_automaton(FULL, "native")
    rng = np.random.default_rng(0)
    pre = [_walk(auto, rng, 300, k) for k in (1, 3, 5, 14)]
    b = auto.start(4, 300, backend=backend, prefix=pre, origin=(0.05, 0.0, 0.0))
    x = _arr(backend, rng.normal(size=(4, auto.vocab_size)).astype(np.float32))
    want = _np(b.apply(x)).copy()
    got = b.apply(x, out=x)
    assert got is x
    assert np.array_equal(_np(x), want)  # -inf where masked, the logits elsewhere
    assert np.isfinite(want).any(axis=1).all() and np.isneginf(want).any(axis=1).all()


# -- wide ase ranges ------------------------------------------------------------------------------


@pytest.mark.parametrize("coordinate", [(-1000.0, 100.0), (-100.0, 1000.0), (-51.0, 49.0), (40.0, 3000.0)])
def test_span_search_finds_any_interior_interval(coordinate: tuple) -> None:
    """Regression: the span search probed three interior points, so with a wide ase range a command
    silently dropped out of the automaton."""
    auto = build_automaton(FULL, "ase", ranges={"coordinate": coordinate})
    tok = auto.tokenizer
    for c, fields in tok.fields.items():
        for f, span in zip(fields, auto.spans[c], strict=True):
            if f.kind == "ref":
                continue
            good = [
                t
                for t in range(f.first_token, f.first_token + f.size)
                if f.param.type.check(tok.decode_value(f, t)) == ""
            ]
            assert span == ((good[0], good[-1] + 1) if good else (f.first_token, f.first_token)), (c, f.key)
    assert not auto.undecodable
    after_wall = auto.prefix_state(_walk_command(auto, "make_wall"), 100)[0]
    part = int(auto.next_state[after_wall, tok.part])
    for c in ("make_door", "make_window", "make_bbox"):
        assert auto.next_state[part, tok.command_token[c]] != auto.reject, c


def _walk_command(auto: Automaton, command: str) -> list[int]:
    """START, one entity of ``command`` with its first allowed value everywhere."""
    tok = auto.tokenizer
    out = [tok.start, tok.part, tok.command_token[command]]
    for lo, _ in auto.spans[command]:
        out.append(lo)
    return out


def test_undecodable_commands_are_explained_without_a_sentinel() -> None:
    """Regression: explain printed a 1073741825-token need for a command that had dropped out."""
    auto = build_automaton(FULL, "ase", ranges={"coordinate": (100.0, 200.0)})  # no coordinate fits [-50, 50]
    tok = auto.tokenizer
    assert "make_wall" in auto.undecodable and "coord" in auto.undecodable["make_wall"]
    part = int(auto.next_state[auto.start_state, tok.part])
    text = auto.explain(part, tok.command_token["make_wall"], 100)
    assert text.startswith("after PART: make_wall can never be decoded in this profile: make_wall.a_x")
    for s in range(auto.n_states):
        for t in [tok.part, tok.stop, *tok.command_token.values(), auto.vocab_size - 1]:
            assert str((1 << 30) + 1) not in auto.explain(s, t, 50)


# -- finished rows ------------------------------------------------------------------------------


@pytest.mark.parametrize("backend", BACKENDS)
def test_finished_rows_keep_their_budget(backend: str) -> None:
    """Regression: a finished row's budget kept falling under PAD until, about three caps on, its mask
    read START's rows and opened again."""
    auto = build_automaton(load_language(), "native", max_length=64)  # a short cap, a short test
    tok = auto.tokenizer
    b = auto.start(2, [3, auto.max_length], backend=backend)
    b.advance(_arr(backend, np.array([tok.stop, tok.stop])))
    pad = _arr(backend, np.array([tok.pad, tok.pad]))
    only_pad = np.zeros(auto.vocab_size, dtype=bool)
    only_pad[tok.pad] = True
    for step in range(4 * auto.max_length):  # the old budget reached START's rows after ~3 caps
        assert _np(b.remaining).tolist() == [1, auto.max_length - 2], step
        assert (_np(b.mask()) == only_pad).all(), step
        b.advance(pad)
    cur = auto.cursor(3)
    for t in [tok.stop] + [tok.pad] * 10:
        cur.advance(t)
    assert cur.remaining == 1 and cur.finished


# -- the size bound -------------------------------------------------------------------------------


def _targets_and_dependents(tmp_path: Path, n: int):
    """n commands that others must reference, declared before their n dependents (the worst order)."""
    lines = []
    for i in range(n):
        lines += [
            f"%extend command: make_t{i}",
            f'make_t{i}: "make_t{i}" arg{{"id", ident{{"{10000 + 1000 * i}"}}}} arg{{"x", coord_x}}',
        ]
    for i in range(n):
        ref = f'arg{{"t_id", ref{{"make_t{i}"}}}}'
        lines += [
            f"%extend command: make_d{i}",
            f'make_d{i}: "make_d{i}" arg{{"id", ident{{"{50000 + 1000 * i}"}}}} {ref} arg{{"y", coord_y}}',
        ]
    path = tmp_path / f"many{n}.lark"
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return load_language([str(path)])


@pytest.mark.parametrize("profile", ["native", "ase"])
def test_states_are_bounded_with_a_clear_error(tmp_path: Path, profile: str) -> None:
    """Regression: the states grew as 2^F in the number F of commands others must reference, unbounded."""
    small = Automaton(_targets_and_dependents(tmp_path, 3).tokenizer(profile))
    assert small.n_states <= 200
    lang = _targets_and_dependents(tmp_path, 9)
    with pytest.raises(DecodeError, match=r"needs more than 1024 states: .* \(make_wall, make_t0, .*make_t8\)"):
        Automaton(lang.tokenizer(profile))
    bigger = Automaton(_targets_and_dependents(tmp_path, 6).tokenizer(profile), max_states=600)
    with pytest.raises(DecodeError, match="more than 200 states"):
        Automaton(_targets_and_dependents(tmp_path, 6).tokenizer(profile), max_states=200)
    assert bigger.n_states <= 600


def test_flags_no_command_needs_are_dropped() -> None:
    """Once every command that needs a wall is behind, the states stop telling walls apart."""
    auto = build_automaton(FULL, "native")
    tok = auto.tokenizer
    order = list(tok.commands)
    for s in range(auto.n_states):
        info = auto.info(s)
        for c, bit in auto._flag_bit.items():
            if info.flags & bit and info.command:
                needers = [d for d in order if c in auto.required[d]]
                assert any(order.index(d) >= order.index(info.command) for d in needers)


# -- prefixes -------------------------------------------------------------------------------------


def test_prefix_errors_name_the_position() -> None:
    auto = build_automaton(FULL, "native")
    tok = auto.tokenizer
    with pytest.raises(DecodeError, match="a prefix starts with START"):
        auto.start(1, 100, backend="numpy", prefix=[tok.part])
    with pytest.raises(DecodeError, match="prefix position 2: after PART: make_door needs a make_wall"):
        auto.start(1, 100, backend="numpy", prefix=[tok.start, tok.part, tok.command_token["make_door"]])
    with pytest.raises(DecodeError, match="12 tokens; the cap is 11"):
        auto.start(1, 11, backend="numpy", prefix=[*_walk_command(auto, "make_wall"), tok.stop])
    top = _walk_command(auto, "make_wall")
    top[3] = tok.value_offset + 2000  # a_x = 50.0, which 50.05 would be with the origin
    with pytest.raises(DecodeError, match=r"prefix position 3: make_wall.a_x token 2013 is outside .* origin"):
        auto.start(1, 100, backend="numpy", prefix=top, origin=(0.05, 0.0, 0.0))


@pytest.mark.parametrize("backend", BACKENDS)
def test_reset_starts_new_sequences_in_some_rows(backend: str) -> None:
    auto = build_automaton(FULL, "native")
    rng = np.random.default_rng(3)
    walks = [_walk(auto, rng, 400, 40) for _ in range(4)]
    b = auto.start(4, 400, backend=backend, prefix=walks)
    keep = _np(b._regs).copy()
    new = _walk(auto, rng, 120, 25, origin=(0.05, 0.0, 0.0))
    b.reset([2], prefix=new, max_length=120, origin=(0.05, 0.0, 0.0))
    b.reset([0])  # just after START, same cap
    fresh = auto.start(4, [400, 400, 120, 400], backend="numpy", prefix=[None, walks[1], new, walks[3]])
    assert _np(b.state).tolist() == fresh.state.tolist()
    assert _np(b.remaining).tolist() == fresh.remaining.tolist()
    assert (_np(b.counts) == fresh.counts).all()
    k = 3 + len(auto.counted)  # state, budget, reference and count registers of the other rows
    assert (_np(b._regs)[[1, 3], :k] == keep[[1, 3], :k]).all()
    assert (_np(b.mask())[[1, 3]] == fresh.mask()[[1, 3]]).all()
    assert b.caps.tolist() == [400, 400, 120, 400] and b.origins[2] == (0.05, 0.0, 0.0)


@pytest.mark.parametrize("backend", BACKENDS)
def test_reorder_follows_the_parents(backend: str) -> None:
    """Random walks with random reorders (repeats included) against fresh batches built from the
    reordered histories: state, budget, counts, origins and masks agree at every step."""
    auto = build_automaton(FULL, "native")
    rng = np.random.default_rng(7)
    n, cap = 6, 160
    origins = [None, (0.05, 0.0, 0.0), (-3.0, 2.0, 0.5), None, (0.0, 0.0, 0.0), (10.0, -20.0, 0.0)]
    b = auto.start(n, cap, backend=backend, origin=origins)
    hist = [[auto.tokenizer.start] for _ in range(n)]
    for step in range(120):
        m = _np(b.mask())
        pick = np.where(m, rng.random(m.shape), -1.0).argmax(axis=1)
        b.advance(_arr(backend, pick))
        for h, t in zip(hist, pick, strict=True):
            h.append(int(t))
        if step % 7 == 3:
            parents = rng.integers(0, n, n)
            b.reorder(_arr(backend, parents))
            hist = [list(hist[p]) for p in parents]
            origins = [origins[p] for p in parents]
        fresh = auto.start(n, cap, backend="numpy", prefix=hist, origin=origins)
        assert _np(b.state).tolist() == fresh.state.tolist(), step
        assert _np(b.remaining).tolist() == fresh.remaining.tolist(), step
        assert (_np(b.counts) == fresh.counts).all(), step
        assert b.origins == fresh.origins
        assert (_np(b.mask()) == fresh.mask()).all(), step
