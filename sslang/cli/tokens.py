"""``sslang tokenize`` and ``detokenize``: scenes to tokens and slots, and back."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import click

from ..corpus import build_corpus
from ..errors import SslangError
from ..output import OutputError, atomic_path, check_output
from ..reader import read_scene_bytes
from ..tokenizer import checked_origin
from .inputs import USAGE, ext_option, fail, language_of, read_or_exit


def _origin(value: str | None) -> tuple[float, float, float] | None:
    if value is None:
        return None
    try:
        xyz = tuple(float(v) for v in value.split(","))
    except ValueError:
        raise click.BadParameter("expected X,Y,Z numbers, e.g. --origin -2.6,-3.3,0") from None
    if len(xyz) != 3:
        raise click.BadParameter("expected three numbers X,Y,Z")
    try:
        return checked_origin(xyz)  # finite, and small enough not to overflow a shifted value
    except SslangError as e:
        raise click.BadParameter(str(e)) from None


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
@click.option(
    "--workers", type=click.IntRange(min=1), default=1, show_default=True, help="Worker processes for a corpus."
)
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
    xyz = _origin(origin)
    out = _npz_output(output, force, path) if output is not None else None
    if Path(path).is_dir():
        if out is None:
            raise click.UsageError("a folder needs -o corpus.npz")
        try:
            summary = build_corpus(
                lang,
                profile,
                Path(path),
                out,
                workers=workers,
                origin=xyz,
                skip_invalid=skip_invalid,
                overwrite=force,
            )
        except SslangError as e:
            fail(str(e))
        click.echo(str(summary), err=True)
        for name in summary.skipped:
            click.echo(f"skipped: {name}", err=True)
        return
    scene = read_or_exit(lang, path)
    lang = scene.language  # with the extensions its "# ext:" comment names
    try:
        seq = lang.tokenizer(profile).tokenize(scene, origin=xyz)
    except SslangError as e:  # located (FILE:LINE:COL) when it is about a value of the file
        fail(str(e) if getattr(e, "diagnostics", ()) else f"{path}: {e}")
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
    if out is not None:
        import numpy as np

        try:
            with atomic_path(out, overwrite=force) as tmp, open(tmp, "wb") as fh:
                np.savez(fh, tokens=seq.tokens, slots=seq.slots)  # a file object: numpy adds no suffix
        except OutputError as e:
            fail(str(e))
        click.echo(f"{out}: {len(seq.tokens)} tokens", err=True)


def _npz_output(output: str, force: bool, source: str) -> Path:
    """The file ``-o`` names, with ``.npz`` added as numpy would (``-o tok`` writes ``tok.npz``), checked
    before any work: not the input, not an existing file without --force; missing folders are made."""
    out = Path(output)
    if out.suffix.lower() != ".npz":
        out = out.with_name(out.name + ".npz")
    try:
        return check_output(out, force=force, inputs=[source])
    except OutputError as e:
        fail(str(e))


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
    try:
        data = sys.stdin.buffer.read() if path == "-" else read_scene_bytes(path)
    except SslangError as e:  # too large, or not text
        fail(str(e))
    except FileNotFoundError as e:  # a usage error, as for every command's missing input
        fail(f"{path}: {e.strerror or e}", USAGE)
    except OSError as e:  # a folder, unreadable
        fail(f"{path}: {e.strerror or e}")
    try:
        payload = json.loads(data)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        fail(f'{path}: expected JSON with a "tokens" list ({e})')
    tokens = payload.get("tokens") if isinstance(payload, dict) else payload
    if not isinstance(tokens, list) or not all(isinstance(t, int) and not isinstance(t, bool) for t in tokens):
        fail(f'{path}: expected JSON with a "tokens" list of integers')
    meta = payload if isinstance(payload, dict) else {}
    prof = profile or meta.get("profile") or "native"
    if prof not in ("native", "ase"):
        fail(f"{path}: unknown profile {prof!r} (native or ase)")
    orig = _origin(origin)
    if orig is None and meta.get("origin") is not None:
        try:
            orig = checked_origin(meta["origin"])
        except SslangError as e:
            fail(f"{path}: {e}")
    if meta.get("language") not in (None, lang.hash):
        fail(
            f"{path}: tokens were made with another language ({str(meta['language'])[:12]}); "
            f"this one is {lang.hash[:12]} (check --ext)"
        )
    try:
        scene = lang.tokenizer(prof).detokenize(tokens, origin=orig)
    except SslangError as e:
        fail(f"{path}: {e}")
    click.echo(scene.write(), nl=False)
