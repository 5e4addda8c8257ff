"""PNG figures: F1 against threshold per class, and floor-plan overlays of scenes.

Overlays use the compiler's renderer (``sslang.mesh.render.render_plan``) when it is installed; until
then, and if it fails, a simple matplotlib top view is drawn here. Either way the ground truth is
drawn in blue and the prediction in red (the renderer's ``scene`` and ``compare`` colours,
:data:`~sslang.mesh.render.COMPARE`); a missing prediction is said so in the title.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ..mesh.render import COMPARE, render_plan
from ..scene import Scene
from .boxes import rectangle
from .corners import entity_points, layout_class
from .evaluate import Evaluation

__all__ = ["OVERLAY_TITLE", "overlay_name", "plot_f1_curves", "plot_overlay"]

_COLOURS = {
    "wall": "tab:blue",
    "door": "tab:orange",
    "window": "tab:green",
    "curved_wall": "tab:purple",
    "wall_prim": "tab:brown",
    "pillar": "tab:pink",
}


def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def plot_f1_curves(ev: Evaluation, out_dir: str | Path) -> list[Path]:
    """``f1_layout.png`` (F1 against distance threshold) and, when objects were scored,
    ``f1_objects.png`` (F1 against IoU threshold, from the matched IoUs). Returns the files."""
    plt = _pyplot()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    lay = ev.summary()["layout"]
    fig, ax = plt.subplots(figsize=(6, 4))
    for cls, e in lay["classes"].items():
        ax.plot(
            lay["thresholds"],
            e["f1"],
            marker="o",
            ms=3,
            label=f"{cls} (avg {e['avg_f1']:.3f})",
            color=_COLOURS.get(cls),
        )
    if lay["mean"]["f1"] is not None:
        ax.plot(lay["thresholds"], lay["mean"]["f1"], "k--", label=f"mean (avg {lay['mean']['avg_f1']:.3f})")
    ax.set(
        xscale="log",
        xlabel="threshold (cm)",
        ylabel="F1",
        ylim=(0, 1.02),
        title=f"Layout F1, {_scenes(lay['mean']['scenes'])}",
    )
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out_dir / "f1_layout.png", dpi=120)
    plt.close(fig)
    written.append(out_dir / "f1_layout.png")
    if ev.summary()["objects"]["scored_scenes"]:
        written.append(_object_curves(ev, out_dir / "f1_objects.png", plt))
    return written


def _scenes(n: int) -> str:
    """``1 scene``, ``2 scenes``."""
    return f"{n} scene" + ("" if n == 1 else "s")


#: the title of a scene's overlay
OVERLAY_TITLE = "{name}: ground truth (blue), prediction (red)"


def _object_curves(ev: Evaluation, path: Path, plt) -> Path:
    t = np.linspace(0.05, 0.95, 19)
    curves: dict[str, list[np.ndarray]] = {}
    for s in ev.scenes:
        for cls, m in (s.objects or {}).items():
            curves.setdefault(cls, []).append(m.f1_curve(t))
    # Every class, most frequent first; a legend in columns beside the plot when there are many.
    order = sorted(curves, key=lambda c: (-len(curves[c]), c))
    cmap = plt.get_cmap("tab20")
    fig, ax = plt.subplots(figsize=(6 + 2 * (len(order) > 10), 4))
    for k, cls in enumerate(order):
        ls = "-" if k < 20 else "--"
        ax.plot(t, np.mean(curves[cls], axis=0), label=cls, color=cmap(k % 20), ls=ls)
    ax.set(xlabel="IoU threshold", ylabel="F1", ylim=(0, 1.02), title=f"Object F1 ({len(order)} classes)")
    ax.grid(alpha=0.3)
    if len(order) > 10:
        ax.legend(fontsize=6, ncol=1 + len(order) // 20, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    else:
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def overlay_name(name: str) -> str:
    """A file name for a scene's overlay.

    >>> overlay_name("ase/scene 0")
    'overlay_ase_scene_0.png'
    """
    return "overlay_" + re.sub(r"[^A-Za-z0-9_.-]+", "_", name).strip("_") + ".png"


def plot_overlay(pred: Scene | None, gt: Scene, out_path: str | Path, title: str = "") -> Path:
    """Draw the prediction over the ground truth (top view) into ``out_path``; ``pred=None`` (a
    missing or unreadable prediction) draws the ground truth alone and says so in the title."""
    out_path = Path(out_path)
    if pred is None:
        title = (title + " — " if title else "") + "no prediction (scored as empty)"
    try:
        empty = Scene([], gt.language, filename="<no prediction>")
        render_plan(gt, out_path, compare=pred if pred is not None else empty, title=title)
        return out_path
    except Exception:  # a renderer failure must not stop an evaluation: fall back
        pass
    return _fallback_overlay(pred, gt, out_path, title)


def _fallback_overlay(pred: Scene | None, gt: Scene, out_path: Path, title: str) -> Path:
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 6))
    for scene, is_gt in ((gt, True), (pred, False)):
        if scene is None:
            continue
        walls = scene.of("make_wall")
        for e in scene:
            cls = layout_class(e.command)
            colour = COMPARE[0] if is_gt else COMPARE[1]
            if cls is not None:
                pts = entity_points(e, walls)
                if cls == "curved_wall":
                    base = pts[: len(pts) // 2]
                elif len(pts) == 8:  # cuboids: their footprint
                    base = pts[[0, 1, 3, 2, 0]]
                else:
                    base = pts[:2]
                lw = {"wall": 1.5, "curved_wall": 1.5}.get(cls, 4.0)
                ax.plot(
                    base[:, 0],
                    base[:, 1],
                    color=colour,
                    lw=lw + (1.5 if is_gt else 0),
                    alpha=0.9,
                    solid_capstyle="butt",
                )
            elif e.command == "make_bbox":
                r = rectangle(
                    float(e["position_x"]),
                    float(e["position_y"]),
                    float(e["angle_z"]),  # type: ignore[arg-type]
                    float(e["scale_x"]),
                    float(e["scale_y"]),
                )  # type: ignore[arg-type]
                xs, ys = zip(*[*r, r[0]], strict=True)
                ax.plot(xs, ys, color=colour, lw=0.8)
    ax.set_aspect("equal")
    ax.set_title(title or "ground truth (blue) vs prediction (red)", fontsize=9)
    ax.grid(alpha=0.2)
    fig.tight_layout()
    fig.savefig(out_path, dpi=100)
    plt.close(fig)
    return out_path
