"""Terminal tables in the manner of the paper's Tables 2 (layout) and 3 (objects), and JSON.

>>> from sslang import load_language
>>> from sslang.metrics import evaluate, evaluate_scene
>>> gt = load_language().read("make_wall, id=0, a_x=0.0, a_y=0.0, a_z=0.0, b_x=4.0, b_y=0.0, "
...                           "b_z=0.0, height=2.5, thickness=0.0")
>>> print(layout_table(evaluate([evaluate_scene(gt, gt)])).splitlines()[4])
F1 @ 5 cm                        1.000   1.000
"""

from __future__ import annotations

import json

from .evaluate import Evaluation

__all__ = ["TABLE_THRESHOLDS_CM", "format_report", "layout_table", "not_scored_table", "object_table", "to_json"]

#: the thresholds printed as rows (JSON has all of them)
TABLE_THRESHOLDS_CM = (1, 2, 5, 10, 25, 50, 100)


def _num(v: float | None, digits: int = 3) -> str:
    return "-" if v is None else f"{v:.{digits}f}"


def _scenes(n: int) -> str:
    return f"{n} scene" + ("" if n == 1 else "s")


def _rows(header: list[str], rows: list[list[str]], first: int = 30, width: int = 8) -> str:
    """A table: each column as wide as its widest cell plus two spaces (at least ``width``), so
    that long class names never run together.

    >>> print(_rows(["t", "window", "curved_wall"], [["a", "1.000", "0.500"]], first=4))
    t     window  curved_wall
    -------------------------
    a      1.000        0.500
    """
    first = max(first, *(len(r[0]) + 2 for r in [header, *rows]))
    widths = [max(width, *(len(r[k]) + 2 for r in [header, *rows] if k < len(r))) for k in range(1, len(header))]
    lines = [header[0].ljust(first) + "".join(h.rjust(w) for h, w in zip(header[1:], widths, strict=True))]
    lines.append("-" * len(lines[0]))
    lines += [r[0].ljust(first) + "".join(c.rjust(w) for c, w in zip(r[1:], widths, strict=False)) for r in rows]
    return "\n".join(line.rstrip() if i > 1 else line for i, line in enumerate(lines))


def layout_table(ev: Evaluation) -> str:
    """Layout F1 per class at a few thresholds, average F1, entity-distance median and p90."""
    lay = ev.summary()["layout"]
    classes = lay["classes"]
    names = list(classes)
    t = lay["thresholds"]
    header = [f"Layout ({_scenes(lay['mean']['scenes'])})", *names, "mean"]
    rows = []
    mean = lay["mean"]["f1"]
    at = lay["mean"].get("f1_at") or {}
    shown = sorted({*(x for x in TABLE_THRESHOLDS_CM if x in t), *(float(k) for k in at)})
    for thr in shown:
        if f"{thr:g}" in at:  # an extra threshold (sslang eval --at), outside the average
            k = f"{thr:g}"
            cells = [_num(classes[c]["f1_at"][k]) for c in names]
            rows.append([f"F1 @ {thr:g} cm", *cells, _num(at[k])])
        else:
            i = t.index(thr)
            cells = [_num(classes[c]["f1"][i]) for c in names]
            rows.append([f"F1 @ {thr:g} cm", *cells, _num(None if mean is None else mean[i])])
    rows.append(
        [f"average F1 ({len(t)} thresholds)", *(_num(classes[c]["avg_f1"]) for c in names), _num(lay["mean"]["avg_f1"])]
    )
    rows.append(["distance median (cm)", *(_num(classes[c]["median_cm"], 1) for c in names), ""])
    rows.append(["distance p90 (cm)", *(_num(classes[c]["p90_cm"], 1) for c in names), ""])
    rows.append(["ground truth / predicted", *(f"{classes[c]['n_gt']}/{classes[c]['n_pred']}" for c in names), ""])
    return _rows(header, rows)


def object_table(ev: Evaluation, group: str = "objects") -> str:
    """Object (or part) F1 at IoU 0.25 / 0.5 per class, with AP when confidences were given."""
    g = ev.summary()[group]
    if g["scored_scenes"] == 0:
        return (
            f"{group.capitalize()}: not scored (no ground-truth scene has "
            f"{'make_bbox' if group == 'objects' else 'make_prim'}; --objects score counts predicted "
            "ones as false positives)"
        )
    ap = g.get("ap")
    header = [f"{group.capitalize()} ({_scenes(g['mean']['scenes'])})", "gt", "pred", "F1@.25", "F1@.5"]
    if ap:
        header += ["AP@.25", "AP@.5"]
    rows = []
    for cls, e in sorted(g["classes"].items(), key=lambda kv: (-kv[1]["n_gt"], kv[0])):
        row = [cls, str(e["n_gt"]), str(e["n_pred"]), _num(e["f1"][0]), _num(e["f1"][1])]
        if ap:
            a = e.get("ap")
            row += [_num(None if a is None else a[0]), _num(None if a is None else a[1])]
        rows.append(row)
    mean = g["mean"]["f1"] or [None, None]
    last = ["mean over classes, scenes", "", "", _num(mean[0]), _num(mean[1])]
    if ap:
        last += [_num(ap["map"][0]), _num(ap["map"][1])]
    rows.append(last)
    out = _rows(header, rows)
    if g.get("ap_note"):
        out += f"\n({g['ap_note']})"
    return out


def not_scored_table(ev: Evaluation) -> str:
    """The commands present in the scenes that are deliberately not scored, and why ("" if none)."""
    ns = ev.summary().get("not_scored") or {}
    if not ns:
        return ""
    lines = ["Not scored:"]
    for c, e in sorted(ns.items()):
        lines.append(
            f"  {c}: {e['n_gt']} in ground truth, {e['n_pred']} predicted, in {_scenes(int(e['scenes']))} "
            f"({e['reason']})"
        )
    return "\n".join(lines)


def format_report(ev: Evaluation) -> str:
    """The layout table, then the object table, then parts when any were scored, then the
    commands not scored."""
    parts = [layout_table(ev), object_table(ev, "objects")]
    if ev.summary()["parts"]["classes"]:
        parts.append(object_table(ev, "parts"))
    ns = not_scored_table(ev)
    if ns:
        parts.append(ns)
    return "\n\n".join(parts) + "\n"


def to_json(ev: Evaluation, *, per_scene: bool = True) -> str:
    """The summary (and per-scene rows) as JSON; undefined figures are null."""
    data = dict(ev.summary())
    if per_scene:
        data["per_scene"] = ev.per_scene()
    return json.dumps(data, indent=2, allow_nan=False, default=float)
