"""Training: AdamW, warm-up + cosine decay, clipping, periodic validation, atomic checkpoints, resume,
and DistributedDataParallel under torchrun.

A run is described by a :class:`Recipe`: a TOML or JSON file (``sslang train --config recipe.toml``)
and/or flags (flags win). ``RUN/`` (``--out``) receives:

- ``metrics.jsonl``: one JSON object per log line (step, the objective ``loss``, its cross-entropy
  ``ce``, lr, tokens/s) and per validation (cross-entropy, the teacher-forced value error overall and per command,
  wall/door/window F1 at 5/10/20 cm, average F1);
- ``curves.png``: the cross-entropy, value-error and F1 curves;
- ``model.safetensors``: the latest weights with their language (see :mod:`.checkpoint`);
- ``state.safetensors``: the same plus the optimizer state and the data position, for ``--resume``.

A run killed and resumed on CPU in one process gives the same weights as one never interrupted,
bit for bit: data order and augmentation are functions of (seed, epoch, index), the schedule is a
function of the step, and the optimizer state is saved exactly.

Distributed: ``torchrun --nproc_per_node=N -m sslang.neural.train --data ... --out RUN`` (gloo on
CPU, nccl on CUDA). Every rank takes its share of each global batch; the loss is normalised by the
global token count, so N processes match one process with the same global batch. Only rank 0 logs,
validates and saves.

>>> r = recipe_from(overrides={"data": ["d"], "out": "run", "steps": 10})
>>> r.steps, r.model, lr_at(r, 0) < lr_at(r, 5)
(10, 'small', True)
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import math
import os
import re
import shutil
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from sslang.errors import SslangError
from sslang.language import Language, load_language
from sslang.tokenizer import PART, STOP, Tokenizer
from sslang.values import Real

from .checkpoint import load_checkpoint, read_metadata, save_checkpoint
from .data import ORDERS, Augmentation, Batch, SceneDataset, bucket_batches, collate, find_scene_folders
from .decoder import value_table
from .find import find_errors, finish_scenes
from .model import PRESETS, SceneScriptModel, build_model, config_from_dict, next_token_targets, voxel_positions
from .refine import RefineExamples, answers, refinables, refine_errors

__all__ = ["RECIPE_OPTIONS", "Recipe", "lr_at", "main", "recipe_from", "train"]

STATE_FILE = "state.safetensors"
MODEL_FILE = "model.safetensors"
METRICS_FILE = "metrics.jsonl"
CURVES_FILE = "curves.png"
RUN_FILES = (STATE_FILE, MODEL_FILE, METRICS_FILE, CURVES_FILE, "tensorboard")


@dataclass
class Recipe:
    """Everything a training run depends on (the file form of ``sslang train``'s flags)."""

    data: list[str] = field(default_factory=list, metadata={"help": "Training data: dataset or scene folders."})
    out: str = field(default="", metadata={"help": "Run folder (RUN/)."})
    val: list[str] = field(
        default_factory=list, metadata={"help": "Held-out folders (default: hold out val_fraction of --data)."}
    )
    ext: list[str] = field(default_factory=list, metadata={"help": "Extensions of the language."})
    profile: str = field(default="native", metadata={"help": "Tokenizer profile: native or ase."})
    model: str = field(default="small", metadata={"help": f"Model preset ({', '.join(PRESETS)})."})
    model_overrides: dict[str, Any] = field(default_factory=dict, metadata={"help": "ModelConfig fields to change."})
    init: str = field(
        default="",
        metadata={
            "help": "Start from this checkpoint (fine-tune; remapped by meaning). Its model config is kept: a "
            "recipe's [model] may only switch on value_features, position_moments, finder or view, add a "
            "refiner (refiner), add decoder layers (n_layers) or change dropout."
        },
    )
    steps: int = field(default=3000, metadata={"help": "Optimizer steps."})
    stop_at: int = field(
        default=0,
        metadata={"help": "End the run at this step, checkpointed, on the schedule of --steps (0: at --steps)."},
    )
    batch_size: int = field(default=8, metadata={"help": "Global batch size (scenes)."})
    lr: float = field(default=2e-3, metadata={"help": "Peak learning rate."})
    min_lr_ratio: float = field(default=0.05, metadata={"help": "Final LR as a fraction of the peak."})
    warmup: int = field(default=100, metadata={"help": "Warm-up steps."})
    weight_decay: float = field(default=0.01, metadata={"help": "AdamW weight decay."})
    clip: float = field(default=1.0, metadata={"help": "Gradient norm clip (0: off)."})
    distance_loss: float = field(
        default=0.0,
        metadata={
            "help": "Weight of the expected distance E_p|v - v*| (in the field's unit, e.g. m) added to the "
            "cross-entropy of real-valued tokens: an ordinal signal toward the right value (0: off)."
        },
    )
    refine_weight: float = field(
        default=1.0,
        metadata={
            "help": "Weight of the refiner's loss (smooth L1 of its corrections and sizes, m) beside the "
            "cross-entropy, when the model has a refiner ([model] refiner > 0)."
        },
    )
    new_weight: float = field(
        default=10.0,
        metadata={
            "help": "Weight of the cross-entropy (and distance) of the entities of a command the --init "
            "checkpoint was not trained with: their PART, command and value tokens. A new command has a few "
            "tokens among a scene's hundreds, and its PART competes with the STOP the model knows well: at "
            "1 (as any token) a 300-step fine-tune never wrote make_stairs."
        },
    )
    refiner_only: bool = field(
        default=False,
        metadata={
            "help": "Train the refiner alone: the encoder and decoder stay as they are (frozen, the decoder "
            "not run), so a shipped model gains a refiner in minutes."
        },
    )
    seed: int = field(default=0, metadata={"help": "Seed (initialisation, data order, augmentation)."})
    precision: str = field(
        default="fp32",
        metadata={
            "help": "Arithmetic of the training forward pass: fp32, or bf16 (autocast: matrix products in "
            "bfloat16, weights, gradients and optimizer state in float32)."
        },
    )
    order: str = field(
        default="canonical",
        metadata={"help": "Entity order of the targets: canonical (the release's: by their points) or file."},
    )
    augment: str = field(default="auto", metadata={"help": "Yaw augmentation: auto, any, quarter, none."})
    translate: float = field(default=0.5, metadata={"help": "Augmentation: max xy shift (m)."})
    max_tokens: int = field(default=0, metadata={"help": "Leave out scenes longer than this (0: the profile's cap)."})
    min_seen: float = field(
        default=0.0,
        metadata={
            "help": "Leave out training scenes whose scan puts points on less than this share of their walls, "
            "doors and windows (sslang.synth.coverage; 1.0: all of them; 0: keep every scene)."
        },
    )
    workers: int = field(
        default=1,
        metadata={
            "help": "Processes that prepare scenes not yet in the cache (voxels, tokens, coverage) before "
            "training starts; the results, and the run, do not depend on it. They are forked: where the "
            "system cannot fork (Windows), the scenes are prepared in this one process."
        },
    )
    val_fraction: float = field(default=0.05, metadata={"help": "Held-out fraction when no --val."})
    val_every: int = field(default=250, metadata={"help": "Validate every N steps (and at the end)."})
    val_scenes: int = field(default=16, metadata={"help": "Scenes decoded and scored at each validation."})
    ckpt_every: int = field(default=100, metadata={"help": "Checkpoint every N steps (and at the end)."})
    log_every: int = field(default=10, metadata={"help": "Write a metrics line every N steps."})
    tensorboard: bool = field(default=False, metadata={"help": "Also write TensorBoard event files."})
    cache_dir: str = field(
        default="", metadata={"help": "Voxel/token cache (default $SSLANG_CACHE or ~/.cache/sslang)."}
    )

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


#: ``Recipe.precision``: float32 throughout, or bfloat16 autocast in the forward pass
PRECISIONS = ("fp32", "bf16")

#: (flag, recipe field, python type, repeatable): the flags of ``sslang train`` and of
#: ``python -m sslang.neural.train``, generated from :class:`Recipe`.
RECIPE_OPTIONS: list[tuple[str, str, type, bool, str]] = [
    (
        "--" + f.name.replace("_", "-"),
        f.name,
        {"int": int, "float": float, "str": str, "bool": bool}.get(str(f.type), str),
        str(f.type).startswith("list"),
        f.metadata.get("help", ""),
    )
    for f in dataclasses.fields(Recipe)
    if f.name != "model_overrides"
]


def recipe_from(
    path: str | Path | None = None, overrides: Mapping[str, Any] | None = None, *, resume: bool = False
) -> Recipe:
    """A Recipe from a TOML/JSON file (or a preset name given as ``path``) and flag overrides.

    ``resume``: the recipe recorded in the run folder (``out``'s state checkpoint) is the base, and
    only what the file or the flags set changes it, so ``--resume`` continues the run that was
    started, preset and schedule included.

    Unknown keys, values of the wrong type and values out of range are an SslangError naming the
    key, located (``FILE:LINE:COL: error: ...``) when the file set it. A ``[model]`` table in the file
    (or a dict ``model``) sets ModelConfig fields on top of its ``preset`` key.

    >>> import tempfile, pathlib
    >>> f = pathlib.Path(tempfile.mkdtemp()) / "r.toml"
    >>> _ = f.write_text('steps = 500\\nlr = "fast"\\n')
    >>> try:
    ...     recipe_from(f)
    ... except SslangError as e:
    ...     print(str(e).replace(str(f), "r.toml"))
    r.toml:2:1: error: lr must be a number, got 'fast' (a string)
    >>> recipe_from(f, {"lr": 1e-3}).steps
    500
    """
    data: dict[str, Any] = {}
    src = _RecipeSource(None, "")
    if path:
        p = Path(path)
        if str(path) in PRESETS and not p.exists():
            data["model"] = str(path)
        elif not p.is_file():
            raise SslangError(f"--config {path}: neither a model preset ({', '.join(PRESETS)}) nor a recipe file")
        else:
            text = p.read_text(encoding="utf-8")
            src = _RecipeSource(p, text)
            try:
                if p.suffix == ".json":
                    data = json.loads(text)
                else:
                    import tomllib

                    data = tomllib.loads(text)
            except ValueError as e:
                # tomllib says "(at line L, column C)", json "line L column C": both become FILE:L:C.
                m = re.search(r"line (\d+),? column (\d+)", str(e))
                where = f"{p}:{m.group(1)}:{m.group(2)}: " if m else f"{p}: "
                why = re.sub(r"\s*\(at line \d+, column \d+\)|: line \d+ column \d+ \(char \d+\)", "", str(e))
                raise SslangError(f"{where}error: not a valid recipe ({why})") from None
            if not isinstance(data, dict):
                raise SslangError(f"{p}: error: a recipe is a table of keys, got {type(data).__name__}")
            if isinstance(data.get("model"), dict):
                m = dict(data["model"])
                data["model"] = m.pop("preset", "small")
                data["model_overrides"] = {**m, **data.get("model_overrides", {})}
    for k, v in (overrides or {}).items():
        if v is None or v == () or v == []:
            continue
        data[k] = list(v) if isinstance(v, tuple) else v
        src.flags.add(k)
    kinds = {f.name: str(f.type) for f in dataclasses.fields(Recipe)}
    if resume and data.get("out"):
        state = Path(data["out"]) / STATE_FILE
        if state.is_file():
            recorded = read_metadata(state).get("train_args") or {}
            # --stop-at is this invocation's: a resume without it finishes the schedule.
            data = {**{k: v for k, v in recorded.items() if k in kinds and k != "stop_at"}, **data}
    unknown = sorted(set(data) - set(kinds))
    if unknown:
        raise SslangError(
            f"{src.where(unknown[0])}error: unknown recipe key{'s' if len(unknown) > 1 else ''} "
            f"{', '.join(unknown)} (known: {', '.join(sorted(kinds))})"
        )
    for k, v in data.items():
        data[k] = _typed(k, v, kinds[k], src)
    r = Recipe(**data)

    def check(ok: bool, key: str, message: str) -> None:
        if not ok:
            raise SslangError(f"{src.where(key)}error: {message}")

    check(r.model in PRESETS, "model", f"unknown model preset '{r.model}' (presets: {', '.join(PRESETS)})")
    try:
        config_from_dict({**PRESETS[r.model].as_dict(), **r.model_overrides})
    except (ValueError, TypeError) as e:
        # At the [model] key the message names (its first word, or an unknown key), else the table.
        words = re.findall(r"\w+", str(e))
        named = [k for k in r.model_overrides if k in words]
        raise SslangError(f"{src.where(named[0] if named else 'model')}error: model config: {e}") from None
    check(r.order in ORDERS, "order", f"order must be one of {', '.join(ORDERS)} (got {r.order!r})")
    check(r.precision in PRECISIONS, "precision", f"precision must be {' or '.join(PRECISIONS)} (got {r.precision!r})")
    check(
        r.augment in ("auto", "any", "quarter", "none"),
        "augment",
        f"augment must be auto, any, quarter or none (got {r.augment!r})",
    )
    for name in ("steps", "batch_size"):
        check(getattr(r, name) >= 1, name, f"{name} must be >= 1")
    check(0 <= r.stop_at <= r.steps, "stop_at", f"stop_at must be between 0 and steps ({r.steps}); got {r.stop_at}")
    for name in (
        "lr",
        "min_lr_ratio",
        "weight_decay",
        "clip",
        "distance_loss",
        "refine_weight",
        "new_weight",
        "translate",
        "val_fraction",
    ):
        v = getattr(r, name)
        check(v >= 0 and math.isfinite(v), name, f"{name} must be a finite number >= 0 (got {v})")
    check(r.val_fraction < 1, "val_fraction", f"val_fraction must be below 1 (got {r.val_fraction})")
    check(0 <= r.min_seen <= 1, "min_seen", f"min_seen must be between 0 and 1 (got {r.min_seen})")
    check(r.workers >= 1, "workers", f"workers must be at least 1 (got {r.workers})")
    for name in ("warmup", "max_tokens", "val_scenes"):
        check(getattr(r, name) >= 0, name, f"{name} must be >= 0 (got {getattr(r, name)})")
    for name in ("val_every", "ckpt_every", "log_every"):
        check(getattr(r, name) >= 1, name, f"{name} must be >= 1 (got {getattr(r, name)})")
    if r.init and r.model_overrides and Path(r.init).is_file():
        try:
            old = config_from_dict(read_metadata(r.init)["config"]).as_dict()
        except (SslangError, KeyError, ValueError, TypeError):
            old = None  # refused with its own message when the checkpoint loads
        if old is not None:
            refused = _refused_override(r.init, old, r.model_overrides)
            check(refused is None, "model_overrides", refused or "")
    return r


@dataclass
class _RecipeSource:
    """Where a recipe's keys came from: a file's text (for locations) and the flags that overrode it."""

    path: Path | None
    text: str
    flags: set[str] = field(default_factory=set)

    def where(self, key: str) -> str:
        """``FILE:LINE:COL: `` of ``key`` in the file, ``FILE: `` if not found, ``""`` for a flag or no file."""
        if self.path is None or key in self.flags:
            return ""
        names = {"model": ("preset", "model"), "model_overrides": ("model",)}.get(key, (key,))
        toml = self.path.suffix != ".json"
        patterns = [rf'^[ \t]*"?{re.escape(n)}"?[ \t]*=' if toml else rf'"{re.escape(n)}"\s*:' for n in names]
        if toml and key.startswith("model"):
            patterns.append(r"^[ \t]*\[model\]")
        for pattern in patterns:
            m = re.search(pattern, self.text, re.MULTILINE)
            if m is not None:
                line = self.text.count("\n", 0, m.start()) + 1
                col = m.start() - (self.text.rfind("\n", 0, m.start()) + 1) + 1
                col += len(m.group(0)) - len(m.group(0).lstrip(" \t"))
                return f"{self.path}:{line}:{col}: "
        return f"{self.path}: "


def _typed(key: str, value: Any, kind: str, src: _RecipeSource) -> Any:
    """``value`` as the Recipe field ``key`` of type ``kind`` wants it, or a located SslangError."""
    what = {"int": "an integer", "float": "a number", "str": "a string", "bool": "true or false"}
    if kind == "float" and isinstance(value, int | float) and not isinstance(value, bool):
        return float(value)
    if kind == "int" and isinstance(value, int) and not isinstance(value, bool):
        return value
    if (kind == "str" and isinstance(value, str)) or (kind == "bool" and isinstance(value, bool)):
        return value
    if kind.startswith("list"):
        if isinstance(value, str):
            return [value]
        if isinstance(value, list | tuple) and all(isinstance(x, str) for x in value):
            return list(value)
        expected = "a list of strings"
    elif kind.startswith("dict"):
        if isinstance(value, dict):
            return value
        expected = "a table"
    else:
        expected = what.get(kind, kind)
    got = {bool: "true or false", int: "an integer", float: "a number", str: "a string", list: "a list"}.get(
        type(value), type(value).__name__
    )
    raise SslangError(f"{src.where(key)}error: {key} must be {expected}, got {value!r} ({got})")


def lr_at(r: Recipe, step: int) -> float:
    """The learning rate of optimizer step ``step`` (0-based): linear warm-up, then cosine to the floor."""
    if step < r.warmup:
        return r.lr * (step + 1) / r.warmup
    span = max(1, r.steps - r.warmup)
    t = min(1.0, (step - r.warmup) / span)
    floor = r.lr * r.min_lr_ratio
    return floor + (r.lr - floor) * 0.5 * (1 + math.cos(math.pi * t))


# -- distributed ---------------------------------------------------------------------------


@dataclass
class _Dist:
    rank: int = 0
    world: int = 1
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))

    @property
    def main(self) -> bool:
        return self.rank == 0


