"""Dataset statistics: the figures that say whether training data looks like test data.

:func:`dataset_stats` reads scene folders, real or synthetic (ASE layout:
``ase_scene_language.txt``, ``semidense_points.csv.gz``, ``trajectory.csv``;
whatever of them a folder has), and measures:

- **layout**: rooms (closed wall loops), walls, wall lengths, room areas,
  the wall height, the scene's span, axis-aligned walls, open wall loops,
  wall lines out of id order, doors and windows (counts, sizes, sills, the
  space above doors, the share of doors naming two walls and the partition
  gap between them, how far each ends from its wall's nearer end), object
  boxes, layout tokens (ase profile, no boxes);
- **point cloud**: points before and after the release's filter (pass rate),
  shares within 5 cm of a wall, on the floor and on the ceiling, more than
  2 cm behind a wall line, the walls, doors and windows with no points on
  them (:mod:`~sslang.synth.coverage`), wall density at horizontal distances from the walk
  (points per m² of wall), how full door and window openings are (points per
  m² of opening over the density of the wall around it), the noise columns and the
  filtered cloud's min corner against the ground truth's;
- **trajectory**: duration, speed, camera height, view pitch (RGB camera
  axis), the view's angle off the walking direction, distance from the walls.

Each statistic pools its values over the scenes (one per scene, room, wall,
door, frame... as its name says) and is summarised as median [min-max] and
mean; wall densities pool points and areas. :func:`format_table` prints one
or two datasets side by side (``sslang stats --compare``).

>>> import tempfile, pathlib
>>> from sslang.synth.dataset import synthesize
>>> root = pathlib.Path(tempfile.mkdtemp()) / "d"
>>> _ = synthesize(root, 2, seed=3, points=False, progress=False)
>>> st = dataset_stats([root])
>>> st.scenes, st["rooms per scene"].n, st["walls per scene"].median >= 4
(2, 2, True)
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..ase import LANGUAGE_FILE, POINTS_FILE, TRAJECTORY_FILE, load_scene_folder
from ..errors import SslangError
from ..mesh.context import is_wall_like, wall_loops
from .coverage import coverage
from .walk import RGB_AXIS, rooms_of, view_directions

if TYPE_CHECKING:
    from ..ase import PointCloud
    from ..language import Language
    from ..scene import Scene
    from ..trajectory import Trajectory

__all__ = ["DENSITY_BINS", "DatasetStats", "Stat", "dataset_stats", "format_table", "plot_stats", "scene_folders"]

#: Horizontal distances (m) from the walk at which wall density is measured (±0.25 m around each).
DENSITY_BINS = (0.25, 0.5, 1.25, 2.25, 3.0, 3.25)
#: An opening counts as filled when it holds at least this share of the scene's wall density.
FILLED = 0.5


@dataclass
class Stat:
    """One statistic: its pooled values (or, for densities, pooled counts over areas)."""

    name: str
    group: str
    values: list[float] = field(default_factory=list)
    count: float = 0.0  # densities: points
    area: float = 0.0  # densities: m²
    density: bool = False

    @property
    def n(self) -> int:
        return len(self.values)

    def _q(self, q: float) -> float:
        return float(np.quantile(self.values, q)) if self.values else math.nan

    @property
    def median(self) -> float:
        if self.density:
            return self.count / self.area if self.area > 0 else math.nan
        return self._q(0.5)

    @property
    def mean(self) -> float:
        return self.median if self.density else (float(np.mean(self.values)) if self.values else math.nan)

    def summary(self) -> dict[str, float]:
        if self.density:
            return {"value": self.median, "points": self.count, "area_m2": self.area}
        return {
            "median": self.median,
            "mean": self.mean,
            "min": self._q(0.0),
            "max": self._q(1.0),
            "p10": self._q(0.1),
            "p90": self._q(0.9),
            "n": self.n,
        }

    def cell(self) -> str:
        """As the table prints it: ``median [min–max], mean`` (densities: points per m²)."""
        if self.density:
            return "—" if math.isnan(self.median) else f"{self.median:.0f} /m²"
        if not self.values:
            return "—"
        s = self.summary()
        if self.name.startswith("share") or " share" in self.name:
            return f"{s['mean']:.2f}"
        return f"{_num(s['median'])} [{_num(s['min'])}–{_num(s['max'])}], mean {_num(s['mean'])}"


def _num(x: float) -> str:
    if math.isnan(x):
        return "nan"
    if abs(x) >= 1000 or float(x).is_integer():
        return f"{x:.0f}"
    if abs(x) < 0.01:
        return f"{x:.1e}"
    return f"{x:.2f}" if abs(x) < 100 else f"{x:.1f}"


class DatasetStats:
    """The statistics of a set of scene folders, by name (in the order they were first measured)."""

    def __init__(self) -> None:
        self.stats: dict[str, Stat] = {}
        self.scenes = 0
        self.sources: list[str] = []

    def __getitem__(self, name: str) -> Stat:
        return self.stats[name]

    def __contains__(self, name: str) -> bool:
        return name in self.stats

    def add(self, group: str, name: str, values: float | Iterable[float]) -> None:
        st = self.stats.setdefault(name, Stat(name, group))
        if isinstance(values, int | float | np.floating | np.integer):
            st.values.append(float(values))
        else:
            st.values.extend(float(v) for v in values)

    def add_density(self, group: str, name: str, count: float, area: float) -> None:
        st = self.stats.setdefault(name, Stat(name, group, density=True))
        st.count += float(count)
        st.area += float(area)

    def as_dict(self) -> dict[str, object]:
        return {
            "scenes": self.scenes,
            "sources": self.sources,
            "stats": {k: {"group": v.group, **v.summary()} for k, v in self.stats.items()},
        }


def scene_folders(paths: Sequence[str | Path]) -> list[Path]:
    """The scene folders under ``paths``: each path is a scene folder or holds scene folders.

    >>> scene_folders(["/nonexistent"])
    Traceback (most recent call last):
    ...
    sslang.errors.SslangError: /nonexistent: not a folder
    """
    out: list[Path] = []
    files = (LANGUAGE_FILE, POINTS_FILE, TRAJECTORY_FILE, "semidense_points.csv")
    for p in map(Path, paths):
        if not p.is_dir():
            raise SslangError(f"{p}: not a folder")
        if any((p / f).exists() for f in files):
            out.append(p)
            continue
        subs = sorted(q for q in p.iterdir() if q.is_dir() and any((q / f).exists() for f in files))
        if not subs:
            raise SslangError(f"{p}: no scene folders ({LANGUAGE_FILE}, {POINTS_FILE} or {TRAJECTORY_FILE})")
        out.extend(subs)
    return out


def dataset_stats(
    paths: Sequence[str | Path],
    *,
    camera: tuple[float, float, float] = RGB_AXIS,
    limit: int | None = None,
    language: Language | None = None,
) -> DatasetStats:
    """Statistics of the scene folders under ``paths`` (see the module docstring).

    ``camera`` is the view axis in the device frame that pitch and heading are measured on.
    ``language`` reads the scenes (None: each folder's, from its manifest's extensions).
    """
    st = DatasetStats()
    st.sources = [str(p) for p in paths]
    for folder in scene_folders(paths)[:limit]:
        f = load_scene_folder(folder, confidence=None, language=language)
        st.scenes += 1
        if f.scene is not None:
            _layout(st, f.scene)
        if f.points is not None and f.scene is not None:
            _points(st, f.scene, f.points, f.trajectory)
        elif f.points is not None:
            filt = f.points.filtered()
            st.add("points", "points per scene (raw)", len(f.points))
            st.add("points", "points per scene (filtered)", len(filt))
        if f.trajectory is not None:
            _trajectory(st, f.trajectory, f.scene, camera)
    return st


# -- layout -----------------------------------------------------------------------------------


def _walls(scene: Scene) -> list:
    return [w for w in scene.of("make_wall")]


def _door_none(scene: Scene, command: str) -> object:
    d = scene.language.commands.get(command)
    p = d.param("wall1_id") if d is not None else None
    return getattr(p.type, "none", None) if p is not None else None


def _layout(st: DatasetStats, scene: Scene) -> None:
    g = "layout"
    walls = _walls(scene)
    rooms = rooms_of(scene)
    st.add(g, "rooms per scene", len(rooms))
    st.add(g, "walls per scene", len(walls))
    st.add(g, "walls per room", [len(ids) for _, ids in rooms])
    lengths = [math.hypot(w["b_x"] - w["a_x"], w["b_y"] - w["a_y"]) for w in walls]
    st.add(g, "wall length (m)", lengths)
    st.add(g, "room floor area (m²)", [poly.area for poly, _ in rooms])
    if walls:
        st.add(g, "wall height (m, per scene)", float(np.median([w["height"] for w in walls])))
        xy = np.array([[w["a_x"], w["a_y"]] for w in walls] + [[w["b_x"], w["b_y"]] for w in walls], dtype=float)
        span = xy.max(axis=0) - xy.min(axis=0)
        st.add(g, "scene span x (m)", span[0])
        st.add(g, "scene span y (m)", span[1])
        ang = [math.degrees(math.atan2(w["b_y"] - w["a_y"], w["b_x"] - w["a_x"])) % 90.0 for w in walls]
        aligned = [min(a, 90.0 - a) < 1.0 for a in ang]
        st.add(g, "share of scenes with all walls axis-aligned", float(all(aligned)))
        in_loops = sum(len(loop) for loop in wall_loops([e for e in scene if is_wall_like(e)]))
        st.add(
            g, "share of scenes with an open wall loop", float(in_loops < len([e for e in scene if is_wall_like(e)]))
        )
        ids = [int(w.id) for w in walls]
        st.add(g, "share of scenes with walls out of id order", float(ids != sorted(ids)))
    by_id = {int(w.id): w for w in walls}
    height = float(np.median([w["height"] for w in walls])) if walls else math.nan
    none = _door_none(scene, "make_door")
    doors = scene.of("make_door")
    st.add(g, "doors per scene", len(doors))
    if doors:
        st.add(g, "share of scenes with an exterior door", float(any(d["wall1_id"] == none for d in doors)))
    for d in doors:
        two = d["wall1_id"] != none
        st.add(g, "share of doors naming two walls", float(two))
        st.add(g, "door width (m)", d["width"])
        st.add(g, "door height (m)", d["height"])
        st.add(g, "space above a door (m)", height - (d["position_z"] + d["height"] / 2))
        a, b = by_id.get(int(d["wall0_id"])), by_id.get(int(d["wall1_id"]))
        if two and a is not None and b is not None:
            st.add(g, "partition gap (m)", _line_distance(a, b))
    windows = scene.of("make_window")
    st.add(g, "windows per scene", len(windows))
    if rooms:
        st.add(g, "windows per room (per scene)", len(windows) / len(rooms))
    for w in windows:
        st.add(g, "window width (m)", w["width"])
        st.add(g, "window height (m)", w["height"])
        st.add(g, "window sill (m)", w["position_z"] - w["height"] / 2)
    for e in (*doors, *windows):
        margin = _end_margin(e, by_id.get(int(e["wall0_id"])))
        if margin is not None:
            st.add(g, "door or window: margin to its wall's nearer end (m)", margin)
            st.add(g, "share of doors and windows within 0.2 m of a wall end", float(margin < 0.2))
    st.add(g, "object boxes per scene", len(scene.of("make_bbox")))
    try:
        from ..scene import Scene as _Scene

        layout = _Scene([e for e in scene if e.command != "make_bbox"], scene.language)
        st.add(g, "layout tokens per scene (ase profile)", len(scene.language.tokenizer("ase").tokenize(layout)))
    except SslangError:
        pass


def _end_margin(opening, wall) -> float | None:
    """How far the opening's nearer edge lies from an end of its (first) wall, along it."""
    if wall is None:
        return None
    a = np.array([wall["a_x"], wall["a_y"]], dtype=float)
    u = np.array([wall["b_x"], wall["b_y"]], dtype=float) - a
    length = float(np.hypot(*u))
    if length < 1e-9:
        return None
    s = float((np.array([opening["position_x"], opening["position_y"]], dtype=float) - a) @ u) / length
    half = float(opening["width"]) / 2
    return min(s - half, length - s - half)


