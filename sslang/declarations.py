"""Reading command and type declarations out of ``.lark`` files.

A declaration is an ordinary Lark rule. A command is a rule named after its
keyword whose body lists its parameters in canonical order::

    make_wall: "make_wall" arg{"id", ident{"0"}} arg{"a_x", coord_x} ...

``arg{key, type}`` is a required parameter, ``opt{key, type, default}`` an
optional one, and a group of ``arg`` alternatives with the same type gives
aliases (the first key is the canonical one). A type is a rule of
``grammar/types.lark`` (or of an extension) built from one of the type
templates there, or a rule of string alternatives (an enumeration).

Files are fragments of one grammar: they are read in order, ``%extend`` adds
alternatives to a rule (new commands join ``command``), ``%override`` replaces
a rule (an extension that adds parameters to a base command). The merged text
is what Lark compiles into the diagnostic parser; this module reads the same
rules into :class:`CommandDecl` objects, keeping the file and line of each so
that a bad declaration is reported where it was written.
"""

from __future__ import annotations

import ast
import dataclasses
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property

from lark import Token, Tree
from lark.exceptions import GrammarError, LarkError, UnexpectedInput
from lark.grammar import NonTerminal

# Lark's own grammar-file parser: the only public way to see a grammar's rules
# with their line numbers. Wrapped here, nowhere else.
from lark.load_grammar import _parse_grammar

from .errors import DeclarationError, Diagnostic, suggest
from .values import Boolean, Enum, Ident, Integer, Label, Real, Ref, ValueType

__all__ = ["CommandDecl", "Fragment", "Param", "read_declarations"]

#: The type templates of types.lark, and the parameters each takes.
TYPE_TEMPLATES = {
    "real": ("unit", "min", "max", "resolution"),
    "coord": ("axis", "min", "max", "resolution"),
    "integer": ("min", "max"),
    "ident": ("first",),
    "ref": ("target",),
    "ref_or_none": ("target", "none"),
    "label": ("vocabulary",),
}
PARAM_TEMPLATES = {"arg": 2, "opt": 3}
#: Rules that fix the file structure; extensions cannot change them.
STRUCTURAL_RULES = frozenset({"start", "command", "arg", "opt", *TYPE_TEMPLATES})


@dataclass(frozen=True)
class Fragment:
    """One ``.lark`` file of a language: its name for messages, its text and its extension name."""

    name: str
    text: str
    extension: str = ""  # "" for the base grammar
    module: str = ""  # dotted or file path of the Python module beside it, if any


@dataclass(frozen=True)
class Param:
    """One parameter of a command, in canonical order."""

    key: str
    type: ValueType
    default: object = None
    optional: bool = False
    aliases: tuple[str, ...] = ()

    @property
    def is_ident(self) -> bool:
        return isinstance(self.type, Ident)

    @property
    def is_ref(self) -> bool:
        return isinstance(self.type, Ref)

    def as_dict(self) -> dict[str, object]:
        d: dict[str, object] = {"key": self.key, "type": self.type.as_dict()}
        if self.optional:
            d["default"] = self.default
        if self.aliases:
            d["aliases"] = list(self.aliases)
        return d


@dataclass(frozen=True)
class CommandDecl:
    """A declared command: its keyword and parameters, and where it was declared."""

    name: str
    params: tuple[Param, ...]
    file: str
    line: int
    extension: str = ""
    extended_by: tuple[str, ...] = ()
    doc: str = ""
    _index: dict[str, int] = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self) -> None:
        idx = self._index
        for i, p in enumerate(self.params):
            idx[p.key] = i
            for a in p.aliases:
                idx[a] = i

    @cached_property
    def keys(self) -> tuple[str, ...]:
        """Canonical keys in order."""
        return tuple(p.key for p in self.params)

    def param(self, key: str) -> Param | None:
        """The parameter a key (or alias) names, or None."""
        i = self._index.get(key)
        return None if i is None else self.params[i]

    def index(self, key: str) -> int:
        """Position of a key (or alias) in canonical order; KeyError when unknown."""
        return self._index[key]

    @cached_property
    def ident(self) -> Param | None:
        """The entity's own id parameter, if the command has one."""
        return next((p for p in self.params if p.is_ident), None)

    def as_dict(self) -> dict[str, object]:
        return {
            "name": self.name,
            "declared_in": f"{self.file}:{self.line}",
            "extension": self.extension,
            "extended_by": list(self.extended_by),
            "doc": self.doc,
            "params": [p.as_dict() for p in self.params],
        }