def _init_dist() -> _Dist:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return _Dist(device=torch.device("cuda") if torch.cuda.is_available() else torch.device("cpu"))
    import torch.distributed as dist

    cuda = torch.cuda.is_available()
    if not dist.is_initialized():
        dist.init_process_group("nccl" if cuda else "gloo")
    rank = dist.get_rank()
    device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0"))) if cuda else torch.device("cpu")
    if cuda:
        torch.cuda.set_device(device)
    return _Dist(rank, dist.get_world_size(), device)


def _all_sum(x: torch.Tensor, d: _Dist) -> torch.Tensor:
    if d.world > 1:
        import torch.distributed as dist

        dist.all_reduce(x)
    return x


# -- the run folder ----------------------------------------------------------------------


def _check_run(out: Path, resume: bool, force: bool) -> None:
    """Refuse a run folder that may not be written (nothing is changed yet)."""
    if not out.exists():
        return
    if not out.is_dir():
        raise SslangError(f"{out}: exists and is not a folder")
    if resume:
        if not (out / STATE_FILE).is_file():
            raise SslangError(f"{out}: nothing to resume (no {STATE_FILE})")
        return
    if any(out.iterdir()) and not force:
        raise SslangError(f"{out}: not empty; use --resume to continue its run, or --force to start over")


