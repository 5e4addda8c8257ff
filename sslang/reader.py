"""Reading scene text into a :class:`~sslang.scene.Scene`, with located diagnostics.

Two paths, one language. Every line first meets a *fast path* generated per
command from its declaration: one compiled regular expression of the canonical
line (``make_wall, id=<int>, a_x=<number>, ...``), typed conversions, and range
checks. Real ASE files take this path for every line, so reading with full
validation costs about what a plain ``split``/``float`` reader costs. Any line
the fast path does not accept goes to the *general path*, which accepts the
lenient superset (any spaces, CRLF, blank lines, ``#`` comments, aliases such
as ``wall_id=``), and which explains what is wrong: the column, what was
expected (from the Lark grammar for syntax, from the declaration for keys and
values) and a "did you mean" for misspelt commands and keys.

All diagnostics of a file are collected. In strict mode (the default) any error
raises :class:`~sslang.errors.SceneError` carrying all of them; in lenient mode
lines with errors are skipped, reported as warnings in ``Scene.warnings``, and
the rest is kept.
"""

from __future__ import annotations

import os
import re
from bisect import bisect_left
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from itertools import chain, pairwise, repeat
from operator import attrgetter, itemgetter
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from lark.exceptions import UnexpectedCharacters, UnexpectedEOF, UnexpectedInput, UnexpectedToken

from .catalog import extension_commands
from .declarations import CommandDecl, Param
from .errors import Diagnostic, SceneError, suggest
from .scene import Entity, Scene
from .values import WORD_PATTERN, Ident, Integer, Label, Real, Ref

if TYPE_CHECKING:
    from .language import Language

__all__ = ["MAX_ERRORS_PER_LINE", "MAX_FILE_BYTES", "Reader", "line_chunks", "read_scene_bytes"]


@dataclass(frozen=True)
class _FastLine:
    """The fast path of one command, derived from its declaration."""

    decl: CommandDecl
    regex: re.Pattern[str]
    lines: re.Pattern[str]  # the same, anchored at line starts and ends, for findall over joined lines
    converters: tuple  # one per parameter: text (or None when absent) -> value
    range_checks: tuple[tuple[int, float, float], ...]  # (index, min, max) of reals and integers
    labels: tuple[tuple[int, frozenset[str]], ...]  # (index, vocabulary) of class labels (unknown: a warning)
    optional: tuple[tuple[int, str], ...]  # (index, key) of optional parameters
    ident: int  # index of the id parameter, or -1
    refs: tuple[tuple[int, str, object], ...]  # (index, target command, none value) of references


def _fast_line(decl: CommandDecl) -> _FastLine:
    parts = [re.escape(decl.name)]
    converters = []
    for p in decl.params:
        group = f"({p.type.pattern})"
        if p.optional:
            parts.append(f"(?:, {re.escape(p.key)}={group})?")
            conv, default = p.type.convert, p.default
            # findall gives "" (fullmatch None) for an absent optional group
            converters.append(lambda t, _c=conv, _d=default: _c(t) if t else _d)
        else:
            parts.append(f", {re.escape(p.key)}={group}")
            converters.append(p.type.convert)
    # The patterns already admit only valid ids, references and enumeration values,
    # so what is left to check per line is numeric ranges and label vocabularies.
    ranges = tuple(
        (i, p.type.min, p.type.max)  # type: ignore[attr-defined]
        for i, p in enumerate(decl.params)
        if isinstance(p.type, Real) or (isinstance(p.type, Integer) and not isinstance(p.type, Ident | Ref))
    )
    labels = tuple((i, frozenset(p.type.vocabulary)) for i, p in enumerate(decl.params) if isinstance(p.type, Label))
    ident = next((i for i, p in enumerate(decl.params) if isinstance(p.type, Ident)), -1)
    refs = tuple((i, p.type.command, p.type.none) for i, p in enumerate(decl.params) if isinstance(p.type, Ref))
    return _FastLine(
        decl,
        re.compile("".join(parts)),
        re.compile("^" + "".join(parts) + "$", re.M),
        tuple(converters),
        ranges,
        labels,
        tuple((i, p.key) for i, p in enumerate(decl.params) if p.optional),
        ident,
        refs,
    )


