"""Synthetic datasets: one ASE-format folder per scene, a manifest, resumable and parallel.

A dataset folder holds ``manifest.json`` (format, seed, language hash,
extensions, options, and totals over the finished scenes) and one folder per
scene, ``scene_000000`` …, each with ``ase_scene_language.txt``,
``semidense_points.csv.gz``, ``trajectory.csv`` and ``scene.json`` (its counts),
written last: a scene folder with ``scene.json`` is finished, anything else is
redone. Every file is written atomically. Scene *k* depends only on the seed,
*k* and the language, never on how many workers or shards made it, so a run
can be split across processes (``workers``) and machines (``shard``: every
*n*-th scene) and resumed after an interruption, with byte-identical results.

>>> import tempfile, pathlib
>>> out = pathlib.Path(tempfile.mkdtemp()) / "data"
>>> summary = synthesize(out, 1, seed=5, points=False, progress=False)
>>> summary.done, sorted(p.name for p in (out / "scene_000000").iterdir())
(1, ['ase_scene_language.txt', 'scene.json', 'trajectory.csv'])
>>> synthesize(out, 1, seed=5, points=False, progress=False).skipped
1
"""

from __future__ import annotations

import hashlib
import json
import re
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from ..ase import LANGUAGE_FILE, POINTS_FILE, TRAJECTORY_FILE, write_atomic, write_points, write_trajectory
from ..errors import SslangError
from ..language import load_language
from ..output import check_folder, is_temporary, remove_stale_temporaries
from .styles import DEFAULT_STYLE, get_style, make_scene
from .walk import rooms_of

__all__ = ["FORMAT", "MARKER", "Summary", "generate_scene", "scene_dir", "synthesize"]

FORMAT = "sslang-synth-1"
MARKER = "scene.json"
MANIFEST = "manifest.json"


def scene_dir(root: str | Path, index: int) -> Path:
    """The folder of scene ``index``."""
    return Path(root) / f"scene_{index:06d}"


@dataclass
class Summary:
    """What a run did, and where the time went (seconds, summed over scenes)."""

    done: int = 0
    skipped: int = 0
    timings: dict[str, float] = field(default_factory=dict)

    def __str__(self) -> str:
        t = ", ".join(f"{k} {v:.1f}s" for k, v in self.timings.items())
        return f"{self.done} scene(s) written, {self.skipped} already there" + (f" ({t})" if t else "")


def generate_scene(
    root: str | Path,
    index: int,
    seed: int,
    extensions: Sequence[str] = (),
    *,
    points: bool = True,
    style: str = DEFAULT_STYLE,
    objects: str | None = None,
) -> dict[str, object]:
    """Make scene ``index`` of the dataset under ``root``; returns its counts and stage timings.

    ``extensions`` are names or ``.lark`` paths (:attr:`~sslang.language.Language.selection`);
    the scene file starts with an ``# ext:`` comment naming them, so that every tool reading it
    finds its language without ``--ext``. ``style`` and ``objects``: :mod:`sslang.synth.styles`.
    """
    lang = load_language(tuple(extensions))
    timings: dict[str, float] = {}
    made = make_scene(get_style(style, objects=objects), lang, seed, index, points=points, timings=timings)
    scene, traj, cloud = made.target, made.trajectory, made.cloud
    text = pragma_line(lang.selection) + scene.write()
    clock = time.perf_counter()
    folder = scene_dir(root, index)
    folder.mkdir(parents=True, exist_ok=True)
    write_atomic(folder / LANGUAGE_FILE, text.encode("utf-8"))
    write_trajectory(folder / TRAJECTORY_FILE, traj)
    if cloud is not None:
        write_points(folder / POINTS_FILE, cloud)
    counts: dict[str, int] = {c: len(scene.of(c)) for c in lang.commands}
    info = {
        "index": index,
        "seed": seed,
        "language": lang.hash,
        "language_sha256": hashlib.sha256(text.encode("utf-8")).hexdigest(),
        "entities": counts,
        "rooms": _rooms(scene),
        "tokens": len(lang.tokenizer("native").tokenize(scene)),
        "frames": len(traj),
        "points": 0 if cloud is None else len(cloud),
        "points_confident": 0 if cloud is None else len(cloud.filtered()),
    }
    write_atomic(folder / MARKER, (json.dumps(info, indent=1, sort_keys=True) + "\n").encode("utf-8"))
    timings["writing"] = time.perf_counter() - clock
    return {"index": index, "timings": timings}


def pragma_line(selection: Sequence[str]) -> str:
    """The ``# ext:`` comment naming a selection of extensions ("" for the base language).

    >>> pragma_line(("prim", "/data/ext/stairs.lark"))
    '# ext: prim /data/ext/stairs.lark\\n'
    """
    if not selection:
        return ""
    bad = [s for s in selection if not re.fullmatch(r"[\w./\\-]+", s)]
    if bad:
        raise SslangError(
            f"extension path {bad[0]!r} cannot be named in a '# ext:' comment (letters, digits, '_', '.', '/', "
            "'\\' and '-' only): move the extension to such a path"
        )
    return "# ext: " + " ".join(selection) + "\n"


def _rooms(scene) -> int:
    return len(rooms_of(scene))


def _job(args: tuple) -> dict[str, object]:
    root, index, seed, extensions, points, style, objects = args
    return generate_scene(root, index, seed, extensions, points=points, style=style, objects=objects)


