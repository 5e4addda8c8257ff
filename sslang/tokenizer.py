"""Tokenizers: Scene ⇄ tokens + slots, two profiles derived from the same declarations.

Both profiles write ``START (PART CMD v1 … vk)* STOP`` and give every token a
*slot*: which parameter of which command it fills (or START / PART / STOP /
the command itself). The slot is the "type" input the SceneScript decoder adds
to each token embedding, and it is the state of the decoding automaton.

``native`` (the default)
    Value tokens from each parameter's declared range and resolution, rounded
    to the nearest step and decoded at the step (error ≤ half a resolution).
    Entity ids are implied (numbered from each command's first id), references
    are kept as the ordinal of the referenced entity among those already
    emitted (or NONE), and every extension is included. Entities are emitted in
    the language's dependency order (walls before the doors that name them),
    keeping file order within a command. Each command token has its own slot.

``ase``
    Bit-exact with Meta's released SceneScript tokenizer: PAD 0, START 1,
    PART 2, STOP 3, commands 7… (make_wall 7, make_door 8, make_window 9,
    make_bbox 10, extensions next), values ``bin + 6``; ``id`` and ``*_id``
    keys are not tokenized; 640 truncating bins over the released ranges
    (toward zero, as the release's ``int()``: a value less than one bin below
    a range's start is bin 0), decoded at the lower bin edge; coordinates
    shifted by an origin (the point cloud's minimum corner) in float32 as the
    release's tensors do; the release's
    type sequence (42 types, PART/STOP swapped relative to the values; extension
    types are appended after NUM); entities sorted as its training targets are
    (wall corners swapped so a < b). ``canonicalize=True`` also folds bbox yaw
    by the box symmetry, as the release's rotation augmentation does.

A scene that does not fit (a value outside the range, an unknown class, too
many tokens) is a :class:`~sslang.errors.TokenizeError` naming the entity —
never silent clamping.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from .catalog import base_commands
from .declarations import CommandDecl, Param
from .errors import Diagnostic, TokenizeError
from .scene import Entity, Scene
from .values import Boolean, Enum, Ident, Integer, Label, Real, Ref

if TYPE_CHECKING:
    from .language import Language

__all__ = ["AseTokenizer", "Field", "NativeTokenizer", "TokenSequence", "Tokenizer", "make_tokenizer"]

PAD, START, PART, STOP = 0, 1, 2, 3


@dataclass(frozen=True)
class TokenSequence:
    """Tokens and their slots (int32 arrays of equal length), and the origin used."""

    tokens: np.ndarray
    slots: np.ndarray
    origin: tuple[float, float, float] | None = None

    def __len__(self) -> int:
        return len(self.tokens)

    def as_dict(self) -> dict[str, object]:
        d: dict[str, object] = {"tokens": self.tokens.tolist(), "slots": self.slots.tolist()}
        if self.origin is not None:
            d["origin"] = list(self.origin)
        return d


@dataclass(frozen=True)
class Field:
    """One tokenized parameter of a command: what the automaton and the model see.

    The allowed tokens of the field are ``first_token .. first_token + size - 1``
    (plus ``none_token`` when the reference may be empty). For a reference
    (native profile), only the first *n* of those are valid, where *n* is the
    number of ``target`` entities emitted so far.
    """

    command: str
    key: str
    slot: int
    first_token: int
    size: int
    kind: str  # "real", "integer", "enum", "label", "ref"
    target: str = ""  # referenced command, for refs
    none_token: int | None = None
    param: Param | None = field(default=None, repr=False, compare=False)

    def describe(self) -> str:
        """What the field expects, in words (for ``explain`` and error messages)."""
        what = self.param.type.describe() if self.param is not None else self.kind
        span = f"tokens [{self.first_token}, {self.first_token + self.size})"
        none = f" or NONE ({self.none_token})" if self.none_token is not None else ""
        return f"parameter {self.key} of {self.command} expects {what}: {span}{none}"


class Tokenizer:
    """Common structure of both profiles; use :func:`make_tokenizer` or ``Language.tokenizer``."""

    profile = ""

    def __init__(self, language: Language, max_length: int = 2048):
        self.language = language
        self.max_length = max_length
        self.pad, self.start, self.part, self.stop = PAD, START, PART, STOP
        # Filled by the profile: command tokens, slots, fields.
        self.command_token: dict[str, int] = {}
        self.command_slot: dict[str, int] = {}
        self.fields: dict[str, tuple[Field, ...]] = {}
        self.slot_names: list[str] = []
        self.vocab_size = 0
        self.pad_slot = self.start_slot = self.part_slot = self.stop_slot = 0

    # -- structure --------------------------------------------------------
    @property
    def n_slots(self) -> int:
        return len(self.slot_names)

    @property
    def commands(self) -> tuple[str, ...]:
        """Commands in emission order."""
        return tuple(self.command_token)

    def token_names(self) -> list[str]:
        """A readable name per token id (for tables, explain and the grammar-engine benchmark)."""
        names = [f"v{i}" for i in range(self.vocab_size)]
        for i, n in ((PAD, "PAD"), (START, "START"), (PART, "PART"), (STOP, "STOP")):
            names[i] = n
        return names

    def entity_length(self, command: str) -> int:
        """Tokens of one entity including its PART."""
        return 2 + len(self.fields[command])

    def check_commands(self, scene: Scene) -> None:
        """TokenizeError naming the first entity whose command this tokenizer's language does not
        declare as the scene does (never a silent drop: select the extension that declares it)."""
        if scene.language is self.language:
            return
        mine = self.language.commands
        seen: set[int] = set()
        for e in scene.entities:
            if id(e.decl) in seen:
                continue
            d = mine.get(e.decl.name)
            if d is None or d.keys != e.decl.keys:
                what = "does not declare" if d is None else "declares other parameters for"
                ext = f" (from extension '{e.decl.extension}')" if e.decl.extension else ""
                raise TokenizeError(
                    f"{scene.filename}: {_where(e)}: the {self.profile} tokenizer's language {what} "
                    f"{e.decl.name}{ext}; select the extension with --ext or a '# ext:' comment"
                )
            seen.add(id(e.decl))

    def check_length(self, n: int, what: str) -> None:
        """TokenizeError when ``n`` tokens (of ``what``, for the message) exceed ``max_length``."""
        if n > self.max_length:
            raise TokenizeError(f"{what} needs {n} tokens; the {self.profile} profile's limit is {self.max_length}")

    # -- API ------------------------------------------------------------------
    def tokenize(self, scene: Scene, origin: Sequence[float] | None = None) -> TokenSequence:
        """Scene → tokens and slots."""
        raise NotImplementedError

    def detokenize(self, tokens: Sequence[int] | np.ndarray, origin: Sequence[float] | None = None) -> Scene:
        """Tokens (up to STOP; PAD after is ignored) → Scene. TokenizeError on an invalid sequence."""
        raise NotImplementedError

    def decode_value(self, f: Field, token: int, origin: Sequence[float] | None = None) -> object:
        """The value one token of field ``f`` stands for (references: the ordinal, or None for NONE),
        coordinates shifted by ``origin`` as ``detokenize`` does; TokenizeError when it does not decode."""
        raise NotImplementedError

    def tokenize_batch(
        self, scenes: Sequence[Scene], origins: Sequence[Sequence[float] | None] | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Scenes → (tokens [B, T], slots [B, T], lengths [B]), padded with PAD / the PAD slot."""
        seqs = [self.tokenize(s, None if origins is None else origins[i]) for i, s in enumerate(scenes)]
        lengths = np.array([len(s) for s in seqs], dtype=np.int32)
        width = int(lengths.max()) if len(seqs) else 0
        toks = np.full((len(seqs), width), self.pad, dtype=np.int32)
        slots = np.full((len(seqs), width), self.pad_slot, dtype=np.int32)
        for i, s in enumerate(seqs):
            toks[i, : len(s)] = s.tokens
            slots[i, : len(s)] = s.slots
        return toks, slots, lengths

    def detokenize_batch(
        self, tokens: np.ndarray, origins: Sequence[Sequence[float] | None] | None = None
    ) -> list[Scene]:
        """A [B, T] array of token rows → Scenes."""
        return [self.detokenize(row, None if origins is None else origins[i]) for i, row in enumerate(tokens)]

    def _split(self, tokens: Sequence[int] | np.ndarray) -> list[tuple[int, str, list[int]]]:
        """Check the sequence structure; return (position of CMD, command, value tokens) per entity."""
        toks = [int(t) for t in tokens]
        if not toks or toks[0] != START:
            raise TokenizeError("a token sequence starts with START (1)")
        by_token = {t: c for c, t in self.command_token.items()}
        out = []
        i = 1
        while True:
            if i >= len(toks):
                raise TokenizeError(f"no STOP: the sequence ends at position {i} without STOP ({STOP})")
            t = toks[i]
            if t == STOP:
                rest = toks[i + 1 :]
                if any(x != PAD for x in rest):
                    raise TokenizeError(f"tokens after STOP at position {i} must be PAD")
                self.check_length(i + 1, "the sequence")
                return out
            if t != PART:
                raise TokenizeError(f"position {i}: expected PART ({PART}) or STOP ({STOP}) between entities, got {t}")
            if i + 1 >= len(toks) or toks[i + 1] not in by_token:
                got = toks[i + 1] if i + 1 < len(toks) else "the end"
                known = ", ".join(f"{c}={v}" for c, v in self.command_token.items())
                raise TokenizeError(f"position {i + 1}: expected a command token ({known}), got {got}")
            cmd = by_token[toks[i + 1]]
            n = len(self.fields[cmd])
            vals = toks[i + 2 : i + 2 + n]
            if len(vals) < n:
                raise TokenizeError(f"position {i + 1}: {cmd} needs {n} value tokens; the sequence ends")
            for k, (f, v) in enumerate(zip(self.fields[cmd], vals, strict=True)):
                ok = f.first_token <= v < f.first_token + f.size or (f.none_token is not None and v == f.none_token)
                if not ok:
                    raise TokenizeError(f"position {i + 2 + k}: {f.describe()}; got {v}")
            out.append((i + 1, cmd, vals))
            i += 2 + n