class Reader:
    """The reader of one Language. Use :meth:`Language.read` rather than building one.

    >>> from sslang import load_language
    >>> lang = load_language()
    >>> try:
    ...     lang.read("make_wal, id=0", "bad.ssl")
    ... except Exception as e:
    ...     print(e)
    bad.ssl:1:1: error: unknown command 'make_wal'
        make_wal, id=0
        ^
        did you mean 'make_wall'?
    """

    def __init__(self, language: Language):
        self.language = language
        self._fast = {name: _fast_line(decl) for name, decl in language.commands.items()}

    def read_file(self, path: str | Path, *, lenient: bool = False) -> Scene:
        """Read a file. Undecodable bytes are an error at their line (a skipped line with
        ``lenient``), not a traceback; a file over :data:`MAX_FILE_BYTES`, or one holding a NUL
        byte (not text: ``/dev/zero``), is an error before it is read whole."""
        return self.read_bytes(read_scene_bytes(path), str(path), lenient=lenient)

    def read_bytes(self, data: bytes, filename: str = "<bytes>", *, lenient: bool = False) -> Scene:
        """Read scene bytes (a file's, stdin's) as UTF-8; each line holding bytes that are not
        UTF-8 is an error at its first such byte, or, with ``lenient``, skipped with a warning.

        >>> from sslang import load_language
        >>> r = load_language().reader
        >>> s = r.read_bytes(b"# caf\\xe9\\nmake_wall, id=0, a_x=0.0, a_y=0.0, a_z=0.0, b_x=1.0, b_y=0.0, "
        ...                  b"b_z=0.0, height=2.5, thickness=0.0\\n", "a.ssl", lenient=True)
        >>> len(s), str(s.warnings[0]).splitlines()[0]
        (1, 'a.ssl:1:6: warning: the line is not UTF-8 text (byte 0xe9) (line skipped)')
        """
        try:
            return self.read(data.decode("utf-8"), filename, lenient=lenient)
        except UnicodeDecodeError:
            pass
        # Undecodable bytes become lone surrogates, one per byte, so that line and column
        # numbers stay those of the file; the lines holding them are reported, not read.
        return self._read(data.decode("utf-8", "surrogateescape"), filename, lenient, undecodable=True)

    def read(self, text: str, filename: str = "<string>", *, lenient: bool = False) -> Scene:
        """Read scene text; raise SceneError with every diagnostic unless ``lenient``.

        Lines end with LF, CRLF or a lone CR (old Mac files).
        """
        return self._read(text, filename, lenient, undecodable=False)

    def check_chunks(
        self, chunks: Iterable[bytes], filename: str, *, lenient: bool = False
    ) -> tuple[int, list[Diagnostic]]:
        """Check a scene given as byte chunks that each end at a line end (:func:`line_chunks`),
        as :meth:`read_bytes` would, without holding the scene: (entities kept, diagnostics).

        Memory is that of one chunk and of the ids seen, not a multiple of the file.

        >>> from sslang import load_language
        >>> wall = b"make_wall, id=%d, a_x=0.0, a_y=0.0, a_z=0.0, b_x=1.0, b_y=0.0, b_z=0.0, height=2.5, "
        >>> wall += b"thickness=0.0\\n"
        >>> r = load_language().reader
        >>> n, diags = r.check_chunks([wall % 0, wall % 1, wall % 0], "a.ssl")
        >>> n, str(diags[0]).splitlines()[0]
        (2, 'a.ssl:3:15: error: duplicate id 0: make_wall 0 is already defined on line 1')
        """
        state = _StreamCheck(self, filename, lenient)
        first = 1
        for data in chunks:
            try:
                text, undecodable = data.decode("utf-8"), False
            except UnicodeDecodeError:
                text, undecodable = data.decode("utf-8", "surrogateescape"), True
            entities, groups, diags, _comments, lines, _nl = self._entities(text, filename, lenient, undecodable, first)
            first += len(lines)
            state.add(entities, groups, diags)
        return state.finish()

    def _read(self, text: str, filename: str, lenient: bool, undecodable: bool) -> Scene:
        entities, groups, diags, comments, lines, final_newline = self._entities(text, filename, lenient, undecodable)
        self._check_scene(entities, groups, filename, diags, lenient)
        if lenient and comments:
            comments = self._keep_pragmas_in_place(lines, entities, comments, filename, diags)
        diags.sort(key=_diag_order)
        if any(d.severity == "error" for d in diags):
            raise SceneError(diags)
        return Scene(
            entities,
            self.language,
            final_newline=final_newline,
            comments=[(bisect_left(entities, number, key=_line_of), text_) for number, text_ in comments],
            filename=filename,
            warnings=diags,
        )

    def _entities(
        self, text: str, filename: str, lenient: bool, undecodable: bool, first_line: int = 1
    ) -> tuple[list[Entity], dict[str, list[Entity]], list[Diagnostic], list[tuple[int, str]], list[str], bool]:
        """The line passes: entities in file order, per command, diagnostics, comments, lines, and
        whether the text ends with a line end. Line numbers start at ``first_line``."""
        fast = self._fast
        if "\r" in text:
            text = _LINE_END.sub("\n", text)
        lines = text.split("\n")
        final_newline = text.endswith("\n")
        if final_newline:
            lines.pop()
        diags: list[Diagnostic] = []
        general: list[Entity] = []
        comments: list[tuple[int, str]] = []  # (line number, text) until entities are placed
        # Pass 1, per line: only sort lines by their command word.
        buckets: dict[str, tuple[list[int], list[str]]] = {name: ([], []) for name in fast}
        for number, line in enumerate(lines, first_line):
            if undecodable:
                bad = _SURROGATE.search(line)
                if bad is not None:
                    byte = ord(bad.group()) - 0xDC00
                    shown = _SURROGATE.sub("\ufffd", line)
                    message = f"the line is not UTF-8 text (byte 0x{byte:02x})"
                    diags.append(_diag(filename, number, bad.start() + 1, message, shown, lenient))
                    continue
            bucket = buckets.get(line[: line.find(",")])
            if bucket is None:
                e = self._general(line, number, filename, diags, comments, lenient)
                if e is not None:
                    general.append(e)
            else:
                bucket[0].append(number)
                bucket[1].append(line)
        # Pass 2, per command: match, convert and range-check whole columns at C speed.
        # Lines the column pass cannot take are read by the general path into ``general``.
        groups = {
            name: self._columns(fast[name], numbers, texts, filename, diags, lenient, general)
            for name, (numbers, texts) in buckets.items()
            if numbers
        }
        entities = _in_file_order(groups, general)
        if general:
            touched = set()
            for e in general:
                groups.setdefault(e.decl.name, []).append(e)
                touched.add(e.decl.name)
            for name in touched:  # back in file order: "already defined on line N" names the first
                groups[name].sort(key=_line_of)
        return entities, groups, diags, comments, lines, final_newline

    def _keep_pragmas_in_place(
        self,
        lines: list[str],
        entities: list[Entity],
        comments: list[tuple[int, str]],
        filename: str,
        diags: list[Diagnostic],
    ) -> list[tuple[int, str]]:
        """An ``# ext:`` comment after a line that lenient reading skipped is no pragma in the
        source; written before the first entity it would become one (``fmt --lenient`` would write
        a file meaning something else). Such a comment is kept as ``## ext: ...``, with a warning."""
        first_code = next(
            (n for n, line in enumerate(lines, 1) if line.strip() and not line.lstrip().startswith("#")),
            len(lines) + 1,
        )
        first_entity = entities[0].line if entities else len(lines) + 1
        out = []
        for number, text in comments:
            if first_code < number < first_entity and _PRAGMA_TEXT.match(text):
                diags.append(
                    Diagnostic(
                        filename,
                        number,
                        1,
                        "this '# ext:' comment follows a skipped line, so it selects nothing; "
                        "kept as '## ext:' so that it does not become the file's extension comment",
                        lines[number - 1],
                        "warning",
                    )
                )
                text = "#" + text
            out.append((number, text))
        return out

    def _columns(
        self,
        f: _FastLine,
        numbers: list[int],
        texts: list[str],
        filename: str,
        diags: list[Diagnostic],
        lenient: bool,
        spill: list[Entity],
    ) -> list[Entity]:
        """The entities of one command's lines; lines the fast path does not take are read by
        the general path, and the entities it makes are appended to ``spill``."""
        # One findall over the command's lines joined: the pattern is anchored to
        # line starts and ends, so as many rows as lines means every line matched.
        # (findall gives strings, not tuples, for a pattern of fewer than two groups:
        # such commands take the per-line match.)
        rows = f.lines.findall("\n".join(texts))
        if len(rows) != len(texts) or not rows or not isinstance(rows[0], tuple):
            rows, numbers, texts = self._match_lines(f, numbers, texts, filename, diags, lenient, spill)
            if not rows:
                return []
        columns = list(zip(*rows, strict=True))
        try:
            values = [list(map(conv, col)) for conv, col in zip(f.converters, columns, strict=True)]
        except ValueError:
            # A value the loose pattern let through but the grammar rejects ("+1", "1.2.3"):
            # such lines go to the diagnosing path, the rest stay fast.
            good_n, good_t = [], []
            for number, text, row in zip(numbers, texts, rows, strict=True):
                try:
                    [conv(g) for conv, g in zip(f.converters, row, strict=True) if g]
                    good_n.append(number)
                    good_t.append(text)
                except ValueError:
                    self._to_general(text, number, filename, diags, lenient, spill)
            return self._columns(f, good_n, good_t, filename, diags, lenient, spill) if good_n else []
        bad: set[int] = set()
        for i, lo, hi in f.range_checks:
            col = values[i]
            if not (lo <= min(col) and max(col) <= hi):
                bad.update(r for r, v in enumerate(col) if not lo <= v <= hi)
        for i, vocab in f.labels:
            if not vocab.issuperset(values[i]):
                bad.update(r for r, v in enumerate(values[i]) if v not in vocab)
        rows = list(zip(*values, strict=True))
        decl = f.decl
        if f.optional:
            opt = f.optional
            explicit = [frozenset(k for j, k in opt if columns[j][r]) for r in range(len(rows))]
            out = list(map(Entity, repeat(decl), rows, numbers, texts, explicit))
        else:
            out = list(map(Entity, repeat(decl), rows, numbers, texts))
        if bad:
            keep = []
            for r, e in enumerate(out):
                if r not in bad or self._check_values(e, filename, diags, lenient):
                    keep.append(e)
            return keep
        return out

    def _match_lines(
        self,
        f: _FastLine,
        numbers: list[int],
        texts: list[str],
        filename: str,
        diags: list[Diagnostic],
        lenient: bool,
        spill: list[Entity],
    ) -> tuple[list[tuple], list[int], list[str]]:
        """Rows of the lines the fast pattern matches; the others go to the general path (``spill``)."""
        rows, good_n, good_t = [], [], []
        for number, text in zip(numbers, texts, strict=True):
            m = f.regex.fullmatch(text)
            if m is None:
                self._to_general(text, number, filename, diags, lenient, spill)
            else:
                rows.append(m.groups())
                good_n.append(number)
                good_t.append(text)
        return rows, good_n, good_t

    def _to_general(
        self, text: str, number: int, filename: str, diags: list[Diagnostic], lenient: bool, spill: list[Entity]
    ) -> None:
        """A line of a known command that the fast path hands to the general path."""
        # Such a line starts with a command word, so it is never a comment-only line.
        e = self._general(text, number, filename, diags, [], lenient)
        if e is not None:
            spill.append(e)

    # -- value and scene checks ---------------------------------------------
    def _check_values(self, e: Entity, filename: str, diags: list[Diagnostic], lenient: bool) -> bool:
        ok = True
        for p, v in zip(e.decl.params, e.values, strict=True):
            problem = p.type.check(v)
            if problem:
                line, col = e.position(p.key)
                diags.append(_diag(filename, line, col, f"{e.decl.name} {p.key}: {problem}", e.source, lenient))
                ok = False
            elif isinstance(p.type, Label) and v not in p.type.vocabulary:
                diags.append(_unknown_label(filename, e, p, v))
        return ok or not lenient

    def _check_scene(
        self,
        entities: list[Entity],
        groups: dict[str, list[Entity]],
        filename: str,
        diags: list[Diagnostic],
        lenient: bool,
    ) -> None:
        """Duplicate ids and dangling references; ``groups`` holds the entities of each command."""
        fast = self._fast
        ids: dict[str, set] = {name: set() for name in fast}
        dropped: set[int] = set()
        for name, group in groups.items():
            f = fast[name]
            if f.ident < 0:
                continue
            col = list(map(itemgetter(f.ident), map(_values_of, group)))
            ids[name] = set(col)
            if len(ids[name]) == len(col):
                continue
            first: dict[object, Entity] = {}
            key = f.decl.params[f.ident].key
            for e, v in zip(group, col, strict=True):
                if v in first:
                    line, c = e.position(key)
                    diags.append(
                        _diag(
                            filename,
                            line,
                            c,
                            f"duplicate id {v}: {name} {v} is already defined on line {first[v].line}",
                            e.source,
                            lenient,
                        )
                    )
                    dropped.add(id(e))
                else:
                    first[v] = e
        for name, group in groups.items():
            for i, target, none in fast[name].refs:
                col = list(map(itemgetter(i), map(_values_of, group)))
                if ids[target].issuperset(col):
                    continue
                key = fast[name].decl.params[i].key
                have = sorted(ids[target])
                hint = f"{target} ids here: {_ranges(have)}" if have else f"the scene has no {target}"
                if none is not None:
                    hint += f"; {none} means none"
                for e, v in zip(group, col, strict=True):
                    if v != none and v not in ids[target]:
                        line, c = e.position(key)
                        diags.append(
                            _diag(
                                filename, line, c, f"{name} {key}={v}: no {target} with id {v}", e.source, lenient, hint
                            )
                        )
                        dropped.add(id(e))
        if lenient and dropped:
            entities[:] = [e for e in entities if id(e) not in dropped]

    # -- the general path -----------------------------------------------------
    def _general(
        self,
        raw: str,
        number: int,
        filename: str,
        diags: list[Diagnostic],
        comments: list[tuple[int, str]],
        lenient: bool,
    ) -> Entity | None:
        line = raw[:-1] if raw.endswith("\r") else raw
        comment = ""
        hash_at = line.find("#")
        if hash_at >= 0:
            comment = line[hash_at + 1 :]
            line = line[:hash_at]
        body = line.strip()
        if not body:
            if hash_at >= 0:
                comments.append((number, comment))
            return None
        before = len(diags)
        hidden = 0  # errors past MAX_ERRORS_PER_LINE, counted and not shown

        def full() -> bool:
            nonlocal hidden
            if len(diags) - before < MAX_ERRORS_PER_LINE:
                return False
            hidden += 1
            return True

        def err(col: int, message: str, hint: str = "") -> None:
            if not full():
                diags.append(_diag(filename, number, col, message, raw, lenient, hint))

        lead = len(line) - len(line.lstrip())
        pieces = _split(line)  # [(text, start column 0-based)]
        name = pieces[0][0].strip()
        decl = self.language.commands.get(name)
        if decl is None:
            if not _WORD.fullmatch(name):
                self._syntax(line, number, filename, diags, raw, lenient)
                return None
            ext = extension_commands().get(name)
            if ext is not None:
                hint = f"{name} is declared by the extension '{ext}': select it with --ext {ext}"
            else:
                hint = suggest(name, list(self.language.commands)) or "known commands: " + ", ".join(
                    self.language.commands
                )
            err(lead + 1, f"unknown command '{name}'", hint)
            return None
        values: dict[int, object] = {}
        given: dict[int, tuple[str, int]] = {}
        last_index = -1
        out_of_order = False
        for text, at in pieces[1:]:
            if "=" not in text:
                if not text.strip():
                    self._syntax(line, number, filename, diags, raw, lenient)
                    return None
                col = at + len(text) - len(text.lstrip()) + 1
                err(
                    col, f"{name} takes key=value parameters; got '{text.strip()}'", self._expected_at(decl, last_index)
                )
                continue
            key_text, _, value_text = text.partition("=")
            key = key_text.strip()
            key_col = at + len(key_text) - len(key_text.lstrip()) + 1
            value_col = at + len(key_text) + 1 + len(value_text) - len(value_text.lstrip()) + 1
            if key not in decl._index:
                if full():
                    continue
                ext = extension_commands().get(f"{name}.{key}")
                if ext is not None and ext not in self.language.extensions:
                    hint = f"{name} {key}= is declared by the extension '{ext}': select it with --ext {ext}"
                else:
                    hint = suggest(key, list(decl._index)) or "keys: " + ", ".join(decl.keys)
                err(key_col, f"unknown key '{key}' for {name}", hint)
                continue
            i = decl.index(key)
            p = decl.params[i]
            if i in given:
                err(key_col, f"duplicate key '{p.key}' in {name} (first given at column {given[i][1]})")
                continue
            given[i] = (key, key_col)
            if i < last_index:
                out_of_order = True
            last_index = max(last_index, i)
            try:
                v = p.type.parse(value_text)
            except ValueError as e:
                err(value_col, f"{name} {p.key}: {e}", f"{name} expects {p.key}={p.type.placeholder()}")
                continue
            problem = p.type.check(v)
            if problem:
                err(value_col, f"{name} {p.key}: {problem}")
                continue
            values[i] = v
        missing = [p for i, p in enumerate(decl.params) if i not in given and not p.optional]
        if missing and any(k != decl.params[i].key for i, (k, _col) in given.items()):
            # The paper's form, with an alias (make_door's wall_id=): a reference that may be "none"
            # and is left out takes its none value (wall1_id=-1), and is written out by fmt.
            for p in [p for p in missing if isinstance(p.type, Ref) and p.type.none is not None]:
                values[decl.index(p.key)] = p.type.none
                missing.remove(p)
        if missing:
            shown = ", ".join(f"{p.key}={p.type.placeholder()}" for p in missing[:3])
            more = f" (and {len(missing) - 3} more)" if len(missing) > 3 else ""
            err(
                len(line.rstrip()) + 1,
                f"{name} is missing {shown}{more}",
                f"{name} expects " + ", ".join(f"{p.key}=" for p in decl.params if not p.optional),
            )
        if hidden:
            diags.append(
                Diagnostic(
                    filename,
                    number,
                    len(raw) + 1,  # sorts after the errors shown
                    f"{hidden} more error(s) on this line not shown",
                    raw,
                    "warning" if lenient else "error",
                )
            )
        if len(diags) != before:
            return None  # the line's own problems are reported; in lenient mode it is skipped
        if out_of_order:
            msg = f"keys of {name} are out of order; they are written " + ", ".join(decl.keys)
            if not lenient:
                err(lead + 1, msg, "`sslang fmt` writes them in order")
                return None
            diags.append(Diagnostic(filename, number, lead + 1, msg + " (reordered)", raw, "warning"))
        ordered = [values.get(i, p.default) for i, p in enumerate(decl.params)]
        explicit = frozenset(decl.params[i].key for i in given)
        e = Entity(decl, ordered, number, raw, explicit, comment)
        for p, v in zip(decl.params, ordered, strict=True):
            if isinstance(p.type, Label) and v not in p.type.vocabulary:
                diags.append(_unknown_label(filename, e, p, v))
        return e

    def _expected_at(self, decl: CommandDecl, last_index: int) -> str:
        if last_index + 1 >= len(decl.params):
            return f"{decl.name} takes no more parameters"
        nxt = decl.params[last_index + 1]
        return f"{decl.name} expects {nxt.key}={nxt.type.placeholder()}"

    def _syntax(self, line: str, number: int, filename: str, diags: list[Diagnostic], raw: str, lenient: bool) -> None:
        """A syntax error located and explained by the Lark grammar."""
        try:
            self.language.lark.parse(line)
        except UnexpectedInput as e:
            col = getattr(e, "column", 1) or 1
            if isinstance(e, UnexpectedEOF):
                col = len(line.rstrip()) + 1
            expected = _pretty_expected(
                self.language, getattr(e, "expected", None) or getattr(e, "allowed", None) or ()
            )
            if isinstance(e, UnexpectedToken):
                got = f"'{e.token}'" if e.token.type != "$END" else "the end of the line"
            elif isinstance(e, UnexpectedCharacters):
                got = repr(line[col - 1]) if col - 1 < len(line) else "the end of the line"
            else:
                got = "the end of the line"
            diags.append(
                _diag(
                    filename,
                    number,
                    col,
                    f"syntax error: unexpected {got}",
                    raw,
                    lenient,
                    f"expected {expected}" if expected else "",
                )
            )
            return
        diags.append(_diag(filename, number, 1, "syntax error", raw, lenient))


