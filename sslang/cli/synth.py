"""``sslang synth``: synthetic training data, one ASE-format folder per scene."""

from __future__ import annotations

import click

from ..errors import SslangError
from .inputs import ext_option, fail, language_of

__all__ = ["synth_command"]


def _shard(value: str | None) -> tuple[int, int]:
    if value is None:
        return (0, 1)
    try:
        k, n = (int(x) for x in value.split("/"))
    except ValueError:
        raise click.BadParameter("expected K/N, e.g. --shard 0/4 (K counts from 0)") from None
    if not (n >= 1 and 0 <= k < n):
        raise click.BadParameter(f"K must be in 0..N-1 (got {value})")
    return (k, n)


@click.command("synth")
@click.option("--out", required=True, type=click.Path(file_okay=False), help="Dataset folder (created).")
@click.option("--scenes", required=True, type=click.IntRange(min=0), help="Scenes in the dataset (0..N-1).")
@click.option("--seed", default=0, show_default=True, type=click.IntRange(min=0), help="Dataset seed.")
@click.option("--workers", default=1, show_default=True, type=click.IntRange(min=1), help="Worker processes.")
@click.option("--shard", metavar="K/N", help="Make only scenes with index % N == K (split a run across machines).")
@click.option("--no-points", is_flag=True, help="Scene programs and trajectories only, no point clouds.")
@click.option("--quiet", "-q", is_flag=True, help="No progress bar.")
@click.option(
    "--style",
    type=click.Choice(["ase", "ase-v1", "ase-v2", "room", "apartment"]),
    default="ase",
    show_default=True,
    help=(
        "ase: calibrated on real ASE scenes; ase-v1: ase before openings were placed against wall ends "
        "(stages 12-19's data); ase-v2: ase before high window sills (stage 20's data); "
        "room: ase with one room per scene (a first training stage); "
        "apartment: grids of small rooms (README, Synthetic training data)."
    ),
)
@click.option(
    "--objects",
    type=click.Choice(["none", "boxes"]),
    help="make_bbox lines in the target: none (as ASE layouts) or boxes. Default: the style's (ase none).",
)
@ext_option
def synth_command(
    out: str,
    scenes: int,
    seed: int,
    workers: int,
    shard: str | None,
    no_points: bool,
    quiet: bool,
    style: str,
    objects: str | None,
    exts: tuple[str, ...],
) -> None:
    """Generate random scenes with simulated semi-dense point clouds, as ASE scene folders.

    Each scene folder holds ase_scene_language.txt, semidense_points.csv.gz and
    trajectory.csv; manifest.json records the seed, the language and totals.
    Scene K depends only on (seed, K, language, style): runs resume where they
    stopped, and workers and shards never change a byte.

    \b
    Examples:
      sslang synth --out data --scenes 1000 --seed 0 --workers 2
      sslang synth --out data --scenes 100000 --shard 3/16     # one of 16 array jobs
      sslang synth --out data-ext --scenes 100 --ext prim --ext door_state
      sslang synth --out data-stairs --scenes 100 --ext examples/stairs/stairs.lark

    Extensions named by path are recorded by their absolute path in manifest.json and in
    each scene's "# ext:" comment; editing one (its .lark or the Python beside it) changes
    the language hash, and a resume then refuses to mix old and new scenes.
    """
    from ..synth.dataset import synthesize

    lang = language_of(exts)
    try:
        summary = synthesize(
            out,
            scenes,
            seed,
            lang.selection,
            workers=workers,
            shard=_shard(shard),
            points=not no_points,
            progress=not quiet,
            style=style,
            objects=objects,
        )
    except SslangError as e:
        fail(str(e))
    if not quiet:
        click.echo(f"{out}: {summary}", err=True)