# ---------------------------------------------------------------------------
# native


def _real_steps(t: Real) -> int:
    return math.floor((t.max - t.min) / t.resolution + 0.5) + 1


class NativeTokenizer(Tokenizer):
    """sslang's own profile (see the module docstring).

    >>> from sslang import load_language
    >>> lang = load_language()
    >>> tok = lang.tokenizer("native")
    >>> scene = lang.read("make_wall, id=0, a_x=0.0, a_y=0.0, a_z=0.0, b_x=4.0, b_y=0.0, b_z=0.0, "
    ...                   "height=2.5, thickness=0.0")
    >>> seq = tok.tokenize(scene)
    >>> seq.tokens[:3].tolist(), len(seq)
    ([1, 2, 5], 12)
    >>> tok.detokenize(seq.tokens)[0]["b_x"]
    4.0
    """

    profile = "native"
    NONE = 4

    def __init__(self, language: Language, max_length: int = 2048, vocab_limit: int = 2048):
        super().__init__(language, max_length)
        self.none = self.NONE
        order = language.order
        self.value_offset = 5 + len(order)
        self.pad_slot, self.start_slot, self.part_slot, self.stop_slot = 0, 1, 2, 3
        self.slot_names = ["PAD", "START", "PART", "STOP"]
        max_size = 1
        for k, name in enumerate(order):
            self.command_token[name] = 5 + k
        for name in order:
            decl = language.commands[name]
            self.command_slot[name] = len(self.slot_names)
            self.slot_names.append(name)
            fields = []
            for p in decl.params:
                if isinstance(p.type, Ident):
                    continue
                size, kind, target, none_token = self._codec(p)
                fields.append(
                    Field(name, p.key, len(self.slot_names), self.value_offset, size, kind, target, none_token, p)
                )
                self.slot_names.append(f"{name}.{p.key}")
                max_size = max(max_size, size)
            self.fields[name] = tuple(fields)
        self.vocab_size = self.value_offset + max_size
        if self.vocab_size > vocab_limit:
            widest = max((f for fs in self.fields.values() for f in fs), key=lambda f: f.size)
            raise TokenizeError(
                f"the native vocabulary would need {self.vocab_size} tokens (limit {vocab_limit}); "
                f"the widest parameter is {widest.command}.{widest.key} with {widest.size} values"
            )

    def _codec(self, p: Param) -> tuple[int, str, str, int | None]:
        t = p.type
        if isinstance(t, Real):
            return _real_steps(t), "real", "", None
        if isinstance(t, Ref):
            # Ordinals up to the most entities of the target that fit in one sequence.
            target = self.language.commands[t.command]
            per_entity = 2 + sum(not isinstance(q.type, Ident) for q in target.params)
            return (self.max_length - 2) // per_entity, "ref", t.command, self.NONE if t.none is not None else None
        if isinstance(t, Integer):
            return t.max - t.min + 1, "integer", "", None
        if isinstance(t, Enum | Boolean):
            return len(t.values), "enum", "", None
        if isinstance(t, Label):
            return len(t.vocabulary), "label", "", None
        raise TokenizeError(f"{p.key}: no native codec for type {t.name}")

    def token_names(self) -> list[str]:
        names = super().token_names()
        names[self.NONE] = "NONE"
        for c, t in self.command_token.items():
            names[t] = c
        return names

    def ordered(self, scene: Scene) -> list[Entity]:
        """Entities in emission order: by the language's dependency order, file order within a command."""
        rank = {c: i for i, c in enumerate(self.language.order)}
        return sorted(scene.entities, key=lambda e: rank[e.decl.name])

    def tokenize(self, scene: Scene, origin: Sequence[float] | None = None) -> TokenSequence:
        self.check_commands(scene)
        o = (0.0, 0.0, 0.0) if origin is None else checked_origin(origin)
        axis = {"x": o[0], "y": o[1], "z": o[2]}
        entities = self.ordered(scene)
        total = 2 + sum(self.entity_length(e.decl.name) for e in entities)
        self.check_length(total, f"{scene.filename} ({len(entities)} entities)")
        toks = [START]
        slots = [self.start_slot]
        # Ordinal of every emitted entity id, per command (references point back).
        ordinals: dict[str, dict[object, int]] = {}
        try:
            for e in entities:
                name = e.decl.name
                toks += [PART, self.command_token[name]]
                slots += [self.part_slot, self.command_slot[name]]
                for f in self.fields[name]:
                    v = e[f.key]
                    toks.append(self._encode(f, v, e, axis, ordinals))
                    slots.append(f.slot)
                if e.decl.ident is not None:
                    table = ordinals.setdefault(name, {})
                    table.setdefault(e.id, len(table))
        except TokenizeError as err:
            raise _located(scene, err) from None
        toks.append(STOP)
        slots.append(self.stop_slot)
        return TokenSequence(np.array(toks, dtype=np.int32), np.array(slots, dtype=np.int32), o)  # type: ignore[arg-type]

    def _encode(self, f: Field, v: object, e: Entity, axis: dict[str, float], ordinals: dict) -> int:
        t = f.param.type  # type: ignore[union-attr]
        if f.kind == "real":
            x = float(v) - axis.get(t.axis, 0.0)  # type: ignore[arg-type, attr-defined]
            q = (x - t.min) / t.resolution + 0.5  # type: ignore[attr-defined]
            if not 0 <= q < f.size:  # (nan and ±inf included)
                raise _range_error(
                    e,
                    f.key,
                    f"{f.key}={v} does not fit {t.describe()}"  # type: ignore[union-attr]
                    + (" after the origin shift" if t.axis and axis.get(t.axis) else ""),  # type: ignore[attr-defined]
                )
            return f.first_token + min(math.floor(q), f.size - 1)
        if f.kind == "ref":
            if v == t.none:  # type: ignore[attr-defined]
                return self.NONE
            pos = ordinals.get(f.target, {}).get(v)
            if pos is None:
                raise TokenizeError(f"{_where(e)}: {f.key}={v} names no {f.target} before it")
            return f.first_token + pos
        if f.kind == "integer":
            return f.first_token + int(v) - t.min  # type: ignore[attr-defined, call-overload]
        if f.kind == "enum":
            return f.first_token + t.values.index(t.format(v))  # type: ignore[attr-defined]
        if v not in t.vocabulary:  # type: ignore[attr-defined]
            raise TokenizeError(f"{_where(e)}: class '{v}' is not in the {t.name} vocabulary")  # type: ignore[union-attr]
        return f.first_token + t.vocabulary.index(v)  # type: ignore[attr-defined]

    def detokenize(self, tokens: Sequence[int] | np.ndarray, origin: Sequence[float] | None = None) -> Scene:
        o = (0.0, 0.0, 0.0) if origin is None else checked_origin(origin)
        axis = {"x": o[0], "y": o[1], "z": o[2]}
        entities: list[Entity] = []
        ids: dict[str, list[int]] = {}
        for pos, name, vals in self._split(tokens):
            decl: CommandDecl = self.language.commands[name]
            fields = {f.key: (f, v, pos + 1 + k) for k, (f, v) in enumerate(zip(self.fields[name], vals, strict=True))}
            out = []
            for p in decl.params:
                if isinstance(p.type, Ident):
                    mine = ids.setdefault(name, [])
                    mine.append(p.type.first + len(mine))
                    out.append(mine[-1])
                    continue
                f, v, at = fields[p.key]
                out.append(self._decode(f, v, at, axis, ids))
            entities.append(Entity(decl, out))
        return Scene(entities, self.language, filename="<tokens>")

    def decode_value(self, f: Field, token: int, origin: Sequence[float] | None = None) -> object:
        if f.kind == "ref" and token == self.NONE and f.none_token is not None:
            return None
        if not f.first_token <= token < f.first_token + f.size:
            raise TokenizeError(f"{f.describe()}; got {token}")
        if f.kind == "ref":
            return token - f.first_token
        axis = {} if origin is None else dict(zip("xyz", checked_origin(origin), strict=True))
        return self._decode(f, token, 0, axis, {})

    def _decode(self, f: Field, v: int, pos: int, axis: dict[str, float], ids: dict[str, list[int]]) -> object:
        t = f.param.type  # type: ignore[union-attr]
        b = v - f.first_token
        if f.kind == "real":
            # Round away float noise so decoded values print as their step (2.45, not 2.4500000000000006);
            # the top step of a range that is not a whole number of steps decodes to the maximum.
            x = min(t.min + b * t.resolution, t.max)  # type: ignore[attr-defined]
            return round(x + axis.get(t.axis, 0.0), 10) + 0.0  # type: ignore[attr-defined]
        if f.kind == "ref":
            if v == self.NONE:
                return t.none  # type: ignore[attr-defined]
            emitted = ids.get(f.target, [])
            if b >= len(emitted):
                raise TokenizeError(
                    f"position {pos}: {f.command}.{f.key} names {f.target} #{b}, but only {len(emitted)} came before"
                )
            return emitted[b]
        if f.kind == "integer":
            return t.min + b  # type: ignore[attr-defined]
        if f.kind == "enum":
            return t.parse(t.values[b])  # type: ignore[attr-defined]
        return t.vocabulary[b]  # type: ignore[attr-defined]