#: Errors shown per line; the rest are counted ("N more error(s) on this line not shown").
MAX_ERRORS_PER_LINE = 10
#: The largest scene file read (bytes); larger files are an error, not a MemoryError.
MAX_FILE_BYTES = 1 << 30

_LINE_END = re.compile(r"\r\n?")
_PRAGMA_TEXT = re.compile(r"\s*ext:")  # a comment's text after '#' that reads as an '# ext:' pragma
_SURROGATE = re.compile("[\udc80-\udcff]")


def read_scene_bytes(path: str | Path, limit: int | None = None) -> bytes:
    """The bytes of a scene file, read in chunks: SceneError for a file over ``limit`` bytes
    (:data:`MAX_FILE_BYTES`) or holding a NUL byte (no scene file does; ``/dev/zero`` is one),
    found before more than a chunk past either is read. OSError as ``open`` raises it.

    >>> try:
    ...     read_scene_bytes("/dev/zero")
    ... except SceneError as e:
    ...     print(e)
    /dev/zero:1:1: error: a NUL byte: this is not a scene file (scene files are text)
    """
    cap = MAX_FILE_BYTES if limit is None else limit
    chunks: list[bytes] = []
    size = 0
    with open(path, "rb") as fh:
        while True:
            chunk = fh.read(1 << 20)
            if not chunk:
                break
            nul = chunk.find(b"\0")
            if nul >= 0:
                data = b"".join(chunks) + chunk
                at, col = _line_col(data, len(data) - len(chunk) + nul)
                raise SceneError(
                    [Diagnostic(str(path), at, col, "a NUL byte: this is not a scene file (scene files are text)")]
                )
            size += len(chunk)
            if size > cap:
                raise SceneError(
                    [
                        Diagnostic(
                            str(path),
                            1,
                            1,
                            f"the file is larger than {_bytes(cap)}, the most sslang reads as one scene",
                        )
                    ]
                )
            chunks.append(chunk)
    return b"".join(chunks)


