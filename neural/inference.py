"""Inference: point clouds (world coordinates) in, scenes (world coordinates) out.

:class:`Predictor` loads a checkpoint with its language, turns each (N, 3) cloud into the model's
input as training did (voxelized at 5 cm, shifted to the cloud's minimum corner), runs batched,
grammar-constrained decoding, and shifts every scene back to world coordinates. Each entity
comes with its log-probability (a confidence for ranking detections, e.g. for AP)::

    from sslang.neural.inference import Predictor
    from sslang.decoding import Sampling
    from sslang.ase import load_scene_folder

    predictor = Predictor.from_checkpoint("model.safetensors")
    cloud = load_scene_folder("data/scene_000001").points.xyz   # (N, 3), confidence-filtered
    [pred] = predictor.predict([cloud], sampling=Sampling(top_p=0.5), max_tokens=1024, seed=0)
    print(pred.scene.write(), pred.entity_logprobs)

>>> import tempfile, pathlib, numpy as np
>>> from sslang import load_language
>>> from sslang.neural.checkpoint import save_checkpoint
>>> from sslang.neural.model import build_model
>>> lang = load_language()
>>> path = pathlib.Path(tempfile.mkdtemp()) / "m.safetensors"
>>> _ = save_checkpoint(path, build_model("tiny", lang.tokenizer("native")), lang)
>>> predictor = Predictor.from_checkpoint(path)
>>> cloud = np.random.default_rng(0).uniform([10.0, 20.0, 0.0], [14.0, 23.0, 2.5], size=(500, 3))
>>> [p] = predictor.predict([cloud], max_tokens=40)
>>> len(p.scene) == len(p.entity_logprobs), p.origin.tolist() == cloud.min(axis=0).tolist()
(True, True)
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from sslang.automaton import build_automaton
from sslang.decoding import GREEDY, Sampling, StreamItem, decode_stream
from sslang.errors import SslangError
from sslang.language import Language
from sslang.scene import Scene
from sslang.values import Ref
from sslang.voxels import VOXEL_SIZE, Voxels, voxelize

from .checkpoint import load_checkpoint
from .find import finish_scenes
from .model import DRAFT, SceneScriptModel, VoxelBatch, voxel_positions
from .quantize import quantize_int8

__all__ = ["Prediction", "Predictor", "restore_prefix", "voxel_batch"]


@dataclass
class Prediction:
    """One decoded scene in world coordinates, with its per-entity and per-token log-probabilities."""

    scene: Scene  # refined, when the model has a refiner (``Predictor.refine``)
    entity_logprobs: np.ndarray  # one per entity of ``scene``
    tokens: np.ndarray  # as decoded: the refiner rewrites values in ``scene``, not tokens
    token_logprobs: np.ndarray
    origin: np.ndarray  # the world point the model's frame starts at (the cloud's minimum corner)
    voxels: int
    prefix_entities: int = 0  # the first entities of ``scene`` that came from the given prefix


def voxel_batch(voxel_sets: Sequence[Voxels]) -> VoxelBatch:
    """Voxels of several scenes (:func:`sslang.voxels.voxelize`) → the model's batched input.

    >>> v = voxelize(np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]))
    >>> voxel_batch([v, v]).coords.shape
    torch.Size([4, 4])
    """
    coords = [
        torch.cat([torch.full((len(v), 1), i, dtype=torch.int64), torch.from_numpy(v.coords.astype(np.int64))], 1)
        for i, v in enumerate(voxel_sets)
    ]
    feats = [torch.from_numpy(v.features.astype(np.float32)) for v in voxel_sets]
    return VoxelBatch(
        torch.cat(coords) if coords else torch.zeros((0, 4), dtype=torch.int64),
        torch.cat(feats) if feats else torch.zeros((0, 3)),
        len(voxel_sets),
    )


class Predictor:
    """A trained model with its language, ready to turn point clouds into scenes. ``int8=True``
    replaces the model's decoder layers by int8 ones, in place (:mod:`sslang.neural.quantize`; CPU only)."""

    def __init__(
        self,
        model: SceneScriptModel,
        language: Language,
        profile: str = "native",
        device: Any = None,
        *,
        int8: bool = False,
        refine: bool = True,
        find: bool = True,
    ):
        if int8 and device is not None and str(device).split(":")[0] != "cpu":
            raise SslangError(f"int8 weights are for decoding on the CPU (torch's int8 kernel), not on {device}")
        self.device = _device(device)
        self.model = model.to(self.device).eval()
        #: the decoder's linear layers hold int8 weights (:mod:`sslang.neural.quantize`)
        self.int8 = int8
        if int8:
            quantize_int8(self.model.decoder)
        self.language = language
        self.profile = profile
        self.automaton = build_automaton(language, profile)
        self.info: dict[str, Any] = {}
        #: decoded openings and objects are refined (:mod:`sslang.neural.refine`), when the model has a refiner
        self.refine = refine and model.refiner is not None
        #: openings the decoder missed are searched for along its walls (:mod:`sslang.neural.find`),
        #: when the model has a finder, before refining
        self.find = find and self.refine and model.config.finder

    @classmethod
    def from_checkpoint(
        cls,
        path: str | Path,
        *,
        language: Language | None = None,
        device: Any = None,
        int8: bool = False,
        refine: bool = True,
        find: bool = True,
    ) -> Predictor:
        """Load ``path`` (see :func:`~sslang.neural.checkpoint.load_checkpoint`): into its own
        language by default, or into ``language`` (remapped by meaning). ``int8``: decode with int8
        weights in the decoder's linear layers (:func:`~sslang.neural.quantize.quantize_int8`),
        faster for a large model on a CPU. ``refine``: use the model's refiner, when it has one;
        ``find``: and its finder, when it has one."""
        ck = load_checkpoint(path, language)
        p = cls(ck.model, ck.language, ck.profile, device, int8=int8, refine=refine, find=find)
        p.info = ck.info
        return p

    @property
    def target_order(self) -> str:
        """The entity order the model was trained on: ``canonical`` (``sslang train --order``'s
        default), or ``file`` for checkpoints trained before there was a choice."""
        return str((self.info.get("train_args") or {}).get("order", "file"))

    def in_target_order(self, scene: Scene) -> Scene:
        """``scene`` (a prefix of known entities) in the order the model was trained to write them."""
        return scene.canonical() if self.target_order == "canonical" else scene

    def voxelize(self, points: np.ndarray) -> Voxels:
        """A world-coordinate (N, 3) cloud → 5 cm voxels shifted to its minimum corner."""
        pts = np.asarray(points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise SslangError(f"a point cloud is an (N, 3) array, got shape {pts.shape}")
        if len(pts) == 0:
            raise SslangError("an empty point cloud")
        if not np.isfinite(pts).all():
            raise SslangError("the point cloud holds inf or nan")
        return voxelize(pts, VOXEL_SIZE)

    @torch.no_grad()
    def predict(
        self,
        points_list: Sequence[np.ndarray],
        *,
        sampling: Sampling = GREEDY,
        max_tokens: int | None = None,
        seed: int = 0,
        batch_size: int = 8,
        prefix: Scene | Sequence[Scene | None] | None = None,
        beam: int = 1,
        samples: int = 1,
        draft: int = DRAFT,
        continuous: bool = True,
    ) -> list[Prediction]:
        """Decode one scene per cloud, ``batch_size`` clouds at a time; scenes in world coordinates.

        ``max_tokens`` caps each sequence (default: the model's length); ``seed`` makes sampling
        reproducible (greedy ignores it). ``prefix`` (a Scene in world coordinates, say the known
        walls; one for every cloud or one per cloud, None for none) is completed: its entities come
        first in the result (``prefix_entities`` of them), in the model's :attr:`target_order`.
        ``beam`` > 1 is beam search (greedy only). ``samples`` > 1 draws that many sequences per
        cloud (one encoding) and keeps the one of the highest mean token log-probability. Otherwise,
        with more than one cloud, the batch is continuous (:meth:`predict_stream`). ``draft``: tokens
        drafted ahead of each decoder call and checked in it (the same scenes in fewer calls; 0 = off),
        where a scene decodes alone (``batch_size`` 1). ``continuous=False`` decodes fixed batches of
        ``batch_size`` instead, each until its longest scene ends (the same scenes, up to rounding).
        """
        if samples < 1:
            raise SslangError(f"samples must be >= 1, got {samples}")
        prefixes: list[Scene | None] | None = None
        if prefix is not None:
            prefixes = [prefix] * len(points_list) if isinstance(prefix, Scene) else list(prefix)
            if len(prefixes) != len(points_list):
                raise SslangError(f"{len(prefixes)} prefixes for {len(points_list)} point clouds")
        if continuous and beam == 1 and samples == 1 and batch_size > 1 and len(points_list) > 1:
            items = zip(points_list, prefixes or [None] * len(points_list), strict=True)
            done = dict(
                self.predict_stream(items, sampling=sampling, max_tokens=max_tokens, seed=seed, batch_size=batch_size)
            )
            return [done[k] for k in range(len(points_list))]
        if prefixes is not None:
            prefixes = [None if q is None else self.in_target_order(q) for q in prefixes]
        out: list[Prediction] = []
        for a in range(0, len(points_list), batch_size):
            voxels = [self.voxelize(p) for p in points_list[a : a + batch_size]]
            batch = voxel_batch(voxels).to(self.device)
            encoded = self.model.encode(batch, centres=self.refine)
            best: list[Prediction | None] = [None] * len(voxels)
            score = [-np.inf] * len(voxels)
            for k in range(samples):
                dec = self.model.generate(
                    batch,
                    self.automaton,
                    sampling=sampling,
                    max_length=max_tokens,
                    seed=seed + a + 7919 * k,
                    origins=[v.origin for v in voxels],
                    prefix=None if prefixes is None else prefixes[a : a + batch_size],
                    beam=beam,
                    encoded=encoded[:2],
                    draft=draft,
                )
                scenes, logprobs = self._finish(
                    dec.scenes, dec.entity_logprobs, encoded, [v.origin for v in voxels], dec.prefix_entities, batch
                )
                if prefixes is not None:
                    scenes = [
                        scene if q is None else restore_prefix(scene, dec.prefix_entities[i], q)
                        for i, (scene, q) in enumerate(zip(scenes, prefixes[a : a + batch_size], strict=True))
                    ]
                for i, v in enumerate(voxels):
                    lp = np.asarray(dec.token_logprobs[i], dtype=np.float64)
                    mean = float(lp.sum() / max(1, len(lp) - 1))
                    if best[i] is None or mean > score[i]:
                        score[i] = mean
                        best[i] = Prediction(
                            scenes[i],
                            logprobs[i],
                            dec.tokens[i],
                            dec.token_logprobs[i],
                            v.origin.copy(),
                            len(v),
                            dec.prefix_entities[i],
                        )
            out.extend(p for p in best if p is not None)
        return out

    def _finish(
        self,
        scenes: Sequence[Scene],
        logprobs: Sequence[np.ndarray],
        encoded: tuple[torch.Tensor, ...] | None,
        origins: Sequence[np.ndarray],
        keep: Sequence[int],
        voxels: VoxelBatch | None,
    ) -> tuple[list[Scene], list[np.ndarray]]:
        """Decoded scenes (and their entities' log-probabilities) → with the openings the finder
        adds, then refined; as they are without a refiner. ``encoded``: the encoder's (memory, mask,
        centres) of the scenes; ``keep``: each scene's prefix entities, which stay as given;
        ``voxels``: the scenes' (the refiner's view reads them)."""
        if not self.refine or encoded is None:
            return list(scenes), list(logprobs)
        return finish_scenes(
            self.model.refiner,
            scenes,
            logprobs,
            self.language,
            *encoded,
            origins,
            keep,
            self.find,
            None if voxels is None else voxel_positions(voxels),
        )

    @torch.no_grad()
    def predict_stream(
        self,
        items: Iterable[np.ndarray | tuple[np.ndarray, Scene | None]],
        *,
        sampling: Sampling = GREEDY,
        max_tokens: int | None = None,
        seed: int = 0,
        batch_size: int = 8,
        draft: int = DRAFT,
    ) -> Iterator[tuple[int, Prediction]]:
        """Decode a stream of clouds (each an (N, 3) array, or (cloud, prefix Scene or None)) with
        continuous batching: ``batch_size`` scenes decode together, and the moment one ends the next
        cloud is drawn from ``items``, voxelized, encoded and started in its row
        (:func:`sslang.decoding.decode_stream`). Yields ``(k, prediction)`` for the ``k``-th cloud
        as each ends, not in input order; a sample depends only on ``seed + k``. With ``batch_size``
        1 each cloud is decoded alone, with ``draft`` (see :meth:`predict`).

        >>> from sslang import load_language
        >>> from sslang.neural.model import build_model
        >>> lang = load_language()
        >>> predictor = Predictor(build_model("tiny", lang.tokenizer("native")), lang)  # untrained
        >>> rng = np.random.default_rng(0)
        >>> clouds = (rng.uniform(0, 3 + k, size=(300, 3)) for k in range(3))  # loaded lazily
        >>> sorted(k for k, _ in predictor.predict_stream(clouds, max_tokens=40, batch_size=2))
        [0, 1, 2]
        """
        if batch_size <= 1:  # one row: decode's loop, whose forced tokens skip the model
            for k, item in enumerate(items):
                points, prefix = _cloud_and_prefix(item)
                [p] = self.predict(
                    [points],
                    sampling=sampling,
                    max_tokens=max_tokens,
                    seed=seed + k,
                    batch_size=1,
                    prefix=[prefix],
                    draft=draft,
                )
                yield k, p
            return
        cap = self.model.config.max_length if max_tokens is None else max_tokens
        cap = min(int(cap), self.model.config.max_length, self.automaton.max_length)
        voxels: dict[int, Voxels] = {}  # of the scenes in flight only: a long stream holds no more
        encodings: dict[int, tuple[torch.Tensor, ...]] = {}  # the same, for the refiner
        given: dict[int, Scene] = {}  # the same: their prefixes, in target order

        def stream() -> Iterator[StreamItem]:
            for k, item in enumerate(items):
                points, prefix = _cloud_and_prefix(item)
                v = voxels[k] = self.voxelize(points)
                payload: Any = voxel_batch([v]).to(self.device)
                if self.refine:  # encoded here, once, for the row and for the refiner
                    encodings[k] = self.model.encode(payload, centres=True)
                    payload = encodings[k][:2]
                if prefix is not None:
                    given[k] = self.in_target_order(prefix)
                yield StreamItem(
                    payload=payload,
                    origin=tuple(float(x) for x in v.origin),
                    prefix=given.get(k),
                    seed=seed + k,
                )

        rows = self.model.row_model(batch_size)
        for k, dec in decode_stream(
            rows, self.automaton, stream(), batch_size, max_length=cap, sampling=sampling, device=self.device
        ):
            v = voxels.pop(k)
            encoded = encodings.pop(k, None)
            one = None if encoded is None else voxel_batch([v]).to(self.device)  # for the refiner's view
            [scene], [logprobs] = self._finish(
                dec.scenes, dec.entity_logprobs, encoded, [v.origin], dec.prefix_entities, one
            )
            if k in given:
                scene = restore_prefix(scene, dec.prefix_entities[0], given.pop(k))
            yield (
                k,
                Prediction(
                    scene,
                    logprobs,
                    dec.tokens[0],
                    dec.token_logprobs[0],
                    v.origin.copy(),
                    len(v),
                    dec.prefix_entities[0],
                ),
            )


def _device(name: Any) -> torch.device:
    """A torch device this torch can use, or an SslangError saying why not."""
    try:
        dev = torch.device(name) if name is not None else torch.device("cpu")
    except (RuntimeError, TypeError) as e:
        raise SslangError(f"--device {name}: not a torch device ({str(e).splitlines()[0]})") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise SslangError(f"--device {name}: this torch ({torch.__version__}) has no CUDA device")
    if dev.type == "mps" and not torch.backends.mps.is_available():
        raise SslangError(f"--device {name}: this torch ({torch.__version__}) has no MPS device")
    return dev


def restore_prefix(scene: Scene, count: int, prefix: Scene) -> Scene:
    """``scene``, whose first ``count`` entities were decoded from ``prefix`` (in the model's target
    order), with those entities exactly as the user wrote them: their values (not the tokens'
    5 cm grid) and their ids. What was decoded after them names them by those ids, and a decoded
    entity whose id a prefix entity of its command holds takes a free one.

    >>> from sslang import load_language
    >>> lang = load_language()
    >>> known = lang.read("make_wall, id=10, a_x=0.012, a_y=0.0, a_z=0.0, b_x=4.0, b_y=0.0, b_z=0.0, "
    ...                   "height=2.5, thickness=0.0")
    >>> decoded = lang.read(
    ...     "make_wall, id=0, a_x=0.0, a_y=0.0, a_z=0.0, b_x=4.0, b_y=0.0, b_z=0.0, height=2.5, thickness=0.0\\n"
    ...     "make_wall, id=1, a_x=4.0, a_y=0.0, a_z=0.0, b_x=4.0, b_y=3.0, b_z=0.0, height=2.5, thickness=0.0\\n"
    ...     "make_door, id=1000, wall0_id=0, wall1_id=-1, position_x=2.0, position_y=0.0, position_z=1.0, "
    ...     "width=0.9, height=2.0")
    >>> out = restore_prefix(decoded, 1, known)
    >>> [(e.id, e["a_x"]) for e in out.entities[:2]], out.entities[2]["wall0_id"]
    ([(10, 0.012), (1, 4.0)], 10)
    """
    if count == 0:
        return scene
    given = list(prefix.entities[:count])
    decoded = list(scene.entities)
    ids: dict[tuple[str, int], int] = {}  # (command, decoded id) -> id in the output
    held: dict[str, set[int]] = {}
    for g, e in zip(given, decoded[:count], strict=True):
        ids[(e.command, e.id)] = g.id
        held.setdefault(g.command, set()).add(g.id)
    rest = decoded[count:]
    taken = {c: set(v) for c, v in held.items()}
    for e in rest:
        if e.id not in held.get(e.command, ()):
            taken.setdefault(e.command, set()).add(e.id)
    for e in rest:
        if e.id in held.get(e.command, ()):
            new = max(taken[e.command]) + 1
            taken[e.command].add(new)
            ids[(e.command, e.id)] = new
    out = list(given)
    for e in rest:
        changes: dict[str, object] = {}
        if (e.command, e.id) in ids:
            changes["id"] = ids[(e.command, e.id)]
        for param in e.decl.params:
            t = param.type
            if isinstance(t, Ref):
                v = e[param.key]
                if v != t.none and (t.command, v) in ids:
                    changes[param.key] = ids[(t.command, v)]
        out.append(e.replace(**changes) if changes else e)
    return scene.replace(out)


def _cloud_and_prefix(item: np.ndarray | tuple[np.ndarray, Scene | None]) -> tuple[np.ndarray, Scene | None]:
    """An item of :meth:`Predictor.predict_stream`: a cloud, or (cloud, prefix or None)."""
    return item if isinstance(item, tuple) else (item, None)