#: The largest origin coordinate (m) a tokenizer takes: beyond it every shifted value overflows.
MAX_ORIGIN = 1e9


def checked_origin(origin: Sequence[float]) -> tuple[float, float, float]:
    """An origin as three finite floats within ±MAX_ORIGIN; TokenizeError otherwise (not a crash in
    quantizing: ``nan``, ``inf`` and ``1e308`` are refused here).

    >>> checked_origin(("1", 2, 3.5))
    (1.0, 2.0, 3.5)
    >>> checked_origin((float("nan"), 0, 0))
    Traceback (most recent call last):
    ...
    sslang.errors.TokenizeError: the origin must be three finite numbers within ±1e+09 m (got nan, 0, 0)
    """
    try:
        xyz = tuple(float(v) for v in origin)
    except (TypeError, ValueError):
        raise TokenizeError(f"the origin must be three numbers (got {origin!r})") from None
    if len(xyz) != 3 or not all(math.isfinite(v) and abs(v) <= MAX_ORIGIN for v in xyz):
        got = ", ".join(f"{v:g}" for v in xyz)
        raise TokenizeError(f"the origin must be three finite numbers within ±{MAX_ORIGIN:g} m (got {got})")
    return xyz  # type: ignore[return-value]


def _range_error(e: Entity, key: str, detail: str) -> TokenizeError:
    """A value of ``e`` that does not fit the profile; :func:`_located` adds file, column and caret."""
    err = TokenizeError(f"{_where(e)}: {detail}")
    err.entity, err.key = e, key  # type: ignore[attr-defined]
    return err