def _bytes(n: int) -> str:
    for unit, size in (("GiB", 1 << 30), ("MiB", 1 << 20), ("KiB", 1 << 10)):
        if n >= size:
            return f"{n / size:g} {unit}"
    return f"{n} bytes"


class _StreamCheck:
    """The scene checks of :meth:`Reader._check_scene` (duplicate ids, dangling references) over
    a scene read chunk by chunk. Only the ids seen are kept, with the line of each, as sorted
    int64 arrays (16 bytes an entity); a reference to an id not seen yet waits for the end."""

    def __init__(self, reader: Reader, filename: str, lenient: bool):
        self.fast = reader._fast
        self.filename = filename
        self.lenient = lenient
        empty = np.zeros(0, dtype=np.int64)
        self.ids: dict[str, tuple[np.ndarray, np.ndarray]] = {name: (empty, empty) for name in self.fast}
        self.pending: list[tuple[str, int, object, int, int, str]] = []  # (command, param, value, line, col, source)
        self.diags: list[Diagnostic] = []
        self.total = 0
        self.dropped: set[int] = set()  # lines of the entities a scene check drops (each once)

    def add(self, entities: list[Entity], groups: dict[str, list[Entity]], diags: list[Diagnostic]) -> None:
        self.diags.extend(diags)
        for name, group in groups.items():
            f = self.fast[name]
            if f.ident < 0 or not group:
                continue
            key = f.decl.params[f.ident].key
            values = _int_array([e.values[f.ident] for e in group])
            lines = np.array([e.line for e in group], dtype=np.int64)
            seen, seen_lines = self.ids[name]
            uniq, first = np.unique(values, return_index=True)  # first: file order within the chunk
            at = np.minimum(np.searchsorted(seen, values), max(len(seen) - 1, 0))
            before = (seen[at] == values) if len(seen) else np.zeros(len(values), dtype=bool)
            repeat = np.ones(len(values), dtype=bool)
            repeat[first] = False
            for r in np.flatnonzero(before | repeat):
                e, v = group[r], int(values[r])
                line0 = int(seen_lines[at[r]]) if before[r] else int(lines[first[np.searchsorted(uniq, v)]])
                line, c = e.position(key)
                message = f"duplicate id {v}: {name} {v} is already defined on line {line0}"
                self.diags.append(_diag(self.filename, line, c, message, e.source, self.lenient))
                self.dropped.add(e.line)
            new = ~before[first]
            merged = np.concatenate([seen, uniq[new]])
            order = np.argsort(merged, kind="stable")
            self.ids[name] = (merged[order], np.concatenate([seen_lines, lines[first][new]])[order])
        for name, group in groups.items():
            for i, target, none in self.fast[name].refs:
                if not group:
                    continue
                known = self.ids[target][0]
                values = _int_array([e.values[i] for e in group])
                at = np.minimum(np.searchsorted(known, values), max(len(known) - 1, 0))
                found = (known[at] == values) if len(known) else np.zeros(len(values), dtype=bool)
                key = self.fast[name].decl.params[i].key
                for r in np.flatnonzero(~found):
                    e = group[r]
                    if e.values[i] != none:
                        line, c = e.position(key)
                        self.pending.append((name, i, e.values[i], line, c, e.source))
        self.total += len(entities)

    def finish(self) -> tuple[int, list[Diagnostic]]:
        for name, i, v, line, c, source in self.pending:
            _, target, none = next(r for r in self.fast[name].refs if r[0] == i)
            known = self.ids[target][0]
            k = int(np.searchsorted(known, v))  # type: ignore[call-overload]
            if k < len(known) and known[k] == v:
                continue
            key = self.fast[name].decl.params[i].key
            have = known.tolist()
            hint = f"{target} ids here: {_ranges(have)}" if have else f"the scene has no {target}"
            if none is not None:
                hint += f"; {none} means none"
            message = f"{name} {key}={v}: no {target} with id {v}"
            self.diags.append(_diag(self.filename, line, c, message, source, self.lenient, hint))
            self.dropped.add(line)
        self.diags.sort(key=_diag_order)
        return self.total - len(self.dropped), self.diags


