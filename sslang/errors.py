"""Errors and located diagnostics.

Every error sslang reports about user input is a :class:`Diagnostic`: a file,
line and column, a message, the source line with a caret under the column, and
a hint (what was expected, or "did you mean ...?"). Errors are collected, not
raised one at a time; an exception carries all of them.

Exception hierarchy::

    SslangError
     ├── DeclarationError   a .lark declaration is invalid (when a Language loads)
     ├── SceneError         a scene file has errors (read, check)
     └── TokenizeError      a scene does not fit a tokenizer profile, or tokens are invalid
"""

from __future__ import annotations

import difflib
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

__all__ = [
    "DeclarationError",
    "Diagnostic",
    "SceneError",
    "SslangError",
    "TokenizeError",
    "suggest",
]


@dataclass(frozen=True)
class Diagnostic:
    """One located message about user input.

    >>> d = Diagnostic("a.ssl", 1, 6, "unknown key 'hieght'", "make_wall, hieght=1.0",
    ...                hint="did you mean 'height'?")
    >>> print(d)
    a.ssl:1:6: error: unknown key 'hieght'
        make_wall, hieght=1.0
             ^
        did you mean 'height'?
    """

    file: str
    line: int
    column: int
    message: str
    source_line: str = ""
    severity: str = "error"
    hint: str = ""

    def __str__(self) -> str:
        out = [f"{self.file}:{self.line}:{self.column}: {self.severity}: {self.message}"]
        if self.source_line:
            text, at = _excerpt(self.source_line.rstrip("\r\n"), max(self.column - 1, 0))
            # Keep tabs so the caret lines up under the same column.
            pad = "".join(c if c == "\t" else " " for c in text[:at])
            out.append("    " + text)
            out.append("    " + pad + "^")
        if self.hint:
            out.append("    " + self.hint)
        return "\n".join(out)

    def as_dict(self) -> dict[str, object]:
        """The machine-readable form (used by ``--json`` outputs)."""
        return {
            "file": self.file,
            "line": self.line,
            "column": self.column,
            "severity": self.severity,
            "message": self.message,
            "hint": self.hint,
        }


#: Source lines longer than this are shown as an excerpt around the caret.
EXCERPT = 120


def _excerpt(text: str, at: int) -> tuple[str, int]:
    """``text`` cut to :data:`EXCERPT` characters around index ``at`` (``...`` marking the cuts),
    and where ``at`` falls in the excerpt: a 40 KB line is not printed once per error.

    >>> text, at = _excerpt("0123456789" * 30, 150)
    >>> len(text), text[:6], text[at]
    (126, '...012', '0')
    """
    if len(text) <= EXCERPT:
        return text, at
    start = min(max(0, at - EXCERPT // 2), len(text) - EXCERPT)
    end = start + EXCERPT
    head = "..." if start > 0 else ""
    tail = "..." if end < len(text) else ""
    return head + text[start:end] + tail, at - start + len(head)


class SslangError(Exception):
    """Root of every error sslang raises on purpose."""


class _DiagnosticsError(SslangError):
    def __init__(self, diagnostics: Iterable[Diagnostic] | str):
        if isinstance(diagnostics, str):
            self.diagnostics: tuple[Diagnostic, ...] = ()
            super().__init__(diagnostics)
        else:
            self.diagnostics = tuple(diagnostics)
            super().__init__("\n".join(str(d) for d in self.diagnostics))


class DeclarationError(_DiagnosticsError):
    """A command or type declaration is invalid; raised when a Language is loaded."""


class SceneError(_DiagnosticsError):
    """A scene file has errors; ``diagnostics`` holds all of them."""


class TokenizeError(_DiagnosticsError):
    """A scene does not fit a tokenizer profile, or a token sequence is invalid; a value of a scene
    read from a file that does not fit is located (``diagnostics``, in the reader's form)."""


def suggest(word: str, candidates: Sequence[str]) -> str:
    """A "did you mean ...?" hint, or "" when nothing is close.

    >>> suggest("make_wal", ["make_wall", "make_door"])
    "did you mean 'make_wall'?"
    """
    close = difflib.get_close_matches(word, list(candidates), n=1, cutoff=0.6)
    return f"did you mean '{close[0]}'?" if close else ""
