"""Pairing prediction files with ground-truth files, and reading them for evaluation.

Ground truth is a scene file, or a folder searched recursively for scene files (``*.txt``,
``*.ssl``). A file named ``ase_scene_language.txt`` is keyed by its folder (ASE layout:
``GT/<scene>/ase_scene_language.txt`` has key ``<scene>``), any other file by its path without
the suffix (flat layout: ``GT/<scene>.txt``). The prediction of key ``k`` is the first of
``PRED/k/ase_scene_language.txt``, ``PRED/k.txt``, ``PRED/k.ssl`` that exists. When both
arguments are files they are paired directly.

Predictions never stop an evaluation: a missing, empty or unreadable prediction counts as an
empty prediction with a warning (``lenient=True`` keeps the valid lines of a partly bad file
instead). Ground truth must be valid: its errors are collected and raised as one SceneError.

>>> import tempfile, pathlib
>>> root = pathlib.Path(tempfile.mkdtemp())
>>> for side in ("gt", "pred"):
...     _ = (root / side / "s1").mkdir(parents=True), (root / side / "s1" / ASE_NAME).write_text("")
>>> [(p.name, p.pred is not None) for p in pair_paths(root / "pred", root / "gt")[0]]
[('s1', True)]
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from ..errors import Diagnostic, SceneError, SslangError
from ..language import Language, load_language, read_scene_file
from ..scene import Scene
from .confidence import confidences
from .evaluate import Evaluation, SceneResult, Unannotated, evaluate, evaluate_scene

__all__ = ["ASE_NAME", "ScenePair", "evaluate_paths", "pair_paths", "read_prediction"]

ASE_NAME = "ase_scene_language.txt"
SUFFIXES = (".txt", ".ssl")


@dataclass(frozen=True)
class ScenePair:
    """One scene to score: its key, its ground-truth file, its prediction file (None: missing)."""

    name: str
    gt: Path
    pred: Path | None


def _key(path: Path, root: Path) -> str:
    rel = path.relative_to(root)
    return (rel.parent if path.name == ASE_NAME else rel.with_suffix("")).as_posix()


def _scene_files(root: Path) -> list[Path]:
    return sorted(p for p in root.rglob("*") if p.is_file() and p.suffix in SUFFIXES)


def _lookup(pred_root: Path, key: str) -> Path | None:
    for cand in (pred_root / key / ASE_NAME, pred_root / f"{key}.txt", pred_root / f"{key}.ssl"):
        if cand.is_file():
            return cand
    return None


def pair_paths(pred: str | Path, gt: str | Path) -> tuple[list[ScenePair], list[str]]:
    """The scene pairs of two files or two folders, and warnings (predictions with no ground truth).

    Raises FileNotFoundError when ``gt`` does not exist.
    """
    pred, gt = Path(pred), Path(gt)
    if not gt.exists():
        raise FileNotFoundError(f"{gt}: no such file or folder")
    if gt.is_dir() and (gt / ASE_NAME).is_file():  # one scene folder: its ground truth file
        gt = gt / ASE_NAME
    if gt.is_file():
        name = gt.parent.name if gt.name == ASE_NAME else gt.stem
        if pred.is_dir():
            return [ScenePair(name, gt, _lookup(pred, name))], []
        return [ScenePair(name, gt, pred if pred.is_file() else None)], []
    pairs = [
        ScenePair(k, f, _lookup(pred, k) if pred.is_dir() else None) for f in _scene_files(gt) for k in [_key(f, gt)]
    ]
    warnings = []
    if pred.is_dir():
        used = {p.pred.resolve() for p in pairs if p.pred is not None}
        extra = [f for f in _scene_files(pred) if f.resolve() not in used]
        if extra:
            shown = ", ".join(str(f) for f in extra[:3]) + (" …" if len(extra) > 3 else "")
            warnings.append(f"{len(extra)} prediction file(s) have no ground truth and were ignored: {shown}")
    elif pred.exists():
        warnings.append(f"{pred}: the ground truth is a folder, the prediction is not; every prediction is missing")
    return pairs, warnings


def read_prediction(
    lang: Language, path: Path | None, *, lenient: bool = False, trust_pragma: bool = False
) -> tuple[Scene | None, list[str]]:
    """A prediction scene (with the extensions its ``# ext:`` comment names), or None (an empty
    prediction) with warnings; never raises for bad input."""
    if path is None:
        return None, ["prediction missing: scored as empty"]
    try:
        scene = read_scene_file(path, lang, lenient=lenient, trust_pragma=trust_pragma)
    except SceneError as e:
        first = str(e.diagnostics[0]).splitlines()[0] if e.diagnostics else str(e)
        more = f" (and {len(e.diagnostics) - 1} more)" if len(e.diagnostics) > 1 else ""
        return None, [f"prediction unreadable, scored as empty: {first}{more}"]
    except OSError as e:
        return None, [f"{path}: prediction unreadable, scored as empty: {e.strerror or e}"]
    notes = [f"prediction: {str(w).splitlines()[0]}" for w in scene.warnings if "not a known" not in str(w)]
    if len(scene) == 0:
        notes.append(f"{path}: prediction empty")
    return scene, notes


def evaluate_paths(
    pred: str | Path,
    gt: str | Path,
    language: Language | None = None,
    *,
    lenient: bool = False,
    unannotated: Unannotated = "skip",
    on_scene: Callable[[ScenePair, Scene | None, Scene, SceneResult], None] | None = None,
    trust_pragma: bool = False,
    extra_cm: Sequence[float] = (),
) -> Evaluation:
    """Score prediction files against ground-truth files (two files, or two folders).

    ``on_scene`` is called after each scene (e.g. to draw overlays). Files are read with the
    extensions their ``# ext:`` comments name (``trust_pragma``: and may run the Python of those
    named by path); ``extra_cm`` are layout thresholds reported beside the paper's (:func:`evaluate`).
    Raises SceneError with every ground-truth diagnostic when some ground truth is invalid,
    FileNotFoundError when ``gt`` is missing, SslangError when it holds no scene.

    >>> import tempfile, pathlib
    >>> d = pathlib.Path(tempfile.mkdtemp())
    >>> _ = (d / "gt.txt").write_text("make_wall, id=0, a_x=0.0, a_y=0.0, a_z=0.0, b_x=4.0, b_y=0.0, "
    ...                               "b_z=0.0, height=2.5, thickness=0.0\\n")
    >>> ev = evaluate_paths(d / "missing.txt", d / "gt.txt")
    >>> ev.summary()["layout"]["mean"]["avg_f1"], ev.warnings
    (0.0, ['gt: prediction missing: scored as empty'])
    """
    lang = language or load_language()
    pairs, warnings = pair_paths(pred, gt)
    if not pairs:
        raise SslangError(f"{gt}: no ground-truth scene files (*.txt, *.ssl) found; nothing to score")
    results: list[SceneResult] = []
    gt_errors: list[Diagnostic] = []
    for pair in pairs:
        try:
            gt_scene = read_scene_file(pair.gt, lang, trust_pragma=trust_pragma)
        except SceneError as e:
            gt_errors.extend(e.diagnostics)
            continue
        except OSError as e:
            gt_errors.append(Diagnostic(str(pair.gt), 0, 0, f"ground truth unreadable: {e.strerror or e}"))
            continue
        pred_scene, notes = read_prediction(lang, pair.pred, lenient=lenient, trust_pragma=trust_pragma)
        conf = None
        if pred_scene is not None:
            try:
                conf = confidences(pred_scene)
            except ValueError as e:
                notes.append(f"{e}; confidences ignored")
                conf = [None] * len(pred_scene)
        result = evaluate_scene(
            pred_scene, gt_scene, pair.name, pred_confidences=conf, unannotated=unannotated, warnings=notes
        )
        warnings.extend(f"{pair.name}: {n}" for n in notes)
        results.append(result)
        if on_scene is not None:
            on_scene(pair, pred_scene, gt_scene, result)
    if gt_errors:
        raise SceneError(gt_errors)
    return evaluate(results, warnings, extra_cm=extra_cm)