@dataclass
class _Def:
    name: str
    tree: Tree
    params: tuple[str, ...]
    fragment: Fragment
    line: int
    extended: list[str] = field(default_factory=list)  # extensions that %extend-ed or %override-n it


class _Reader:
    def __init__(self, fragments: Sequence[Fragment]):
        self.fragments = fragments
        self.defs: dict[str, _Def] = {}
        self.terms: dict[str, tuple[Fragment, int]] = {}
        self.errors: list[Diagnostic] = []
        self.types: dict[str, ValueType] = {}

    # -- messages -------------------------------------------------------
    def error(self, frag: Fragment, line: int, message: str, needle: str = "", hint: str = "") -> None:
        """An error at ``line`` of ``frag``, at the column of ``needle`` in it (else column 1)."""
        src = _source_line(frag, line)
        col = src.find(needle) + 1 if needle and needle in src else 1
        self.errors.append(Diagnostic(frag.name, line, col, message, src, hint=hint))

    # -- pass 1: collect rules ---------------------------------------------
    def collect(self) -> None:
        for frag in self.fragments:
            try:
                tree = _parse_grammar(frag.text, frag.name)
            except (GrammarError, UnexpectedInput, LarkError) as e:
                line = getattr(e, "line", 1) or 1
                msg = str(e).splitlines()[0]
                col = getattr(e, "column", 1) or 1
                self.errors.append(
                    Diagnostic(frag.name, line, col, f"invalid grammar: {msg}", _source_line(frag, line))
                )
                continue
            for stmt in tree.children:
                self._statement(frag, stmt)

    def _statement(self, frag: Fragment, stmt: Tree) -> None:
        kind = stmt.data
        if kind == "rule":
            self._rule(frag, stmt, mode="define")
        elif kind in ("extend", "override"):
            inner = stmt.children[0]
            if inner.data == "rule":
                self._rule(frag, inner, mode=kind)
            else:  # a terminal
                self._term(frag, inner, mode=kind)
        elif kind == "term":
            self._term(frag, stmt, mode="define")

    def _rule(self, frag: Fragment, node: Tree, mode: str) -> None:
        name_tok = node.children[1]
        name = str(name_tok)
        line = name_tok.line or 1
        params = tuple(str(p) for p in node.children[2].children)
        body = node.children[-1]
        old = self.defs.get(name)
        if mode == "define":
            if old is not None:
                what = "command" if name.startswith("make_") else "rule"
                self.error(
                    frag,
                    line,
                    f"duplicate {what} '{name}': already declared at {old.fragment.name}:{old.line}",
                    name,
                )
                return
            self.defs[name] = _Def(name, body, params, frag, line)
        elif old is None:
            self.error(frag, line, f"%{mode} of '{name}', which is not declared", name)
        elif (
            frag.extension
            and not (mode == "extend" and name == "command")
            and (mode == "extend" or name in STRUCTURAL_RULES or old.params)
        ):
            # Extensions add commands and types; the file structure is the base grammar's.
            self.error(
                frag,
                line,
                f"an extension may not %{mode} '{name}'",
                name,
                hint="extensions add commands (%extend command: make_x), add or override types, and override commands",
            )
        elif mode == "override":
            new = _Def(name, body, params, frag, line, [*old.extended, frag.extension or frag.name])
            self.defs[name] = new
        else:  # extend: add alternatives
            old.tree = Tree("expansions", _alternatives(old.tree) + _alternatives(body))
            old.extended.append(frag.extension or frag.name)

    def _term(self, frag: Fragment, node: Tree, mode: str) -> None:
        tok = node.children[0]
        name = str(tok)
        if mode == "define" and name in self.terms:
            f0, l0 = self.terms[name]
            self.error(frag, tok.line or 1, f"duplicate terminal '{name}': already declared at {f0.name}:{l0}", name)
        self.terms[name] = (frag, tok.line or 1)

    # -- pass 2: interpret -------------------------------------------------
    def commands(self) -> list[CommandDecl]:
        top = self.defs.get("command")
        if top is None:
            self.errors.append(Diagnostic("<grammar>", 1, 1, "no rule 'command' (is grammar/sslang.lark missing?)"))
            return []
        names: list[str] = []
        for alt in _alternatives(top.tree):
            items = _items(alt)
            if len(items) != 1 or not isinstance(items[0], NonTerminal):
                self.error(top.fragment, top.line, "'command' alternatives must each name one command rule", "command")
                continue
            names.append(items[0].name)
        out = []
        seen = set()
        for name in names:
            if name in seen:
                d = self.defs.get(name)
                if d:
                    self.error(d.fragment, d.line, f"command '{name}' is added to 'command' twice", name)
                continue
            seen.add(name)
            d = self.defs.get(name)
            if d is None:
                self.error(top.fragment, top.line, f"command '{name}' is listed but not declared", name)
                continue
            decl = self._command(d)
            if decl is not None:
                out.append(decl)
        # A command rule that never joined `command` would silently parse nothing.
        for name, d in self.defs.items():
            if name.startswith("make_") and name not in seen and not d.params:
                self.error(
                    d.fragment,
                    d.line,
                    f"command '{name}' is declared but never added to 'command'",
                    name,
                    hint=f"add the line: %extend command: {name}",
                )
        return out

    def _command(self, d: _Def) -> CommandDecl | None:
        alts = _alternatives(d.tree)
        if len(alts) != 1:
            self.error(d.fragment, d.line, f"command '{d.name}' must have exactly one form", d.name)
            return None
        items = _items(alts[0])
        if not items or _literal(items[0]) != d.name:
            self.error(
                d.fragment,
                d.line,
                f"command '{d.name}' must start with its keyword",
                d.name,
                hint=f'write: {d.name}: "{d.name}" arg{{"key", type}} ...',
            )
            return None
        params: list[Param] = []
        keys: set[str] = set()
        ok = True
        for item in items[1:]:
            p = self._param(d, item)
            if p is None:
                ok = False
                continue
            for k in (p.key, *p.aliases):
                if k in keys:
                    self.error(d.fragment, d.line, f"duplicate parameter '{k}' in {d.name}", f'"{k}"')
                    ok = False
                keys.add(k)
            params.append(p)
        idents = [p for p in params if p.is_ident]
        if len(idents) > 1:
            self.error(d.fragment, d.line, f"{d.name} declares more than one ident parameter", d.name)
            ok = False
        if not ok:
            return None
        return CommandDecl(
            name=d.name,
            params=tuple(params),
            file=d.fragment.name,
            line=d.line,
            extension=self._origin(d.name),
            extended_by=tuple(d.extended),
            doc=_doc_above(d.fragment.text, d.line),
        )

    def _origin(self, name: str) -> str:
        # The extension that first declared the rule ("" for the base).
        for frag in self.fragments:
            if re.search(rf"^{re.escape(name)}\s*:", frag.text, re.M):
                return frag.extension
        return ""

    def _param(self, d: _Def, item: object) -> Param | None:
        if isinstance(item, Tree) and item.data == "expansions":
            # Aliases: (arg{"wall0_id", t} | arg{"wall_id", t}); the first key is canonical.
            forms = []
            for alt in _alternatives(item):
                sub = _items(alt)
                if len(sub) != 1:
                    self.error(d.fragment, d.line, f"in {d.name}: an alias group must hold one arg{{}} per alternative")
                    return None
                p = self._param(d, sub[0])
                if p is None:
                    return None
                forms.append(p)
            first = forms[0]
            for p in forms[1:]:
                if p.type != first.type or p.optional != first.optional:
                    self.error(
                        d.fragment, d.line, f"in {d.name}: aliases of '{first.key}' must have the same type", p.key
                    )
                    return None
            return Param(first.key, first.type, first.default, first.optional, tuple(p.key for p in forms[1:]))
        if not (isinstance(item, Tree) and item.data == "template_usage"):
            self.error(
                d.fragment,
                d.line,
                f'in {d.name}: each parameter must be written arg{{"key", type}} or opt{{"key", type, "default"}}',
                hint="positional values are not part of the language",
            )
            return None
        tname = item.children[0].name
        args = item.children[1:]
        if tname not in PARAM_TEMPLATES:
            self.error(d.fragment, d.line, f"in {d.name}: '{tname}' is not arg or opt", tname)
            return None
        if len(args) != PARAM_TEMPLATES[tname]:
            self.error(d.fragment, d.line, f"in {d.name}: {tname}{{}} takes {PARAM_TEMPLATES[tname]} arguments", tname)
            return None
        key = _literal(_unwrap(args[0]))
        if key is None:
            self.error(d.fragment, d.line, f"in {d.name}: a parameter key must be a string literal", tname)
            return None
        if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", key):
            # A scene writes "key=value": a key with a space, '=' or ',' could never be read back.
            self.error(
                d.fragment,
                d.line,
                f"in {d.name}: parameter key {key!r} must be a word (letters, digits, '_'; not starting with a digit)",
                f'"{key}"',
            )
            return None
        vtype = self._type(_unwrap(args[1]), d, key)
        if vtype is None:
            return None
        if tname == "arg":
            return Param(key, vtype)
        default_text = _literal(_unwrap(args[2]))
        if default_text is None:
            self.error(d.fragment, d.line, f"in {d.name}: the default of '{key}' must be a string literal", key)
            return None
        try:
            default = vtype.parse(default_text)
            problem = vtype.check(default)
        except ValueError as e:
            problem = str(e)
        if problem:
            self.error(
                d.fragment, d.line, f"in {d.name}: default of '{key}' is invalid: {problem}", f'"{default_text}"'
            )
            return None
        return Param(key, vtype, default, optional=True)

    def _type(self, expr: object, where: _Def, key: str) -> ValueType | None:
        if isinstance(expr, NonTerminal):
            return self._named_type(expr.name, where, key)
        if isinstance(expr, Tree) and expr.data == "template_usage":
            tname = expr.children[0].name
            return self._template_type(tname, expr.children[1:], tname, where, key)
        self.error(where.fragment, where.line, f"in {where.name}: the type of '{key}' must name a value type", key)
        return None

    def _named_type(self, name: str, where: _Def, key: str, _stack: tuple[str, ...] = ()) -> ValueType | None:
        if name in self.types:
            return self.types[name]
        d = self.defs.get(name)
        if d is None or name in _stack:
            known = [n for n, x in self.defs.items() if not x.params and not n.startswith("make_")]
            self.error(
                where.fragment,
                where.line,
                f"unknown type '{name}' for parameter '{key}' of {where.name}",
                name,
                hint=suggest(name, known),
            )
            return None
        if d.params:
            self.error(where.fragment, where.line, f"type template '{name}' needs arguments", name)
            return None
        alts = _alternatives(d.tree)
        singles = [_items(a) for a in alts]
        result: ValueType | None
        if all(len(s) == 1 and _literal(s[0]) is not None for s in singles):
            values = tuple(_literal(s[0]) for s in singles)  # type: ignore[misc]
            result = Boolean(name) if name == "boolean" else Enum(name, values)  # type: ignore[arg-type]
            if len(set(values)) != len(values):
                self.error(d.fragment, d.line, f"enumeration '{name}' lists a value twice", name)
        elif len(singles) == 1 and len(singles[0]) == 1 and isinstance(singles[0][0], NonTerminal):
            inner = self._named_type(singles[0][0].name, d, key, (*_stack, name))
            result = None if inner is None else _renamed(inner, name)
        elif len(singles) == 1 and len(singles[0]) == 1 and isinstance(singles[0][0], Tree):
            t = singles[0][0]
            if t.data != "template_usage":
                result = None
            else:
                result = self._template_type(t.children[0].name, t.children[1:], name, d, key)
        else:
            result = None
        if result is None and not self.errors:
            self.error(
                d.fragment, d.line, f"rule '{name}' (the type of '{key}' in {where.name}) is not a value type", name
            )
        if result is not None:
            self.types[name] = result
        return result

    def _template_type(self, tname: str, args: list, name: str, d: _Def, key: str) -> ValueType | None:
        if tname not in TYPE_TEMPLATES:
            self.error(
                d.fragment,
                d.line,
                f"unknown type template '{tname}' for '{key}'",
                tname,
                suggest(tname, list(TYPE_TEMPLATES)),
            )
            return None
        want = TYPE_TEMPLATES[tname]
        if len(args) != len(want):
            self.error(d.fragment, d.line, f"{tname}{{}} takes {len(want)} arguments ({', '.join(want)})", tname)
            return None
        vals = [_unwrap(a) for a in args]
        try:
            if tname == "label":
                if not isinstance(vals[0], NonTerminal) or vals[0].name not in self.defs:
                    raise ValueError("label{} takes the name of a rule listing the labels")
                vocab = tuple(_literal(_items(a)[0]) for a in _alternatives(self.defs[vals[0].name].tree))
                if None in vocab:
                    raise ValueError(f"rule '{vals[0].name}' must be string alternatives")
                return Label(name, vocab)  # type: ignore[arg-type]
            texts = [_literal(v) for v in vals]
            if None in texts:
                raise ValueError(f"the arguments of {tname}{{}} must be string literals")
            if tname in ("real", "coord"):
                if tname == "real":
                    unit, lo, hi, res = texts
                    axis = ""
                else:
                    axis, lo, hi, res = texts
                    unit = "m"
                t: ValueType = Real(name, unit, float(lo), float(hi), float(res), axis)  # type: ignore[arg-type]
                if not (float(lo) < float(hi)) or not float(res) > 0:
                    raise ValueError("real{} needs min < max and resolution > 0")
                if tname == "coord" and axis not in ("x", "y", "z"):
                    raise ValueError(f"axis must be x, y or z, not {axis!r}")
                return t
            if tname == "integer":
                lo, hi = texts
                if int(lo) > int(hi):  # type: ignore[arg-type]
                    raise ValueError("integer{} needs min <= max")
                return Integer(name, int(lo), int(hi))  # type: ignore[arg-type]
            if tname == "ident":
                return Ident(name, 0, 2**31 - 1, int(texts[0]))  # type: ignore[arg-type]
            target = texts[0]
            none = int(texts[1]) if tname == "ref_or_none" else None  # type: ignore[arg-type]
            return Ref(name, -(2**31), 2**31 - 1, target, none)  # type: ignore[arg-type]
        except ValueError as e:
            self.error(d.fragment, d.line, f"invalid {tname}{{}} for '{key}': {e}", tname)
            return None