def _start_run(out: Path, resume: bool, force: bool) -> None:
    """Make the run folder, or with ``force`` clear the last run's files from it: only once the
    recipe, the data and the model are known to be good, so that a refused run deletes nothing."""
    out.mkdir(parents=True, exist_ok=True)
    if force and not resume:
        for name in RUN_FILES:
            p = out / name
            if p.is_dir():
                shutil.rmtree(p)
            elif p.exists():
                p.unlink()


def _data_hashes(roots: Sequence[str], folders: Sequence[Path]) -> dict[str, Any]:
    out: dict[str, Any] = {"roots": {}}
    for r in roots:
        m = Path(r) / "manifest.json"
        if m.is_file():
            out["roots"][str(r)] = "sha256:" + hashlib.sha256(m.read_bytes()).hexdigest()
    names = "\n".join(sorted(str(f) for f in folders))
    out["scenes"] = len(folders)
    out["scene_list_sha256"] = hashlib.sha256(names.encode()).hexdigest()
    return out


def _split_val(folders: list[Path], fraction: float) -> tuple[list[Path], list[Path]]:
    """Hold out scenes by a hash of their name (stable when the dataset grows)."""
    if fraction <= 0 or len(folders) < 2:
        return folders, []

    def h(p: Path) -> float:
        return int(hashlib.sha256(p.name.encode()).hexdigest()[:8], 16) / 2**32

    val = [f for f in folders if h(f) < fraction]
    if not val:
        val = [min(folders, key=h)]
    train = [f for f in folders if f not in set(val)]
    return train, val


# -- optimizer state <-> tensors (safetensors: no pickle) ------------------------------------


def _optimizer_tensors(opt: torch.optim.Optimizer, params: list[torch.nn.Parameter]) -> dict[str, torch.Tensor]:
    out = {}
    for i, p in enumerate(params):
        st = opt.state.get(p)
        if not st:
            continue
        for k, v in st.items():
            out[f"optim.{i}.{k}"] = v if torch.is_tensor(v) else torch.tensor(v)
    return out


def _load_optimizer(opt: torch.optim.Optimizer, params: list[torch.nn.Parameter], tensors: Mapping[str, torch.Tensor]):
    for key, v in tensors.items():
        if not key.startswith("optim."):
            continue
        _, i, name = key.split(".", 2)
        opt.state[params[int(i)]][name] = v.clone()


# -- validation ------------------------------------------------------------------------------

F1_THRESHOLDS_CM = (5, 10, 20)