def _manifest(
    seed: int, extensions: Sequence[str], points: bool, style: str = DEFAULT_STYLE, objects: str | None = None
) -> dict[str, object]:
    lang = load_language(tuple(extensions))
    pragma_line(lang.selection)  # every extension can be named in the scenes' "# ext:" comment
    return {
        "format": FORMAT,
        "seed": seed,
        "language": lang.hash,
        #: names and absolute .lark paths: load_language(manifest["extensions"]) is the same language
        "extensions": list(lang.selection),
        "points": points,
        "style": style,
        "objects": get_style(style, objects=objects).objects,
    }


def _check_target(root: Path, want: dict[str, object]) -> None:
    """Refuse any non-empty folder that is not this same dataset (never touch a user's files)."""
    if not root.exists():
        return
    if not root.is_dir():
        raise SslangError(f"{root}: exists and is not a folder")
    if not any(not is_temporary(p.name) for p in root.iterdir()):
        return  # empty, or only what a run killed while writing its first manifest left
    m = root / MANIFEST
    if not m.is_file():
        raise SslangError(f"{root}: not empty and not an sslang dataset (no {MANIFEST}); refusing to write there")
    try:
        have = json.loads(m.read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:
        raise SslangError(f"{m}: unreadable ({e}); refusing to write there") from None
    if have.get("format") != FORMAT:
        raise SslangError(f"{root}: not an sslang dataset ({MANIFEST} has format {have.get('format')!r})")
    if have.get("language") != want["language"] and have.get("extensions") == want["extensions"]:
        raise SslangError(
            f"{root}: the language changed since this dataset was started: the same extensions "
            f"({', '.join(want['extensions']) or 'base'}) now have other declarations or module source "
            f"(hash {str(have.get('language'))[:12]} in {MANIFEST}, {str(want['language'])[:12]} now). Resuming would "
            "mix scenes of the old and new samplers: use another --out, or restore the extension"
        )
    for key in ("seed", "language", "points", "style", "objects"):
        if have.get(key) != want[key]:
            raise SslangError(
                f"{root}: a dataset made with {key}={have.get(key)!r}; this run has {key}={want[key]!r} "
                "(use another --out, or the same options)"
            )


def _write_manifest(root: Path, base: dict[str, object]) -> None:
    totals: dict[str, int] = {}
    scenes = 0
    for marker in sorted(root.glob(f"scene_*/{MARKER}")):
        try:
            info = json.loads(marker.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            continue
        scenes += 1
        for k in ("points", "points_confident", "frames", "rooms", "tokens"):
            totals[k] = totals.get(k, 0) + int(info.get(k, 0))
        for c, n in info.get("entities", {}).items():
            totals[c] = totals.get(c, 0) + int(n)
    data = {**base, "scenes": scenes, "counts": dict(sorted(totals.items()))}
    write_atomic(root / MANIFEST, (json.dumps(data, indent=1, sort_keys=True) + "\n").encode("utf-8"))


def synthesize(
    out: str | Path,
    scenes: int,
    seed: int = 0,
    extensions: Sequence[str] = (),
    *,
    workers: int = 1,
    shard: tuple[int, int] = (0, 1),
    points: bool = True,
    progress: bool = True,
    style: str = DEFAULT_STYLE,
    objects: str | None = None,
) -> Summary:
    """Make scenes ``0 .. scenes-1`` (those of ``shard`` = (k, n): every index ≡ k mod n) under ``out``.

    Finished scenes are skipped. ``workers`` > 1 spreads scenes over processes.
    """
    k, n = shard
    if not (n >= 1 and 0 <= k < n):
        raise SslangError(f"shard must be K/N with 0 <= K < N (got {k}/{n})")
    if scenes < 0:
        raise SslangError(f"scenes must be >= 0 (got {scenes})")
    root = Path(out)
    base = _manifest(seed, extensions, points, style, objects)
    _check_target(root, base)
    check_folder(root)  # made with its parents; OutputError (not a traceback) when it cannot be written
    if not (root / MANIFEST).exists():
        _write_manifest(root, base)
    mine = [i for i in range(scenes) if i % n == k]
    todo = [i for i in mine if not (scene_dir(root, i) / MARKER).is_file()]
    # A kill mid-write leaves .NAME.tmpPID files: in the root, or in a scene not finished (its marker
    # is written last). Remove those whose process is gone (a live shard's are its own).
    for folder in (root, *(scene_dir(root, i) for i in todo)):
        remove_stale_temporaries(folder)
    summary = Summary(skipped=len(mine) - len(todo))
    jobs = [(str(root), i, seed, tuple(base["extensions"]), points, style, objects) for i in todo]  # type: ignore[arg-type]
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(jobs), unit="scene", desc="synth", dynamic_ncols=True)
    try:
        if workers > 1 and len(jobs) > 1:
            import multiprocessing as mp

            # spawn: manifold3d's thread pool does not survive fork
            with mp.get_context("spawn").Pool(min(workers, len(jobs))) as pool:
                for r in pool.imap_unordered(_job, jobs):
                    _tally(summary, r, bar)
        else:
            for job in jobs:
                _tally(summary, _job(job), bar)
    finally:
        if bar is not None:
            bar.close()
        _write_manifest(root, base)
    return summary


def _tally(summary: Summary, result: dict[str, object], bar) -> None:
    summary.done += 1
    for key, v in result["timings"].items():  # type: ignore[union-attr]
        summary.timings[key] = summary.timings.get(key, 0.0) + float(v)
    if bar is not None:
        bar.update(1)
