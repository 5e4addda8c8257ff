"""The SceneScript model: a sparse voxel encoder and a transformer decoder, in one readable file.

``SceneScriptModel(config, vocab_size, n_slots, values)``; :func:`build_model` takes the vocabulary,
the slot table and the value table (``decoder.value_table``, read when ``config.value_features``)
from a tokenizer (a :class:`~sslang.language.Language` and a profile). The config is a frozen
dataclass with named presets (:data:`PRESETS`): ``tiny`` for tests, ``small`` for the shipped CPU
model, ``paper`` for the published size (d=512, 8 layers, 8 heads, ≈20M-parameter encoder).

:meth:`SceneScriptModel.step_function` gives the ``step`` that :func:`sslang.decoding.decode` calls,
so every generated sequence is grammar-constrained; :meth:`SceneScriptModel.generate` does both.

>>> import torch
>>> from sslang import load_language
>>> lang = load_language()
>>> model = build_model(PRESETS["tiny"], lang.tokenizer("native")).eval()
>>> voxels = VoxelBatch(torch.tensor([[0, 0, 0, 0], [0, 4, 0, 0]]), torch.zeros(2, 3), 1)
>>> out = model.generate(voxels, lang, max_length=30)
>>> len(out.scenes), int(out.tokens[0][-1]) == lang.tokenizer("native").stop
(1, True)
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import torch
import torch.nn.functional as F
from torch import nn

from sslang.automaton import Automaton, Prefix, build_automaton
from sslang.decoding import GREEDY, Decoded, Sampling, decode

from .decoder import Decoder, KVCache, value_table
from .encoder import VoxelEncoder
from .find import findables
from .refine import Refinable, RefineExamples, Refiner, refinables
from .view import viewables

if TYPE_CHECKING:
    from sslang.language import Language
    from sslang.tokenizer import Tokenizer

__all__ = [
    "DRAFT",
    "PRESETS",
    "ModelConfig",
    "RowDecoding",
    "SceneScriptModel",
    "VoxelBatch",
    "build_model",
    "config_from_dict",
    "next_token_targets",
]


@dataclass(frozen=True)
class ModelConfig:
    """Every size of the network. Vocabulary and slots come from the language, not from here."""

    d_model: int = 128
    n_layers: int = 3
    n_heads: int = 4
    d_ff: int = 512
    max_length: int = 2048
    dropout: float = 0.0
    enc_channels: tuple[int, ...] = (8, 16, 32, 64, 96)
    stem_kernel: int = 3
    enc_blocks: int = 1
    stem_blocks: int = 0
    groups: int = 8
    fourier_bands: int = 10
    extent_m: float = 25.6
    #: add the Fourier features of each value token's number to the decoder's input (the tokenizer's
    #: value table; see ``decoder.value_table``), through a projection that starts at zero
    value_features: bool = False
    #: each cross-attention head also reads the centroid and spread of the encoder tokens it attends
    #: to (``decoder.moment_features``: an opening's extents), through a map that starts at zero
    position_moments: bool = False
    #: width of the refiner (``neural.refine``): after decoding, each opening's and object's centre
    #: and sizes are read again from the encoder tokens around it; 0: no refiner
    refiner: int = 0
    #: encoder tokens the refiner reads around each entity
    refiner_neighbours: int = 48
    #: the refiner also searches along the decoded walls for the openings the decoder missed
    #: (``neural.find``); needs a refiner
    finder: bool = False
    #: the refiner also reads a picture of the scan around each opening (on its wall) and each wall
    #: end (from above) (``neural.view``): the 5 cm voxels where the 80 cm tokens blur an opening's
    #: edges and a wall's corners; needs a refiner
    view: bool = False

    def __post_init__(self) -> None:
        # A recipe's [model] table is TOML: "yes" for a switch or 0.5 for a width would otherwise
        # build a model silently (a non-empty string is true).
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            kind = {"bool": bool, "int": int, "float": (int, float)}.get(str(f.type))
            if kind is not None and (not isinstance(v, kind) or (kind is not bool and isinstance(v, bool))):
                raise ValueError(f"{f.name} must be {str(f.type).replace('bool', 'true or false')} (got {v!r})")
        if not isinstance(self.enc_channels, tuple) or not self.enc_channels:
            raise ValueError(
                f"enc_channels must be a list of encoder widths, one per level (got {self.enc_channels!r})"
            )
        at_least = dict(d_model=1, n_layers=1, n_heads=1, d_ff=1, max_length=2, enc_blocks=0, stem_blocks=0, groups=1)
        for name, low in {**at_least, "fourier_bands": 0}.items():
            if getattr(self, name) < low:
                raise ValueError(f"{name} must be at least {low} (got {getattr(self, name)})")
        if any(not isinstance(c, int) or isinstance(c, bool) or c < 1 for c in self.enc_channels):
            raise ValueError(f"enc_channels must be positive integers (got {list(self.enc_channels)})")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1) (got {self.dropout})")
        if self.stem_kernel < 1 or self.stem_kernel % 2 == 0:
            raise ValueError(f"stem_kernel must be an odd size (a submanifold convolution's; got {self.stem_kernel})")
        if not (math.isfinite(self.extent_m) and self.extent_m > 0):
            raise ValueError(f"extent_m must be a positive length in m (got {self.extent_m})")
        if self.refiner < 0 or self.refiner % 4:
            raise ValueError(f"refiner must be 0 (none) or a positive multiple of 4, its heads (got {self.refiner})")
        if self.refiner_neighbours < 1:
            raise ValueError(f"refiner_neighbours must be at least 1 (got {self.refiner_neighbours})")
        if self.finder and not self.refiner:
            raise ValueError("finder needs a refiner (refiner > 0): it reads the tokens as the refiner does")
        if self.view and not self.refiner:
            raise ValueError("view needs a refiner (refiner > 0): its heads add to the refiner's")
        if self.d_model % self.n_heads:
            raise ValueError(f"d_model {self.d_model} must be a multiple of n_heads {self.n_heads}")
        if any(c % self.groups for c in self.enc_channels) or (2 * self.enc_channels[-1]) % self.groups:
            raise ValueError(f"encoder widths {self.enc_channels} must be multiples of groups {self.groups}")

    def as_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["enc_channels"] = list(self.enc_channels)
        return d


def config_from_dict(d: dict[str, Any]) -> ModelConfig:
    """The inverse of :meth:`ModelConfig.as_dict`; unknown keys are an error naming them.

    >>> config_from_dict(PRESETS["tiny"].as_dict()) == PRESETS["tiny"]
    True
    """
    known = {f.name for f in dataclasses.fields(ModelConfig)}
    extra = sorted(set(d) - known)
    if extra:
        raise ValueError(f"unknown model config keys: {', '.join(extra)} (known: {', '.join(sorted(known))})")
    d = dict(d)
    if isinstance(d.get("enc_channels"), list):  # JSON and TOML have lists; anything else __post_init__ refuses
        d["enc_channels"] = tuple(d["enc_channels"])
    return ModelConfig(**d)


#: Tokens drafted ahead of each decoder call by default (``decode``'s ``draft``; a batch of one scene):
#: the fastest of 2-8 for the shipped model on this 2-core CPU, where a call of 7 positions costs 1.7-2
#: calls of one and keeps 2.3 tokens on average (benchmarks/bench_predict.py).
DRAFT = 6

#: Named sizes. ``small`` is sized for training on a 2-core CPU in about an hour (≈2.5M parameters):
#: on that machine the number of optimizer steps, not the width, limits what a model learns.
PRESETS: dict[str, ModelConfig] = {
    "tiny": ModelConfig(
        d_model=32,
        n_layers=2,
        n_heads=2,
        d_ff=64,
        max_length=512,
        enc_channels=(8, 16),
        stem_kernel=3,
        enc_blocks=1,
        stem_blocks=0,
        groups=4,
        fourier_bands=4,
    ),
    "small": ModelConfig(),
    "paper": ModelConfig(
        d_model=512,
        n_layers=8,
        n_heads=8,
        d_ff=2048,
        max_length=2048,
        enc_channels=(32, 64, 128, 256, 320),
        stem_kernel=7,
        enc_blocks=2,
        stem_blocks=1,
        groups=8,
    ),
}


@dataclass
class VoxelBatch:
    """Voxels of ``batch_size`` scenes: [N, 4] int64 (scene, x, y, z) and [N, 3] mean-xyz features."""

    coords: torch.Tensor
    features: torch.Tensor
    batch_size: int

    def to(self, device: Any) -> VoxelBatch:
        return VoxelBatch(self.coords.to(device), self.features.to(device), self.batch_size)


def voxel_positions(voxels: VoxelBatch) -> tuple[torch.Tensor, torch.Tensor]:
    """The voxels' positions [N, 3] (their points' mean, m, the model's frame) and scenes [N], as
    the refiner's view reads them."""
    return voxels.features[:, :3].float(), voxels.coords[:, 0]