def _int_array(values: list) -> np.ndarray:
    """Ids as int64, or as Python ints (an object array) when one does not fit: ids are unbounded."""
    try:
        return np.array(values, dtype=np.int64)
    except OverflowError:
        return np.array(values, dtype=object)


def line_chunks(path: str | Path, size: int = 1 << 20, limit: int | None = None) -> Iterator[bytes]:
    """A file's bytes in chunks of about ``size`` that end at a line end (the last one may not), for
    :meth:`Reader.check_chunks`. A NUL byte (not text), or more than ``limit`` bytes from a file
    that is not a regular one (a device, a pipe; :data:`MAX_FILE_BYTES`), is a SceneError.

    >>> import tempfile, pathlib
    >>> f = pathlib.Path(tempfile.mkdtemp()) / "s.ssl"
    >>> _ = f.write_bytes(b"a\\nbb\\nccc")
    >>> list(line_chunks(f, size=3))
    [b'a\\n', b'bb\\n', b'ccc']
    """
    cap = MAX_FILE_BYTES if limit is None else limit
    with open(path, "rb") as fh:
        regular = os.path.isfile(path)
        rest = b""
        total = 0
        line = 1
        while True:
            block = fh.read(size)
            total += len(block)
            if not regular and total > cap:
                raise SceneError([Diagnostic(str(path), 1, 1, f"the input is larger than {_bytes(cap)}")])
            if block.find(b"\0") >= 0:
                data = rest + block  # rest starts a line
                at, col = _line_col(data, data.find(b"\0"), line)
                raise SceneError(
                    [Diagnostic(str(path), at, col, "a NUL byte: this is not a scene file (scene files are text)")]
                )
            if not block:
                if rest:
                    yield rest
                return
            data = rest + block
            # Cut after the last line end: LF, or a lone CR (old Mac files) whose next byte is here
            # and is not LF, so that a CRLF is never split in two line ends.
            cut = max(data.rfind(b"\n"), data.rfind(b"\r", 0, len(data) - 1)) + 1
            if cut and data[cut - 1 : cut] == b"\r" and data[cut : cut + 1] == b"\n":
                cut += 1
            if cut == 0:  # no line end yet: keep reading
                rest = data
                continue
            line += len(_EOL.findall(data, 0, cut))
            rest = data[cut:]
            yield data[:cut]


