"""``sslang check``, ``fmt``, ``commands``, ``grammar`` and ``extensions``: the language itself."""

from __future__ import annotations

import json
import sys
from collections.abc import Iterable

import click

from ..errors import SceneError
from ..language import available_extensions
from .inputs import check_path, ext_option, language_of, read_or_exit, scene_files


@click.command()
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
            count, diags = check_path(lang, f, lenient=lenient)  # streamed: memory is not a multiple of the file
        except SceneError as e:
            bad += 1
            _report(e.diagnostics, as_json)
            continue
        except OSError as e:
            bad += 1
            click.echo(f"{f}: {e.strerror or e}", err=True)
            continue
        _report(diags, as_json)
        if any(d.severity == "error" for d in diags):
            bad += 1
        else:
            n_entities += count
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


@click.command()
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


@click.command()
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


@click.command()
@ext_option
def grammar(exts: tuple[str, ...]) -> None:
    """Print the merged Lark grammar of the selected language."""
    click.echo(language_of(exts).grammar, nl=False)


@click.command()
@ext_option
def extensions(exts: tuple[str, ...]) -> None:
    """List the extensions --ext accepts by name, and those --ext selects here by path (checked)."""
    lang = language_of(exts)
    known = available_extensions()
    for name, where in known.items():
        click.echo(f"{name:<14} {where}")
    for name in lang.extensions:
        if name not in known:
            files = sorted({f.name for f in lang.fragments if f.extension == name and f.name.endswith(".lark")})
            click.echo(f"{name:<14} {', '.join(files)} (--ext)")