@torch.no_grad()
def validate(
    model: SceneScriptModel, dataset: SceneDataset, recipe: Recipe, device: torch.device, language: Language
) -> dict[str, Any]:
    """Validation loss over ``dataset``, and constrained greedy decoding of its first ``val_scenes``
    scenes scored with :mod:`sslang.metrics` (F1 at 5/10/20 cm per layout class, average F1)."""
    from sslang.automaton import build_automaton
    from sslang.metrics import evaluate, evaluate_scene

    model.eval()
    tok = dataset.tokenizer
    real = RealSlots(tok, device)
    total, count = 0.0, 0
    errors, error_slots, error_values = [], [], []
    refined: list[tuple[torch.Tensor, RefineExamples]] = []
    found: list[tuple[torch.Tensor, RefineExamples]] = []
    bs = max(1, recipe.batch_size)
    for a in range(0, len(dataset), bs):
        b = collate([dataset[i] for i in range(a, min(len(dataset), a + bs))], tok.pad, tok.pad_slot).to(device)
        logits, target, slots, valid, r, f = _next_tokens(model, b)
        if r is not None:
            refined.append((answers(model.refiner, r, b.refine).cpu(), b.refine.to("cpu")))
        if f is not None:
            found.append((f.cpu(), b.find.to("cpu")))
        total += float(torch.nn.functional.cross_entropy(logits[valid].float(), target[valid], reduction="sum"))
        count += int(valid.sum())
        sel = valid & real.select(slots)
        if sel.any():
            errors.append(real.argmax_error(logits[sel], target[sel], slots[sel]).cpu())
            error_slots.append(slots[sel].cpu())
            error_values.append(real.value(target[sel], slots[sel]).cpu())
    out: dict[str, Any] = {"val_loss": total / max(count, 1)}
    if errors:
        # Teacher-forced: how far the most likely value is from the true one, given the true prefix.
        # It moves long before F1 does, since F1 needs every coordinate of an entity right.
        e = torch.cat(errors)
        out["val_value_error"] = {
            "median": float(e.median()),
            "mean": float(e.mean()),
            "within_10cm": float((e <= 0.1).float().mean()),
        }
        # Per command too: a class that lags (openings behind walls) shows here before in its F1.
        cmd = real.command.cpu()[torch.cat(error_slots)]
        out["val_value_error_by_command"] = {
            name: {
                "mean": float(e[cmd == c].mean()),
                "within_10cm": float((e[cmd == c] <= 0.1).float().mean()),
                "values": int((cmd == c).sum()),
            }
            for c, name in enumerate(real.commands)
            if (cmd == c).any()
        }
        # And per field, beside the error of always writing the field's median: a field whose
        # error sits at that constant's has not been learned (an opening's width, say).
        out["val_value_error_by_field"] = _errors_by_field(e, torch.cat(error_slots), torch.cat(error_values), real)
    if refined:
        out["val_refine_error"] = refine_errors(
            torch.cat([r for r, _ in refined]), RefineExamples.concat([x for _, x in refined]), refinables(language)
        )
    if found:
        out["val_find"] = find_errors(
            torch.cat([r for r, _ in found]), RefineExamples.concat([x for _, x in found]), refinables(language)
        )
    k = min(recipe.val_scenes, len(dataset))
    if k:
        auto = build_automaton(language, dataset.profile)
        results = []
        cap = int(min(model.config.max_length, auto.max_length, 1.5 * dataset.lengths()[:k].max() + 32))
        for a in range(0, k, bs):
            items = [dataset[i] for i in range(a, min(k, a + bs))]
            b = collate(items, tok.pad, tok.pad_slot).to(device)
            encoded = model.encode(b.voxels, centres=model.refiner is not None)
            dec = model.generate(b.voxels, auto, max_length=cap, origins=b.origins, encoded=encoded[:2])
            scenes = dec.scenes
            if model.refiner is not None:
                scenes, _ = finish_scenes(
                    model.refiner,
                    scenes,
                    dec.entity_logprobs,
                    language,
                    *encoded,
                    b.origins,
                    voxels=voxel_positions(b.voxels),
                )
            for it, pred in zip(items, scenes, strict=True):
                gt = tok.detokenize(it["tokens"].numpy(), it["origin"])
                results.append(evaluate_scene(pred, gt, it["name"], pred_confidences=[None] * len(pred)))
        summary = evaluate(results).summary()["layout"]
        f1: dict[str, dict[str, float]] = {}
        for cls in ("wall", "door", "window"):
            c = summary["classes"].get(cls)
            if c is None:
                continue
            per_scene = [r.layout[cls] for r in results if cls in r.layout]
            f1[cls] = {f"{t}cm": float(np.mean([m.f1(t / 100) for m in per_scene])) for t in F1_THRESHOLDS_CM}
            f1[cls]["avg"] = c["avg_f1"]
        out["f1"] = f1
        means = [v["avg"] for v in f1.values()]
        out["avg_f1"] = float(np.mean(means)) if means else None
        out["decoded"] = k
    model.train()
    return out


def plot_curves(run: Path) -> Path | None:
    """``RUN/curves.png`` from ``metrics.jsonl``: training and validation cross-entropy, the
    teacher-forced value error, and F1 at 10 cm; with a refiner, a fourth panel of its loss and of
    its validation error per size, beside that of writing the size's median."""
    rows = _read_metrics(run / METRICS_FILE)
    if not rows:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    refined = [r for r in rows if "val_refine_error" in r or "refine_loss" in r]
    fig, axes = plt.subplots(1, 4 if refined else 3, figsize=(19 if refined else 14, 4))
    ax1, ax2, ax3 = axes[:3]
    # Cross-entropy on both sides ("ce"; runs before it was logged have only the objective).
    tr = [(r["step"], r.get("ce", r["loss"])) for r in rows if "loss" in r and "refine_loss" not in r]
    va = [(r["step"], r["val_loss"]) for r in rows if "val_loss" in r]
    if tr:
        ax1.plot(*zip(*tr, strict=True), label="train")
    if va:
        ax1.plot(*zip(*va, strict=True), "o-", label="validation")
    ax1.set_yscale("log")
    ax1.set_xlabel("step")
    ax1.set_ylabel("cross-entropy")
    if ax1.get_lines():  # training the refiner alone reads no token: no cross-entropy to draw
        ax1.legend()
    err = [(r["step"], r["val_value_error"]) for r in rows if "val_value_error" in r]
    if err:
        steps = [s for s, _ in err]
        ax2.plot(steps, [e["mean"] for _, e in err], "o-", label="mean")
        ax2.plot(steps, [e["median"] for _, e in err], "o-", label="median")
        by = [(r["step"], r["val_value_error_by_command"]) for r in rows if "val_value_error_by_command" in r]
        for cmd in sorted({c for _, b in by for c in b}):
            pts = [(s, b[cmd]["mean"]) for s, b in by if cmd in b]
            ax2.plot(*zip(*pts, strict=True), "--", label=f"mean, {cmd}")
        ax2.set_yscale("symlog", linthresh=0.01)  # a median of exactly 0 (the right bin) stays on the plot
        ax2.set_ylim(bottom=0)
        ax2.legend()
    ax2.set_xlabel("step")
    ax2.set_ylabel("teacher-forced value error (m)")
    for cls in ("wall", "door", "window"):
        pts = [(r["step"], r["f1"][cls]["10cm"]) for r in rows if cls in (r.get("f1") or {})]
        if pts:
            ax3.plot(*zip(*pts, strict=True), "o-", label=f"{cls} F1@10cm")
    avg = [(r["step"], r["avg_f1"]) for r in rows if r.get("avg_f1") is not None]
    if avg:
        ax3.plot(*zip(*avg, strict=True), "k--", label="average F1")
    ax3.set_ylim(0, 1)
    ax3.set_xlabel("step")
    if ax3.get_lines():
        ax3.legend()
    if refined:
        ax4 = axes[3]
        pts = [(r["step"], r["refine_loss"]) for r in rows if "refine_loss" in r]
        if pts:
            ax4.plot(*zip(*pts, strict=True), color="0.6", label="training loss")
        val = [(r["step"], r["val_refine_error"]) for r in rows if "val_refine_error" in r]
        sizes = sorted({k for _, v in val for k in v if not k.endswith((".along", ".across", ".up"))})
        for k in sizes:
            line = ax4.plot(*zip(*[(s, v[k]["median"]) for s, v in val if k in v], strict=True), "o-", label=k)[0]
            ax4.axhline(val[-1][1][k]["constant"], ls=":", color=line.get_color())
        ax4.set_yscale("log")
        ax4.set_xlabel("step")
        ax4.set_ylabel("refiner: median error (m; a yaw's rad); dotted: the median's")
        if ax4.get_lines():
            ax4.legend(fontsize=7)
    fig.tight_layout()
    path = run / CURVES_FILE
    tmp = run / f".{CURVES_FILE}.tmp{os.getpid()}.png"
    fig.savefig(tmp, dpi=80)
    plt.close(fig)
    os.replace(tmp, path)
    return path


def _read_metrics(path: Path) -> list[dict[str, Any]]:
    if not path.is_file():
        return []
    rows = []
    for line in path.read_text(encoding="utf-8").splitlines():
        if line.strip():
            try:
                rows.append(json.loads(line))
            except ValueError:
                continue
    return rows


def _truncate_metrics(path: Path, step: int) -> None:
    rows = [r for r in _read_metrics(path) if int(r.get("step", 0)) <= step]
    from sslang.ase import write_atomic

    write_atomic(path, "".join(json.dumps(r, sort_keys=True) + "\n" for r in rows).encode())


# -- the loop ----------------------------------------------------------------------------------


