"""Checkpoints that know their language: safetensors weights (no pickle, no code runs on load) and
metadata.

The metadata (one JSON document under the ``sslang`` key of the safetensors header) holds the model
config, the tokenizer profile, the full text of the declarations, the language hash, a table of
what every token id and slot id means, the training arguments, the data manifest hashes, the step,
the sslang version, the validation figures, and a checksum of the tensor bytes.

Loading into another language remaps by meaning, because ids cannot be trusted across languages
(native value ids shift when a command is added): old rows are kept under their new ids, rows for
new tokens start from the mean of their kind (a new command's token from the old commands'), new
slots from the mean of the old slots most like them (the same parameter name and type, else the
same type, else the same kind), so that a new command's fields start apart.
A removed command or parameter, a changed range or resolution, or another profile is refused with
a message saying what differs.

>>> import tempfile, pathlib
>>> from sslang import load_language
>>> from sslang.neural.model import build_model
>>> lang = load_language()
>>> model = build_model("tiny", lang.tokenizer("native"))
>>> path = pathlib.Path(tempfile.mkdtemp()) / "m.safetensors"
>>> _ = save_checkpoint(path, model, lang, "native", step=3)
>>> loaded = load_checkpoint(path)
>>> loaded.info["step"], loaded.language.hash == lang.hash
(3, True)
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from sslang.declarations import Fragment
from sslang.errors import SslangError
from sslang.language import Language, build_language, load_language
from sslang.tokenizer import NativeTokenizer, Tokenizer

from .model import SceneScriptModel, config_from_dict

__all__ = ["Checkpoint", "CheckpointError", "load_checkpoint", "read_metadata", "save_checkpoint", "vocabulary_tables"]

FORMAT = "sslang-neural-1"
_META_KEY = "sslang"
#: parameters whose rows are token ids / slot ids
TOKEN_ROWS = ("decoder.token_embedding.weight", "decoder.head.4.weight", "decoder.head.4.bias")
SLOT_ROWS = ("decoder.slot_embedding.weight",)


class CheckpointError(SslangError):
    """A checkpoint that cannot be read, or cannot be loaded into the requested language."""


def vocabulary_tables(tokenizer: Tokenizer) -> dict[str, list]:
    """What every token id and slot id means, language-independently.

    Tokens: ``PAD``, ``START``, ``PART``, ``STOP``, ``NONE``, ``cmd:make_wall``, ``value:k`` (value
    bin k of whichever field the slot names; native) or ``bin:k`` (ase). Slots:
    ``{"name": "make_wall.a_x", "kind": "real", "field": "<type, range, resolution, size>"}``.

    >>> from sslang import load_language
    >>> t = vocabulary_tables(load_language().tokenizer("native"))
    >>> t["tokens"][:6], t["slots"][5]["name"]
    (['PAD', 'START', 'PART', 'STOP', 'NONE', 'cmd:make_wall'], 'make_wall.a_x')
    """
    names = tokenizer.token_names()
    tokens: list[str] = []
    if isinstance(tokenizer, NativeTokenizer):
        by_id = {t: c for c, t in tokenizer.command_token.items()}
        for i in range(tokenizer.vocab_size):
            if i in by_id:
                tokens.append(f"cmd:{by_id[i]}")
            elif i >= tokenizer.value_offset:
                tokens.append(f"value:{i - tokenizer.value_offset}")
            else:
                tokens.append(names[i])
    else:
        num = getattr(tokenizer, "NUM", 6)
        tokens = [f"bin:{i - num}" if i >= num else names[i] for i in range(tokenizer.vocab_size)]
    fields = {f.slot: f for fs in tokenizer.fields.values() for f in fs}
    commands = {s: c for c, s in tokenizer.command_slot.items()}
    slots = []
    for s, name in enumerate(tokenizer.slot_names):
        if s in fields:
            f = fields[s]
            t = f.param.type.as_dict() if f.param is not None else {}
            sig = json.dumps({"type": t, "size": f.size, "none": f.none_token is not None}, sort_keys=True)
            slots.append({"name": name, "kind": f.kind, "field": sig})
        elif s in commands and tokenizer.profile == "native":
            slots.append({"name": name, "kind": "command", "field": ""})
        else:
            slots.append({"name": name, "kind": "special", "field": ""})
    return {"tokens": tokens, "slots": slots, "commands": list(tokenizer.command_token)}


def _checksum(tensors: Mapping[str, torch.Tensor]) -> str:
    h = hashlib.sha256()
    for k in sorted(tensors):
        t = tensors[k].detach().contiguous().cpu()
        h.update(k.encode())
        h.update(str(t.dtype).encode() + str(tuple(t.shape)).encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def _language_record(language: Language) -> dict[str, Any]:
    return {
        "hash": language.hash,
        "extensions": list(language.extensions),
        "fragments": [{"name": f.name, "text": f.text, "extension": f.extension} for f in language.fragments],
    }


def save_checkpoint(
    path: str | Path,
    model: SceneScriptModel,
    language: Language,
    profile: str = "native",
    *,
    step: int = 0,
    train_args: Mapping[str, Any] | None = None,
    data: Mapping[str, Any] | None = None,
    validation: Mapping[str, Any] | None = None,
    extra_tensors: Mapping[str, torch.Tensor] | None = None,
    extra: Mapping[str, Any] | None = None,
) -> Path:
    """Write model weights (and ``extra_tensors``, e.g. optimizer state) with metadata, atomically."""
    from safetensors.torch import save_file

    import sslang

    tok = language.tokenizer(profile)
    if tok.vocab_size != model.vocab_size or tok.n_slots != model.n_slots:
        raise CheckpointError(
            f"the model has {model.vocab_size} tokens and {model.n_slots} slots; the {profile} tokenizer of "
            f"{language!r} has {tok.vocab_size} and {tok.n_slots}"
        )
    tensors = {f"model.{k}": v.detach().contiguous().clone() for k, v in model.state_dict().items()}
    for k, v in (extra_tensors or {}).items():
        tensors[k] = v.detach().contiguous().clone()
    meta = {
        "format": FORMAT,
        "config": model.config.as_dict(),
        "profile": profile,
        "language": _language_record(language),
        "vocabulary": vocabulary_tables(tok),
        "vocab_size": model.vocab_size,
        "n_slots": model.n_slots,
        "parameters": model.parameter_counts(),
        "train_args": dict(train_args or {}),
        "data": dict(data or {}),
        "validation": dict(validation or {}),
        "step": int(step),
        "sslang_version": sslang.__version__,
        "torch_version": torch.__version__,
        "checksum": _checksum(tensors),
        **dict(extra or {}),
    }
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    save_file(tensors, str(tmp), metadata={_META_KEY: json.dumps(meta, sort_keys=True)})
    with open(tmp, "rb") as fh:
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    return path


def read_metadata(path: str | Path) -> dict[str, Any]:
    """The metadata of a checkpoint, without reading its tensors."""
    from safetensors import safe_open

    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint")
    try:
        with safe_open(str(path), framework="pt") as f:
            raw = (f.metadata() or {}).get(_META_KEY)
    except Exception as e:  # safetensors raises its own error types for bad headers
        raise CheckpointError(f"{path}: not a readable safetensors file ({e})") from None
    if raw is None:
        raise CheckpointError(f"{path}: a safetensors file without sslang metadata (not an sslang checkpoint)")
    try:
        meta = json.loads(raw)
    except ValueError as e:
        raise CheckpointError(f"{path}: corrupted metadata ({e})") from None
    if meta.get("format") != FORMAT:
        raise CheckpointError(f"{path}: checkpoint format {meta.get('format')!r}, expected {FORMAT!r}")
    return meta


def _read_tensors(path: Path, meta: dict[str, Any]) -> dict[str, torch.Tensor]:
    from safetensors.torch import load_file

    try:
        tensors = load_file(str(path))
    except Exception as e:
        raise CheckpointError(f"{path}: corrupted checkpoint ({e})") from None
    if _checksum(tensors) != meta.get("checksum"):
        raise CheckpointError(f"{path}: corrupted checkpoint (the tensor checksum does not match its metadata)")
    return tensors


def stored_language(meta: dict[str, Any]) -> Language:
    """The language a checkpoint was trained on: the installed one when its hash matches, else rebuilt
    from the stored declaration text (enough to tokenize and decode; no extension Python modules)."""
    rec = meta["language"]
    try:
        lang = load_language(rec["extensions"])
        if lang.hash == rec["hash"]:
            return lang
    except SslangError:
        pass
    fragments = [Fragment(f["name"], f["text"], f.get("extension", "")) for f in rec["fragments"]]
    return build_language(fragments, tuple(rec["extensions"]))


@dataclass
class Checkpoint:
    """A loaded checkpoint: the model (in eval mode), its language and profile, its metadata, and any
    extra tensors (optimizer state) it holds."""

    model: SceneScriptModel
    language: Language
    profile: str
    info: dict[str, Any]
    extra_tensors: dict[str, torch.Tensor] = field(default_factory=dict)
    remapped: bool = False


def load_checkpoint(path: str | Path, language: Language | None = None, *, profile: str | None = None) -> Checkpoint:
    """Load a checkpoint, into its own language (default) or into ``language`` (remapped by meaning).

    CheckpointError when the file is unreadable or corrupted, when ``profile`` differs from the
    checkpoint's, or when ``language`` removed a command or parameter or changed a range.
    """
    path = Path(path)
    meta = read_metadata(path)
    tensors = _read_tensors(path, meta)
    ck_profile = meta["profile"]
    if profile is not None and profile != ck_profile:
        raise CheckpointError(f"{path}: trained with the {ck_profile} tokenizer profile, not {profile}")
    config = config_from_dict(meta["config"])
    state = {k[len("model.") :]: v for k, v in tensors.items() if k.startswith("model.")}
    extra = {k: v for k, v in tensors.items() if not k.startswith("model.")}
    remapped = False
    if language is None or language.hash == meta["language"]["hash"]:
        lang = language or stored_language(meta)
        tok = lang.tokenizer(ck_profile)
    else:
        lang = language
        tok = lang.tokenizer(ck_profile)
        state = remap_state(state, meta["vocabulary"], vocabulary_tables(tok), where=str(path))
        remapped = True
    model = SceneScriptModel.for_tokenizer(config, tok)
    if model.refiner is not None:  # a command the file has no head for gets a fresh one, not applied
        state = model.refiner.complete_state(state)
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as e:
        raise CheckpointError(f"{path}: weights do not fit the model config ({str(e).splitlines()[0]})") from None
    model.eval()
    return Checkpoint(model, lang, ck_profile, meta, extra, remapped)


def _diff_message(where: str, what: str) -> CheckpointError:
    return CheckpointError(f"{where}: cannot load into this language: {what}")


def remap_state(
    state: dict[str, torch.Tensor], old: dict[str, list], new: dict[str, list], *, where: str = "checkpoint"
) -> dict[str, torch.Tensor]:
    """Token and slot rows of ``state`` moved from the ``old`` tables' ids to the ``new`` ones'.

    Refuses (CheckpointError) a removed command, a removed parameter, or a field whose type, range,
    resolution or size changed.
    """
    removed = [c for c in old["commands"] if c not in new["commands"]]
    if removed:
        raise _diff_message(where, f"command {', '.join(removed)} was removed (the checkpoint was trained with it)")
    new_slots = {s["name"]: (i, s) for i, s in enumerate(new["slots"])}
    for s in old["slots"]:
        if s["name"] not in new_slots:
            raise _diff_message(where, f"slot {s['name']} was removed (a parameter the checkpoint was trained with)")
        _, ns = new_slots[s["name"]]
        if ns["field"] != s["field"] or ns["kind"] != s["kind"]:
            raise _diff_message(
                where,
                f"parameter {s['name']} changed: {_describe_field(s['field'])} became {_describe_field(ns['field'])}",
            )
    old_tokens = {t: i for i, t in enumerate(old["tokens"])}
    token_map = [old_tokens.get(t) for t in new["tokens"]]
    old_slots = {s["name"]: i for i, s in enumerate(old["slots"])}
    slot_map = [old_slots.get(s["name"]) for s in new["slots"]]
    token_kind = [_token_kind(t) for t in new["tokens"]]
    old_token_kind = [_token_kind(t) for t in old["tokens"]]
    out = dict(state)
    for key in TOKEN_ROWS:
        if key in state:
            out[key] = _remap_rows(state[key], token_map, token_kind, old_token_kind)
    # A new slot starts where the old slots most like it are: those of the same parameter name and
    # type (a new command's position_x from the doors' and windows' position_x), else of the same
    # type (its angle from the boxes' yaw), else of the same kind. One mean over every real slot
    # would start all of a new command's fields alike, so that the decoder could not tell where in
    # the entity it is writing (its yaw came out as a height).
    slot_keys = [_slot_keys(s) for s in new["slots"]]
    old_slot_keys = [_slot_keys(s) for s in old["slots"]]
    for key in SLOT_ROWS:
        if key in state:
            out[key] = _remap_rows(state[key], slot_map, slot_keys, old_slot_keys)
    return out


def _slot_keys(slot: dict) -> list[str]:
    """What a slot is like, most specific first: its parameter and type, its type, its kind."""
    param = slot["name"].rsplit(".", 1)[-1]
    if not slot["field"]:
        return [slot["kind"]]
    return [f"{param}|{slot['field']}", slot["field"], slot["kind"]]


def _token_kind(name: str) -> str:
    return name.split(":", 1)[0] if ":" in name else "special"


def _describe_field(sig: str) -> str:
    try:
        d = json.loads(sig)
    except ValueError:
        return sig or "(none)"
    t = d.get("type", {})
    parts = [t.get("kind", "?")]
    if "min" in t:
        parts.append(f"[{t['min']}, {t['max']}]")
    if t.get("resolution"):
        parts.append(f"resolution {t['resolution']}")
    parts.append(f"{d.get('size')} values")
    return " ".join(str(p) for p in parts)


def _remap_rows(
    w: torch.Tensor,
    mapping: list[int | None],
    kinds: Sequence[str | Sequence[str]],
    old_kinds: Sequence[str | Sequence[str]],
) -> torch.Tensor:
    """Rows of ``w`` in the new ids' order: an old row where ``mapping`` has one, else the mean of the
    old rows of the first of its kinds (a kind, or kinds most specific first) that any old row has."""

    def as_list(k: str | Sequence[str]) -> list[str]:
        return [k] if isinstance(k, str) else list(k)

    old_lists = [as_list(k) for k in old_kinds]
    rows = []
    means: dict[str, torch.Tensor] = {}
    for i, src in enumerate(mapping):
        if src is not None:
            rows.append(w[src])
            continue
        for kind in as_list(kinds[i]):
            if kind not in means:
                same = [j for j, ks in enumerate(old_lists) if kind in ks and j < len(w)]
                if not same:
                    continue
                means[kind] = w[same].mean(0)
            rows.append(means[kind])
            break
        else:
            rows.append(w.mean(0))
    return torch.stack(rows).contiguous()
