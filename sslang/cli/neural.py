"""``sslang train`` and ``sslang model info``: training SceneScript models and inspecting checkpoints."""

from __future__ import annotations

import json
import math
from pathlib import Path

import click

from ..errors import SslangError
from ..neural.checkpoint import read_metadata
from ..neural.train import RECIPE_OPTIONS, recipe_from, train
from .inputs import USAGE, fail, language_of

__all__ = ["model_group", "train_command"]

_CLUSTER_HELP = """
\b
Examples:
  sslang synth --out data --scenes 2000 --workers 2
  sslang train --data data --out run --config small --steps 3000
  sslang train --out run --resume                              # after a kill
  sslang train --init base/model.safetensors --ext mycmd.lark --data data-mycmd --out ft

\b
A recipe file (TOML or JSON) holds the same keys as the flags (underscores),
and a [model] table with `preset` and ModelConfig fields; flags win.

\b
On several processes or machines (DistributedDataParallel; gloo on CPU, nccl on CUDA):
  torchrun --standalone --nproc_per_node=2 -m sslang.neural.train --data data --out run
  torchrun --nnodes=4 --nproc_per_node=8 --rdzv-backend=c10d --rdzv-endpoint=HOST:29500 \\
      --rdzv-id=job1 -m sslang.neural.train --config recipe.toml --out run
--batch-size is the global batch; only rank 0 logs, validates and saves.
"""


def _recipe_options(f):
    for flag, name, typ, multiple, help_ in reversed(RECIPE_OPTIONS):
        if typ is bool:
            f = click.option(flag, name, is_flag=True, default=False, help=help_)(f)
        elif multiple:
            f = click.option(flag, name, multiple=True, help=help_ + " (repeatable)")(f)
        else:
            f = click.option(flag, name, type=typ, default=None, help=help_)(f)
    return f


@click.command("train", epilog=_CLUSTER_HELP)
@click.option("--config", "config", metavar="PRESET|FILE", help="A model preset (tiny, small, paper) or a recipe file.")
@click.option(
    "--resume",
    is_flag=True,
    help="Continue the run in --out from its last checkpoint, with its recorded recipe (flags given change it).",
)
@click.option("--force", is_flag=True, help="Start over in a non-empty --out (deletes its run files).")
@click.option("--quiet", "-q", is_flag=True, help="No progress bar.")
@_recipe_options
def train_command(config: str | None, resume: bool, force: bool, quiet: bool, **flags: object) -> None:
    """Train a SceneScript model on ASE-format scene folders.

    RUN/ (--out) receives metrics.jsonl, curves.png, model.safetensors (weights that know their
    language) and state.safetensors (for --resume).
    """
    flags = {k: v for k, v in flags.items() if not (isinstance(v, bool) and not v)}
    if flags.get("ext"):
        language_of(flags["ext"])  # an --ext that names nothing is a usage error (exit 2), as everywhere
    try:
        recipe = recipe_from(config, flags, resume=resume)
    except SslangError as e:
        # A bad value in the recipe file is bad input (1); one on the command line, or a --config
        # that is neither a preset nor a file, is a usage error (2).
        in_file = config is not None and Path(config).is_file() and str(e).startswith(str(config))
        fail(str(e), 1 if in_file else USAGE)
    try:
        result = train(recipe, resume=resume, force=force, progress=not quiet)
    except SslangError as e:
        fail(str(e))
    if not quiet:
        figures = {k: result[k] for k in ("step", "loss", "val_loss", "avg_f1") if k in result}
        click.echo(
            f"{recipe.out}: "
            + ", ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in figures.items()),
            err=True,
        )


@click.group("model")
def model_group() -> None:
    """Inspect trained models."""


def _count(n: int) -> str:
    return f"{n / 1e6:.2f}M" if n >= 1e5 else f"{n / 1e3:.1f}k"