#: Model config keys a fine-tune (``--init``) may change: per key, which new values it may take
#: (``allowed(old, new)``) and how the refusal says so. They add no weights, or add a branch or layers
#: that start at zero (``DecoderLayer.start_as_identity``), so the checkpoint's model is unchanged at
#: step 0.
_GROWABLE: dict[str, tuple[Any, str]] = {
    "value_features": (lambda old, new: new is True, "switch on value_features"),
    "position_moments": (lambda old, new: new is True, "switch on position_moments"),
    "n_layers": (
        lambda old, new: isinstance(new, int) and not isinstance(new, bool) and new > old,
        "add decoder layers (a larger n_layers)",
    ),
    "refiner": (
        lambda old, new: old == 0 and isinstance(new, int) and not isinstance(new, bool) and new > 0,
        "add a refiner (refiner > 0 where it was 0)",
    ),
    "refiner_neighbours": (lambda old, new: True, "change refiner_neighbours"),
    "finder": (lambda old, new: new is True, "switch on finder"),
    "view": (lambda old, new: new is True, "switch on view"),
    "dropout": (lambda old, new: True, "change dropout"),
}
_GROWABLE_TEXT = "it may " + " or ".join(
    [", ".join(what for _, what in list(_GROWABLE.values())[:-1]), list(_GROWABLE.values())[-1][1]]
)


def _refused_override(init: str, old: Mapping[str, Any], overrides: Mapping[str, Any]) -> str | None:
    """Why a fine-tune from ``init`` (whose model config is ``old``) cannot take these ``[model]``
    keys, or None: only those of ``_GROWABLE`` may differ from the checkpoint's, as it allows."""
    for k, v in overrides.items():
        if old.get(k) != v and (k not in _GROWABLE or not _GROWABLE[k][0](old.get(k), v)):
            return (
                f"--init {init}: its model has {k} = {old.get(k)!r}; a fine-tune cannot make it "
                f"{v!r} ({_GROWABLE_TEXT}): drop {k} from the recipe's [model]"
            )
    return None


def _grown(model: SceneScriptModel, recipe: Recipe, tok: Tokenizer) -> SceneScriptModel:
    """``model`` with the recipe's ``[model]`` keys applied: only those of ``_GROWABLE``; any other
    key that differs from the checkpoint's config is refused, naming it."""
    old = model.config
    refused = _refused_override(recipe.init, old.as_dict(), recipe.model_overrides)
    if refused:
        raise SslangError(refused)
    changed = {k: v for k, v in recipe.model_overrides.items() if getattr(old, k) != v}
    if not changed:
        return model
    grown = SceneScriptModel.for_tokenizer(dataclasses.replace(old, **changed), tok)
    missing, unexpected = grown.load_state_dict(model.state_dict(), strict=False)
    # What is missing is the new branch, at its zero start, and the new layers, which start as the
    # identity (each appended after the trained ones).
    new_layers = tuple(f"decoder.layers.{i}." for i in range(old.n_layers, grown.config.n_layers))

    def grown_part(key: str) -> bool:
        return key.startswith(("decoder.value_projection.", "refiner.", *new_layers)) or ".cross_attn.readout." in key

    assert not unexpected and all(grown_part(k) for k in missing), (missing, unexpected)
    for layer in grown.decoder.layers[old.n_layers :]:
        layer.start_as_identity()
    return grown


def _config_diff(old: Any, new: Any) -> str:
    """The fields two model configs differ in, ``name old -> new``."""
    a, b = old.as_dict(), new.as_dict()
    return ", ".join(f"{k} {a.get(k)} -> {b.get(k)}" for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k))


def _check_init_extensions(init: str, language: Language) -> None:
    """A fine-tune keeps every command its --init knows: an extension of the checkpoint left out of
    --ext is refused, naming it and the files its declarations came from."""
    rec = read_metadata(init).get("language", {})
    missing = [e for e in rec.get("extensions", ()) if e not in language.extensions]
    if missing:
        files = sorted({f["name"] for f in rec.get("fragments", ()) if f.get("extension") in missing})
        raise SslangError(
            f"{init}: trained with the extension(s) {', '.join(missing)} ({', '.join(files)}): "
            "select them with --ext as well (a fine-tune keeps every command of its --init)"
        )


def _build(recipe: Recipe, language: Language, d: _Dist) -> tuple[SceneScriptModel, dict[str, Any]]:
    torch.manual_seed(recipe.seed)
    info: dict[str, Any] = {}
    if recipe.init:
        ck = load_checkpoint(recipe.init, language, profile=recipe.profile)
        tok = language.tokenizer(recipe.profile)
        model = _grown(ck.model, recipe, tok)
        known = set((ck.info.get("vocabulary") or {}).get("commands", ()))
        info = {"init": str(recipe.init), "init_step": ck.info.get("step"), "remapped": ck.remapped}
        info["new_commands"] = [c for c in tok.commands if c not in known]  # what a fine-tune teaches
    else:
        config = config_from_dict({**PRESETS[recipe.model].as_dict(), **recipe.model_overrides})
        model = build_model(config, language.tokenizer(recipe.profile))
    return model.to(d.device), info