def _located(scene: Scene, err: TokenizeError) -> TokenizeError:
    """``err`` in the reader's form (FILE:LINE:COL, the line, a caret under the value) when it
    names an entity that was read from a file."""
    e = getattr(err, "entity", None)
    if e is None or not e.line or not e.source:
        return err
    line, col = e.position(err.key)  # type: ignore[attr-defined]
    return TokenizeError([Diagnostic(scene.filename, line, col, str(err), e.source)])


def _written_key(e: Entity, key: str, value: object) -> str:
    """The key under which ``value`` stands in ``e``'s source line: ``key``, or its twin corner
    (``a_x`` / ``b_x``) where the profile's canonical form swapped a wall's corners."""
    twin = {"a": "b", "b": "a"}.get(key[:1], "") + key[1:] if key[:2] in ("a_", "b_") else None
    for k in (key, twin) if twin and e.source else ():
        _, col = e.position(k)
        try:
            if float(re.match(r"[^,\s#]*", e.source[col - 1 :]).group(0)) == float(value):  # type: ignore[arg-type,union-attr]
                return k
        except ValueError:
            pass
    return key


def _where(e: Entity) -> str:
    ident = f" {e.id}" if e.id is not None else ""
    line = f" (line {e.line})" if e.line else ""
    return f"{e.decl.name}{ident}{line}"