def _line_distance(a, b) -> float:
    """Distance between two (parallel) walls: from b's midpoint to a's line."""
    pa = np.array([a["a_x"], a["a_y"]], dtype=float)
    u = np.array([a["b_x"] - a["a_x"], a["b_y"] - a["a_y"]], dtype=float)
    u /= max(np.hypot(*u), 1e-12)
    m = np.array([(b["a_x"] + b["b_x"]) / 2, (b["a_y"] + b["b_y"]) / 2], dtype=float)
    r = m - pa
    return float(abs(r[0] * u[1] - r[1] * u[0]))


# -- point cloud ------------------------------------------------------------------------------


@dataclass
class _WallFrame:
    a: np.ndarray
    u: np.ndarray
    n: np.ndarray  # into the room
    length: float
    z0: float
    height: float


def _frames(scene: Scene) -> list[_WallFrame]:
    import shapely

    polys = [poly for poly, _ in rooms_of(scene)]
    out = []
    for w in _walls(scene):
        a = np.array([w["a_x"], w["a_y"]], dtype=float)
        d = np.array([w["b_x"], w["b_y"]], dtype=float) - a
        length = float(np.hypot(*d))
        if length < 1e-6:
            continue
        u = d / length
        n = np.array([u[1], -u[0]])
        probe = a + u * length / 2 + n * 0.2
        if not any(shapely.contains_xy(p, probe[0], probe[1]) for p in polys) and any(
            shapely.contains_xy(p, *(a + u * length / 2 - n * 0.2)) for p in polys
        ):
            n = -n
        out.append(_WallFrame(a, u, n, length, min(float(w["a_z"]), float(w["b_z"])), float(w["height"])))
    return out