def train(
    recipe: Recipe,
    *,
    resume: bool = False,
    force: bool = False,
    progress: bool = True,
    stop_after: int | None = None,
) -> dict[str, Any]:
    """Run (or resume) the training that ``recipe`` describes; returns the last figures.

    ``stop_after`` ends the process's work after that many steps in all, without a final checkpoint,
    as a kill would (tests of ``resume`` use it).
    """
    d = _init_dist()
    if not recipe.out:
        raise SslangError("no run folder (--out RUN)")
    if not recipe.data:
        raise SslangError("no training data (--data DIR)")
    out = Path(recipe.out)
    language = load_language(recipe.ext)
    tok = language.tokenizer(recipe.profile)
    real = RealSlots(tok, d.device)
    if recipe.distance_loss > 0 and not bool((real.size > 0).any()):
        raise SslangError(f"distance_loss needs real-valued value tokens; the {recipe.profile} profile has none")
    # The recipe is checked before RUN/ is made: a refused run leaves nothing behind.
    if recipe.init:
        _check_init_extensions(recipe.init, language)
    if d.main:
        _check_run(out, resume, force)
    folders = find_scene_folders(recipe.data)
    if recipe.val:
        train_folders, val_folders = folders, find_scene_folders(recipe.val)
    else:
        train_folders, val_folders = _split_val(folders, recipe.val_fraction)
    if recipe.augment == "auto":
        aug = Augmentation.for_language(language, recipe.translate)
    else:
        aug = Augmentation(recipe.augment, recipe.translate)
    cache = recipe.cache_dir or None
    model, init_info = _build(recipe, language, d)
    refine = model.refiner is not None
    finding = tuple(model.refiner.finding) if refine else ()
    new_commands = list(init_info.get("new_commands", ()))
    new_weight = None
    if recipe.new_weight != 1 and new_commands and not recipe.refiner_only:
        new_weight = EntityWeights(tok, new_commands, recipe.new_weight)
    if d.main and new_commands:
        print(
            f"new command(s), not in --init: {', '.join(new_commands)} "
            f"(their entities' tokens weigh {recipe.new_weight:g} in the loss: --new-weight)",
            file=sys.stderr,
        )
    if recipe.refiner_only:
        if not refine:
            raise SslangError("refiner_only trains the refiner, and this model has none: set [model] refiner = 128")
        for name, p in model.named_parameters():
            p.requires_grad_(name.startswith("refiner."))
    max_tokens = min(recipe.max_tokens or model.config.max_length, model.config.max_length)
    train_set = SceneDataset(
        train_folders,
        language,
        recipe.profile,
        augmentation=aug,
        seed=recipe.seed,
        max_tokens=max_tokens,
        cache_dir=cache,
        progress=progress and d.main,
        order=recipe.order,
        min_seen=recipe.min_seen,
        workers=recipe.workers,
        refine=refine,
        find=finding,
    )
    val_set = SceneDataset(
        val_folders,
        language,
        recipe.profile,
        max_tokens=max_tokens,
        cache_dir=cache,
        order=recipe.order,
        workers=recipe.workers,
        refine=refine,
        find=finding,
    )
    if d.main:
        for name, why in train_set.skipped + val_set.skipped:
            print(f"warning: {name}: left out: {why}", file=sys.stderr)
        if train_set.unseen:
            print(
                f"{len(train_set.unseen)} training scene(s) left out: their scan sees less than "
                f"{recipe.min_seen:.0%} of their walls, doors and windows (--min-seen)",
                file=sys.stderr,
            )
    if len(train_set) == 0:
        why = [f"{len(folders)} scene folder(s) found"]
        if len(val_folders) and not recipe.val:
            why.append(f"{len(val_folders)} held out for validation (--val-fraction {recipe.val_fraction:g})")
        if train_set.skipped or train_set.unseen:
            why.append(f"{len(train_set.skipped) + len(train_set.unseen)} left out (see the warnings above)")
        raise SslangError(f"no usable training scenes: {', '.join(why)}")
    if recipe.batch_size % d.world:
        raise SslangError(f"batch_size {recipe.batch_size} is not a multiple of the {d.world} processes")

    trained = [(n, p) for n, p in model.named_parameters() if p.requires_grad]
    decay = [p for n, p in trained if p.ndim >= 2 and "embedding" not in n]
    no_decay = [p for n, p in trained if not (p.ndim >= 2 and "embedding" not in n)]
    params = decay + no_decay
    opt = torch.optim.AdamW(
        [{"params": decay, "weight_decay": recipe.weight_decay}, {"params": no_decay, "weight_decay": 0.0}],
        lr=recipe.lr,
        betas=(0.9, 0.95),
    )
    step, epoch, position = 0, 0, 0
    history: dict[str, Any] = {}
    if resume:
        ck = load_checkpoint(out / STATE_FILE, language, profile=recipe.profile)
        if ck.model.config != model.config:
            raise SslangError(
                f"{out}: its run trained another model ({_config_diff(ck.model.config, model.config)}); "
                "--resume continues that run: leave out what changes the model, or start over with --force"
            )
        model.load_state_dict(ck.model.state_dict())
        _load_optimizer(opt, params, ck.extra_tensors)
        step, epoch, position = (int(ck.info["step"]), int(ck.info["epoch"]), int(ck.info["position"]))
        history = ck.info.get("validation", {})
        if d.main:
            _truncate_metrics(out / METRICS_FILE, step)
    net: torch.nn.Module = model
    if d.world > 1:
        from torch.nn.parallel import DistributedDataParallel

        net = DistributedDataParallel(model)
    lengths = train_set.lengths()
    voxel_counts = train_set.voxel_counts()
    data_info = _data_hashes(recipe.data, train_folders)
    if d.main:
        _start_run(out, resume, force)
    _barrier(d)
    writer = _tensorboard(out, recipe, d)
    end = recipe.stop_at or recipe.steps  # the last step this process runs
    if step > end:
        raise SslangError(f"{out}: the run is at step {step}, past the {end} asked for (--steps, --stop-at)")
    if resume and step == end and d.main:
        print(f"{out}: the run is at step {step} already: nothing to train", file=sys.stderr)
    bar = None
    if progress and d.main:
        from tqdm import tqdm

        bar = tqdm(total=end, initial=step, unit="step", desc="train", dynamic_ncols=True)

    def checkpoint() -> None:
        if d.world > 1:
            _check_replicas(model, d)
        if not d.main:
            return
        common = {
            "step": step,
            "train_args": recipe.as_dict(),
            "data": data_info,
            "validation": history,
        }
        # The state first: a kill between the two writes leaves a resumable run.
        extra = {"epoch": epoch, "position": position, "init": init_info}
        state = _optimizer_tensors(opt, params)
        save_checkpoint(out / STATE_FILE, model, language, recipe.profile, extra_tensors=state, extra=extra, **common)
        save_checkpoint(out / MODEL_FILE, model, language, recipe.profile, extra={"init": init_info}, **common)

    model.train()
    t0 = time.perf_counter()
    window = {"tokens": 0, "scenes": 0, "time": 0.0, "loss": 0.0, "ce": 0.0, "n": 0}
    batches = bucket_batches(lengths, recipe.batch_size, seed=recipe.seed, epoch=epoch, voxels=voxel_counts)
    result: dict[str, Any] = {}
    while step < end:
        if stop_after is not None and step >= stop_after:
            break
        if position >= len(batches):
            epoch, position = epoch + 1, 0
            batches = bucket_batches(lengths, recipe.batch_size, seed=recipe.seed, epoch=epoch, voxels=voxel_counts)
        global_batch = batches[position]
        position += 1
        train_set.set_epoch(epoch)
        mine = global_batch[d.rank :: d.world]
        clock = time.perf_counter()
        batch = collate([train_set[i] for i in mine], tok.pad, tok.pad_slot).to(d.device)
        for g in opt.param_groups:
            g["lr"] = lr_at(recipe, step)
        with torch.autocast(d.device.type, dtype=torch.bfloat16, enabled=recipe.precision == "bf16"):
            # The refiner's term is its mean over every process's entities, scaled to the tokens (as
            # the objective is summed over tokens and divided by their global count below).
            # The finder's term is its mean over every process's anchors, scaled to the refiner's
            # examples: each counts as much as the refiner's.
            refine_scale, find_scale = 0.0, 0.0
            if batch.refine is not None:
                counts = torch.tensor(
                    [
                        float((batch.lengths - 1).sum()),
                        float(len(batch.refine)),
                        float(0 if batch.find is None else len(batch.find)),
                    ],
                    device=d.device,
                )
                counts = _all_sum(counts, d)
                if not recipe.refiner_only:
                    refine_scale = float(counts[0] / counts[1].clamp(min=1.0))
                find_scale = float(counts[1] / counts[2].clamp(min=1.0))
            loss_sum, n_local, ce_sum = _loss_sum(
                net,
                batch,
                real,
                recipe.distance_loss,
                recipe.refine_weight * refine_scale,
                only_refiner=recipe.refiner_only,
                find_weight=find_scale,
                weights=None if new_weight is None else new_weight(batch.tokens)[:, 1:],
            )
        n_global = _all_sum(torch.tensor([float(n_local)], device=d.device), d).item()
        (loss_sum * (d.world / n_global)).backward()
        if recipe.clip > 0:
            torch.nn.utils.clip_grad_norm_(model.parameters(), recipe.clip)
        opt.step()
        opt.zero_grad(set_to_none=True)
        step += 1
        sums = _all_sum(torch.stack([loss_sum.detach(), ce_sum]), d) / n_global
        mean_loss, mean_ce = float(sums[0]), float(sums[1])
        window["tokens"] += int(n_global)
        window["scenes"] += len(global_batch)
        window["time"] += time.perf_counter() - clock
        window["loss"] += mean_loss
        window["ce"] += mean_ce
        window["n"] += 1
        if bar is not None:
            bar.update(1)
            rate = window["tokens"] / max(window["time"], 1e-9)
            bar.set_postfix({"loss": f"{mean_loss:.3f}", ("ent_s" if recipe.refiner_only else "tok_s"): f"{rate:.0f}"})
        if d.main and (step % recipe.log_every == 0 or step == end):
            row = {
                "step": step,
                "epoch": epoch,
                "loss": window["loss"] / window["n"],
                # Training the refiner alone, the objective is its loss per entity, and no token is read.
                ("refine_loss" if recipe.refiner_only else "ce"): window["ce"] / window["n"],
                "lr": lr_at(recipe, step - 1),
                ("entities_per_s" if recipe.refiner_only else "tokens_per_s"): window["tokens"]
                / max(window["time"], 1e-9),
                "scenes_per_s": window["scenes"] / max(window["time"], 1e-9),
                "elapsed_s": time.perf_counter() - t0,
            }
            _append(out / METRICS_FILE, row)
            if writer is not None:
                writer.add_scalar("train/loss", row["loss"], step)
                writer.add_scalar("train/lr", row["lr"], step)
            result.update(row)
            window = {"tokens": 0, "scenes": 0, "time": 0.0, "loss": 0.0, "ce": 0.0, "n": 0}
        if d.main and len(val_set) and (step % recipe.val_every == 0 or step == end):
            v = validate(model, val_set, recipe, d.device, language)
            v["step"] = step
            history = v
            _append(out / METRICS_FILE, v)
            if writer is not None:
                writer.add_scalar("val/loss", v["val_loss"], step)
                if v.get("avg_f1") is not None:
                    writer.add_scalar("val/avg_f1", v["avg_f1"], step)
                for cmd, e in v.get("val_value_error_by_command", {}).items():
                    writer.add_scalar(f"val/value_error/{cmd}", e["mean"], step)
            plot_curves(out)
            result.update(v)
            if bar is not None:
                f1 = v.get("avg_f1")
                figures = f", average F1 {f1:.3f}" if f1 is not None else ""
                bar.write(f"step {step}: val loss {v['val_loss']:.4f}{figures}")
        if step % recipe.ckpt_every == 0 or step == end:
            checkpoint()
        _barrier(d)
    if bar is not None:
        bar.close()
    if writer is not None:
        writer.close()
    if d.main and (out / METRICS_FILE).exists():
        plot_curves(out)
    # Every rank leaves together: a rank that tears its process group down while rank 0 still
    # plots was seen to abort in gloo's shutdown (once, in a loaded full-suite run).
    _barrier(d)
    result["step"] = step
    return result