def _source_line(frag: Fragment, line: int) -> str:
    """Line ``line`` (1-based) of a fragment's text, or "" when there is no such line."""
    lines = frag.text.splitlines()
    return lines[line - 1] if 0 < line <= len(lines) else ""


def _renamed(t: ValueType, name: str) -> ValueType:
    return dataclasses.replace(t, name=name)


def _alternatives(expansions: Tree) -> list[Tree]:
    if isinstance(expansions, Tree) and expansions.data == "expansions":
        return list(expansions.children)
    return [expansions]


def _items(expansion: Tree) -> list:
    if not isinstance(expansion, Tree) or expansion.data != "expansion":
        return [_unwrap(expansion)]
    return [_unwrap(c) for c in expansion.children]


def _unwrap(node: object) -> object:
    while isinstance(node, Tree) and node.data == "value" and len(node.children) == 1:
        node = node.children[0]
    if isinstance(node, Tree) and node.data == "expansions" and len(node.children) == 1:
        inner = node.children[0]
        if isinstance(inner, Tree) and inner.data == "expansion" and len(inner.children) == 1:
            return _unwrap(inner.children[0])
    return node


def _literal(node: object) -> str | None:
    node = _unwrap(node)
    if isinstance(node, Tree) and node.data == "literal":
        tok = node.children[0]
        if isinstance(tok, Token) and tok.type == "STRING":
            return ast.literal_eval(str(tok).rstrip("i"))
    return None


