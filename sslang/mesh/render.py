"""Pictures of scenes for people: floor plans and 3D views (matplotlib, Agg backend).

The floor plan draws what the compiler would build, seen from above: walls
filled, openings cut, doors with their leaf and swing arc, windows as a double
line, object boxes outlined and labelled by class, the footprint of any other
command's parts (pillars, curved walls, object parts), a scale bar and a
legend. ``compare`` overlays a second scene in another colour (ground truth vs
prediction); ``points`` overlays a point cloud.

>>> import tempfile, pathlib
>>> from sslang import load_language
>>> scene = load_language().read("make_wall, id=0, a_x=0.0, a_y=0.0, a_z=0.0, b_x=4.0, b_y=0.0, "
...                              "b_z=0.0, height=2.5, thickness=0.0")
>>> out = pathlib.Path(tempfile.mkdtemp()) / "plan.png"
>>> render_plan(scene, out, title="one wall").stat().st_size > 1000
True
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..ase import AseFolder, load_points, load_scene_folder
from ..errors import SslangError
from .compiler import CompileOptions, class_color, command_color, geometry_parts, geometry_table
from .context import Context, is_wall_like
from .geometry import Part

if TYPE_CHECKING:
    from matplotlib.axes import Axes

    from ..scene import Entity, Scene
    from .compiler import CompiledScene

__all__ = ["load_points", "plot_plan", "render_3d", "render_folder", "render_loaded_folder", "render_plan"]

WALL_FILL = "#b8b8b0"
WALL_EDGE = "#3a3a3a"
DOOR = "#8c5a2b"
WINDOW = "#2b7bb9"
TRAJECTORY = "#e6007e"
#: Parts whose bottom is this far (m) above the floor are drawn dashed (beams, wall cabinets).
OVERHEAD = 1.2
#: Colours of the first and second scene in comparisons (ground truth, prediction).
COMPARE = ("#1f4e9c", "#d1392b")


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _rgb(c: Sequence[int]) -> tuple[float, float, float]:
    return (c[0] / 255, c[1] / 255, c[2] / 255)


def plot_plan(
    ax: Axes,
    scene: Scene,
    color: str | None = None,
    label: str | None = None,
    *,
    labels: bool = True,
    options: CompileOptions | None = None,
) -> dict[str, tuple[float, float, float]]:
    """Draw the floor plan of ``scene`` on ``ax``; returns the colour of each extension command
    drawn in its own colour (for the legend).

    With ``color`` everything is drawn in that one colour (for overlays) and
    ``label`` names the scene in the legend; without, walls are grey, doors
    brown, windows blue, boxes coloured by class and an extension's commands
    (not walls, not joined to a wall or box) in their ``COLOR``. ``labels``
    writes class and command names at their centres. ``options``: the compile options the plan
    is drawn with (a wall written with thickness 0 takes their ``default_thickness``; boxes their
    ``bbox_style``); leaves, panes and slabs are never drawn.
    """
    from matplotlib.patches import Arc, Polygon

    table = geometry_table(scene.language)
    base = options or CompileOptions()
    ctx = Context(scene, dataclasses.replace(base, door_leaves=False, window_panes=False, slabs=False))
    mono = color is not None
    wall_fill = color if mono else WALL_FILL
    wall_alpha = 0.35 if mono else 1.0
    edge = color if mono else WALL_EDGE
    z_wall, z_open, z_obj = 2, 3, 4
    cut_regions = []
    first_wall = True
    walls = scene.of("make_wall")
    floor = min((min(float(w["a_z"]), float(w["b_z"])) for w in walls), default=-math.inf)
    own_style: dict[str, tuple[float, float, float]] = {}
    for e in scene:
        fn = table[e.command]
        parts = geometry_parts(fn, e, ctx) if fn is not None else []
        parts = [p for p in parts if not p.problem()]
        if e.command in ("make_door", "make_window"):
            for p in parts:
                if p.role == "cut":
                    cut_regions.append((e, p))
            continue
        if parts and _drawn_in_own_colour(e, parts):
            # An extension's command (not a wall, not joined to one): its COLOR, a label, a legend entry.
            c = color if mono else _rgb(command_color(scene.language, e.command))
            own_style.setdefault(e.command, c)  # type: ignore[arg-type]
            high = all(_bottom(p) > floor + OVERHEAD for p in parts)
            for p in parts:
                ax.add_patch(
                    Polygon(
                        p.footprint(),
                        closed=True,
                        fill=not (mono or high),
                        facecolor=(*_rgb_any(c), 0.45),
                        edgecolor=c,
                        lw=1.0,
                        ls="--" if high else "-",
                        zorder=z_obj,
                    )
                )
            if labels:
                pts = np.concatenate([p.footprint() for p in parts])
                ax.text(
                    float(pts[:, 0].mean()),
                    float(pts[:, 1].mean()),
                    command_label(e.command),
                    fontsize=6,
                    ha="center",
                    va="center",
                    color="black",
                    zorder=z_obj + 2,
                    clip_on=True,
                )
            continue
        for p in parts:
            if e.command == "make_bbox" or (p.role == "into" and p.targets[0][0] == "make_bbox"):
                cls = str(e.get("class", ""))
                host = ctx.entity("make_bbox", p.targets[0][1]) if p.role == "into" else e
                c = color if mono else _rgb(class_color(str(host["class"]) if host is not None else cls))
                fp = p.footprint()
                ax.add_patch(
                    Polygon(
                        fp,
                        closed=True,
                        fill=not mono,
                        facecolor=(*_rgb_any(c), 0.25),
                        edgecolor=c,
                        lw=1.0,
                        zorder=z_obj,
                    )
                )
                if labels and e.command == "make_bbox":
                    ax.text(
                        float(e["position_x"]),
                        float(e["position_y"]),
                        cls.replace("_", " "),
                        fontsize=6,
                        ha="center",
                        va="center",
                        color="black" if not mono else color,
                        zorder=z_obj + 2,
                        clip_on=True,
                    )
            elif _bottom(p) > floor + OVERHEAD:
                # Beams and other parts high above the floor: dashed outline, as plans draw them.
                ax.add_patch(
                    Polygon(
                        p.footprint(), closed=True, fill=False, edgecolor=edge, lw=0.8, ls="--", zorder=z_wall + 0.5
                    )
                )
            else:
                kw = {"label": (label or "walls") if first_wall else None}
                first_wall = False
                ax.add_patch(
                    Polygon(
                        p.footprint(),
                        closed=True,
                        facecolor=wall_fill,
                        alpha=wall_alpha,
                        edgecolor=edge,
                        lw=0.8,
                        zorder=z_wall,
                        **kw,
                    )
                )
    for e, p in cut_regions:
        w, t = p.size[0], p.size[1] - 2 * ctx.options.cutter_margin
        r = np.asarray(p.rotation)
        u, n = r[:2, 0], r[:2, 1]
        c = np.asarray(p.center[:2])
        quad = np.array(
            [c - u * w / 2 - n * t / 2, c + u * w / 2 - n * t / 2, c + u * w / 2 + n * t / 2, c - u * w / 2 + n * t / 2]
        )
        ax.add_patch(Polygon(quad, closed=True, facecolor="white", edgecolor="none", zorder=z_open))
        if e.command == "make_window":
            for off in (-t / 4, t / 4):
                a, b = c - u * w / 2 + n * off, c + u * w / 2 + n * off
                ax.plot([a[0], b[0]], [a[1], b[1]], color=color or WINDOW, lw=1.2, zorder=z_open + 1)
    # Doors: the leaf at its open angle (90° when the scene has no door states) and the swing arc.
    seen_doors = set()
    for e, _p in cut_regions:
        if e.command != "make_door" or id(e) in seen_doors:
            continue
        seen_doors.add(id(e))
        host = ctx.entity("make_wall", int(e["wall0_id"]))
        if host is None:
            continue
        w = float(e["width"])
        f = ctx.wall_frame(host)
        room = ctx.room_side(host)
        hinge = str(e.get("hinge_side", "left"))
        direction = str(e.get("open_direction", "in"))
        angle = float(e.get("open_degree", 0.0)) or math.pi / 2
        outward = -room
        left = np.array([-outward[1], outward[0]])
        side = left if hinge == "left" else -left
        swing = room if direction == "in" else -room
        centre = np.array([e["position_x"], e["position_y"]], dtype=float)
        centre = f.a + f.u * float(np.dot(centre - f.a, f.u)) + f.n * float(np.dot(centre - f.a, f.n))
        hinge_pt = centre + side * w / 2
        closed = -side
        leaf = closed * math.cos(angle) + swing * math.sin(angle)
        tip = hinge_pt + leaf * w
        dc = color or DOOR
        ax.plot([hinge_pt[0], tip[0]], [hinge_pt[1], tip[1]], color=dc, lw=1.6, zorder=z_open + 1)
        a0 = math.degrees(math.atan2(closed[1], closed[0]))
        a1 = math.degrees(math.atan2(leaf[1], leaf[0]))
        lo, hi = (a0, a1) if (a1 - a0) % 360 <= 180 else (a1, a0)
        ax.add_patch(Arc(hinge_pt, 2 * w, 2 * w, theta1=lo, theta2=hi, color=dc, lw=0.8, ls="--", zorder=z_open + 1))
    ax.set_aspect("equal")
    ax.autoscale_view()
    return own_style


def command_label(command: str) -> str:
    """How plans name a command: ``make_radiator`` → ``radiator``.

    >>> command_label("make_wall_prim")
    'wall prim'
    """
    return (command[5:] if command.startswith("make_") else command).replace("_", " ")


def _drawn_in_own_colour(e: Entity, parts: Sequence[Part]) -> bool:
    """Whether an entity is drawn in its command's colour: an extension's own command that is
    not a wall, whose parts are not joined into a wall or an object box."""
    if not e.decl.extension or e.command in ("make_wall", "make_door", "make_window", "make_bbox"):
        return False
    if is_wall_like(e):
        return False
    return not any(p.role == "into" and p.targets and p.targets[0][0] in ("make_wall", "make_bbox") for p in parts)


def _bottom(p: Part) -> float:
    r = np.abs(np.asarray(p.rotation))
    half = r @ (np.asarray(p.size) / 2)
    return float(p.center[2] - half[2]) if p.shape != "prism" else float(p.center[2])


def _rgb_any(c: object) -> tuple[float, float, float]:
    from matplotlib.colors import to_rgb

    return to_rgb(c)  # type: ignore[arg-type]


def _scale_bar(ax: Axes) -> None:
    x0, x1 = ax.get_xlim()
    y0, y1 = ax.get_ylim()
    span = x1 - x0
    length = next((s for s in (0.5, 1, 2, 5, 10, 20) if s >= span / 8), 50)
    # Room below the drawing for the bar, so it never covers a wall.
    y0 -= (y1 - y0) * 0.08
    ax.set_ylim(y0, y1)
    bx, by = x0 + span * 0.03, y0 + (y1 - y0) * 0.025
    ax.plot([bx, bx + length], [by, by], color="black", lw=3, solid_capstyle="butt", zorder=10)
    ax.text(bx + length / 2, by + (y1 - y0) * 0.012, f"{length:g} m", ha="center", va="bottom", fontsize=8, zorder=10)


def render_plan(
    scene: Scene,
    out_path: str | Path,
    compare: Scene | None = None,
    points: object = None,
    title: str | None = None,
    *,
    names: tuple[str, str] = ("ground truth", "prediction"),
    dpi: int = 150,
    trajectory: np.ndarray | None = None,
    options: CompileOptions | None = None,
) -> Path:
    """Write a floor-plan PNG of ``scene`` to ``out_path``; returns the path.

    ``compare``: a second scene drawn over the first in a second colour, the
    legend naming them ``names``. ``points``: an (N, 3) array or a file for
    :func:`load_points`, drawn under the plan. ``trajectory``: (N, 2+) device
    positions, drawn as a path from a circle (start) to a square (end). ``options``: see
    :func:`plot_plan`.
    """
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(9, 9))
    if points is not None:
        pts = points if isinstance(points, np.ndarray) else load_points(points)  # type: ignore[arg-type]
        if len(pts) > 200_000:
            pts = pts[np.random.default_rng(0).choice(len(pts), 200_000, replace=False)]
        ax.scatter(pts[:, 0], pts[:, 1], s=0.3, c="#5a5a5a", alpha=0.4, linewidths=0, zorder=1, rasterized=True)
    handles = []
    if trajectory is not None and len(trajectory):
        tr = np.asarray(trajectory)
        ax.plot(tr[:, 0], tr[:, 1], color=TRAJECTORY, lw=0.9, alpha=0.9, zorder=6)
        ax.plot(*tr[0, :2], "o", color=TRAJECTORY, ms=5, zorder=7)
        ax.plot(*tr[-1, :2], "s", color=TRAJECTORY, ms=5, zorder=7)
        handles.append(Line2D([], [], color=TRAJECTORY, label="trajectory"))
    if compare is None:
        own = plot_plan(ax, scene, options=options)
        handles += [
            Patch(facecolor=WALL_FILL, edgecolor=WALL_EDGE, label="wall"),
            Line2D([], [], color=DOOR, label="door"),
            Line2D([], [], color=WINDOW, label="window"),
        ]
        handles += [
            Patch(facecolor=(*_rgb_any(c), 0.45), edgecolor=c, label=command_label(cmd)) for cmd, c in own.items()
        ]
        classes = sorted({str(e["class"]) for e in scene.of("make_bbox")})
        handles += [
            Patch(facecolor=(*_rgb(class_color(c)), 0.25), edgecolor=_rgb(class_color(c)), label=c.replace("_", " "))
            for c in classes
        ]
    else:
        plot_plan(ax, scene, color=COMPARE[0], label=names[0], labels=False, options=options)
        plot_plan(ax, compare, color=COMPARE[1], label=names[1], labels=False, options=options)
        handles += [Patch(facecolor=c, alpha=0.5, edgecolor=c, label=n) for c, n in zip(COMPARE, names, strict=True)]
    if points is not None:
        handles.append(Line2D([], [], marker=".", ls="", color="#7a7a7a", label="points"))
    ax.margins(0.06)
    ax.autoscale_view()
    _scale_bar(ax)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.grid(True, lw=0.3, alpha=0.5)
    ax.set_title(title or Path(scene.filename).name)
    ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False)
    out = Path(out_path)
    fig.savefig(out, dpi=dpi, bbox_inches="tight")
    plt.close(fig)
    return out


def render_3d(
    model: CompiledScene,
    out_path: str | Path,
    title: str | None = None,
    *,
    dpi: int = 150,
    elev: float = 35.0,
    azim: float = -60.0,
) -> Path:
    """Write a shaded 3D view of a compiled scene.

    matplotlib paints polygons back to front (the painter's algorithm) within one collection,
    and collections one after the other: every triangle of every node goes into one collection,
    in depth order, and triangles longer than a small fraction of the scene are split first, so
    that a long wall does not hide what stands against or hangs on it (:func:`view_triangles`).
    """
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    plt = _pyplot()
    fig = plt.figure(figsize=(9, 8))
    ax = fig.add_subplot(projection="3d")
    el, az = np.radians(elev), np.radians(azim)
    eye = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    tris, colors, _owner = view_triangles(model, eye)
    if len(tris):
        ax.add_collection3d(Poly3DCollection(tris, facecolors=colors, edgecolors=colors, linewidths=0.3))
    verts = [n.vertices for n in model.nodes.values() if len(n.vertices)]
    lo = np.min([v.min(axis=0) for v in verts], axis=0) if verts else np.full(3, np.inf)
    hi = np.max([v.max(axis=0) for v in verts], axis=0) if verts else np.full(3, -np.inf)
    if np.all(np.isfinite(lo)):
        ext = np.maximum(hi - lo, 1e-3)
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_zlim(lo[2], hi[2])
        ax.set_box_aspect(tuple(ext))  # true proportions
    ax.view_init(elev=elev, azim=azim)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    ax.set_title(title or Path(model.source.filename).name)
    out = Path(out_path)
    fig.savefig(out, dpi=dpi, bbox_inches="tight")
    plt.close(fig)
    return out


def view_triangles(
    model: CompiledScene, eye: np.ndarray, *, max_edge: float | None = None
) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """The front-facing triangles of every node as seen from direction ``eye`` (unit, toward the
    viewer), shaded, split until no edge is longer than ``max_edge`` (default: 1/25 of the scene's
    extent, at least 0.1 m) and sorted back to front. Returns (T, 3, 3) triangles, (T, 4) RGBA
    colours and each triangle's node name.

    >>> from sslang import load_language
    >>> from sslang.mesh.compiler import compile_scene
    >>> m = compile_scene(load_language().read("make_wall, id=0, a_x=0.0, a_y=0.0, a_z=0.0, b_x=4.0, "
    ...                                        "b_y=0.0, b_z=0.0, height=2.5, thickness=0.2"))
    >>> tris, colors, names = view_triangles(m, np.array([0.0, -1.0, 0.0]))
    >>> bool(len(tris) > 2), set(names)
    (True, {'wall_0'})
    """
    light = np.array([0.3, -0.5, 0.8])
    light /= np.linalg.norm(light)
    eye = np.asarray(eye, dtype=float)
    nodes = [n for n in model.nodes.values() if len(n.faces)]
    if not nodes:
        return np.zeros((0, 3, 3)), np.zeros((0, 4)), []
    if max_edge is None:
        allv = np.concatenate([n.vertices for n in nodes])
        max_edge = max(0.1, float(np.max(allv.max(axis=0) - allv.min(axis=0))) / 25)
    out_t, out_c, owner = [], [], []
    for node in nodes:
        tris = node.vertices[node.faces]
        normals = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
        norm = np.linalg.norm(normals, axis=1, keepdims=True)
        normals = normals / np.where(norm > 0, norm, 1)
        # Back faces drawn over front ones are matplotlib's worst artefact: cull them.
        front = normals @ eye > 0
        tris, normals = _split(tris[front], normals[front], max_edge)
        shade = 0.55 + 0.45 * np.clip(normals @ light, 0, 1)
        base = np.asarray(node.color[:3]) / 255
        alpha = node.color[3] / 255
        out_t.append(tris)
        out_c.append(np.c_[np.clip(base[None] * shade[:, None], 0, 1), np.full(len(tris), alpha)])
        owner += [node.name] * len(tris)
    tris, colors = np.concatenate(out_t), np.concatenate(out_c)
    order = np.argsort(tris.mean(axis=1) @ eye, kind="stable")  # far (small) first
    return tris[order], colors[order], [owner[i] for i in order]


def _split(tris: np.ndarray, normals: np.ndarray, max_edge: float, depth: int = 6) -> tuple[np.ndarray, np.ndarray]:
    """Triangles split in four (edge midpoints) until no edge is longer than ``max_edge``."""
    done_t, done_n = [], []
    for _ in range(depth):
        if not len(tris):
            break
        edges = np.linalg.norm(tris - np.roll(tris, 1, axis=1), axis=-1).max(axis=1)
        big = edges > max_edge
        done_t.append(tris[~big])
        done_n.append(normals[~big])
        t, n = tris[big], normals[big]
        a, b, c = t[:, 0], t[:, 1], t[:, 2]
        ab, bc, ca = (a + b) / 2, (b + c) / 2, (c + a) / 2
        tris = np.concatenate([np.stack(x, axis=1) for x in ((a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca))])
        normals = np.concatenate([n, n, n, n])
    done_t.append(tris)
    done_n.append(normals)
    return np.concatenate(done_t), np.concatenate(done_n)


def render_folder(
    folder: str | Path, out_path: str | Path, language: object = None, title: str | None = None, *, dpi: int = 150
) -> Path:
    """Floor plan of an ASE scene folder (real or ``sslang synth``'s) over its confident points and
    its trajectory.

    >>> import tempfile, pathlib
    >>> from sslang.synth.dataset import synthesize, scene_dir
    >>> root = pathlib.Path(tempfile.mkdtemp()) / "d"
    >>> _ = synthesize(root, 1, seed=2, points=False, progress=False)
    >>> render_folder(scene_dir(root, 0), root / "p.png").stat().st_size > 1000
    True
    """
    return render_loaded_folder(folder, load_scene_folder(folder, language), out_path, title, dpi=dpi)  # type: ignore[arg-type]


def render_loaded_folder(
    folder: str | Path,
    f: AseFolder,
    out_path: str | Path,
    title: str | None = None,
    *,
    dpi: int = 150,
    options: CompileOptions | None = None,
) -> Path:
    """:func:`render_folder` of a scene folder already read (``f``, from ``folder``), its plan drawn
    with ``options`` (see :func:`plot_plan`)."""
    if f.scene is None:
        raise SslangError(f"{folder}: no ase_scene_language.txt to draw")
    pts = f.points.xyz if f.points is not None else None
    traj = f.trajectory.positions if f.trajectory is not None else None
    name = title or Path(folder).resolve().name
    if f.points is not None:
        name += f" ({len(f.points):,} points)"
    return render_plan(f.scene, out_path, points=pts, title=name, dpi=dpi, trajectory=traj, options=options)