class EntityWeights:
    """Per token, ``weight`` where it belongs to an entity of one of ``commands`` (its PART, its
    command token and its values), 1 elsewhere: a fine-tune's lever on a command the model is learning.

    >>> from sslang.language import load_language
    >>> from sslang.tokenizer import START
    >>> tok = load_language().tokenizer("native")
    >>> w = EntityWeights(tok, ["make_door"], 5.0)
    >>> wall, door = tok.command_token["make_wall"], tok.command_token["make_door"]
    >>> w(torch.tensor([[START, PART, wall, 9, PART, door, 9, STOP]])).tolist()
    [[1.0, 1.0, 1.0, 1.0, 5.0, 5.0, 5.0, 1.0]]
    """

    def __init__(self, tokenizer: Tokenizer, commands: Sequence[str], weight: float):
        unknown = [c for c in commands if c not in tokenizer.command_token]
        if unknown:
            raise SslangError(f"no such command in the language: {', '.join(unknown)}")
        self.ids = torch.tensor([tokenizer.command_token[c] for c in commands], dtype=torch.int64)
        self.weight = float(weight)

    def __call__(self, tokens: torch.Tensor) -> torch.Tensor:
        """[B, T] token sequences (from START) → [B, T] float weights."""
        b, t = tokens.shape
        # An entity runs from its PART to the next PART or STOP; its command is the token after its
        # PART (in the ase profile a command token is also a number, so only that place counts).
        entity = torch.cumsum((tokens == PART) | (tokens == STOP), dim=1)
        after_part = torch.zeros_like(tokens, dtype=torch.bool)
        after_part[:, 1:] = tokens[:, :-1] == PART
        new = after_part & torch.isin(tokens, self.ids.to(tokens.device))
        hit = torch.zeros(b, t + 1, dtype=torch.bool, device=tokens.device)
        hit.scatter_(1, torch.where(new, entity, t), new)
        marked = hit.gather(1, entity) & (tokens != STOP) & (entity > 0)
        return torch.ones(tokens.shape, dtype=torch.float32, device=tokens.device).masked_fill(marked, self.weight)


class RealSlots:
    """Per slot: whether its values are real numbers, their resolution and their count (native
    profile), so that a value token's bin is a distance: the ordinal tables of the distance term
    and of the teacher-forced value error."""

    def __init__(self, tokenizer: Tokenizer, device: torch.device | str = "cpu"):
        self.offset = int(getattr(tokenizer, "value_offset", tokenizer.vocab_size))
        self.width = tokenizer.vocab_size - self.offset
        # A bin is a distance only in the real fields whose values are the shared value tokens.
        table = value_table(tokenizer)
        shared = (table[:, 4] >= 0) & (table[:, 0] == self.offset)
        res = torch.where(shared, table[:, 3], 0.0).float()
        size = torch.where(shared, table[:, 1], 0.0).long()
        #: the commands, sorted, and per slot the index of its command (-1: not a field's slot)
        self.commands = sorted(tokenizer.fields)
        command = torch.full((tokenizer.n_slots,), -1, dtype=torch.int64)
        # Angles are periodic: 0 and 2π (and -π and π) are one yaw, so their distance wraps. A
        # linear one pulls a field that is unsure between quarter turns to their median (an
        # angle of 123° for a flight of stairs that climbs along 0°, 90°, 180° or 270°).
        period = torch.zeros(tokenizer.n_slots)
        for c, name in enumerate(self.commands):
            for f in tokenizer.fields[name]:
                command[f.slot] = c
                if f.param is not None and isinstance(f.param.type, Real) and f.param.type.unit == "rad":
                    period[f.slot] = 2 * math.pi
        self.period = period.to(device)
        self.resolution, self.size, self.command = res.to(device), size.to(device), command.to(device)
        self.first = torch.where(shared, table[:, 2], 0.0).float().to(device)
        self.slot_names = list(tokenizer.slot_names)  # ``make_window.width``

    def select(self, slots: torch.Tensor) -> torch.Tensor:
        """The positions (a bool mask) whose slot is real-valued."""
        return self.size[slots] > 0

    def value_logits(self, logits: torch.Tensor, slots: torch.Tensor) -> torch.Tensor:
        """[N, V] logits of N real-valued positions → [N, width] logits of their bins, -inf past each field's size."""
        v = logits[:, self.offset :].float()
        k = torch.arange(self.width, device=v.device)[None, :]
        return v.masked_fill(k >= self.size[slots][:, None], float("-inf"))

    def expected_distance(self, logits: torch.Tensor, target: torch.Tensor, slots: torch.Tensor) -> torch.Tensor:
        """[N] E_p|v - v*| in each field's unit, p the model's distribution over the field's values
        (for an angle, the distance around the circle)."""
        p = torch.softmax(self.value_logits(logits, slots), dim=-1)
        k = torch.arange(self.width, device=p.device)[None, :]
        d = (k - (target - self.offset)[:, None]).abs().float() * self.resolution[slots][:, None]
        return (p * self._wrapped(d, slots[:, None])).sum(-1)

    def _wrapped(self, d: torch.Tensor, slots: torch.Tensor) -> torch.Tensor:
        """Distances ``d`` >= 0 around the circle where the slot is an angle's, as they are elsewhere."""
        period = self.period[slots].expand_as(d)
        r = torch.remainder(d, period.clamp(min=1e-12))
        return torch.where(period > 0, torch.minimum(r, period - r), d)

    def value(self, target: torch.Tensor, slots: torch.Tensor) -> torch.Tensor:
        """[N] the numbers that N real-valued target tokens stand for, in each field's unit."""
        return self.first[slots] + (target - self.offset).float() * self.resolution[slots]

    def argmax_error(self, logits: torch.Tensor, target: torch.Tensor, slots: torch.Tensor) -> torch.Tensor:
        """[N] |argmax - v*| in each field's unit (teacher-forced; for an angle, around the circle)."""
        k = self.value_logits(logits, slots).argmax(-1)
        return self._wrapped((k - (target - self.offset)).abs().float() * self.resolution[slots], slots)


