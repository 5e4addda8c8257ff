"""The automaton's tables: structure, exhaustive liveness, slots, explanations (no torch needed)."""

from __future__ import annotations

import numpy as np
import pytest

from sslang import TokenizeError, available_extensions, load_language
from sslang.automaton import COMMAND, FIELD, PART, START, Automaton, build_automaton

LANGS = {"base": (), "all": tuple(available_extensions())}
CASES = [(name, profile) for name in LANGS for profile in ("native", "ase")]


def automaton(name: str, profile: str) -> Automaton:
    return build_automaton(load_language(LANGS[name]), profile)


@pytest.fixture(params=CASES, ids=[f"{n}-{p}" for n, p in CASES])
def auto(request: pytest.FixtureRequest) -> Automaton:
    return automaton(*request.param)


def between(a: Automaton, s: int) -> bool:
    info = a.info(s)
    return info.kind == START or (info.kind in (COMMAND, FIELD) and info.expects is None)


def test_cached_by_language_hash_and_options() -> None:
    lang = load_language(LANGS["all"])
    a = build_automaton(lang, "native")
    assert a is build_automaton(lang, "native")
    assert a is not build_automaton(lang, "ase")
    assert a is not build_automaton(lang, "native", ordered=False)
    assert build_automaton(load_language(), "native") is not a


