"""``sslang tokenize`` and ``detokenize``: scenes to tokens and slots, and back."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import click

from ..corpus import build_corpus
from ..errors import SslangError
from .inputs import ext_option, fail, language_of, read_or_exit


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


@click.command()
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


@click.command()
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