def _doc_above(text: str, line: int) -> str:
    """The comment block right above a rule, else the file's leading comment block."""
    lines = text.splitlines()

    def block(rows: list[str]) -> list[str]:
        doc = []
        for src in rows:
            s = src.strip()
            if not s.startswith("//"):
                break
            doc.append(s[2:].strip())
        return doc

    above = block(list(reversed(lines[: line - 1])))[::-1] or block(lines)
    return " ".join(d for d in above if d)


def read_declarations(fragments: Sequence[Fragment]) -> tuple[list[CommandDecl], dict[str, ValueType]]:
    """Read the commands and types that ``fragments`` declare, in order.

    Raises :class:`DeclarationError` naming the file and line of every problem.

    >>> from sslang.catalog import base_fragments
    >>> commands, types = read_declarations(base_fragments())
    >>> [c.name for c in commands], types["coord_x"].unit
    (['make_wall', 'make_door', 'make_window', 'make_bbox'], 'm')
    """
    r = _Reader(fragments)
    r.collect()
    commands = [] if r.errors else r.commands()
    if not r.errors:
        _check_refs(r, commands)
    if r.errors:
        raise DeclarationError(r.errors)
    return commands, r.types


def _check_refs(r: _Reader, commands: list[CommandDecl]) -> None:
    by_name = {c.name: c for c in commands}
    for c in commands:
        frag = next(f for f in r.fragments if f.name == c.file)
        for p in c.params:
            if isinstance(p.type, Ref):
                target = by_name.get(p.type.command)
                if target is None:
                    r.error(
                        frag,
                        c.line,
                        f"'{p.key}' of {c.name} refers to unknown command '{p.type.command}'",
                        p.type.command,
                        suggest(p.type.command, list(by_name)),
                    )
                elif target.ident is None:
                    r.error(
                        frag,
                        c.line,
                        f"'{p.key}' of {c.name} refers to {target.name}, which has no ident parameter",
                        p.type.command,
                    )