def _wall_coords(f: _WallFrame, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(s along, signed distance into the room, z above the wall's foot) of points."""
    r = xyz[:, :2] - f.a
    return r @ f.u, r @ f.n, xyz[:, 2] - f.z0


def _wall_distance(f: _WallFrame, local: tuple[np.ndarray, np.ndarray, np.ndarray]) -> np.ndarray:
    """Distance of points from the wall's face, from their :func:`_wall_coords` ``local``."""
    s, d, z = local
    ds = np.maximum(0.0, np.maximum(-s, s - f.length))
    dz = np.maximum(0.0, np.maximum(-z, z - f.height))
    return np.sqrt(ds**2 + d**2 + dz**2)


def _openings(scene: Scene, frames_by_id: dict[int, _WallFrame]) -> list[tuple[str, _WallFrame, float, float, float]]:
    """(kind, wall frame, s centre, z bottom, z top, width) of every door and window on a known wall."""
    out = []
    none_door = _door_none(scene, "make_door")
    for cmd in ("make_door", "make_window"):
        for e in scene.of(cmd):
            f = frames_by_id.get(int(e["wall0_id"]))
            if f is None:
                continue
            c = np.array([e["position_x"], e["position_y"]], dtype=float)
            s = float((c - f.a) @ f.u)
            z0 = float(e["position_z"] - e["height"] / 2) - f.z0
            kind = "window"
            if cmd == "make_door":
                kind = "interior door" if e["wall1_id"] != none_door else "exterior door"
            out.append((kind, f, s, z0, z0 + float(e["height"]), float(e["width"])))
    return out


def _points(st: DatasetStats, scene: Scene, raw: PointCloud, traj: Trajectory | None) -> None:
    import shapely
    from scipy.spatial import cKDTree

    g = "points"
    filt = raw.filtered()
    xyz = filt.xyz
    st.add(g, "points per scene (raw)", len(raw))
    st.add(g, "points per scene (filtered)", len(filt))
    if len(raw):
        st.add(g, "filter pass share", len(filt) / len(raw))
        st.add(g, "inv_dist_std (raw, median per scene)", float(np.median(raw.inv_dist_std)))
        st.add(g, "dist_std (raw, median per scene)", float(np.median(raw.dist_std)))
    if not len(xyz):
        return
    ids = [int(w.id) for w in _walls(scene) if math.hypot(w["b_x"] - w["a_x"], w["b_y"] - w["a_y"]) >= 1e-6]
    frames = _frames(scene)
    by_id = dict(zip(ids, frames, strict=True))
    openings = _openings(scene, by_id)
    # Points in each wall's frame, one wall at a time (all at once would hold walls x 3 x points
    # floats): this pass gives the distance to the walls and what lies behind them, the density
    # pass below the rest.
    dist = np.full(len(xyz), np.inf)
    # behind the wall line: within a wall's extent, 2-30 cm on the side away from its room
    behind = np.zeros(len(xyz), dtype=bool)
    for f in frames:
        s, d, z = local = _wall_coords(f, xyz)
        dist = np.minimum(dist, _wall_distance(f, local))
        behind |= (s > 0) & (s < f.length) & (z > 0.05) & (z < f.height - 0.05) & (d < -0.02) & (d > -0.3)
    st.add(g, "share of points within 5 cm of a wall", float(np.mean(dist < 0.05)))
    seen = coverage(scene, xyz)
    if seen.total:
        st.add(g, "share of walls, doors and windows with no points (per scene)", 1.0 - seen.share)
        st.add(g, "share of scenes whose scan sees all walls, doors and windows", float(not seen.unseen))
    rooms = [poly for poly, _ in rooms_of(scene)]
    walls = _walls(scene)
    if rooms and walls:
        z0 = min(min(float(w["a_z"]), float(w["b_z"])) for w in walls)
        h = float(np.median([w["height"] for w in walls]))
        inside = np.zeros(len(xyz), dtype=bool)
        for poly in rooms:
            inside |= shapely.contains_xy(poly.buffer(0.05), xyz[:, 0], xyz[:, 1])
        st.add(g, "share of points on the floor", float(np.mean(inside & (np.abs(xyz[:, 2] - z0) < 0.05))))
        st.add(g, "share of points on the ceiling", float(np.mean(inside & (np.abs(xyz[:, 2] - z0 - h) < 0.05))))
        lo = np.r_[np.min([[w["a_x"], w["a_y"]] for w in walls] + [[w["b_x"], w["b_y"]] for w in walls], axis=0), z0]
        off = xyz.min(axis=0) - lo
        for axis, v in zip("xyz", off, strict=True):
            st.add(g, f"filtered min corner − ground truth's, {axis} (m)", float(v))
    st.add(g, "share of points > 2 cm behind a wall line", float(np.mean(behind)))
    # wall density against the horizontal distance from the walk, and how full openings are
    if traj is None or not len(traj) or not frames:
        return
    tree = cKDTree(traj.positions[:, :2])
    step = 0.1
    fills: dict[int, float] = {}  # by opening, added below in the openings' order
    for f in frames:
        mine = [(i, s0, z0, z1, w) for i, (_kind, ff, s0, z0, z1, w) in enumerate(openings) if ff is f]
        s, d, z = _wall_coords(f, xyz)
        on = (np.abs(d) < 0.05) & (s >= 0) & (s <= f.length) & (z >= 0.05) & (z <= f.height - 0.05)
        # a grid over the wall's face: its area at each distance from the walk
        gs, gz = np.meshgrid(np.arange(step / 2, f.length, step), np.arange(0.05 + step / 2, f.height - 0.05, step))
        gs, gz = gs.ravel(), gz.ravel()
        free_cell = np.ones(len(gs), dtype=bool)
        free_pt = np.ones(len(s), dtype=bool)
        for _i, s0, oz0, oz1, w in mine:
            free_cell &= ~((np.abs(gs - s0) < w / 2) & (gz > oz0) & (gz < oz1))
            free_pt &= ~((np.abs(s - s0) < w / 2) & (z > oz0) & (z < oz1))
        cells = f.a + np.outer(gs[free_cell], f.u)
        dc, _ = tree.query(cells)
        sel = on & free_pt
        dp, _ = tree.query(xyz[sel, :2])
        for c in DENSITY_BINS:
            st.add_density(
                g,
                f"wall density at {c:g} m from the walk",
                np.sum(np.abs(dp - c) < 0.25),
                np.sum(np.abs(dc - c) < 0.25) * step * step,
            )
        area = float(free_cell.sum()) * step * step
        wall_density = int(sel.sum()) / area if area > 0 else 0.0
        m = 0.05
        for i, s0, oz0, oz1, w in mine:  # how full this wall's openings are
            inside = (np.abs(s - s0) < w / 2 - m) & (z > oz0 + m) & (z < oz1 - m) & (d < 0.02) & (d > -0.15)
            hole = max(w - 2 * m, 0.0) * max(oz1 - oz0 - 2 * m, 0.0)
            if hole > 0 and wall_density > 0:
                fills[i] = inside.sum() / hole / wall_density
    for i, fill in sorted(fills.items()):
        kind = openings[i][0]
        st.add(g, f"{kind} fill (× wall density)", fill)
        st.add(g, f"share of {kind}s filled (≥ {FILLED:g}× wall density)", float(fill >= FILLED))


# -- trajectory -------------------------------------------------------------------------------


def _trajectory(st: DatasetStats, traj: Trajectory, scene: Scene | None, camera: tuple[float, float, float]) -> None:
    g = "trajectory"
    if len(traj) < 2:
        return
    t = (traj.timestamps_us - traj.timestamps_us[0]) / 1e6
    st.add(g, "duration (s)", float(t[-1]))
    p = traj.positions
    dt = np.diff(t)
    ok = dt > 0
    speed = np.hypot(*np.diff(p[:, :2], axis=0).T)[ok] / dt[ok]
    st.add(g, "speed (m/s, per frame)", speed)
    st.add(g, "path length (m)", float(np.sum(np.hypot(*np.diff(p[:, :2], axis=0).T))))
    floor = 0.0
    if scene is not None:
        zs = [min(float(w["a_z"]), float(w["b_z"])) for w in scene if is_wall_like(w)]
        floor = min(zs) if zs else 0.0
    z = p[:, 2] - floor
    st.add(g, "camera height (m, per frame)", z)
    st.add(g, "share of frames below 1.4 m", float(np.mean(z < 1.4)))
    v = view_directions(traj, camera)
    pitch = np.degrees(np.arcsin(np.clip(v[:, 2], -1.0, 1.0)))
    st.add(g, "view pitch (°, per frame)", pitch)
    st.add(g, "share of frames pitched below −20°", float(np.mean(pitch < -20.0)))
    vel = np.diff(p[:, :2], axis=0)
    moving = np.flatnonzero(np.hypot(*vel.T) / np.maximum(np.diff(t), 1e-9) > 0.5)
    if len(moving):
        walk = np.arctan2(vel[moving, 1], vel[moving, 0])
        look = np.arctan2(v[moving, 1], v[moving, 0])
        off = np.degrees(np.abs((look - walk + np.pi) % (2 * np.pi) - np.pi))
        st.add(g, "view off the walking direction (°, per moving frame)", off)
    if scene is not None:
        frames = _frames(scene)
        if frames:
            d = np.full(len(p), np.inf)
            flat = np.c_[p[:, :2], np.full(len(p), 1.0)]
            for f in frames:
                s, dd, _z = _wall_coords(f, flat)
                ds = np.maximum(0.0, np.maximum(-s, s - f.length))
                d = np.minimum(d, np.hypot(ds, dd))
            st.add(g, "distance from the nearest wall (m, per frame)", d)
            st.add(g, "share of frames within 1 m of a wall", float(np.mean(d < 1.0)))


# -- output -----------------------------------------------------------------------------------


def format_table(a: DatasetStats, b: DatasetStats | None = None, names: tuple[str, str] = ("data", "compare")) -> str:
    """A Markdown table of ``a`` (and ``b`` beside it), grouped by layout, points, trajectory."""
    cols = [names[0]] + ([names[1]] if b is not None else [])
    head = f"| statistic | {' | '.join(f'{c} ({s.scenes} scenes)' for c, s in zip(cols, [a, b], strict=False))} |"
    lines = [head, "|---|" + "---|" * len(cols)]
    order = list(a.stats) + [k for k in (b.stats if b is not None else {}) if k not in a.stats]
    group = None
    for k in sorted(order, key=lambda k: ["layout", "points", "trajectory"].index(_group(k, a, b))):
        gname = _group(k, a, b)
        if gname != group:
            lines.append(f"| **{gname}** |" + " |" * len(cols))
            group = gname
        row = [a.stats[k].cell() if k in a.stats else "—"]
        if b is not None:
            row.append(b.stats[k].cell() if k in b.stats else "—")
        lines.append(f"| {k} | {' | '.join(row)} |")
    return "\n".join(lines)


def _group(k: str, a: DatasetStats, b: DatasetStats | None) -> str:
    return a.stats[k].group if k in a.stats else b.stats[k].group  # type: ignore[union-attr]


def plot_stats(
    out: str | Path,
    datasets: Sequence[tuple[str, DatasetStats]],
    folders: Sequence[Sequence[Path]],
    *,
    language: Language | None = None,
) -> list[Path]:
    """Histograms of every statistic (one PNG per group) and top-down density maps of the first
    scenes of each dataset under ``out`` (read with ``language``, as :func:`dataset_stats`);
    returns the files written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for group in ("layout", "points", "trajectory"):
        names = [k for k, s in datasets[0][1].stats.items() if s.group == group and not s.density and s.n > 1]
        if not names:
            continue
        cols = 4
        rows = math.ceil(len(names) / cols)
        fig, axes = plt.subplots(rows, cols, figsize=(4 * cols, 2.8 * rows), squeeze=False)
        for ax, k in zip(axes.ravel(), names, strict=False):
            for label, ds in datasets:
                if k in ds.stats and ds.stats[k].values:
                    ax.hist(ds.stats[k].values, bins=30, alpha=0.5, density=True, label=label)
            ax.set_title(k, fontsize=8)
        for ax in axes.ravel()[len(names) :]:
            ax.axis("off")
        axes.ravel()[0].legend(fontsize=7)
        fig.tight_layout()
        path = out / f"{group}.png"
        fig.savefig(path, dpi=80)
        plt.close(fig)
        written.append(path)
    maps = [(label, f) for (label, _), fs in zip(datasets, folders, strict=True) for f in list(fs)[:3]]
    if maps:
        fig, axes = plt.subplots(1, len(maps), figsize=(4.5 * len(maps), 4.5), squeeze=False)
        for ax, (label, folder) in zip(axes.ravel(), maps, strict=True):
            f = load_scene_folder(folder, language=language)
            if f.points is not None and len(f.points):
                ax.hist2d(f.points.xyz[:, 0], f.points.xyz[:, 1], bins=150, cmap="magma", norm="log")
            if f.trajectory is not None:
                ax.plot(f.trajectory.positions[:, 0], f.trajectory.positions[:, 1], "c-", lw=0.8)
            ax.set_aspect("equal")
            ax.set_title(f"{label}: {folder.name}", fontsize=8)
        fig.tight_layout()
        path = out / "density_maps.png"
        fig.savefig(path, dpi=80)
        plt.close(fig)
        written.append(path)
    return written
