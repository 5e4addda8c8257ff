"""``sslang eval PRED GT``: score predictions against ground truth (a thin layer over sslang.metrics)."""

from __future__ import annotations

from pathlib import Path

import click

from ..errors import SceneError
from .inputs import ext_option, fail, language_of

__all__ = ["eval_command"]

_MAX_WARNINGS = 20


@click.command("eval")
@click.argument("pred", metavar="PRED", type=click.Path())
@click.argument("gt", metavar="GT", type=click.Path())
@click.option("--json", "as_json", is_flag=True, help="Print the figures as JSON on stdout (tables otherwise).")
@click.option("--plots", "plots_dir", type=click.Path(file_okay=False), help="Write PNG figures into this folder.")
@click.option("--max-overlays", type=int, default=50, show_default=True, help="Floor-plan overlays drawn with --plots.")
@click.option("--lenient", is_flag=True, help="Keep the valid lines of partly bad predictions (else scored as empty).")
@click.option(
    "--objects",
    "unannotated",
    type=click.Choice(["skip", "score"]),
    default="skip",
    show_default=True,
    help="Ground truth without any make_bbox: skip its object scores, or score predicted boxes as false positives.",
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
    Folders: GT/<scene>/ase_scene_language.txt (ASE) or GT/<scene>.txt; the
    prediction of <scene> is PRED/<scene>/ase_scene_language.txt, PRED/<scene>.txt
    or PRED/<scene>.ssl. Missing, empty or invalid predictions count as empty
    (with a warning); invalid ground truth is an error (exit 1).

    \b
    Examples:
      sslang eval pred.txt gt/ase_scene_language.txt
      sslang eval preds/ ase_val/ --json > scores.json
      sslang eval preds/ ase_val/ --plots figures/
    """
    from ..metrics.pairing import evaluate_paths
    from ..metrics.report import format_report, to_json

    if plots_dir is not None and not force and Path(plots_dir).is_dir() and any(Path(plots_dir).iterdir()):
        fail(f"{plots_dir} is not empty; figures there would be overwritten (use --force)")
    lang = language_of(exts)
    overlays: list[tuple[str, object, object]] = []

    def keep(pair, pred_scene, gt_scene, result) -> None:
        if plots_dir is not None and len(overlays) < max_overlays:
            overlays.append((pair.name, pred_scene, gt_scene))

    try:
        ev = evaluate_paths(pred, gt, lang, lenient=lenient, unannotated=unannotated, on_scene=keep)  # type: ignore[arg-type]
    except (SceneError, FileNotFoundError) as e:
        fail(str(e))
    for w in ev.warnings[:_MAX_WARNINGS]:
        click.echo(f"warning: {w}", err=True)
    if len(ev.warnings) > _MAX_WARNINGS:
        click.echo(f"warning: … and {len(ev.warnings) - _MAX_WARNINGS} more (all of them are in --json)", err=True)
    if plots_dir is not None:
        from ..metrics.plots import overlay_name, plot_f1_curves, plot_overlay

        out = Path(plots_dir)
        written = plot_f1_curves(ev, out)
        for name, p, g in overlays:
            written.append(
                plot_overlay(p, g, out / overlay_name(name), title=f"{name}: ground truth (black), prediction (red)")
            )  # type: ignore[arg-type]
        click.echo(f"{len(written)} figure(s) in {out}", err=True)
    click.echo(to_json(ev, per_scene=not no_per_scene) if as_json else format_report(ev), nl=not as_json)
