"""Tokenizing folders of scenes into one ``.npz`` corpus, in worker processes.

The corpus holds every scene's tokens and slots concatenated (``tokens``,
``slots``), ``offsets`` (scene *i* is ``tokens[offsets[i]:offsets[i+1]]``), the
scene ``names`` (paths relative to the folder), the ``origins`` used, and the
``profile`` and ``language`` hash it was made with, so a training run can check it
was given tokens of its own language.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import SceneError, SslangError, TokenizeError
from .language import Language, load_language, read_scene_file, scene_language
from .output import atomic_path
from .scene import scene_paths

__all__ = ["CorpusSummary", "build_corpus", "load_corpus"]


@dataclass(frozen=True)
class CorpusSummary:
    """What :func:`build_corpus` wrote: scene and token counts, the scenes left out, the file."""

    scenes: int
    tokens: int
    skipped: tuple[str, ...]
    path: str

    def __str__(self) -> str:
        skipped = f", {len(self.skipped)} skipped" if self.skipped else ""
        return f"{self.path}: {self.scenes} scenes, {self.tokens} tokens{skipped}"


def _tokenize_chunk(args: tuple) -> list[tuple[str, object]]:
    extensions, profile, origin, paths = args
    lang = load_language(extensions)
    tok = lang.tokenizer(profile)
    out: list[tuple[str, object]] = []
    for p in paths:
        try:
            seq = tok.tokenize(read_scene_file(p, lang), origin=origin)
            out.append((p, (seq.tokens, seq.slots, seq.origin)))
        except (SceneError, TokenizeError) as e:
            out.append((p, f"{p}: {e}" if isinstance(e, TokenizeError) and not e.diagnostics else str(e)))
        except OSError as e:
            out.append((p, f"{p}: {e.strerror or e}"))
    return out


def build_corpus(
    language: Language,
    profile: str,
    folder: Path,
    output: Path,
    *,
    workers: int = 1,
    origin: Sequence[float] | None = None,
    skip_invalid: bool = False,
    progress: bool = True,
    overwrite: bool = True,
) -> CorpusSummary:
    """Tokenize every scene under ``folder`` into ``output`` (written atomically).

    An invalid scene fails the whole run with every message, unless ``skip_invalid``. With
    ``overwrite=False`` an existing ``output`` is an error (:class:`~sslang.output.OutputError`).

    >>> import tempfile, pathlib
    >>> from sslang import load_language
    >>> d = pathlib.Path(tempfile.mkdtemp())
    >>> _ = (d / "a.ssl").write_text("make_wall, id=0, a_x=0.0, a_y=0.0, a_z=0.0, b_x=3.0, b_y=0.0, "
    ...                              "b_z=0.0, height=2.5, thickness=0.0\\n")
    >>> print(build_corpus(load_language(), "native", d, d / "c.npz", progress=False).scenes)
    1
    >>> load_corpus(d / "c.npz")["names"].tolist()
    ['a.ssl']
    """
    paths = scene_paths(folder)
    if not paths:
        raise SslangError(f"{folder}: no scene files (*.ssl, *.txt) found")
    # One language for the whole corpus: the given one and every extension a file's
    # "# ext:" comment names (what sslang synth writes), so that every scene is tokenized.
    pragma_errors: dict[str, str] = {}
    for p in paths:
        try:
            with open(p, "rb") as f:
                head = f.read(1 << 16).decode("utf-8", errors="replace")
            language = scene_language(language, head, p)
        except SceneError as e:
            pragma_errors[str(p)] = str(e)
        except OSError as e:
            pragma_errors[str(p)] = f"{p}: {e.strerror or e}"
    chunk = max(1, min(256, len(paths) // max(1, workers * 4)))
    jobs = [
        (
            language.selection,
            profile,
            None if origin is None else tuple(origin),
            [str(p) for p in paths[i : i + chunk] if str(p) not in pragma_errors],
        )
        for i in range(0, len(paths), chunk)
    ]
    results: dict[str, object] = dict(pragma_errors)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(paths), unit="scene", desc="tokenize", dynamic_ncols=True)
    try:
        with ProcessPoolExecutor(max_workers=workers) if workers > 1 else nullcontext() as pool:
            for part in (map if pool is None else pool.map)(_tokenize_chunk, jobs):
                results.update(part)
                if bar is not None:
                    bar.update(len(part))
    finally:
        if bar is not None:
            bar.close()
    errors = [v for v in results.values() if isinstance(v, str)]
    if errors and not skip_invalid:
        raise SslangError(
            "\n".join(errors) + f"\n{len(errors)} of {len(paths)} scenes are invalid; nothing written "
            "(--skip-invalid writes the rest)"
        )
    good = [(str(p), results[str(p)]) for p in paths if not isinstance(results[str(p)], str)]
    tokens = [v[0] for _, v in good]  # type: ignore[index]
    offsets = np.zeros(len(good) + 1, dtype=np.int64)
    offsets[1:] = np.cumsum([len(t) for t in tokens])
    names = np.array([os.path.relpath(p, folder) for p, _ in good])
    with atomic_path(output, overwrite=overwrite) as tmp, open(tmp, "wb") as fh:
        np.savez(  # to a file object: numpy adds no suffix, and the temporary name is never a user's file
            fh,
            tokens=np.concatenate(tokens) if tokens else np.zeros(0, np.int32),
            slots=np.concatenate([v[1] for _, v in good]) if good else np.zeros(0, np.int32),  # type: ignore[index]
            offsets=offsets,
            names=names,
            origins=np.array([v[2] for _, v in good], dtype=np.float64).reshape(-1, 3),  # type: ignore[index]
            profile=np.array(profile),
            language=np.array(language.hash),
        )
    skipped = tuple(p for p in results if isinstance(results[p], str))
    return CorpusSummary(len(good), int(offsets[-1]), skipped, str(output))


def load_corpus(path: str | Path) -> dict[str, np.ndarray]:
    """The arrays of a corpus file (see the module docstring)."""
    with np.load(path) as z:
        return {k: z[k] for k in z.files}