@model_group.command("info")
@click.argument("checkpoint", metavar="CKPT")
@click.option("--json", "as_json", is_flag=True, help="The metadata as JSON (without the declaration text).")
def info_command(checkpoint: str, as_json: bool) -> None:
    """Print a checkpoint's config, parameter counts, language, training data and validation figures."""
    try:
        meta = read_metadata(checkpoint)
    except SslangError as e:
        fail(str(e))
    lang = meta["language"]
    if as_json:
        slim = {k: v for k, v in meta.items() if k not in ("language", "vocabulary")}
        slim["language"] = {"hash": lang["hash"], "extensions": lang["extensions"]}
        slim["commands"] = meta["vocabulary"]["commands"]
        click.echo(json.dumps(slim, indent=1, sort_keys=True))
        return
    p = meta["parameters"]
    cfg = meta["config"]
    lines = [
        f"checkpoint   {checkpoint}",
        f"step         {meta['step']}   (sslang {meta['sslang_version']}, torch {meta['torch_version']})",
        f"parameters   {_count(p['total'])} (encoder {_count(p['encoder'])}, decoder {_count(p['decoder'])}"
        + (f", refiner {_count(p['refiner'])})" if "refiner" in p else ")"),
        "config       " + ", ".join(f"{k}={v}" for k, v in cfg.items()),
        f"profile      {meta['profile']} ({meta['vocab_size']} tokens, {meta['n_slots']} slots)",
        f"language     {lang['hash'][:16]}  extensions: {', '.join(lang['extensions']) or '(none)'}",
        f"commands     {', '.join(meta['vocabulary']['commands'])}",
        "declared in  " + ", ".join(f["name"] for f in lang["fragments"]),
    ]
    data = meta.get("data") or {}
    if data:
        roots = ", ".join(f"{r} ({h[:19]})" for r, h in data.get("roots", {}).items()) or "(no manifests)"
        lines.append(f"data         {data.get('scenes', '?')} scenes: {roots}")
    args = meta.get("train_args") or {}
    if args:
        keys = ("model", "steps", "batch_size", "lr", "warmup", "seed", "augment", "init")
        lines.append("training     " + ", ".join(f"{k}={args[k]}" for k in keys if args.get(k) not in (None, "")))
    new = (meta.get("init") or {}).get("new_commands") or []
    if new:
        weight = args.get("new_weight", 1.0)
        lines.append(f"new commands {', '.join(new)} (not in --init; their tokens weighed {weight:g} in the loss)")
    val = meta.get("validation") or {}
    if val:
        loss = val.get("val_loss", float("nan"))
        f1 = val.get("avg_f1")
        f1_text = f"{f1:.3f}" if isinstance(f1, (int, float)) else "not decoded"
        lines.append(f"validation   step {val.get('step')}: loss {loss:.4f}, average F1 {f1_text}")
        for cls, f in (val.get("f1") or {}).items():
            figures = [f"F1@{k} {f[k]:.3f}" for k in ("5cm", "10cm", "20cm") if k in f]
            lines.append(f"  {cls:<10} " + ", ".join(figures) + (f", average F1 {f['avg']:.3f}" if "avg" in f else ""))
        fields = val.get("val_value_error_by_field") or {}
        for cmd, e in (val.get("val_value_error_by_command") or {}).items():
            lines.append(
                f"  {cmd:<12} teacher-forced values: mean error {e['mean']:.3f}, {e['within_10cm']:.1%} within 10 cm"
            )
            # Each field beside the error of a constant (its median): equal means not learned.
            for name, f in fields.items():
                if name.startswith(cmd + "."):
                    lines.append(
                        f"    {name[len(cmd) + 1 :]:<12} {f['within_10cm']:6.1%} within 10 cm, median error "
                        f"{f['median']:.3f} (writing the median: {f['constant']:.3f})"
                    )
        refined = val.get("val_refine_error") or {}
        if refined:
            # From the true entities drawn off as in training: what the refiner corrects, and the
            # error of not correcting (a point) or of writing the median (a size).
            lines.append("  refiner      median error per output, from points drawn off as in training:")
            for name, f in refined.items():
                if name.endswith(".yaw"):  # a turn, in radians: said in degrees
                    lines.append(
                        f"    {name:<22} {math.degrees(f['median']):.1f}° (unturned: "
                        f"{math.degrees(f['constant']):.1f}°; {f['values']} values)"
                    )
                    continue
                lines.append(
                    f"    {name:<22} {f['median']:.3f} m (uncorrected or the median: {f['constant']:.3f}; "
                    f"{f['values']} values)"
                )
        found = val.get("val_find") or {}
        if found:
            # On anchors along the true walls, drawn as in training (half of them at most positive).
            lines.append("  finder       on anchors along the walls, drawn as in training:")
            for name, f in found.items():
                lines.append(
                    f"    {name:<22} precision {f['precision']:.1%}, recall {f['recall']:.1%} "
                    f"({f['positive']:.0%} positive of {f['anchors']}); centre along {f['along']:.3f} m "
                    f"(the anchor's {f['along_anchor']:.3f}), up {f['up']:.3f} m (the anchor's {f['up_anchor']:.3f})"
                )
    click.echo("\n".join(lines))
