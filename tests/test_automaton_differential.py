"""A differential check: the automaton's masks against a recognizer written from the declarations.

The recognizer below knows the token layout of each profile (the format reference, §2) and reads
parameter types from the declarations; it never looks at the automaton's tables, nor at the
tokenizer's fields. Along random walks (biased toward STOP, PART, NONE and the edges of ranges,
with caps that end mid-entity) both must allow exactly the same tokens at every step.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from sslang import Language, available_extensions, load_language
from sslang.automaton import build_automaton
from sslang.values import Enum, Ident, Integer, Label, Real, Ref

PAD, START, PART, STOP = 0, 1, 2, 3


class Recognizer:
    """Allowed next tokens of a prefix, from first principles (one sequence, incremental)."""

    def __init__(self, lang: Language, profile: str, cap: int):
        self.lang, self.profile, self.cap = lang, profile, cap
        tok = lang.tokenizer(profile)  # only for its public constants: vocabulary size, classes, bins
        self.vocab = tok.vocab_size
        if profile == "native":
            self.order = list(lang.order)
            self.cmd_token = {c: 5 + i for i, c in enumerate(self.order)}
            self.first = 5 + len(self.order)
        else:
            base = [c for c in ("make_wall", "make_door", "make_window", "make_bbox") if c in lang.commands]
            self.order = base + [c for c in lang.order if c not in base]
            self.cmd_token = {c: 7 + i for i, c in enumerate(self.order)}
            self.first = 6
            self.bins, self.classes, self.ranges = tok.num_bins, tok.classes, tok.ranges
        self.params = {c: [p for p in lang.commands[c].params if self._tokenized(p)] for c in self.order}
        self.tokens = [START]
        self.entities: list[str] = []  # commands emitted, in order
        self.current: str | None = None  # the command being written
        self.filled = 0

    def _tokenized(self, p) -> bool:
        if isinstance(p.type, Ident):
            return False
        return not (self.profile == "ase" and (p.key == "id" or "_id" in p.key))

    def _size(self, p) -> int:
        """How many value tokens of parameter p decode to a value its declaration accepts."""
        t = p.type
        if self.profile == "native":
            if isinstance(t, Real):
                n = math.floor((t.max - t.min) / t.resolution + 0.5) + 1
                while round(t.min + (n - 1) * t.resolution, 10) > t.max:
                    n -= 1
                return n
            if isinstance(t, Ref):
                return sum(e == t.command for e in self.entities) - (t.command == self.current)
            if isinstance(t, Enum):
                return len(t.values)
            if isinstance(t, Label):
                return len(t.vocabulary)
            return t.max - t.min + 1
        if isinstance(t, Real):
            lo, hi = (0.0, 32.0) if t.axis else self.ranges.get(t.name, (t.min, t.max))
            return sum(t.min <= b / self.bins * (hi - lo) + lo <= t.max for b in range(self.bins))
        if isinstance(t, Label):
            return len(self.classes)
        if isinstance(t, Enum):
            return len(t.values)
        assert isinstance(t, Integer)
        return max(0, min(t.max, self.bins - 1) - max(t.min, 0) + 1)

    def _startable(self, c: str) -> bool:
        last = self.entities[-1] if self.entities else None
        if last is not None and self.order.index(c) < self.order.index(last):
            return False
        for p in self.lang.commands[c].params:
            if isinstance(p.type, Ref) and p.type.none is None and p.type.command not in self.entities:
                return False
        return True

    def _entity_tokens(self, c: str) -> int:
        return 1 + len(self.params[c])  # the command and its values (PART counted apart)

    def allowed(self) -> np.ndarray:
        out = np.zeros(self.vocab, dtype=bool)
        room = self.cap - len(self.tokens)  # tokens that may still follow
        last = self.tokens[-1]
        if last == STOP or (self.tokens and STOP in self.tokens):
            out[PAD] = True
            return out
        if self.current is None and last == PART:
            for c in self.order:
                if self._startable(c) and self._entity_tokens(c) + 1 <= room:
                    out[self.cmd_token[c]] = True
            return out
        if self.current is not None and self.filled < len(self.params[self.current]):
            p = self.params[self.current][self.filled]
            out[self.first : self.first + self._size(p)] = True
            if self.profile == "native" and isinstance(p.type, Ref) and p.type.none is not None:
                out[4] = True
            return out
        # Between entities: STOP, or PART when some entity can still start and finish.
        out[STOP] = room >= 1
        fits = [c for c in self.order if self._startable(c) and 1 + self._entity_tokens(c) + 1 <= room]
        out[PART] = bool(fits)
        return out

    def feed(self, t: int) -> None:
        if self.current is None and self.tokens[-1] == PART:
            self.current = next(c for c, x in self.cmd_token.items() if x == t)
            self.entities.append(self.current)
            self.filled = 0
        elif self.current is not None and self.filled < len(self.params[self.current]):
            self.filled += 1
        if self.current is not None and self.filled == len(self.params[self.current]):
            self.current = None
        self.tokens.append(t)


LANGS = [(), tuple(available_extensions())]


@pytest.mark.parametrize("profile", ["native", "ase"])
@pytest.mark.parametrize("extensions", LANGS, ids=["base", "all"])
def test_masks_equal_an_independent_recognizer(extensions: tuple[str, ...], profile: str) -> None:
    lang = load_language(extensions)
    auto = build_automaton(lang, profile)
    rng = np.random.default_rng(len(extensions) * 7 + len(profile))
    n, steps = 32, 300
    caps = rng.integers(2, steps + 2, size=n)
    caps[:4] = [2, 3, 12, 13]  # nothing, STOP only, edges of the first entity
    batch = auto.start(n, caps, backend="numpy")
    rec = [Recognizer(lang, profile, int(c)) for c in caps]
    favourite = np.array([PART, 4, auto.vocab_size - 1, rec[0].first, rec[0].first + 1])
    for _ in range(steps):
        mask = batch.mask()
        for i, r in enumerate(rec):
            want = r.allowed()
            assert (mask[i] == want).all(), (
                f"seq {i} after {r.tokens}: automaton only {np.flatnonzero(mask[i] & ~want)[:8]}, "
                f"recognizer only {np.flatnonzero(want & ~mask[i])[:8]}"
            )
        score = rng.random(mask.shape)
        score[:, favourite] += rng.random((n, len(favourite))) * 0.7  # lean toward the edge tokens
        score[:, STOP] *= 0.15  # a scene ends early now and then, mostly at its cap
        pick = np.argmax(np.where(mask, score, -1.0), axis=1)
        batch.advance(pick)
        for r, t in zip(rec, pick, strict=True):
            r.feed(int(t))
    assert batch.finished.all()
    entities = [len(r.entities) for r in rec]
    assert max(entities) >= 10 and sum(r.tokens.index(STOP) + 1 == r.cap for r in rec) >= 3  # walks reach caps


@pytest.mark.parametrize("profile", ["native", "ase"])
def test_random_sequences_are_judged_alike(profile: str) -> None:
    """Mostly invalid random sequences: the automaton rejects exactly where the recognizer does."""
    lang = load_language(tuple(available_extensions()))
    auto = build_automaton(lang, profile)
    rng = np.random.default_rng(11)
    for _ in range(200):
        rec = Recognizer(lang, profile, 60)
        cur = auto.cursor(60)
        for _ in range(59):
            ok = rec.allowed()
            t = int(rng.choice(np.flatnonzero(ok))) if rng.random() < 0.9 else int(rng.integers(auto.vocab_size))
            assert cur.allows(t) == bool(ok[t])
            if not ok[t]:
                break
            cur.advance(t)
            rec.feed(t)
