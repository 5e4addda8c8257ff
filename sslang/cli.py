"""The ``sslang`` command line: a thin layer over the library.

Exit status: 0 on success, 1 when an input is invalid (messages on stderr, each
``FILE:LINE:COL: message``), 2 on a usage error. No traceback is ever shown for
bad input. ``--ext NAME`` (repeatable) selects extensions on every subcommand.
"""

from __future__ import annotations

import importlib
import json
import sys
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import NoReturn

import click

from .errors import SceneError, SslangError, suggest
from .language import Language, available_extensions, load_language, pragma_extensions
from .scene import SCENE_SUFFIXES as SCENE_SUFFIXES  # re-exported for the other cli modules
from .scene import Scene, scene_paths

#: Subcommands that live in their own modules (one feature each), loaded on use.
#: name -> "module:attribute" of a click.Command.
LAZY_COMMANDS = {
    "compile": "sslang.cli_compile:compile_command",
    "render": "sslang.cli_compile:render_command",
    "eval": "sslang.cli_eval:eval_command",
    "synth": "sslang.cli_synth:synth_command",
}


class _Group(click.Group):
    def list_commands(self, ctx: click.Context) -> list[str]:
        names = set(super().list_commands(ctx))
        for name, target in LAZY_COMMANDS.items():
            if importlib.util.find_spec(target.split(":")[0]) is not None:
                names.add(name)
        return sorted(names)

    def get_command(self, ctx: click.Context, name: str) -> click.Command | None:
        cmd = super().get_command(ctx, name)
        if cmd is not None or name not in LAZY_COMMANDS:
            return cmd
        module, _, attr = LAZY_COMMANDS[name].partition(":")
        try:
            return getattr(importlib.import_module(module), attr)
        except ModuleNotFoundError as e:
            # A missing optional dependency is a clear message, not a traceback.
            raise click.UsageError(f"'sslang {name}' needs {e.name}: pip install 'sslang[{name}]'") from None

    def resolve_command(self, ctx: click.Context, args: list[str]):
        try:
            return super().resolve_command(ctx, args)
        except click.UsageError:
            hint = suggest(args[0], self.list_commands(ctx)) if args else ""
            raise click.UsageError(f"no such command '{args[0]}'" + (f"; {hint}" if hint else "")) from None


def ext_option(f):
    """``--ext NAME`` (repeatable): an extension name, entry point or ``.lark`` path."""
    return click.option(
        "--ext",
        "exts",
        multiple=True,
        metavar="NAME",
        help="Select an extension (repeatable): " + ", ".join(available_extensions()) + ", or a .lark path.",
    )(f)


def language_of(exts: Sequence[str]) -> Language:
    """The Language of ``--ext`` options; declaration errors exit 1 with their messages."""
    try:
        return load_language(exts)
    except SslangError as e:
        fail(str(e))


def fail(message: str, code: int = 1) -> NoReturn:
    """Print ``message`` on stderr and exit with ``code``."""
    click.echo(message, err=True)
    sys.exit(code)


def scene_files(paths: Iterable[str]) -> list[Path]:
    """Files named (``-`` is stdin), and scene files (``*.ssl``, ``*.txt``) found under folders, sorted."""
    out: list[Path] = []
    for p in map(Path, paths):
        if str(p) == "-":
            out.append(p)
        elif p.is_dir():
            out.extend(scene_paths(p))
        elif p.exists():
            out.append(p)
        else:
            raise click.BadParameter(f"{p}: no such file or folder", param_hint="FILE")
    return out


def file_language(lang: Language, text: str, path: Path | None = None) -> Language:
    """``lang`` plus the extensions the file names in a ``# ext: ...`` comment
    (``.lark`` paths there are relative to the file)."""
    extra = []
    for e in pragma_extensions(text):
        if e.endswith(".lark") and path is not None and not Path(e).is_absolute():
            e = str(path.parent / e)
        if e not in lang.extensions and Path(e).stem not in lang.extensions:
            extra.append(e)
    return language_of((*_selection(lang), *extra)) if extra else lang


def _selection(lang: Language) -> tuple[str, ...]:
    # Extensions loaded by path are named by their stem; reload them by their file.
    files = {
        f.extension: f.name
        for f in lang.fragments
        if f.extension and f.name.endswith(".lark") and not f.name.startswith("extensions/")
    }
    return tuple(files.get(e, e) for e in lang.extensions)


def read_path(lang: Language, path: str | Path, *, lenient: bool = False) -> Scene:
    """Read a scene file (``-`` for stdin) with ``lang`` and the extensions the file names
    in a ``# ext: ...`` comment; SceneError (bytes that are not UTF-8 included) or OSError."""
    if str(path) == "-":
        text = sys.stdin.read()
        return file_language(lang, text).read(text, "<stdin>", lenient=lenient)
    data = Path(path).read_bytes()
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        return lang.read_file(path, lenient=lenient)  # raises the located decoding error
    return file_language(lang, text, Path(path)).read(text, str(path), lenient=lenient)