# ---------------------------------------------------------------------------
# ase

#: The released ASE model's normalization ranges, by value type.
ASE_RANGES: dict[str, tuple[float, float]] = {
    "coordinate": (0.0, 32.0),
    "length": (0.0, 25.6),
    "size": (0.0, 20.0),
    "angle": (-6.2832, 6.2832),
}
ASE_BASE_COMMANDS = ("make_wall", "make_door", "make_window", "make_bbox")


def _is_id_param(key: str) -> bool:
    # The release skips "id" and every key containing "_id".
    return key == "id" or "_id" in key


def _ase_inexpressible(decl: CommandDecl) -> str:
    """Why the release's format cannot carry a command ("" when it can). Ids and references are
    not tokenized: detokenizing numbers entities again and names the wall nearest to the entity
    (wall references) or the box before it (``make_bbox`` references), as the release does."""
    for p in decl.params:
        t = p.type
        if isinstance(t, Ref):
            if t.command not in ("make_wall", "make_bbox"):
                return f"its reference {p.key} to {t.command} has no ase form (only make_wall and make_bbox)"
            if t.command == "make_wall" and decl.param("position_x") is None and decl.param("pos_x") is None:
                return f"its wall reference {p.key} is found again from position_x/y or pos_x/y, which it lacks"
        elif _is_id_param(p.key) and not isinstance(t, Ident):
            return f"the release drops every key containing '_id', and {p.key} is not a reference"
    return ""