def test_table_shapes(auto: Automaton) -> None:
    n, v = auto.n_states, auto.vocab_size
    assert auto.next_state.shape == (n, v)
    assert auto.allowed.shape == (n, (v + 7) // 8) and auto.allowed.dtype == np.uint8
    assert auto.dist.shape == auto.slot.shape == (n,)
    assert auto.row_index.shape == (n, auto.max_length + 1)
    assert auto.next_state.max() < n and not auto.next_state.flags.writeable
    # The bitmask is exactly the tokens with a successor.
    bits = np.unpackbits(auto.allowed, axis=1, bitorder="little")[:, :v].astype(bool)
    assert (bits == (auto.next_state != auto.reject)).all()


def test_every_state_is_reachable(auto: Automaton) -> None:
    seen = {auto.init}
    frontier = [auto.init]
    while frontier:
        s = frontier.pop()
        for t in np.unique(auto.next_state[s]):
            if t != auto.reject and t not in seen:
                seen.add(int(t))
                frontier.append(int(t))
    assert seen | {auto.reject} == set(range(auto.n_states))


def test_dist_is_the_fewest_tokens_to_finish(auto: Automaton) -> None:
    tok = auto.tokenizer
    assert auto.dist[auto.start_state] == 1  # STOP
    shortest = min(tok.entity_length(c) for c in tok.commands if not auto.required[c])
    assert auto.dist[auto.next_state[auto.start_state, tok.part]] == shortest - 1 + 1
    for s, info in enumerate(auto.states):
        if info.kind == FIELD:
            assert auto.dist[s] == len(tok.fields[info.command]) - 1 - info.index + 1


def test_exhaustive_liveness(auto: Automaton) -> None:
    """For every state and remaining budget: the mask is non-empty, every allowed token leaves a
    completable sequence, every completable token is allowed, and STOP only ends a scene."""
    tok, cap = auto.tokenizer, auto.max_length
    r = np.arange(cap + 1)
    for s in range(auto.n_states):
        if s in (auto.reject, auto.init):
            continue
        info = auto.info(s)
        nxt = auto.next_state[s]
        f = info.expects
        assert (nxt[tok.stop] != auto.reject) == between(auto, s), auto.describe(s)
        if f is not None and f.kind == "ref":
            # A reference state: the window of the count, for every count a sequence can have.
            kmax = (cap - 2) // tok.entity_length(f.target) + 1
            for k in range(kmax + 1):
                counts = np.zeros(len(auto.counted) + 1, dtype=np.int64)
                counts[auto.counted.index(f.target)] = k
                row = auto.rows[auto.row(s, cap, counts)]
                have = k - (f.target == info.command)
                want = np.zeros(auto.vocab_size, dtype=bool)
                want[f.first_token : f.first_token + min(max(have, 0), f.size)] = True
                if f.none_token is not None:
                    want[f.none_token] = True
                assert (row == want).all()
            if f.none_token is None:  # the command only starts once a target exists
                assert info.flags & auto._flag_bit[f.target]
            continue
        rows = auto.rows[auto.row_index[s]]  # [cap + 1, V]
        thr = np.where(nxt == auto.reject, cap + 10, 1 + auto.dist[nxt])
        thr[nxt == auto.pad_state] = 0
        live = r >= auto.dist[s]
        assert rows[live].any(axis=1).all(), f"empty mask in {auto.describe(s)}"
        # Sound: an allowed token keeps the sequence completable within the budget.
        assert not (rows & (thr[None, :] > r[:, None])).any(), auto.describe(s)
        # Complete: every token that keeps it completable is allowed.
        assert (rows == (thr[None, :] <= r[:, None])).all(), auto.describe(s)


def test_forced_table(auto: Automaton) -> None:
    n = auto.rows.sum(axis=1)
    assert (auto.forced == np.where(n == 1, auto.rows.argmax(axis=1), -1)).all()
    assert auto.forced[auto.row(auto.stop_state, 0)] == auto.tokenizer.pad


def test_slots_follow_the_tokenizer(auto: Automaton) -> None:
    tok = auto.tokenizer
    for s, info in enumerate(auto.states):
        if info.kind == COMMAND:
            assert auto.slot[s] == tok.command_slot[info.command]
        elif info.kind == FIELD:
            assert auto.slot[s] == tok.fields[info.command][info.index].slot
        elif info.kind == PART:
            assert auto.slot[s] == tok.part_slot
    assert auto.slot[auto.stop_state] == tok.stop_slot and auto.slot[auto.start_state] == tok.start_slot
    if tok.profile == "ase":
        assert (tok.part_slot, tok.stop_slot) == (3, 2)  # swapped relative to the token ids
        assert {auto.slot[s] for s, i in enumerate(auto.states) if i.kind == COMMAND} == {6}


def test_ase_spans_are_what_decodes() -> None:
    a = automaton("all", "ase")
    tok = a.tokenizer
    cls = next(f for f in tok.fields["make_bbox"] if f.key == "class")
    assert a.spans["make_bbox"][0] == (tok.NUM, tok.NUM + len(tok.classes))
    assert cls.size == len(tok.classes)  # the tokenizer's field spans exactly what decodes
    prim = dict(zip([f.key for f in tok.fields["make_prim"]], a.spans["make_prim"], strict=True))
    assert prim["prim_num"] == (6, 6 + 64) and prim["class"] == (6, 8)


def test_commands_keep_the_emission_order() -> None:
    a = automaton("all", "native")
    tok = a.tokenizer
    after_bbox = a.trace([1, 2, tok.command_token["make_bbox"]] + [tok.value_offset] * 8 + [tok.part])[-1]
    allowed = {c for c, t in tok.command_token.items() if a.rows[a.row(after_bbox, 100), t]}
    assert allowed == {"make_bbox", "make_curved_wall", "make_pillar", "make_prim"}
    free = build_automaton(load_language(LANGS["all"]), "native", ordered=False)
    after = free.trace([1, 2, tok.command_token["make_bbox"]] + [tok.value_offset] * 8 + [tok.part])[-1]
    assert {c for c, t in tok.command_token.items() if free.rows[free.row(after, 100), t]} == {
        "make_wall",
        "make_bbox",
        "make_curved_wall",
        "make_pillar",
        "make_prim",
    }


def test_references_count_emitted_targets() -> None:
    a = automaton("base", "native")
    tok = a.tokenizer
    wall = [tok.part, tok.command_token["make_wall"]] + [tok.value_offset] * 8
    door = [tok.part, tok.command_token["make_door"]]
    cur = a.cursor()
    for t in wall + wall + door:
        cur.advance(t)
    ordinals = np.flatnonzero(cur.allowed())
    assert ordinals.tolist() == [tok.value_offset, tok.value_offset + 1]  # wall #0 or #1, no NONE
    cur.advance(tok.value_offset + 1)
    assert np.flatnonzero(cur.allowed()).tolist() == [tok.NONE, tok.value_offset, tok.value_offset + 1]
    assert not cur.allows(tok.value_offset + 2)
    assert cur.explain(tok.value_offset + 2) == "make_door.wall1_id names make_wall #2, but only 2 came before"


def test_budget_forces_stop() -> None:
    a = automaton("base", "native")
    tok = a.tokenizer
    wall = [tok.part, tok.command_token["make_wall"]] + [tok.value_offset] * 8
    assert a.accepts([1, *wall, tok.stop], max_length=12)
    # After one wall, 10 of 21 tokens remain: a door (9 with STOP) fits, another wall (10) does not.
    with pytest.raises(TokenizeError, match="position 12: after PART: make_wall needs 10 tokens with STOP; 9 tokens"):
        a.trace([1, *wall, *wall, tok.stop], max_length=21)
    with pytest.raises(TokenizeError, match="position 11: no entity fits the length budget: STOP must come now"):
        a.trace([1, *wall, *wall, tok.stop], max_length=20)
    cur = a.cursor(max_length=12)
    for t in wall:
        cur.advance(t)
    assert cur.forced() == tok.stop


@pytest.mark.parametrize(
    ("tokens", "message"),
    [
        ([2], "a sequence starts with START (1); got PART (2)"),
        ([1, 9], "between entities PART (2) or STOP (3) is expected; got token 9"),
        ([1, 2, 6], "after PART: make_door needs a make_wall before it (wall0_id names one)"),
        (
            [1, 2, 5, 9, 9, 9, 9, 9, 9, 2],
            "parameter height of make_wall expects a length in [0, 25.6] m (tokens [9, 1290)); got PART (2)",
        ),
        (
            [1, 2, 5, *[9] * 6, 1289, 1290],
            "parameter thickness of make_wall expects a length in [0, 25.6] m (tokens [9, 1290)); got token 1290",
        ),
        ([1, 3, 3], "after STOP only PAD (0) may follow; got STOP (3)"),
        (
            [1, 2, 8, *[9] * 8, 2, 5],
            "after PART: make_wall cannot follow make_bbox: the native profile emits "
            "commands in the order make_wall, make_door, make_window, make_bbox",
        ),
    ],
)
def test_trace_explains_the_first_rejected_token(tokens: list[int], message: str) -> None:
    a = automaton("base", "native")
    with pytest.raises(TokenizeError) as err:
        a.trace(tokens)
    assert str(err.value) == f"position {len(tokens) - 1}: {message}"


def test_explain_in_the_ase_profile() -> None:
    a = automaton("base", "ase")
    s = a.trace([1, 2, 10])[-1]  # make_bbox: the class comes first
    assert a.explain(s, 6 + 40) == (
        "parameter class of make_bbox expects a class label (35 known) (tokens [6, 41)); got token 46"
    )


def test_trace_accepts_pad_after_stop_only() -> None:
    a = automaton("base", "native")
    assert a.accepts([1, 3, 0, 0])
    assert not a.accepts([1, 2])  # unfinished
    assert not a.accepts([1, 0])


def test_rejects_out_of_vocabulary_tokens() -> None:
    a = automaton("base", "native")
    assert (
        a.explain(a.start_state, a.vocab_size) == f"token {a.vocab_size} is outside the vocabulary [0, {a.vocab_size})"
    )
    b = a.start(2, backend="numpy")
    b.advance(np.array([a.tokenizer.part, 5]))
    assert b.rejected.tolist() == [False, True]
    assert b.mask()[1].tolist() == [True] + [False] * (a.vocab_size - 1)  # a rejected sequence pads


def test_start_checks_the_cap() -> None:
    a = automaton("base", "native")
    with pytest.raises(ValueError, match="max_length must be in"):
        a.start(1, max_length=1, backend="numpy")
    with pytest.raises(ValueError, match="max_length must be in"):
        a.start(1, max_length=a.max_length + 1, backend="numpy")


def test_numpy_batch_matches_the_cursor() -> None:
    """Batched rows equal one-sequence rows along random walks with mixed caps."""
    a = automaton("all", "native")
    rng = np.random.default_rng(3)
    caps = rng.integers(2, 300, size=32)
    batch = a.start(32, caps, backend="numpy")
    cursors = [a.cursor(int(c)) for c in caps]
    logits = rng.normal(size=(32, a.vocab_size)).astype(np.float32)
    for _ in range(300):
        rows = batch.row()
        assert rows.tolist() == [c.row() for c in cursors]
        masked = batch.apply(logits)
        assert (np.isfinite(masked) == batch.mask()).all()
        pick = np.argmax(masked + rng.gumbel(size=masked.shape).astype(np.float32), axis=1)
        batch.advance(pick)
        for c, t in zip(cursors, pick, strict=True):
            c.advance(int(t))
        assert batch.slots.tolist() == [c.slot for c in cursors]
    assert batch.finished.all() and not batch.rejected.any()


def test_build_from_a_tokenizer_directly() -> None:
    tok = load_language(LANGS["all"]).tokenizer("native")
    a = Automaton(tok)
    assert a.n_states == build_automaton(load_language(LANGS["all"])).n_states


@pytest.mark.parametrize("backend", ["numpy", "torch"])
def test_fused_batch_registers_match_the_cursor(backend: str) -> None:
    """The flat step tables keep state, budget and reference counts exactly as the cursor does."""
    if backend == "torch":
        torch = pytest.importorskip("torch")
    a = automaton("all", "native")
    rng = np.random.default_rng(5)
    caps = rng.integers(2, 200, size=16)
    batch = a.start(16, caps, backend=backend)
    cursors = [a.cursor(int(c)) for c in caps]
    for _ in range(200):
        m = np.asarray(batch.mask())
        pick = np.where(m, rng.random(m.shape), -1.0).argmax(axis=1)
        batch.advance(torch.from_numpy(pick) if backend == "torch" else pick)
        for c, t in zip(cursors, pick, strict=True):
            c.advance(int(t))
        assert np.asarray(batch.state).tolist() == [c.state for c in cursors]
        assert np.asarray(batch.remaining).tolist() == [c.remaining for c in cursors]
        assert np.asarray(batch.counts).tolist() == [c.counts for c in cursors]
        assert np.asarray(batch.row()).tolist() == [c.row() for c in cursors]


@pytest.mark.parametrize("backend", ["numpy", "torch"])
def test_tokens_outside_the_vocabulary_reject(backend: str) -> None:
    a = automaton("all", "native")
    tokens = np.array([-1, a.vocab_size, a.vocab_size + 7, a.tokenizer.part])
    if backend == "torch":
        torch = pytest.importorskip("torch")
        tokens = torch.from_numpy(tokens)
    batch = a.start(4, backend=backend)
    batch.advance(tokens)
    assert np.asarray(batch.rejected).tolist() == [True, True, True, False]
    cur = a.cursor()
    assert cur.advance(-1) == a.reject and not a.cursor().allows(a.vocab_size)


def test_every_open_state_has_a_draft_class_and_each_axis_one(auto: Automaton) -> None:
    # decode(draft=...) proposes, per class, the token taken last in it: every field of every
    # command (extensions included) gets a class; coordinates of one axis share theirs across
    # commands, and nothing else shares a class with a coordinate.
    by_class: dict[int, set[str]] = {}
    for s, info in enumerate(auto.states):
        c = int(auto.draft_class[s])
        if auto.done[s] or info.kind == "init":
            assert c == -1
            continue
        assert 0 <= c < len(auto.draft_classes), auto.describe(s)
        f = info.expects
        axis = getattr(f.param.type, "axis", "") if f is not None and f.param is not None else ""
        key = f"axis {axis}" if axis else f"{f.command}.{f.key}" if f is not None else info.kind
        by_class.setdefault(c, set()).add(key)
    for c, keys in by_class.items():
        name = auto.draft_classes[c]
        if name.startswith("axis"):
            assert keys == {name}
        elif name == "part or stop":
            assert keys <= {"start", "field"}
        elif name == "command":
            assert keys == {"part"}
        else:
            assert keys == {name}


def test_snapshot_restore_and_apply_rows(auto: Automaton) -> None:
    tok = auto.tokenizer
    b = auto.start(2, [60, 60], backend="numpy")
    saved = b.snapshot()
    rows0 = b.row().copy()
    b.advance(np.array([tok.part, tok.stop]))
    rows1 = b.row().copy()
    assert b.finished.tolist() == [False, True]
    logits = np.random.default_rng(0).normal(size=(2, 2, auto.vocab_size)).astype(np.float32)
    both = b.apply_rows(logits, np.stack([rows0, rows1], axis=1))
    np.testing.assert_array_equal(both[:, 1], b.apply(logits[:, 1]))
    b.restore(saved)
    assert b.finished.tolist() == [False, False] and (b.row() == rows0).all()
    np.testing.assert_array_equal(both[:, 0], b.apply(logits[:, 0]))