def read_or_exit(lang: Language, path: str | Path, *, lenient: bool = False) -> Scene:
    """:func:`read_path`, or print the diagnostics and exit 1."""
    try:
        return read_path(lang, path, lenient=lenient)
    except SceneError as e:
        fail(str(e))
    except OSError as e:
        fail(f"{path}: {e.strerror or e}")


@click.group(cls=_Group, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="sslang")
def main() -> None:
    """sslang: the SceneScript language toolchain.

    A scene is a short program, one command per line:

    \b
      make_wall, id=0, a_x=0.0, a_y=0.0, a_z=0.0, b_x=4.0, b_y=0.0, b_z=0.0, height=2.5, thickness=0.0

    Every command is declared once in a .lark file; the reader, writer,
    tokenizers (and the rest of the toolchain) derive from the declarations.
    Select extensions with --ext (prim, curved_wall, wall_prim, door_state,
    pillar, or a path to your own .lark file); a scene file may also name the
    extensions it needs in a leading comment: "# ext: prim door_state".

    \b
    Examples:
      sslang check scene.ssl            validate (exit 1 on errors)
      sslang fmt scene.ssl              canonical text on stdout
      sslang tokenize scene.ssl --json  tokens and slots
      sslang commands --ext prim        the declared commands
    """


@main.command()
@click.argument("paths", nargs=-1, required=True, metavar="FILE...")
@click.option("--lenient", is_flag=True, help="Skip bad lines with warnings instead of failing.")
@click.option("--quiet", "-q", is_flag=True, help="Print nothing on success.")
@click.option("--json", "as_json", is_flag=True, help="Diagnostics as JSON lines on stdout.")
@ext_option
def check(paths: tuple[str, ...], lenient: bool, quiet: bool, as_json: bool, exts: tuple[str, ...]) -> None:
    """Validate scene files or folders of them (exit 0 valid, 1 invalid).

    Every error of every file is reported as FILE:LINE:COL with the line, a
    caret and what was expected. Warnings (unknown class labels, lines
    skipped with --lenient) do not fail the check.
    """
    lang = language_of(exts)
    files = scene_files(paths)
    bad = 0
    n_entities = 0
    for f in files:
        try:
            scene = read_path(lang, f, lenient=lenient)
        except SceneError as e:
            bad += 1
            _report(e.diagnostics, as_json)
            continue
        except OSError as e:
            bad += 1
            click.echo(f"{f}: {e.strerror or e}", err=True)
            continue
        n_entities += len(scene)
        _report(scene.warnings, as_json)
    if not quiet and not as_json:
        status = "ok" if not bad else f"{bad} invalid"
        click.echo(f"{len(files)} file(s), {n_entities} entities: {status}", err=True)
    sys.exit(1 if bad else 0)


def _report(diags: Iterable[object], as_json: bool) -> None:
    for d in diags:
        if as_json:
            click.echo(json.dumps(d.as_dict()))  # type: ignore[attr-defined]
        else:
            click.echo(str(d), err=True)


@main.command()
@click.argument("path", metavar="FILE")
@click.option("--lenient", is_flag=True, help="Skip bad lines (with warnings) instead of failing.")
@ext_option
def fmt(path: str, lenient: bool, exts: tuple[str, ...]) -> None:
    """Print the canonical form of a scene file on stdout (FILE may be -)."""
    lang = language_of(exts)
    scene = read_or_exit(lang, path, lenient=lenient)
    for w in scene.warnings:
        click.echo(str(w), err=True)
    click.echo(scene.write(), nl=False)


def _origin(value: str | None) -> tuple[float, float, float] | None:
    if value is None:
        return None
    try:
        xyz = tuple(float(v) for v in value.split(","))
    except ValueError:
        raise click.BadParameter("expected X,Y,Z numbers, e.g. --origin -2.6,-3.3,0") from None
    if len(xyz) != 3:
        raise click.BadParameter("expected three numbers X,Y,Z")
    return xyz  # type: ignore[return-value]