class AseTokenizer(Tokenizer):
    """Meta's released tokenizer, bit for bit (see the module docstring).

    >>> from sslang import load_language
    >>> lang = load_language()
    >>> tok = lang.tokenizer("ase")
    >>> scene = lang.read("make_wall, id=0, a_x=1.0, a_y=2.0, a_z=0.0, b_x=5.0, b_y=2.0, b_z=0.0, "
    ...                   "height=3.0, thickness=0.0")
    >>> seq = tok.tokenize(scene, origin=(0.0, 0.0, 0.0))
    >>> seq.tokens.tolist(), seq.slots.tolist()[:4]
    ([1, 2, 7, 26, 46, 6, 106, 46, 6, 81, 6, 3], [1, 3, 6, 8])
    """

    profile = "ase"
    NUM = 6

    def __init__(
        self,
        language: Language,
        num_bins: int = 640,
        classes: Sequence[str] | None = None,
        ranges: dict[str, tuple[float, float]] | None = None,
        max_length: int = 2048,
        canonicalize: bool = False,
    ):
        super().__init__(language, max_length)
        self.num_bins = num_bins
        self.ranges = dict(ASE_RANGES, **(ranges or {}))
        self.canonicalize = canonicalize
        bbox_class = language.commands["make_bbox"].param("class")
        self.classes = tuple(classes) if classes is not None else tuple(bbox_class.type.vocabulary)  # type: ignore[union-attr]
        self.vocab_size = num_bins + self.NUM
        base = [c for c in ASE_BASE_COMMANDS if c in language.commands]
        order = base + [c for c in language.order if c not in base]
        # The release's type enumeration: PAD START STOP PART, two unused, COMMAND, then one type per
        # parameter of the base commands (ids included), then NUM; extension types come after NUM.
        self.pad_slot, self.start_slot, self.stop_slot, self.part_slot = 0, 1, 2, 3
        self.command_type = 6
        self.slot_names = ["PAD", "START", "STOP", "PART", "NOT_USED", "NOT_USED_1", "COMMAND"]
        param_type: dict[tuple[str, str], int] = {}

        def add_types(cmd: str, keys: Sequence[str]) -> None:
            for key in keys:
                param_type[(cmd, key)] = len(self.slot_names)
                self.slot_names.append(f"{cmd}_{key}".upper())

        # The release's 42 types are those of the base declarations; parameters an
        # extension adds (to a base command or its own) get types after NUM.
        released = base_commands()
        for c in base:
            add_types(c, released[c].keys)
        self.slot_names.append("NUM")
        for c in base:
            add_types(c, [k for k in language.commands[c].keys if k not in released[c].keys])
        for c in order[len(base) :]:
            add_types(c, language.commands[c].keys)
        #: commands the release's format cannot carry, and why (tokenizing one is an error naming it)
        self.inexpressible: dict[str, str] = {}
        for k, c in enumerate(order):
            self.command_token[c] = self.NUM + 1 + k
            self.command_slot[c] = self.command_type
            decl = language.commands[c]
            why = _ase_inexpressible(decl)
            if why:
                self.inexpressible[c] = why
            fields = []
            for p in decl.params:
                if _is_id_param(p.key) or isinstance(p.type, Ident | Ref):
                    continue
                # Each field spans exactly the tokens that decode: all bins for reals,
                # the values of an enumeration, the class list, the integers in range.
                t = p.type
                first, size = self.NUM, num_bins
                if isinstance(t, Enum):
                    kind, size = "enum", len(t.values)
                elif isinstance(t, Label):
                    kind, size = "label", len(self.classes)
                elif isinstance(t, Real):
                    kind = "real"
                else:
                    kind = "integer"
                    lo = max(0, t.min)  # type: ignore[attr-defined]
                    first, size = self.NUM + lo, max(0, min(num_bins - 1, t.max) - lo + 1)  # type: ignore[attr-defined]
                fields.append(Field(c, p.key, param_type[(c, p.key)], first, size, kind, param=p))
            self.fields[c] = tuple(fields)

    def token_names(self) -> list[str]:
        names = super().token_names()
        for i in range(self.NUM, self.vocab_size):
            names[i] = f"n{i - self.NUM}"
        return names

    def _range(self, t: Real) -> tuple[float, float]:
        if t.axis:
            return self.ranges["coordinate"]
        return self.ranges.get(t.name, (t.min, t.max))

    # -- the release's order and yaw convention --------------------------------
    def canonical(self, scene: Scene) -> list[Entity]:
        """Entities as the release orders its targets: commands in order, each sorted lexicographically,
        wall corners swapped so a < b (and, with ``canonicalize``, bbox yaw folded by the box symmetry)."""
        out: list[Entity] = []
        for c in self.command_token:
            group = [self._canonical_entity(e) for e in scene.entities if e.decl.name == c]
            if group and c in _SORT_KEYS:
                keys = np.array([_SORT_KEYS[c](e) for e in group], dtype=np.float64)
                group = [group[i] for i in np.lexsort(keys.T)]
            out.extend(group)
        return out

    def _canonical_entity(self, e: Entity) -> Entity:
        if e.decl.name == "make_wall":
            a = np.array([e["a_x"], e["a_y"], e["a_z"]])
            b = np.array([e["b_x"], e["b_y"], e["b_z"]])
            first, second = np.stack([a, b])[np.lexsort(np.stack([a, b]).T)]
            return e.replace(
                a_x=float(first[0]),
                a_y=float(first[1]),
                a_z=float(first[2]),
                b_x=float(second[0]),
                b_y=float(second[1]),
                b_z=float(second[2]),
            )
        if e.decl.name == "make_bbox" and self.canonicalize:
            ang = (float(e["angle_z"]) + np.pi) % (2 * np.pi) - np.pi
            symmetry = np.pi / 2 if np.isclose(e["scale_x"], e["scale_y"], atol=1e-3) else np.pi
            return e.replace(angle_z=float((ang + np.pi) % symmetry - np.pi))
        return e

    def default_origin(self, scene: Scene) -> tuple[float, float, float]:
        """The per-axis minimum over every coordinate of the scene (all shifted values ≥ 0)."""
        lo = [math.inf, math.inf, math.inf]
        for e in scene.entities:
            for p, v in zip(e.decl.params, e.values, strict=True):
                if isinstance(p.type, Real) and p.type.axis:
                    k = "xyz".index(p.type.axis)
                    lo[k] = min(lo[k], float(v))  # type: ignore[arg-type]
        return tuple(0.0 if math.isinf(v) else v for v in lo)  # type: ignore[return-value]

    def tokenize(self, scene: Scene, origin: Sequence[float] | None = None) -> TokenSequence:
        self.check_commands(scene)
        for e in scene.entities:
            why = self.inexpressible.get(e.decl.name)
            if why:
                raise TokenizeError(
                    f"{scene.filename}: {_where(e)}: the ase profile cannot express {e.decl.name}: {why}"
                )
        o = self.default_origin(scene) if origin is None else checked_origin(origin)
        entities = self.canonical(scene)
        total = 2 + sum(self.entity_length(e.decl.name) for e in entities)
        self.check_length(total, f"{scene.filename} ({len(entities)} entities)")
        neg = np.float32(0.0) - np.asarray(o, dtype=np.float32)  # the release translates by -min in float32
        toks = [START]
        slots = [self.start_slot]
        try:
            for e in entities:
                name = e.decl.name
                toks += [PART, self.command_token[name]]
                slots += [self.part_slot, self.command_type]
                for f in self.fields[name]:
                    toks.append(self.NUM + self._bin(f, e, neg))
                    slots.append(f.slot)
        except TokenizeError as err:
            raise _located(scene, err) from None
        toks.append(STOP)
        slots.append(self.stop_slot)
        return TokenSequence(np.array(toks, dtype=np.int32), np.array(slots, dtype=np.int32), o)  # type: ignore[arg-type]

    def _bin(self, f: Field, e: Entity, neg: np.ndarray) -> int:
        p = f.param
        t = p.type  # type: ignore[union-attr]
        v = e[f.key]
        if isinstance(t, Real):
            lo, hi = self._range(t)
            if t.axis:
                shifted = np.float32(v) + neg["xyz".index(t.axis)]
                x = float(shifted)
            else:
                x = float(v)  # type: ignore[arg-type]
            if t.axis and e.decl.name == "make_wall":
                # Walls keep float32 tensors through normalization in the release.
                q = (shifted - np.float32(lo)) / np.float32(hi - lo) * np.float32(self.num_bins)
            else:
                q = (x - lo) / (hi - lo) * self.num_bins
            # The release's int() truncates toward zero: a value less than one bin below lo is bin 0
            # (real walls can sit a little outside their cloud's minimum corner); one further below
            # would be a negative bin there, silently garbage, so it is an error here.
            if not (-1 < q < self.num_bins):  # (nan and ±inf included)
                key = _written_key(e, f.key, v)
                raise _range_error(
                    e,
                    key,
                    f"{key}={v} is outside the ase range [{lo:g}, {hi:g}]"
                    + (" after the origin shift (set --origin to the point cloud's minimum corner)" if t.axis else ""),
                )
            return int(q)
        if isinstance(t, Label):
            if v not in self.classes:
                raise TokenizeError(f"{_where(e)}: class '{v}' is not in the ase class list")
            return self.classes.index(v)  # type: ignore[arg-type]
        if isinstance(t, Enum):
            return t.values.index(t.format(v))
        b = int(v)  # type: ignore[call-overload]
        if not 0 <= b < self.num_bins:
            raise _range_error(e, f.key, f"{f.key}={v} is outside [0, {self.num_bins})")
        return b

    def detokenize(self, tokens: Sequence[int] | np.ndarray, origin: Sequence[float] | None = None) -> Scene:
        o = np.asarray((0.0, 0.0, 0.0) if origin is None else checked_origin(origin), dtype=np.float32)
        ids = {"make_wall": 0, "make_door": 1000, "make_window": 2000, "make_bbox": 3000}
        entities: list[Entity] = []
        walls: list[Entity] = []
        for _pos, name, vals in self._split(tokens):
            decl = self.language.commands[name]
            fields = {f.key: (f, v - self.NUM) for f, v in zip(self.fields[name], vals, strict=True)}  # bins
            out: list[object] = []
            for p in decl.params:
                if p.key in fields:
                    _, b = fields[p.key]
                    out.append(self._unbin(p, b, o))
                elif isinstance(p.type, Ident):
                    first = ids.get(name, p.type.first)
                    out.append(first)
                    ids[name] = first + 1
                elif isinstance(p.type, Ref):
                    out.append(None)  # assigned below, as the release does
                else:
                    out.append(p.default)
            entities.append(Entity(decl, out))
            if name == "make_wall":
                walls.append(entities[-1])
        return Scene(self._assign_refs(entities, walls, ids), self.language, final_newline=False, filename="<tokens>")

    def decode_value(self, f: Field, token: int, origin: Sequence[float] | None = None) -> object:
        if not f.first_token <= token < f.first_token + f.size:
            raise TokenizeError(f"{f.describe()}; got {token}")
        o = np.zeros(3, dtype=np.float32) if origin is None else np.asarray(checked_origin(origin), dtype=np.float32)
        return self._unbin(f.param, token - self.NUM, o)  # type: ignore[arg-type]

    def _unbin(self, p: Param, b: int, o: np.ndarray) -> object:
        t = p.type
        if isinstance(t, Real):
            lo, hi = self._range(t)
            x = b / self.num_bins * (hi - lo) + lo
            if t.axis:
                # Shifted back by the origin in float32, as the release's translate() does.
                return float(np.float32(x) + o["xyz".index(t.axis)])
            return x
        if isinstance(t, Label):
            if b >= len(self.classes):
                raise TokenizeError(f"class token {b} is outside the class list ({len(self.classes)} classes)")
            return self.classes[b]
        if isinstance(t, Enum):
            if b >= len(t.values):
                raise TokenizeError(f"{p.key}: token {b} is outside {t.describe()}")
            return t.parse(t.values[b])
        return b

    def _assign_refs(self, entities: list[Entity], walls: list[Entity], ids: dict[str, int]) -> list[Entity]:
        out = []
        last_bbox = ids.get("make_bbox", 3000) - 1
        bbox_ids = iter(e.id for e in entities if e.decl.name == "make_bbox")
        current_bbox = None
        for e in entities:
            if e.decl.name == "make_bbox":
                current_bbox = next(bbox_ids)
            changes = {}
            for p, v in zip(e.decl.params, e.values, strict=True):
                if v is not None or not isinstance(p.type, Ref):
                    continue
                if p.type.command == "make_wall":
                    # The release names the wall nearest to the opening's centre, in both wall0 and wall1.
                    changes[p.key] = _nearest_wall(e, walls, p.type.none)
                elif p.type.command == "make_bbox":
                    changes[p.key] = current_bbox if current_bbox is not None else last_bbox
                else:
                    changes[p.key] = p.type.none if p.type.none is not None else 0
            out.append(e.replace(**changes) if changes else e)
        return out