class SceneScriptModel(nn.Module):
    """Encoder + decoder. ``forward`` is teacher forcing; ``generate`` is constrained decoding.
    ``values``: the tokenizer's value table, needed when ``config.value_features``; ``refine``: the
    language's refinable commands (:func:`~neural.refine.refinables`), needed when ``config.refiner``;
    ``find``: the commands the finder searches for (:func:`~neural.find.findables`), when ``config.finder``."""

    def __init__(
        self,
        config: ModelConfig,
        vocab_size: int,
        n_slots: int,
        values: torch.Tensor | None = None,
        refine: Sequence[Refinable] = (),
        find: Sequence[str] = (),
    ):
        super().__init__()
        if config.value_features and values is None:
            raise ValueError("value_features needs the tokenizer's value table (build_model passes it)")
        self.config = config
        self.vocab_size = vocab_size
        self.n_slots = n_slots
        c = config
        self.encoder = VoxelEncoder(
            c.enc_channels,
            c.d_model,
            stem_kernel=c.stem_kernel,
            blocks=c.enc_blocks,
            stem_blocks=c.stem_blocks,
            groups=c.groups,
            fourier_bands=c.fourier_bands,
            extent_m=c.extent_m,
            positions=c.position_moments,
        )
        self.decoder = Decoder(
            vocab_size,
            n_slots,
            c.d_model,
            c.n_layers,
            c.n_heads,
            c.max_length,
            c.d_ff,
            c.dropout,
            values=values if c.value_features else None,
            fourier_bands=c.fourier_bands,
            extent_m=c.extent_m,
            position_moments=c.position_moments,
        )
        self.refiner = (
            Refiner(
                c.d_model,
                refine,
                c.refiner,
                c.refiner_neighbours,
                find=find if c.finder else (),
                view=viewables(refine) if c.view else None,
            )
            if c.refiner
            else None
        )

    @classmethod
    def for_tokenizer(cls, config: ModelConfig, tokenizer: Tokenizer) -> SceneScriptModel:
        """A fresh model of ``config`` for a tokenizer's vocabulary, slots, value table and refinable
        commands (its config as given: :func:`build_model` also fits ``max_length`` to the tokenizer)."""
        lang = tokenizer.language
        find = [r.command for r in findables(lang)]
        return cls(config, tokenizer.vocab_size, tokenizer.n_slots, value_table(tokenizer), refinables(lang), find)

    def parameter_counts(self) -> dict[str, int]:
        """Parameters of the encoder, the decoder (and the refiner, when there is one), and in all."""
        counts = {"encoder": sum(p.numel() for p in self.encoder.parameters())}
        counts["decoder"] = sum(p.numel() for p in self.decoder.parameters())
        if self.refiner is not None:
            counts["refiner"] = sum(p.numel() for p in self.refiner.parameters())
        counts["total"] = sum(counts.values())
        return counts

    def encode(self, voxels: VoxelBatch, *, centres: bool = False) -> tuple[torch.Tensor, ...]:
        """Voxels → (memory [B, M, d], mask [B, M]); with ``centres``, also each token's cell centre
        [B, M, 3] (metres, the model's frame), which the refiner reads."""
        return self.encoder(voxels.coords, voxels.features, voxels.batch_size, centres=centres)

    def forward(
        self,
        voxels: VoxelBatch,
        tokens: torch.Tensor | None,
        slots: torch.Tensor | None,
        refine: RefineExamples | None = None,
        find: RefineExamples | None = None,
    ) -> Any:
        """[B, T] input tokens and slots → [B, T, V] next-token logits. With ``refine`` (examples of
        the scenes' entities), → (logits, the refiner's [E, 3 + S] output); with ``find`` too (anchors
        along walls, ``neural.find``), → (logits, that, the finder's [A, 3] output); ``tokens`` None
        skips the decoder (logits None: training the refiner alone)."""
        if refine is None:
            memory, mask = self.encode(voxels)
            return self.decoder(tokens, slots, memory, mask)
        if self.refiner is None:
            raise ValueError("this model has no refiner ([model] refiner = 0)")
        memory, mask, centres = self.encode(voxels, centres=True)
        logits = None if tokens is None else self.decoder(tokens, slots, memory, mask)
        refined = self.refiner(memory, mask, centres, refine, voxel_positions(voxels))
        if find is None:
            return logits, refined
        return logits, refined, self.refiner.find(memory, mask, centres, find)

    def loss(
        self, voxels: VoxelBatch, tokens: torch.Tensor, slots: torch.Tensor, lengths: torch.Tensor
    ) -> torch.Tensor:
        """Mean cross-entropy of every next token of the padded [B, T] targets (``lengths`` [B] real tokens)."""
        logits = self(voxels, tokens[:, :-1], slots[:, :-1])
        target, valid = next_token_targets(tokens, lengths)
        return F.cross_entropy(logits[valid].float(), target[valid])

    def step_function(self, memory: torch.Tensor, mask: torch.Tensor, *, use_cache: bool = True):
        """The ``step(tokens, slots, cache) -> (logits, cache)`` of :func:`sslang.decoding.decode` for
        these scenes. With ``use_cache`` only new positions run (a :class:`KVCache`); without, the
        whole prefix is recomputed every call (the release's way; for tests and benchmarks).

        ``memory`` holds one row per scene or one per sequence: with ``k`` times more sequences than
        scenes (beam search: scene ``i``'s beams are rows ``i * k`` to ``i * k + k - 1``), each scene's
        memory is repeated for its ``k`` rows. The cache reorders itself for beam search
        (:meth:`KVCache.reorder`), so no ``reorder_cache`` is needed. Both kinds also have the
        ``verify`` and ``rewind`` of ``decode``'s ``draft`` (drafted tokens checked in one call).
        """
        decoder = self.decoder

        def rows_for(n: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
            if n == memory.shape[0]:
                return memory, mask, None
            if n % memory.shape[0]:
                raise ValueError(f"{n} sequences for {memory.shape[0]} scenes: not a whole number per scene")
            k = n // memory.shape[0]
            scene = torch.arange(memory.shape[0], device=memory.device).repeat_interleave(k)
            return memory[scene], mask[scene], scene

        return _CachedStep(decoder, rows_for) if use_cache else _Recompute(decoder, rows_for)

    def row_model(self, rows: int) -> RowDecoding:
        """The model as a :class:`~sslang.decoding.RowModel` on ``rows`` rows, for
        :func:`sslang.decoding.decode_stream` (continuous batching): ``admit(row, voxels)`` encodes
        one scene (a :class:`VoxelBatch` of one) and starts its sequence in ``row``."""
        return RowDecoding(self, rows)

    @torch.no_grad()
    def generate(
        self,
        voxels: VoxelBatch,
        language_or_automaton: Language | Automaton,
        *,
        profile: str = "native",
        sampling: Sampling = GREEDY,
        max_length: int | Sequence[int] | None = None,
        seed: int = 0,
        origins: Sequence[Sequence[float]] | None = None,
        prefix: Prefix | Sequence[Prefix | None] | None = None,
        beam: int = 1,
        use_cache: bool = True,
        encoded: tuple[torch.Tensor, torch.Tensor] | None = None,
        draft: int = DRAFT,
    ) -> Decoded:
        """Constrained decoding of one scene per voxel set (:func:`sslang.decoding.decode`).

        ``origins`` (one (x, y, z) per scene: the shift of its voxels) go to ``decode``'s ``origin``:
        the mask then allows only coordinates that land inside the declared ranges once shifted back,
        and the scenes come back shifted by them (without: in the voxels' shifted frame).
        ``prefix`` (a Scene such as the known walls, in the same frame as the scenes, or tokens; one
        for all or one per scene) is completed rather than decoded from nothing; ``beam`` > 1 is
        beam search (greedy only), with the KV cache reordered between steps. With the cache, finished
        scenes leave the batch (``decode(compact=True)``). ``encoded``: :meth:`encode`'s result for
        ``voxels`` when already computed (several samples of one batch). ``draft``: tokens drafted
        ahead of each model call and checked in it (``decode``'s ``draft``: the same tokens in fewer
        calls; 0 = off), for a batch of one scene (not with beam search).
        """
        auto = (
            language_or_automaton
            if isinstance(language_or_automaton, Automaton)
            else build_automaton(language_or_automaton, profile)
        )
        cap = self.config.max_length if max_length is None else max_length
        if isinstance(cap, int):
            cap = min(cap, self.config.max_length, auto.max_length)
        memory, mask = self.encode(voxels) if encoded is None else encoded
        step = self.step_function(memory, mask, use_cache=use_cache)
        return decode(
            step,
            auto,
            voxels.batch_size,
            max_length=cap,
            sampling=sampling,
            seed=seed,
            device=voxels.coords.device,
            origin=None if origins is None else [tuple(float(x) for x in o) for o in origins],
            prefix=prefix,
            beam=beam,
            compact=use_cache,
            # Drafts pay for one sequence: with more rows a call keeps only the drafts all rows
            # agree on, and costs more per position (measured 1.3-1.6x slower at 2-8 rows).
            draft=draft if beam == 1 and voxels.batch_size == 1 else 0,
        )


class _CachedStep:
    """:meth:`SceneScriptModel.step_function` with the KV cache: each call runs the positions the
    cache has not seen; ``verify`` returns the logits after each of the last ``n`` of them, and
    ``rewind`` forgets positions (a rejected draft), which the next call then runs again."""

    def __init__(self, decoder: Decoder, rows_for: Any):
        self.decoder, self.rows_for = decoder, rows_for

    def _run(self, tokens: torch.Tensor, slots: torch.Tensor, cache: KVCache | None) -> tuple[torch.Tensor, KVCache]:
        if cache is None:
            mem, msk, scene = self.rows_for(tokens.shape[0])
            cache = self.decoder.new_cache(mem, msk, memory_rows=scene)
        return self.decoder.step(tokens[:, cache.length :], slots[:, cache.length :], cache), cache

    def __call__(self, tokens: torch.Tensor, slots: torch.Tensor, cache: KVCache | None):
        logits, cache = self._run(tokens, slots, cache)
        return logits[:, -1], cache

    def verify(self, tokens: torch.Tensor, slots: torch.Tensor, cache: KVCache | None, n: int):
        logits, cache = self._run(tokens, slots, cache)
        if logits.shape[1] < n:
            raise ValueError(f"{n} positions asked for, {logits.shape[1]} run")
        return logits[:, -n:], cache

    @staticmethod
    def rewind(cache: KVCache, length: int) -> KVCache:
        if not 0 <= length <= cache.length:
            raise ValueError(f"cannot rewind a cache of {cache.length} positions to {length}")
        cache.length = length  # the buffers keep the rest, overwritten by the next call
        return cache


class _Recompute:
    """:meth:`SceneScriptModel.step_function` without a cache (the release's loop): every call runs
    the whole prefix."""

    def __init__(self, decoder: Decoder, rows_for: Any):
        self.decoder, self.rows_for = decoder, rows_for

    def __call__(self, tokens: torch.Tensor, slots: torch.Tensor, cache: object):
        return self.verify(tokens, slots, cache, 1)[0][:, 0], cache

    def verify(self, tokens: torch.Tensor, slots: torch.Tensor, cache: object, n: int):
        mem, msk, _ = self.rows_for(tokens.shape[0])
        return self.decoder(tokens, slots, mem, msk)[:, -n:], cache

    @staticmethod
    def rewind(cache: object, length: int) -> object:
        return cache


class RowDecoding:
    """:meth:`SceneScriptModel.row_model`: rows of a :class:`~neural.decoder.RowCache`, each its own scene."""

    def __init__(self, model: SceneScriptModel, rows: int):
        self.model = model
        self.cache = model.decoder.new_row_cache(rows)

    @torch.no_grad()
    def admit(self, row: int, voxels: VoxelBatch | tuple[torch.Tensor, torch.Tensor]) -> None:
        """Start ``row`` on one scene: its voxels, or its ``(memory, mask)`` already encoded."""
        if isinstance(voxels, tuple):
            memory, mask = voxels
        elif voxels.batch_size != 1:
            raise ValueError(f"admit takes one scene's voxels, got a batch of {voxels.batch_size}")
        else:
            memory, mask = self.model.encode(voxels)
        self.model.decoder.admit(self.cache, row, memory[0][mask[0]])

    def keep(self, rows: torch.Tensor) -> None:
        self.cache.keep(rows)

    @torch.no_grad()
    def step(self, tokens: torch.Tensor, slots: torch.Tensor) -> torch.Tensor:
        return self.model.decoder.step_rows(tokens, slots, self.cache)


def next_token_targets(tokens: torch.Tensor, lengths: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Teacher forcing's targets for padded [B, T] ``tokens`` (inputs ``tokens[:, :-1]``): the [B, T-1]
    next tokens, and the mask of those that are real (``lengths`` [B] real tokens, START to STOP).

    >>> target, valid = next_token_targets(torch.tensor([[1, 5, 2, 0], [1, 2, 0, 0]]), torch.tensor([3, 2]))
    >>> target[valid].tolist()
    [5, 2, 2]
    """
    target = tokens[:, 1:]
    valid = torch.arange(target.shape[1], device=target.device)[None, :] < (lengths[:, None] - 1)
    return target, valid


def build_model(config: ModelConfig | str, tokenizer: Tokenizer) -> SceneScriptModel:
    """A fresh model for a tokenizer's vocabulary and slots (``config``: a ModelConfig or a preset name).

    >>> from sslang import load_language
    >>> m = build_model("tiny", load_language().tokenizer("native"))
    >>> m.vocab_size == load_language().tokenizer("native").vocab_size
    True
    """
    if isinstance(config, str):
        if config not in PRESETS:
            raise ValueError(f"unknown model preset '{config}' (presets: {', '.join(PRESETS)})")
        config = PRESETS[config]
    if config.max_length > tokenizer.max_length:
        config = dataclasses.replace(config, max_length=tokenizer.max_length)
    return SceneScriptModel.for_tokenizer(config, tokenizer)
