"""Per-entity confidences of a prediction file.

Two ways to attach a confidence to an entity, read in this order (the sidecar wins):

1. An end-of-line comment on the entity's line: ``# conf=0.93`` (a probability in [0, 1]) or
   ``# logp=-0.07`` (a natural-log probability ≤ 0, what sslang's decoder writes; the confidence
   is exp(logp)). Other words may share the comment: ``# logp=-0.07 tokens=10``.
2. A sidecar JSON file next to the prediction, named ``<prediction file>.conf.json``: either a
   list with one number per entity in file order, or an object mapping 1-based line numbers
   (as strings) to numbers. Numbers are confidences; wrap either form as ``{"logp": ...}`` to
   give log-probabilities instead.

Only the ranking matters for AP, so conf and logp give the same AP.

>>> from sslang import load_language
>>> scene = load_language().read(
...     "make_bbox, id=3000, class=chair, position_x=0.0, position_y=0.0, position_z=0.5, angle_z=0.0, "
...     "scale_x=1.0, scale_y=1.0, scale_z=1.0  # conf=0.25")
>>> confidences(scene)
[0.25]
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

from ..scene import Scene

__all__ = ["SIDECAR_SUFFIX", "confidences", "parse_comment", "sidecar_path"]

SIDECAR_SUFFIX = ".conf.json"
_KEY = re.compile(r"(?<![\w.])(conf|confidence|logp)\s*=\s*([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)")


def parse_comment(comment: str) -> float | None:
    """The confidence written in an end-of-line comment, or None.

    >>> parse_comment(" logp=-0.5 tokens=10"), parse_comment(" conf=0.9"), parse_comment(" nice chair")
    (0.6065306597126334, 0.9, None)
    """
    m = _KEY.search(comment)
    if m is None:
        return None
    v = float(m.group(2))
    return math.exp(min(v, 0.0)) if m.group(1) == "logp" else v


def sidecar_path(prediction: str | Path) -> Path:
    """Where the sidecar confidences of a prediction file live.

    >>> sidecar_path("out/scene_0.txt").as_posix()
    'out/scene_0.txt.conf.json'
    """
    p = Path(prediction)
    return p.with_name(p.name + SIDECAR_SUFFIX)


def confidences(scene: Scene, sidecar: str | Path | None = None) -> list[float | None]:
    """One confidence (or None) per entity of ``scene``, in order.

    ``sidecar`` defaults to :func:`sidecar_path` of the scene's file when that exists. A malformed
    sidecar raises ValueError with the file's name.
    """
    out = [parse_comment(e.comment) if e.comment else None for e in scene]
    if sidecar is None and scene.filename and not scene.filename.startswith("<"):
        candidate = sidecar_path(scene.filename)
        sidecar = candidate if candidate.is_file() else None
    if sidecar is None:
        return out
    try:
        data = json.loads(Path(sidecar).read_text(encoding="utf-8"))
        logp = isinstance(data, dict) and set(data) == {"logp"}
        if isinstance(data, dict) and set(data) in ({"logp"}, {"conf"}):
            data = next(iter(data.values()))
        if isinstance(data, list):
            if len(data) != len(out):
                raise ValueError(f"{len(data)} values for {len(out)} entities")
            values = dict(enumerate(data))
        elif isinstance(data, dict):
            by_line = {e.line: i for i, e in enumerate(scene)}
            values = {by_line[int(k)]: v for k, v in data.items() if int(k) in by_line}
        else:
            raise ValueError("expected a list or an object")
        for i, v in values.items():
            if v is not None:
                out[i] = math.exp(min(float(v), 0.0)) if logp else float(v)
    except (OSError, ValueError, TypeError) as e:
        raise ValueError(f"{sidecar}: bad confidences ({e})") from None
    return out