def _nearest_wall(e: Entity, walls: list[Entity], none: int | None) -> int:
    if not walls:
        return none if none is not None else 0
    keys = ("position_x", "position_y") if e.decl.param("position_x") else ("pos_x", "pos_y")
    pt = np.array([float(e[keys[0]]), float(e[keys[1]])])  # type: ignore[arg-type]
    best, best_d = walls[0], math.inf
    for w in walls:
        a = np.array([w["a_x"], w["a_y"]], dtype=float)
        b = np.array([w["b_x"], w["b_y"]], dtype=float)
        d = _point_segment_distance(pt, a, b)
        if d < best_d:
            best, best_d = w, d
    return best.id  # type: ignore[return-value]


def _point_segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    ab = b - a
    n = float(ab @ ab)
    if n == 0.0:
        return float(np.linalg.norm(p - a))
    s = min(max(float((p - a) @ ab) / n, 0.0), 1.0)
    return float(np.linalg.norm(p - (a + s * ab)))


# np.lexsort sorts by the last key first: these give the release's order
# (walls by a then b, each z, y, x; openings by centre z, y, x; boxes by y, x).
_SORT_KEYS = {
    "make_wall": lambda e: (e["b_x"], e["b_y"], e["b_z"], e["a_x"], e["a_y"], e["a_z"]),
    "make_door": lambda e: (e["position_x"], e["position_y"], e["position_z"]),
    "make_window": lambda e: (e["position_x"], e["position_y"], e["position_z"]),
    "make_bbox": lambda e: (e["position_x"], e["position_y"]),
}


def make_tokenizer(language: Language, profile: str = "native", **options: object) -> Tokenizer:
    """The tokenizer of ``profile`` for ``language``; prefer ``language.tokenizer(profile)`` (cached)."""
    if profile == "native":
        return NativeTokenizer(language, **options)  # type: ignore[arg-type]
    if profile == "ase":
        return AseTokenizer(language, **options)  # type: ignore[arg-type]
    raise TokenizeError(f"unknown tokenizer profile '{profile}' (native or ase)")
