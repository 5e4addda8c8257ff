"""Training data: ASE-format scene folders as a torch Dataset, augmentation, bucketed batches.

Each scene folder (ours from ``sslang synth``, or a real ASE folder) holds
``ase_scene_language.txt`` and ``semidense_points.csv.gz``. Points are kept with the released
confidence filters, voxelized at 5 cm and shifted to the cloud's minimum corner, and the program is
tokenized in that shifted frame (``sslang tokenize --origin``). Both are cached on disk: voxels by
the points file, tokens by the language hash and profile, so a new language re-tokenizes but never
re-reads a cloud.

Targets are in canonical entity order by default (``order="canonical"``, the release's): each
command's entities sorted by their points, so that the first wall is the one nearest the
cloud's corner and not whichever the file listed first.

Augmentation applies one random yaw about z and a translation to the cloud (its voxel means,
re-voxelized) and to the program (:meth:`sslang.scene.Scene.transformed`, derived from the
declarations). Every random draw is seeded by (seed, epoch, scene index): a run is reproducible
and resumes bit for bit.

>>> import numpy as np
>>> bucket_batches(np.array([5, 50, 6, 49]), 2, seed=0, epoch=0)
[[2, 0], [1, 3]]
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from sslang.ase import LANGUAGE_FILE, POINTS_FILE, load_scene_folder, write_atomic
from sslang.errors import SslangError
from sslang.language import Language
from sslang.transform import command_transform
from sslang.voxels import VOXEL_SIZE, voxelize

from .find import find_examples
from .model import VoxelBatch
from .refine import RefineExamples, examples_from_scene

if TYPE_CHECKING:
    from sslang.scene import Scene

#: Entity orders of the training targets: ``canonical`` (the release's: each command's entities by
#: their points as (z, y, x), :meth:`sslang.scene.Scene.canonical`) or ``file`` (as written).
ORDERS = ("canonical", "file")

__all__ = [
    "ORDERS",
    "Augmentation",
    "Batch",
    "SceneDataset",
    "bucket_batches",
    "cache_root",
    "collate",
    "find_scene_folders",
    "toy_room",
]


def cache_root() -> Path:
    """Where voxels and tokens are cached: ``$SSLANG_CACHE``, else ``~/.cache/sslang``."""
    env = os.environ.get("SSLANG_CACHE")
    if env:
        return Path(env)
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "sslang"


def _folders_holding(root: Path, name: str) -> list[Path]:
    """The folders under ``root`` that hold a file ``name``, sorted, following links to folders (a
    subset of a dataset made of links to its scenes), each real folder once (a link back up is not
    walked again)."""
    seen: set[str] = set()
    out = []
    for here, dirs, files in os.walk(root, followlinks=True):
        real = os.path.realpath(here)
        if real in seen:
            dirs[:] = []
            continue
        seen.add(real)
        if name in files:
            out.append(Path(here))
    return sorted(out)


def find_scene_folders(roots: Sequence[str | Path]) -> list[Path]:
    """Scene folders (holding both the language file and the points) under each root, sorted.

    A root may itself be a scene folder. A root with none is an SslangError naming it.
    """
    out: list[Path] = []
    for r in roots:
        root = Path(r)
        if not root.is_dir():
            raise SslangError(f"{root}: not a folder")
        found = [root] if (root / LANGUAGE_FILE).is_file() else _folders_holding(root, LANGUAGE_FILE)
        found = [p for p in found if (p / POINTS_FILE).is_file() or (p / "semidense_points.csv").is_file()]
        if not found:
            raise SslangError(f"{root}: no scene folders ({LANGUAGE_FILE} with {POINTS_FILE})")
        out.extend(found)
    return out


@dataclass(frozen=True)
class Augmentation:
    """One random yaw and translation per sample.

    ``yaw``: "any" (uniform in [0, 2π)), "quarter" (multiples of 90°, for languages with
    axis-aligned boxes), or "none". ``translate``: the half-width (m) of a uniform xy shift.
    """

    yaw: str = "any"
    translate: float = 0.0

    def __post_init__(self) -> None:
        if self.yaw not in ("any", "quarter", "none"):
            raise ValueError(f"yaw augmentation must be any, quarter or none (got {self.yaw!r})")

    def draw(self, rng: np.random.Generator) -> tuple[float, tuple[float, float, float]]:
        if self.yaw == "any":
            yaw = float(rng.uniform(0.0, 2 * math.pi))
        elif self.yaw == "quarter":
            yaw = float(rng.integers(0, 4)) * math.pi / 2
        else:
            yaw = 0.0
        t = rng.uniform(-self.translate, self.translate, size=2) if self.translate > 0 else np.zeros(2)
        return yaw, (float(t[0]), float(t[1]), 0.0)

    @staticmethod
    def for_language(language: Language, translate: float = 0.0) -> Augmentation:
        """The "any" yaw when every command can follow any yaw, else "quarter" ("none" with a lone coordinate)."""
        rules = [command_transform(d) for d in language.commands.values()]
        if any(r.lone for r in rules):
            return Augmentation("none", translate)
        return Augmentation("quarter" if any(r.swaps for r in rules) else "any", translate)


def _file_key(path: Path) -> str:
    st = path.stat()
    return hashlib.sha256(f"{path.resolve()}\0{st.st_size}\0{st.st_mtime_ns}".encode()).hexdigest()[:32]


@dataclass
class _Entry:
    folder: Path
    voxel_file: Path
    n_voxels: int
    tokens: np.ndarray
    slots: np.ndarray
    origin: np.ndarray


class SceneDataset(torch.utils.data.Dataset):
    """Scene folders → voxels and token targets (see the module docstring).

    Items are dicts: ``coords`` [V, 3] int64, ``features`` [V, 3] float32, ``tokens`` and ``slots``
    [T] int64, ``origin`` (3,) float64 (world position of the shifted frame's zero), ``name``.
    Scenes that do not tokenize (a value out of range, too long for ``max_tokens``) are left out
    and listed in :attr:`skipped` with the reason. With ``refine``, items also hold ``refine``: the
    refiner's examples of the scene (:func:`~neural.refine.examples_from_scene`, points drawn off by
    a draw seeded like the augmentation's); with ``find`` (commands), ``find``: the finder's anchors
    along its walls (:func:`~neural.find.find_examples`), drawn alike.
    """

    def __init__(
        self,
        folders: Sequence[str | Path],
        language: Language,
        profile: str = "native",
        *,
        augmentation: Augmentation | None = None,
        seed: int = 0,
        max_tokens: int | None = None,
        cache_dir: str | Path | None = None,
        progress: bool = False,
        order: str = "canonical",
        min_seen: float = 0.0,
        workers: int = 1,
        refine: bool = False,
        find: Sequence[str] = (),
    ):
        if order not in ORDERS:
            raise SslangError(f"order must be one of {', '.join(ORDERS)} (got {order!r})")
        self.order = order
        self.language = language
        self.profile = profile
        self.tokenizer = language.tokenizer(profile)
        self.augmentation = augmentation
        self.seed = seed
        self.epoch = 0
        self.max_tokens = max_tokens or self.tokenizer.max_length
        self.cache = Path(cache_dir) if cache_dir is not None else cache_root()
        self.entries: list[_Entry] = []
        self.skipped: list[tuple[str, str]] = []
        self.min_seen = min_seen
        self.refine = refine
        self.find = tuple(find)
        #: scenes left out by ``min_seen``: (folder, share of walls, doors and windows the scan sees)
        self.unseen: list[tuple[str, float]] = []
        folders = [Path(f) for f in folders]
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=len(folders), unit="scene", desc="data", dynamic_ncols=True, leave=False)
        if workers > 1 and len(folders) > 1:
            self._prewarm(folders, workers, bar)
            if bar is not None:  # the loop below now reads the cache: quick, no bar needed
                bar.close()
                bar = None
        for f in folders:
            try:
                entry, share = self._prepare(f, seen=min_seen > 0)
            except SslangError as e:
                self.skipped.append((str(f), str(e).splitlines()[0]))
                entry, share = None, None
            if entry is not None and share is not None and share < min_seen:
                self.unseen.append((str(f), share))
                entry = None
            if entry is not None:
                if len(entry.tokens) > self.max_tokens:
                    self.skipped.append((str(f), f"{len(entry.tokens)} tokens > max_tokens {self.max_tokens}"))
                else:
                    self.entries.append(entry)
            if bar is not None:
                bar.update(1)
        if bar is not None:
            bar.close()

    # -- caching -------------------------------------------------------------------------
    def _prewarm(self, folders: list[Path], workers: int, bar: Any) -> None:
        """Fill the cache for ``folders`` in ``workers`` forked processes (a language cannot be
        pickled: the children inherit this dataset). Where fork is not available, nothing is done
        and the caller's loop prepares the scenes in this process."""
        import multiprocessing

        global _PREWARMING
        if "fork" not in multiprocessing.get_all_start_methods():
            return
        _PREWARMING = self
        try:
            ctx = multiprocessing.get_context("fork")
            with ctx.Pool(min(workers, len(folders))) as pool:
                for _ in pool.imap_unordered(_prewarm_one, folders, chunksize=8):
                    if bar is not None:
                        bar.update(1)
        finally:
            _PREWARMING = None

    def _prepare(self, folder: Path, *, seen: bool = False) -> tuple[_Entry, float | None]:
        """The scene's cached voxels and tokens, and with ``seen`` the share of its walls, doors
        and windows its (filtered) scan sees; the cloud is read at most once, and not at all when
        everything is cached."""
        pts = folder / POINTS_FILE
        if not pts.is_file():
            pts = folder / "semidense_points.csv"
        lang_file = folder / LANGUAGE_FILE
        for need, name in ((pts, POINTS_FILE), (lang_file, LANGUAGE_FILE)):
            if not need.is_file():
                raise SslangError(f"{folder}: no {name}")
        vkey = _file_key(pts)
        text_key = hashlib.sha256(lang_file.read_bytes()).hexdigest()[:32]
        loaded = None
        vfile = self.cache / "voxels" / vkey[:2] / f"{vkey}.npz"
        if not vfile.is_file():
            loaded = load_scene_folder(folder, self.language)
            cloud = loaded.points
            if cloud is None or len(cloud) == 0:
                raise SslangError(f"{folder}: no confident points")
            v = voxelize(cloud.xyz)
            vfile.parent.mkdir(parents=True, exist_ok=True)
            _save_npz(vfile, coords=v.coords, features=v.features, counts=v.counts, origin=v.origin)
        with np.load(vfile) as z:
            origin = z["origin"]
            n_voxels = len(z["coords"])
        tdir = self.cache / "tokens" / f"{self.language.hash[:16]}-{self.profile}-{self.order}"
        tfile = tdir / f"{text_key}-{vkey}.npz"
        if not tfile.is_file():
            scene = self._ordered(loaded.scene if loaded is not None else self.language.read_file(lang_file))
            seq = self.tokenizer.tokenize(scene, origin=tuple(origin))
            tdir.mkdir(parents=True, exist_ok=True)
            _save_npz(tfile, tokens=seq.tokens, slots=seq.slots)
        with np.load(tfile) as z:
            tokens, slots = z["tokens"], z["slots"]
        share = None
        if seen:
            sfile = self.cache / "seen" / vkey[:2] / f"{vkey}-{text_key}.json"
            if sfile.is_file():
                share = float(json.loads(sfile.read_text())["share"])
            else:
                from sslang.synth.coverage import coverage

                if loaded is None:
                    loaded = load_scene_folder(folder, self.language)
                xyz = loaded.points.xyz if loaded.points is not None else np.zeros((0, 3))
                c = coverage(loaded.scene, xyz)
                sfile.parent.mkdir(parents=True, exist_ok=True)
                write_atomic(sfile, json.dumps({"share": c.share, "seen": c.seen, "total": c.total}).encode())
                share = c.share
        return _Entry(folder, vfile, n_voxels, tokens, slots, origin), share

    def _ordered(self, scene: Scene) -> Scene:
        # After the augmentation: the order follows the rotated geometry, as the model sees it.
        return scene.canonical() if self.order == "canonical" else scene

    # -- items ---------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.entries)

    def lengths(self) -> np.ndarray:
        """Token length of every scene (augmentation keeps it)."""
        return np.array([len(e.tokens) for e in self.entries], dtype=np.int64)

    def voxel_counts(self) -> np.ndarray:
        return np.array([e.n_voxels for e in self.entries], dtype=np.int64)

    def set_epoch(self, epoch: int) -> None:
        """Augmentation draws depend on (seed, epoch, index)."""
        self.epoch = epoch

    def names(self) -> list[str]:
        return [str(e.folder) for e in self.entries]

    def __getitem__(self, index: int) -> dict[str, Any]:
        e = self.entries[index]
        with np.load(e.voxel_file) as z:
            coords, features = z["coords"], z["features"]
        tokens, slots, origin = e.tokens, e.slots, e.origin
        scene = None
        aug = self.augmentation
        if aug is not None and (aug.yaw != "none" or aug.translate > 0):
            rng = np.random.default_rng([self.seed, self.epoch, index])
            yaw, shift = aug.draw(rng)
            world = features.astype(np.float64) + origin
            c, s = math.cos(yaw), math.sin(yaw)
            rot = world.copy()
            rot[:, 0] = c * world[:, 0] - s * world[:, 1] + shift[0]
            rot[:, 1] = s * world[:, 0] + c * world[:, 1] + shift[1]
            v = voxelize(rot, VOXEL_SIZE)
            coords, features, origin = v.coords, v.features, v.origin
            scene = self._ordered(self.language.read_file(e.folder / LANGUAGE_FILE).transformed(yaw, shift))
            seq = self.tokenizer.tokenize(scene, origin=tuple(origin))
            tokens, slots = seq.tokens, seq.slots
        item = {
            "coords": torch.from_numpy(coords.astype(np.int64)),
            "features": torch.from_numpy(features.astype(np.float32)),
            "tokens": torch.from_numpy(tokens.astype(np.int64)),
            "slots": torch.from_numpy(slots.astype(np.int64)),
            "origin": np.asarray(origin, dtype=np.float64),
            "name": str(e.folder),
        }
        if (self.refine or self.find) and scene is None:
            scene = self.language.read_file(e.folder / LANGUAGE_FILE)
        if self.refine:
            rng = np.random.default_rng([self.seed, self.epoch, index, 11])
            item["refine"] = examples_from_scene(scene, self.language, origin, rng)
        if self.find:
            rng = np.random.default_rng([self.seed, self.epoch, index, 13])
            item["find"] = find_examples(scene, self.language, origin, rng, self.find)
        return item


#: The dataset a forked prewarm worker prepares scenes for.
_PREWARMING: SceneDataset | None = None


def _prewarm_one(folder: Path) -> None:
    ds = _PREWARMING
    # Whatever fails here, the parent prepares again, and reports it there as a left-out scene.
    with contextlib.suppress(Exception):
        ds._prepare(folder, seen=ds.min_seen > 0)  # type: ignore[union-attr]


def _save_npz(path: Path, **arrays: np.ndarray) -> None:
    import io

    buf = io.BytesIO()
    np.savez(buf, **arrays)
    write_atomic(path, buf.getvalue())


@dataclass
class Batch:
    """A collated batch: voxels, padded [B, T] tokens and slots, lengths, origins and names."""

    voxels: VoxelBatch
    tokens: torch.Tensor
    slots: torch.Tensor
    lengths: torch.Tensor
    origins: list[np.ndarray]
    names: list[str]
    refine: RefineExamples | None = None  # the refiner's examples, when the dataset makes them
    find: RefineExamples | None = None  # the finder's anchors, when the dataset makes them

    def to(self, device: Any) -> Batch:
        return Batch(
            self.voxels.to(device),
            self.tokens.to(device),
            self.slots.to(device),
            self.lengths.to(device),
            self.origins,
            self.names,
            None if self.refine is None else self.refine.to(device),
            None if self.find is None else self.find.to(device),
        )


def collate(items: Sequence[dict[str, Any]], pad: int = 0, pad_slot: int = 0) -> Batch:
    """Items of :class:`SceneDataset` → one :class:`Batch` (voxels get their scene index)."""
    coords = torch.cat(
        [
            torch.cat([torch.full((len(it["coords"]), 1), i, dtype=torch.int64), it["coords"]], 1)
            for i, it in enumerate(items)
        ]
    )
    features = torch.cat([it["features"] for it in items])
    lengths = torch.tensor([len(it["tokens"]) for it in items], dtype=torch.int64)
    width = int(lengths.max())
    tokens = torch.full((len(items), width), pad, dtype=torch.int64)
    slots = torch.full((len(items), width), pad_slot, dtype=torch.int64)
    for i, it in enumerate(items):
        tokens[i, : len(it["tokens"])] = it["tokens"]
        slots[i, : len(it["slots"])] = it["slots"]
    return Batch(
        VoxelBatch(coords, features, len(items)),
        tokens,
        slots,
        lengths,
        [it["origin"] for it in items],
        [it["name"] for it in items],
        RefineExamples.concat([it["refine"] for it in items]) if items and "refine" in items[0] else None,
        RefineExamples.concat([it["find"] for it in items]) if items and "find" in items[0] else None,
    )


def bucket_batches(
    lengths: np.ndarray,
    batch_size: int,
    *,
    seed: int,
    epoch: int,
    chunk: int = 32,
    voxels: np.ndarray | None = None,
) -> list[list[int]]:
    """Batches of indices for one epoch: shuffled, then sorted by token length (then voxel count)
    within chunks of ``chunk`` batches, so that a batch holds scenes of similar size; batches in
    shuffled order. Deterministic in (seed, epoch). A last incomplete batch is dropped (when there
    is a full one)."""
    rng = np.random.default_rng([seed, epoch, 7])
    order = rng.permutation(len(lengths))
    span = batch_size * chunk
    vox = np.zeros(len(lengths), dtype=np.int64) if voxels is None else np.asarray(voxels)
    batches = []
    for a in range(0, len(order), span):
        part = order[a : a + span]
        part = part[np.lexsort((-vox[part], -lengths[part]))]
        batches.extend(part[i : i + batch_size].tolist() for i in range(0, len(part), batch_size))
    if len(batches) > 1 and len(batches[-1]) < batch_size:
        batches = [b for b in batches if len(b) == batch_size]
    perm = rng.permutation(len(batches))
    return [batches[i] for i in perm]


def toy_room(
    folder: str | Path,
    width: float,
    depth: float,
    height: float = 2.5,
    *,
    corner: tuple[float, float] = (0.0, 0.0),
    door: bool = False,
    points_per_m2: float = 40.0,
    seed: int = 0,
    language: Language | None = None,
) -> Path:
    """Write one rectangular room as an ASE scene folder, with points sampled on its walls: a toy
    scene for smoke tests of a training setup (``sslang synth`` makes realistic ones).

    >>> import tempfile
    >>> f = toy_room(Path(tempfile.mkdtemp()) / "room", 4.0, 3.0)
    >>> sorted(p.name for p in f.iterdir())
    ['ase_scene_language.txt', 'semidense_points.csv.gz']
    """
    from sslang.ase import PointCloud, write_points
    from sslang.language import load_language

    lang = language or load_language()
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    x0, y0 = corner
    c = [(x0, y0), (x0 + width, y0), (x0 + width, y0 + depth), (x0, y0 + depth)]
    lines = []
    for i in range(4):
        (ax, ay), (bx, by) = c[i], c[(i + 1) % 4]
        lines.append(
            f"make_wall, id={i}, a_x={ax!r}, a_y={ay!r}, a_z=0.0, b_x={bx!r}, b_y={by!r}, b_z=0.0, "
            f"height={height!r}, thickness=0.0"
        )
    if door:
        lines.append(
            f"make_door, id=1000, wall0_id=0, wall1_id=-1, position_x={x0 + width / 2!r}, position_y={y0!r}, "
            "position_z=1.0, width=0.9, height=2.0"
        )
    text = "\n".join(lines) + "\n"
    lang.read(text)  # a toy scene is still a valid one
    rng = np.random.default_rng(seed)
    pts = []
    for i in range(4):
        (ax, ay), (bx, by) = c[i], c[(i + 1) % 4]
        length = math.hypot(bx - ax, by - ay)
        n = max(1, int(points_per_m2 * length * height))
        s, z = rng.random(n), rng.random(n) * height
        pts.append(np.stack([ax + s * (bx - ax), ay + s * (by - ay), z], axis=1))
    xyz = np.concatenate(pts)
    n = len(xyz)
    write_points(folder / POINTS_FILE, PointCloud(xyz, np.full(n, 5e-4), np.full(n, 5e-3)))
    write_atomic(folder / LANGUAGE_FILE, text.encode("utf-8"))
    return folder
