"""Value types of parameters, as declared in the grammar (``grammar/types.lark``).

A value type knows how to read its text form, check a value against its declared
range, write it back, and describe itself for messages and ``sslang commands``.
Types are built from the declarations by :mod:`sslang.declarations`; nothing here
lists a concrete type.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

__all__ = [
    "Boolean",
    "Enum",
    "Ident",
    "Integer",
    "Label",
    "Real",
    "Ref",
    "ValueType",
]

# The text forms the grammar accepts (types.lark: NUMBER, INT, WORD).
NUMBER_PATTERN = r"-?(?:\d+\.\d*|\.\d+|\d+)(?:[eE][-+]?\d+)?"
INT_PATTERN = r"-?\d+"
WORD_PATTERN = r"[A-Za-z_][A-Za-z0-9_]*"
_NUMBER = re.compile(NUMBER_PATTERN)
_INT = re.compile(INT_PATTERN)
_WORD = re.compile(WORD_PATTERN)


def format_float(value: float) -> str:
    """Python's ``str`` of a float: the shortest repr that round-trips, as ASE writes.

    >>> format_float(1e-05), format_float(3.0)
    ('1e-05', '3.0')
    """
    return repr(float(value))


@dataclass(frozen=True)
class ValueType:
    """Base of all value types. ``name`` is the grammar rule that declares it."""

    name: str

    #: the text pattern of a value, as a regular expression (for the fast reader)
    pattern = ""

    def parse(self, text: str) -> object:
        """Read a value from its text; ``ValueError`` with a message when it is malformed."""
        raise NotImplementedError

    def convert(self, text: str) -> object:
        """Read a value already known to match ``pattern`` (the fast path)."""
        return self.parse(text)

    def check(self, value: object) -> str:
        """A message when ``value`` is outside the type's declared range, else ""."""
        return ""

    def format(self, value: object) -> str:
        """The value's canonical text."""
        return str(value)

    def describe(self) -> str:
        """What the type accepts, for messages: "a length in [0, 25.6] m"."""
        raise NotImplementedError

    def placeholder(self) -> str:
        """Short form for "expected key=<...>" hints."""
        return f"<{self.name}>"

    def as_dict(self) -> dict[str, object]:
        """The declaration as plain data (``sslang commands --json``, hashing, docs)."""
        raise NotImplementedError


def _fmt(x: float) -> str:
    return f"{x:g}"


@dataclass(frozen=True)
class Real(ValueType):
    """A float with a unit, an inclusive range and a resolution (the tokenizer's step)."""

    unit: str = ""
    min: float = -math.inf
    max: float = math.inf
    resolution: float = 0.0
    axis: str = ""

    # The fast reader's pattern is a superset of NUMBER over a small alphabet (three
    # times faster to match); float() then rejects what NUMBER would, and the
    # reader sends those lines to the diagnosing path.
    pattern = r"-?[0-9.][-0-9.e+]*+"

    def parse(self, text: str) -> float:
        t = text.strip()
        if t.lower().lstrip("+-") in ("inf", "infinity", "nan"):
            raise ValueError(f"{t} is not allowed: values must be finite numbers")
        if not _NUMBER.fullmatch(t):
            raise ValueError(f"expected a number, got {t!r}")
        return float(t)

    convert = staticmethod(float)  # type: ignore[assignment]

    def check(self, value: object) -> str:
        v = float(value)  # type: ignore[arg-type]
        if math.isinf(v) and isinstance(value, float):
            # Text reaches here as inf only by overflow (``1e400``): ``inf`` itself fails to parse.
            return f"a number too large for a float (beyond ±1.8e308): {self.describe()}"
        if not math.isfinite(v):
            return f"{v} is not allowed: values must be finite numbers"
        if v < self.min and self.min == 0.0 and self.unit == "m":
            return f"negative {self.name} {format_float(v)}: {self.describe()}"
        if not self.min <= v <= self.max:
            return f"{format_float(v)} is outside {self.describe()}"
        return ""

    def format(self, value: object) -> str:
        return format_float(value)  # type: ignore[arg-type]

    def describe(self) -> str:
        unit = f" {self.unit}" if self.unit else ""
        return f"{_article(self.name)} {self.name} in [{_fmt(self.min)}, {_fmt(self.max)}]{unit}"

    def as_dict(self) -> dict[str, object]:
        return {
            "kind": "real",
            "name": self.name,
            "unit": self.unit,
            "min": self.min,
            "max": self.max,
            "resolution": self.resolution,
            "axis": self.axis,
        }


