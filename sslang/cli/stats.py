"""``sslang stats``: the figures of datasets of scene folders, real or synthetic, side by side."""

from __future__ import annotations

import json
from pathlib import Path

import click

from ..errors import SslangError
from ..synth.styles import DEFAULT_STYLE, STYLES
from .inputs import ext_option, fail, language_of, require_paths

__all__ = ["scan_command", "stats_command"]


@click.command("stats")
@click.argument("dirs", nargs=-1, required=True, type=click.Path())
@click.option(
    "--compare",
    "compare",
    multiple=True,
    type=click.Path(),
    help="A second dataset, printed beside (repeatable: the folders given together are that one dataset, as DIR...).",
)
@click.option("--json", "as_json", is_flag=True, help="Print the figures as JSON on stdout.")
@click.option(
    "--plots", "plots", type=click.Path(file_okay=False), help="Write histograms and top-down density maps here."
)
@click.option(
    "--limit",
    type=click.IntRange(min=1),
    help="Read at most this many scenes of each dataset (DIR..., and --compare's).",
)
@click.option("--force", is_flag=True, help="Write figures into a --plots folder that is not empty.")
@ext_option
def stats_command(
    dirs: tuple[str, ...],
    compare: tuple[str, ...],
    as_json: bool,
    plots: str | None,
    limit: int | None,
    force: bool,
    exts: tuple[str, ...],
) -> None:
    """Statistics of scene folders: layout, point cloud and trajectory.

    DIR is a scene folder (ase_scene_language.txt, semidense_points.csv.gz,
    trajectory.csv; any of them) or a folder of scene folders (a dataset).
    With --compare, a second dataset is printed beside the first: use it to
    see whether your training data looks like your test data. Scenes are read
    with --ext, else with the extensions their dataset's manifest.json names,
    and those their "# ext:" comments name.

    \b
    Examples:
      sslang stats data
      sslang stats data --compare ase_scans --plots figures
      sslang stats data --json > stats.json
    """
    from ..synth.stats import dataset_stats, format_table, plot_stats, scene_folders

    require_paths(*dirs, *compare)
    if plots is not None and Path(plots).exists() and any(Path(plots).iterdir()) and not force:
        fail(f"{plots}: not empty (use --force to write figures there)")
    lang = language_of(exts)
    try:
        reader = lang if exts else None  # None: each folder's language, from its manifest
        a = dataset_stats(dirs, limit=limit, language=reader)
        b = dataset_stats(compare, limit=limit, language=reader) if compare else None
        if as_json:
            data = {"data": a.as_dict()}
            if b is not None:
                data["compare"] = b.as_dict()
            click.echo(json.dumps(data, indent=1, allow_nan=True))
        else:
            names = (", ".join(dirs), ", ".join(compare))
            click.echo(format_table(a, b, names))
        if plots is not None:
            sets = [(Path(dirs[0]).name or "data", a)] + ([(Path(compare[0]).name or "compare", b)] if b else [])
            folders = [scene_folders(dirs)[:limit]] + ([scene_folders(compare)[:limit]] if b else [])
            for p in plot_stats(plots, sets, folders, language=reader):  # type: ignore[arg-type]
                click.echo(f"wrote {p}", err=True)
    except SslangError as e:
        fail(str(e))


@click.command("scan")
@click.argument("source", type=click.Path())
@click.option("--out", required=True, type=click.Path(file_okay=False), help="Folder for the scanned scene (new).")
@click.option(
    "--style",
    type=click.Choice(list(STYLES)),  # the registry: a style added there is accepted and listed here
    default=DEFAULT_STYLE,
    show_default=True,
    help="Whose scanner: a style of sslang synth.",
)
@click.option("--seed", default=0, show_default=True, type=click.IntRange(min=0), help="Seed of the simulated noise.")
@click.option("--force", is_flag=True, help="Overwrite the files of a folder that is not empty.")
@ext_option
def scan_command(source: str, out: str, style: str, seed: int, force: bool, exts: tuple[str, ...]) -> None:
    """Scan a scene folder's ground truth along its own trajectory.csv with the simulator.

    SOURCE holds ase_scene_language.txt and trajectory.csv (e.g. a real ASE
    scene); OUT gets them and a simulated semidense_points.csv.gz: the way the
    shipped model is evaluated on real layouts, and a dataset to --compare.

    \b
    Example:
      sslang scan ase/scene_0 --out scans/scene_0 && sslang stats data --compare scans
    """
    from ..synth.scan import scan_folder

    require_paths(source)
    lang = language_of(exts)
    try:
        # no --ext: the extensions the dataset manifest names (and the file's "# ext:" comment)
        scan_folder(source, out, style=style, seed=seed, force=force, language=lang if exts else None)
    except SslangError as e:
        fail(str(e))
    click.echo(f"wrote {out}", err=True)