def _errors_by_field(
    errors: torch.Tensor, slots: torch.Tensor, values: torch.Tensor, real: RealSlots
) -> dict[str, dict[str, float | int]]:
    """Per field (``make_window.width``): the teacher-forced error's median and share within 10 cm,
    and ``constant``, the median error of writing the median of the field's true values instead.

    >>> tok = load_language().tokenizer("native")
    >>> real = RealSlots(tok)
    >>> slot = next(f.slot for f in tok.fields["make_door"] if f.key == "width")
    >>> e = _errors_by_field(torch.tensor([0.0, 0.1, 0.5]), torch.full((3,), slot), torch.tensor([0.8, 1.0, 1.6]), real)
    >>> e["make_door.width"]
    {'median': 0.1, 'within_10cm': 0.666667, 'constant': 0.2, 'values': 3}
    """
    out: dict[str, dict[str, float | int]] = {}
    for slot in sorted(set(slots.tolist())):
        sel = slots == slot
        e, v = errors[sel], values[sel]
        out[real.slot_names[slot]] = {
            "median": round(float(e.median()), 6),
            "within_10cm": round(float((e <= 0.1).float().mean()), 6),
            "constant": round(float((v - v.median()).abs().median()), 6),
            "values": int(sel.sum()),
        }
    return out


def _loss_sum(
    net: torch.nn.Module,
    b: Batch,
    real: RealSlots | None = None,
    distance: float = 0.0,
    refine_weight: float = 1.0,
    *,
    only_refiner: bool = False,
    find_weight: float = 1.0,
    weights: torch.Tensor | None = None,
) -> tuple[torch.Tensor, int, torch.Tensor]:
    """The objective summed over the batch's next tokens (their cross-entropy, plus ``distance``
    times the expected distance of the real-valued ones, plus ``refine_weight`` times the refiner's
    loss summed over the batch's refiner examples, when it has them), the number of tokens, and the
    summed cross-entropy alone (detached, for the logs). ``only_refiner``: the refiner's loss summed
    over its examples, and their number (the decoder does not run). With the finder's anchors
    (``b.find``), its loss times ``find_weight`` is added to the refiner's. ``weights`` [B, T-1]: a
    weight per next token for its cross-entropy and distance (:class:`EntityWeights`; the logged
    cross-entropy stays unweighted)."""
    import torch.nn.functional as F

    if only_refiner:
        ex = b.refine
        out = net(b.voxels, None, None, ex, b.find)
        refiner = _unwrap(net).refiner
        loss = refiner.loss(out[1], ex)
        if b.find is not None:
            loss = loss + find_weight * refiner.find_loss(out[2], b.find)
        return loss, len(ex), loss.detach()
    logits, target, slots, valid, refined, found = _next_tokens(net, b)
    per_token = F.cross_entropy(logits[valid].float(), target[valid], reduction="none")
    ce = per_token.sum()
    loss = ce if weights is None else (per_token * weights[valid]).sum()
    if distance > 0 and real is not None:
        sel = valid & real.select(slots)
        if sel.any():
            dist_terms = real.expected_distance(logits[sel], target[sel], slots[sel])
            if weights is not None:
                dist_terms = dist_terms * weights[sel]
            loss = loss + distance * dist_terms.sum()
    if refined is not None and len(b.refine):
        refiner = _unwrap(net).refiner
        term = refiner.loss(refined, b.refine)
        if found is not None:
            term = term + find_weight * refiner.find_loss(found, b.find)
        loss = loss + refine_weight * term
    return loss, int(valid.sum()), ce.detach()


def _unwrap(net: torch.nn.Module) -> SceneScriptModel:
    """The model inside DistributedDataParallel (or the model itself)."""
    return getattr(net, "module", net)


def _next_tokens(
    net: torch.nn.Module, b: Batch
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
    """Teacher forcing on a batch: the [B, T-1, V] logits, the target tokens and their slots, the
    mask of real (not padding) target positions, and the refiner's and the finder's outputs for the
    batch's examples (None when it has none)."""
    # Through DDP's forward, not model.loss.
    refined = found = None
    if b.find is not None:
        logits, refined, found = net(b.voxels, b.tokens[:, :-1], b.slots[:, :-1], b.refine, b.find)
    elif b.refine is not None:
        logits, refined = net(b.voxels, b.tokens[:, :-1], b.slots[:, :-1], b.refine)
    else:
        logits = net(b.voxels, b.tokens[:, :-1], b.slots[:, :-1])
    target, valid = next_token_targets(b.tokens, b.lengths)
    return logits, target, b.slots[:, 1:], valid, refined, found


def _check_replicas(model: torch.nn.Module, d: _Dist) -> None:
    """All ranks must hold the same weights (DDP keeps them so); a drift is an error, not a silent fork."""
    import torch.distributed as dist

    with torch.no_grad():
        flat = torch.cat([p.detach().reshape(-1).double().cpu() for p in model.parameters()])
        weights = torch.arange(1, len(flat) + 1, dtype=torch.float64).remainder_(7919) + 1
        mine = torch.stack([flat.sum(), (flat * weights).sum(), (flat * flat).sum()]).to(d.device)
    every = [torch.zeros_like(mine) for _ in range(d.world)]
    dist.all_gather(every, mine)
    if any(not torch.equal(every[0], x) for x in every[1:]):
        raise SslangError("the DDP replicas' weights differ; stopping (check the ranks' torch versions and devices)")


def _append(path: Path, row: Mapping[str, Any]) -> None:
    with open(path, "a", encoding="utf-8") as fh:
        fh.write(json.dumps(row, sort_keys=True) + "\n")


def _barrier(d: _Dist) -> None:
    if d.world > 1:
        import torch.distributed as dist

        dist.barrier()


def _tensorboard(out: Path, recipe: Recipe, d: _Dist):
    if not (recipe.tensorboard and d.main):
        return None
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        print("warning: --tensorboard: tensorboard is not installed (pip install tensorboard)", file=sys.stderr)
        return None
    return SummaryWriter(str(out / "tensorboard"))


# -- python -m sslang.neural.train (what torchrun runs) ------------------------------------------


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m sslang.neural.train",
        description="Train a SceneScript model (the same flags as `sslang train`).",
        epilog="On a cluster: torchrun --nnodes=2 --nproc_per_node=8 --rdzv-backend=c10d "
        "--rdzv-endpoint=HOST:29500 -m sslang.neural.train --data DIR --out RUN",
    )
    p.add_argument("--config", help="Model preset or recipe file (TOML/JSON).")
    p.add_argument(
        "--resume", action="store_true", help="Continue the run in --out, with its recorded recipe (flags change it)."
    )
    p.add_argument("--force", action="store_true", help="Start over in a non-empty --out.")
    p.add_argument("--quiet", "-q", action="store_true", help="No progress bar.")
    for flag, name, typ, multiple, help_ in RECIPE_OPTIONS:
        if typ is bool:
            p.add_argument(flag, dest=name, action="store_true", default=None, help=help_)
        elif multiple:
            p.add_argument(flag, dest=name, action="append", help=help_ + " (repeatable)")
        else:
            p.add_argument(flag, dest=name, type=typ, help=help_)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``python -m sslang.neural.train`` (and of torchrun)."""
    args = vars(_parser().parse_args(argv))
    config, resume, force, quiet = args.pop("config"), args.pop("resume"), args.pop("force"), args.pop("quiet")
    try:
        recipe = recipe_from(config, args, resume=resume)
        train(recipe, resume=resume, force=force, progress=not quiet)
    except SslangError as e:
        print(str(e), file=sys.stderr)  # as sslang train prints it
        return 1
    finally:
        if int(os.environ.get("WORLD_SIZE", "1")) > 1:
            import torch.distributed as dist

            if dist.is_initialized():
                dist.destroy_process_group()
    return 0


if __name__ == "__main__":
    sys.exit(main())