_EOL = re.compile(rb"\r\n|\r|\n")


def _line_col(data: bytes, index: int, first_line: int = 1) -> tuple[int, int]:
    """(line, column), 1-based, of byte ``index`` of ``data`` (which starts line ``first_line``)."""
    ends = [m.end() for m in _EOL.finditer(data, 0, index)]
    return first_line + len(ends), index - (ends[-1] if ends else 0) + 1


_line_of = attrgetter("line")
_values_of = attrgetter("values")
_WORD = re.compile(WORD_PATTERN)  # a command name


def _unknown_label(filename: str, e: Entity, p: Param, v: object) -> Diagnostic:
    """The warning for a class label outside the declared vocabulary (the entity is kept)."""
    line, col = e.position(p.key)
    return Diagnostic(
        filename,
        line,
        col,
        f"{e.decl.name} {p.key}: '{v}' is not a known {p.type.name}; tokenizers will reject it",
        e.source,
        "warning",
        suggest(str(v), p.type.vocabulary),  # type: ignore[attr-defined]
    )


def _in_file_order(groups: dict[str, list[Entity]], general: list[Entity]) -> list[Entity]:
    """All entities by line. Real files list each command in one block, so usually
    concatenating the blocks already gives file order and no sort is needed."""
    blocks = sorted((g for g in groups.values() if g), key=lambda g: g[0].line)
    out = list(chain.from_iterable(blocks))
    in_order = all(a[-1].line < b[0].line for a, b in pairwise(blocks))
    if general or not in_order:
        out.extend(general)
        out.sort(key=_line_of)
    return out