@main.command()
@click.argument("path", metavar="FILE|DIR")
@click.option(
    "--profile",
    type=click.Choice(["native", "ase"]),
    default="native",
    show_default=True,
    help="native: sslang's tokens; ase: bit-exact with Meta's released tokenizer.",
)
@click.option(
    "--origin",
    help="X,Y,Z subtracted from coordinates before quantizing (ase: the point cloud's "
    "minimum corner). Default: native 0,0,0; ase the scene's own minimum corner.",
)
@click.option("--json", "as_json", is_flag=True, help='Print {"tokens": [...], "slots": [...]} (one file).')
@click.option("-o", "--output", type=click.Path(dir_okay=False), help="Corpus .npz (when FILE is a folder).")
@click.option("--workers", type=int, default=1, show_default=True, help="Worker processes for a corpus.")
@click.option("--force", is_flag=True, help="Overwrite an existing output file.")
@click.option("--skip-invalid", is_flag=True, help="Corpus: leave out invalid scenes (listed) instead of failing.")
@ext_option
def tokenize(
    path: str,
    profile: str,
    origin: str | None,
    as_json: bool,
    output: str | None,
    workers: int,
    force: bool,
    skip_invalid: bool,
    exts: tuple[str, ...],
) -> None:
    """Tokenize a scene (tokens + slots), or a folder of scenes into a corpus .npz.

    \b
    sslang tokenize scene.ssl --json                 {"tokens": [...], "slots": [...]}
    sslang tokenize scene.ssl --profile ase --origin -2.6,-3.3,0 --json
    sslang tokenize scenes/ -o corpus.npz --workers 2
    """
    lang = language_of(exts)
    tok = lang.tokenizer(profile)
    if Path(path).is_dir():
        if output is None:
            raise click.UsageError("a folder needs -o corpus.npz")
        from .corpus import build_corpus

        if Path(output).exists() and not force:
            fail(f"{output} exists; use --force to overwrite it")
        try:
            summary = build_corpus(
                lang,
                profile,
                Path(path),
                Path(output),
                workers=workers,
                origin=_origin(origin),
                skip_invalid=skip_invalid,
            )
        except SslangError as e:
            fail(str(e))
        click.echo(str(summary), err=True)
        for name in summary.skipped:
            click.echo(f"skipped: {name}", err=True)
        return
    scene = read_or_exit(lang, path)
    try:
        seq = tok.tokenize(scene, origin=_origin(origin))
    except SslangError as e:
        fail(f"{path}: {e}")
    if as_json or output is None:
        payload = {
            "profile": profile,
            "language": lang.hash,
            "tokens": seq.tokens.tolist(),
            "slots": seq.slots.tolist(),
        }
        if seq.origin is not None:
            payload["origin"] = list(seq.origin)
        click.echo(json.dumps(payload) if as_json else " ".join(map(str, seq.tokens.tolist())))
    if output is not None:
        import numpy as np

        if Path(output).exists() and not force:
            fail(f"{output} exists; use --force to overwrite it")
        np.savez(output, tokens=seq.tokens, slots=seq.slots)


@main.command()
@click.argument("path", metavar="JSON", default="-")
@click.option(
    "--profile",
    type=click.Choice(["native", "ase"]),
    default=None,
    help="Default: the profile recorded in the JSON, else native.",
)
@click.option("--origin", help="X,Y,Z added back to coordinates (default: recorded in the JSON).")
@ext_option
def detokenize(path: str, profile: str | None, origin: str | None, exts: tuple[str, ...]) -> None:
    """Turn tokenize's JSON ({"tokens": [...]}) back into scene text."""
    lang = language_of(exts)
    raw = sys.stdin.read() if path == "-" else Path(path).read_text(encoding="utf-8")
    try:
        payload = json.loads(raw)
        tokens = payload["tokens"] if isinstance(payload, dict) else payload
    except (json.JSONDecodeError, KeyError, TypeError) as e:
        fail(f'{path}: expected JSON with a "tokens" list ({e})')
    prof = profile or (payload.get("profile") if isinstance(payload, dict) else None) or "native"
    orig = _origin(origin)
    if orig is None and isinstance(payload, dict) and payload.get("origin") is not None:
        orig = tuple(payload["origin"])
    if isinstance(payload, dict) and payload.get("language") not in (None, lang.hash):
        fail(
            f"{path}: tokens were made with another language ({payload['language'][:12]}); "
            f"this one is {lang.hash[:12]} (check --ext)"
        )
    try:
        scene = lang.tokenizer(prof).detokenize(tokens, origin=orig)
    except SslangError as e:
        fail(f"{path}: {e}")
    click.echo(scene.write(), nl=False)


@main.command()
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
@ext_option
def commands(as_json: bool, exts: tuple[str, ...]) -> None:
    """List the commands of the selected language, with parameter types and ranges."""
    lang = language_of(exts)
    if as_json:
        click.echo(json.dumps({"language": lang.hash, "commands": lang.describe()}, indent=2))
        return
    for name, decl in lang.commands.items():
        origin = f"[{decl.extension}]" if decl.extension else ""
        click.echo(f"{name} {origin}  ({decl.file}:{decl.line})")
        if decl.doc:
            click.echo(f"    {decl.doc}")
        for p in decl.params:
            extra = f" = {p.type.format(p.default)} (optional)" if p.optional else ""
            alias = f"  alias: {', '.join(p.aliases)}" if p.aliases else ""
            res = getattr(p.type, "resolution", None)
            res_s = f", resolution {res:g}" if res else ""
            click.echo(f"    {p.key:<16} {p.type.describe()}{res_s}{extra}{alias}")
        click.echo()


@main.command()
@ext_option
def grammar(exts: tuple[str, ...]) -> None:
    """Print the merged Lark grammar of the selected language."""
    click.echo(language_of(exts).grammar, nl=False)


@main.command()
def extensions() -> None:
    """List the extensions --ext accepts."""
    for name, where in available_extensions().items():
        click.echo(f"{name:<14} {where}")


if __name__ == "__main__":  # pragma: no cover
    main()