@dataclass(frozen=True)
class Integer(ValueType):
    """An int in an inclusive range."""

    min: int = 0
    max: int = 0

    pattern = INT_PATTERN

    def parse(self, text: str) -> int:
        t = text.strip()
        if not _INT.fullmatch(t):
            raise ValueError(f"expected an integer, got {t!r}")
        return int(t)

    convert = staticmethod(int)  # type: ignore[assignment]

    def check(self, value: object) -> str:
        if not self.min <= value <= self.max:  # type: ignore[operator]
            return f"{value} is outside {self.describe()}"
        return ""

    def describe(self) -> str:
        return f"an integer in [{self.min}, {self.max}]"

    def as_dict(self) -> dict[str, object]:
        return {"kind": "integer", "name": self.name, "min": self.min, "max": self.max}


@dataclass(frozen=True)
class Ident(Integer):
    """The entity's own id; ids of a command count up from ``first``."""

    first: int = 0

    pattern = r"\d+"  # ids are never negative: the fast path accepts only what is valid

    def check(self, value: object) -> str:
        return "" if value >= 0 else f"id {value} is negative"  # type: ignore[operator]

    def describe(self) -> str:
        return f"an id (numbered from {self.first})"

    def placeholder(self) -> str:
        return "<int>"

    def as_dict(self) -> dict[str, object]:
        return {"kind": "ident", "name": self.name, "first": self.first}


@dataclass(frozen=True)
class Ref(Integer):
    """The id of an entity of ``command``; ``none`` (when set) is the value meaning "no entity"."""

    command: str = ""
    none: int | None = None

    @property
    def pattern(self) -> str:  # type: ignore[override]
        # Only ids or the "none" value: anything else takes the diagnosing path.
        return r"\d+" if self.none is None or self.none >= 0 else rf"\d+|{self.none}"

    def check(self, value: object) -> str:
        if value == self.none:
            return ""
        return "" if value >= 0 else f"{value} is not an id{self._none_hint()}"  # type: ignore[operator]

    def _none_hint(self) -> str:
        return f" (use {self.none} for none)" if self.none is not None else ""

    def describe(self) -> str:
        none = f", or {self.none} for none" if self.none is not None else ""
        return f"the id of a {self.command}{none}"

    def placeholder(self) -> str:
        return "<int>"

    def as_dict(self) -> dict[str, object]:
        return {"kind": "ref", "name": self.name, "command": self.command, "none": self.none}


@dataclass(frozen=True)
class Enum(ValueType):
    """One of a fixed list of bare words."""

    values: tuple[str, ...] = ()

    @property
    def pattern(self) -> str:  # type: ignore[override]
        return "|".join(re.escape(v) for v in self.values)

    def parse(self, text: str) -> str:
        t = text.strip()
        if t not in self.values:
            raise ValueError(f"expected one of {', '.join(self.values)}; got {t!r}")
        return t

    def convert(self, text: str) -> str:
        return text

    def check(self, value: object) -> str:
        if value not in self.values:
            return f"{value!r} is not one of {', '.join(self.values)}"
        return ""

    def describe(self) -> str:
        return "one of " + " | ".join(self.values)

    def placeholder(self) -> str:
        return "|".join(self.values)

    def as_dict(self) -> dict[str, object]:
        return {"kind": "enum", "name": self.name, "values": list(self.values)}


@dataclass(frozen=True)
class Boolean(Enum):
    """True or False (Python's spelling)."""

    values: tuple[str, ...] = ("False", "True")

    def parse(self, text: str) -> bool:
        return super().parse(text) == "True"

    def convert(self, text: str) -> bool:  # type: ignore[override]
        return text == "True"

    def check(self, value: object) -> str:
        return "" if isinstance(value, bool) else f"{value!r} is not True or False"

    def format(self, value: object) -> str:
        return "True" if value else "False"

    def describe(self) -> str:
        return "True or False"

    def as_dict(self) -> dict[str, object]:
        return {"kind": "boolean", "name": self.name}


@dataclass(frozen=True)
class Label(ValueType):
    """A class label: any bare word; ``vocabulary`` lists the known ones (the tokens)."""

    vocabulary: tuple[str, ...] = ()

    pattern = WORD_PATTERN

    def parse(self, text: str) -> str:
        t = text.strip()
        if not _WORD.fullmatch(t):
            raise ValueError(f"expected a bare-word class label, got {t!r}")
        return t

    def convert(self, text: str) -> str:
        return text

    def describe(self) -> str:
        return f"a class label ({len(self.vocabulary)} known)"

    def placeholder(self) -> str:
        return "<class>"

    def as_dict(self) -> dict[str, object]:
        return {"kind": "label", "name": self.name, "vocabulary": list(self.vocabulary)}


def _article(word: str) -> str:
    return "an" if word[:1] in "aeiou" else "a"