def _diag_order(d: Diagnostic) -> tuple[int, int]:
    return (d.line, d.column)


def _pretty_expected(language: Language, names) -> str:
    shown = []
    for n in sorted(set(names)):
        if n in ("$END", "_NL", "COMMENT"):
            continue
        try:
            pat = language.lark.get_terminal(n).pattern
        except KeyError:
            shown.append(n)
            continue
        if pat.type == "str":
            shown.append(f"'{pat.value}'")
        elif n == "NUMBER":
            shown.append("a number")
        elif n == "INT":
            shown.append("an integer")
        elif n == "WORD":
            shown.append("a word")
        else:
            shown.append(n.lower())
    return " or ".join(shown[:8]) + (" ..." if len(shown) > 8 else "")


def _split(line: str) -> list[tuple[str, int]]:
    """The comma-separated pieces of a line, each with its 0-based start column."""
    out = []
    start = 0
    for piece in line.split(","):
        out.append((piece, start))
        start += len(piece) + 1
    return out


def _diag(filename: str, line: int, col: int, message: str, source: str, lenient: bool, hint: str = "") -> Diagnostic:
    if lenient:
        message += " (line skipped)"
    return Diagnostic(filename, line, col, message, source, "warning" if lenient else "error", hint)


def _ranges(ids: list[int]) -> str:
    out = []
    i = 0
    while i < len(ids):
        j = i
        while j + 1 < len(ids) and ids[j + 1] == ids[j] + 1:
            j += 1
        out.append(str(ids[i]) if i == j else f"{ids[i]}-{ids[j]}")
        i = j + 1
    return ", ".join(out[:6]) + (" ..." if len(out) > 6 else "")
