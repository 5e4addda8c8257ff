"""``sslang eval PRED GT``: score predictions against ground truth (a thin layer over sslang.metrics)."""

from __future__ import annotations

import math
from pathlib import Path

import click

from ..errors import SslangError
from ..output import OutputError, check_folder
from .inputs import USAGE, ext_option, fail, language_of, require_paths, trust_pragmas

__all__ = ["eval_command"]

_MAX_WARNINGS = 20


def _finite(ctx: click.Context, param: click.Parameter, values: tuple[float, ...]) -> tuple[float, ...]:
    # FloatRange lets nan and inf through (no comparison with them is true): neither is a distance
    for v in values:
        if not math.isfinite(v):
            raise click.BadParameter(f"{v} is not a finite distance in cm")
    return values


def _prediction_path(pred: str, gt: str) -> str:
    """PRED as the pairing reads it, after refusing a PRED that cannot hold GT's predictions: a file
    against a folder of scenes (exit 2), a folder with no prediction for any GT scene (exit 1).
    Predictions missing for some of GT's scenes count as empty; for all of them, PRED is wrong."""
    from ..metrics.pairing import ASE_NAME, pair_paths

    p, g = Path(pred), Path(gt)
    one_scene = g.is_file() or (g / ASE_NAME).is_file()
    if not one_scene and not p.is_dir():
        fail(f"{pred}: not a folder, but the ground truth {gt} is a folder of scenes (PRED must be one too)", USAGE)
    pairs, _ = pair_paths(p, g)
    if one_scene and p.is_dir() and pairs[0].pred is None and (p / ASE_NAME).is_file():
        return str(p / ASE_NAME)  # one scene folder against one scene (`eval pred/scene_0 gt/scene_0`)
    if pairs and all(pair.pred is None for pair in pairs):
        k = pairs[0].name if one_scene else "<scene>"
        fail(
            f"{pred}: no prediction for any of the {len(pairs)} ground-truth scene(s) of {gt} "
            f"(looked for {p / k / ASE_NAME}, {p / k}.txt, {p / k}.ssl)"
        )
    return pred


@click.command("eval")
@click.argument("pred", metavar="PRED", type=click.Path())
@click.argument("gt", metavar="GT", type=click.Path())
@click.option("--json", "as_json", is_flag=True, help="Print the figures as JSON on stdout (tables otherwise).")
@click.option("--plots", "plots_dir", type=click.Path(file_okay=False), help="Write PNG figures into this folder.")
@click.option("--max-overlays", type=int, default=50, show_default=True, help="Floor-plan overlays drawn with --plots.")
@click.option(
    "--lenient/--strict",
    default=True,
    show_default=True,
    help="Predictions: skip a bad line with a warning (lenient), or score a partly bad prediction as empty "
    "(strict). Ground truth is always read strictly.",
)
@click.option(
    "--objects",
    "unannotated",
    type=click.Choice(["skip", "score"]),
    default="skip",
    show_default=True,
    help="Ground truth without any make_bbox: skip its object scores, or score predicted boxes as false positives.",
)
@click.option(
    "--at",
    "extra_cm",
    type=click.FloatRange(min=0, min_open=True),
    callback=_finite,
    multiple=True,
    metavar="CM",
    help="Also report layout F1 at this distance (cm; repeatable), e.g. --at 20, outside the paper's average F1.",
)
@click.option("--no-per-scene", is_flag=True, help="Leave the per-scene rows out of --json.")
@click.option("--force", is_flag=True, help="Write figures into a --plots folder that is not empty.")
@ext_option
def eval_command(
    pred: str,
    gt: str,
    as_json: bool,
    plots_dir: str | None,
    max_overlays: int,
    lenient: bool,
    unannotated: str,
    extra_cm: tuple[float, ...],
    no_per_scene: bool,
    force: bool,
    exts: tuple[str, ...],
) -> None:
    """Score predicted scenes PRED against ground truth GT (two files, or two folders).

    Layout (walls, doors, windows, and extension classes when present): F1 of
    matched entities at distance thresholds of 1 to 100 cm, average F1, entity
    distance median and p90. Objects: F1 at 3D IoU 0.25 and 0.5, and AP when
    predictions carry confidences (an end-of-line '# conf=0.9' or '# logp=-0.1',
    or a PRED.conf.json sidecar).

    \b
    Every command of the language is scored, or said not to be: extension
    commands by their geometry's oriented box (layout-like ones, on or of walls,
    by entity distance over its corners; the others by 3D IoU), unless their
    module's METRIC says otherwise. Files are read with the extensions their
    "# ext:" comments name; the Python of a path-named extension runs only
    after --ext PATH.

    \b
    Folders: GT/<scene>/ase_scene_language.txt (ASE) or GT/<scene>.txt; the
    prediction of <scene> is PRED/<scene>/ase_scene_language.txt, PRED/<scene>.txt
    or PRED/<scene>.ssl. Missing, empty or unreadable predictions count as empty
    (with a warning), but a PRED folder without any of GT's scenes is an error;
    so is invalid ground truth (exit 1). A PRED or GT that does not exist, or a
    PRED file against a GT folder of scenes, is a usage error (exit 2).

    \b
    Examples:
      sslang eval pred.txt gt/ase_scene_language.txt
      sslang eval preds/ ase_val/ --json > scores.json
      sslang eval preds/ ase_val/ --at 20                # and F1 at 20 cm
      sslang eval preds/ ase_val/ --plots figures/
    """
    from ..metrics.pairing import evaluate_paths
    from ..metrics.report import format_report, to_json

    require_paths(pred, gt)
    pred = _prediction_path(pred, gt)
    if plots_dir is not None and not force and Path(plots_dir).is_dir() and any(Path(plots_dir).iterdir()):
        fail(f"{plots_dir} is not empty; figures there would be overwritten (use --force)")
    if plots_dir is not None:
        try:
            check_folder(plots_dir)  # made (with parents) and writable, before the evaluation runs
        except OutputError as e:
            fail(str(e))
    lang = language_of(exts)
    overlays: list[tuple[str, object, object]] = []

    def keep(pair, pred_scene, gt_scene, result) -> None:
        if plots_dir is not None and len(overlays) < max_overlays:
            overlays.append((pair.name, pred_scene, gt_scene))

    try:
        ev = evaluate_paths(
            pred,
            gt,
            lang,
            lenient=lenient,
            unannotated=unannotated,  # type: ignore[arg-type]
            on_scene=keep,
            trust_pragma=trust_pragmas(),
            extra_cm=extra_cm,
        )
    except (SslangError, FileNotFoundError) as e:
        fail(str(e))
    for w in ev.warnings[:_MAX_WARNINGS]:
        click.echo(f"warning: {w}", err=True)
    if len(ev.warnings) > _MAX_WARNINGS:
        click.echo(f"warning: … and {len(ev.warnings) - _MAX_WARNINGS} more (all of them are in --json)", err=True)
    if plots_dir is not None:
        from ..metrics.plots import OVERLAY_TITLE, overlay_name, plot_f1_curves, plot_overlay

        out = Path(plots_dir)
        try:
            written = plot_f1_curves(ev, out)
            for name, p, g in overlays:
                title = OVERLAY_TITLE.format(name=name)
                written.append(plot_overlay(p, g, out / overlay_name(name), title=title))  # type: ignore[arg-type]
        except OSError as e:
            fail(f"{out}: cannot write the figures: {e.strerror or e}")
        click.echo(f"{len(written)} figure(s) in {out}", err=True)
    click.echo(to_json(ev, per_scene=not no_per_scene) if as_json else format_report(ev), nl=not as_json)
