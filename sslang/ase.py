"""ASE scene folders: reading and writing the language, semi-dense points and trajectory.

The same code reads a real Aria Synthetic Environments folder and one that
``sslang synth`` wrote. Columns are found by name (newer ASE files add
``num_observations``); points are kept, as the released SceneScript model does,
when ``inv_dist_std <= 0.001`` and ``dist_std <= 0.01`` (:class:`Confidence`).
:func:`load_points` also reads PLY, XYZ and NPZ clouds.

>>> import tempfile, pathlib, numpy as np
>>> folder = pathlib.Path(tempfile.mkdtemp())
>>> cloud = PointCloud(np.array([[0.5, 1.0, 2.0], [1.0, 1.0, 1.0]]), np.array([5e-4, 5e-3]), np.array([2e-3, 5e-2]))
>>> _ = write_points(folder / "semidense_points.csv.gz", cloud)
>>> back = read_points(folder / "semidense_points.csv.gz")
>>> back.xyz.tolist(), len(read_points(folder / "semidense_points.csv.gz", confidence=None))
([[0.5, 1.0, 2.0]], 2)
"""

from __future__ import annotations

import gzip
import io
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .errors import SslangError
from .language import load_language, pragmas_trusted, read_scene_file
from .output import write_atomic
from .trajectory import Trajectory

if TYPE_CHECKING:
    from .language import Language
    from .scene import Scene

__all__ = [
    "LANGUAGE_FILE",
    "POINTS_FILE",
    "TRAJECTORY_FILE",
    "AseFolder",
    "Confidence",
    "PointCloud",
    "load_points",
    "load_scene_folder",
    "read_points",
    "read_trajectory",
    "write_atomic",
    "write_points",
    "write_trajectory",
]

LANGUAGE_FILE = "ase_scene_language.txt"
POINTS_FILE = "semidense_points.csv.gz"
TRAJECTORY_FILE = "trajectory.csv"
POINT_COLUMNS = ("uid", "graph_uid", "px_world", "py_world", "pz_world", "inv_dist_std", "dist_std")
TRAJECTORY_COLUMNS = (
    "graph_uid",
    "tracking_timestamp_us",
    "utc_timestamp_ns",
    "tx_world_device",
    "ty_world_device",
    "tz_world_device",
    "qx_world_device",
    "qy_world_device",
    "qz_world_device",
    "qw_world_device",
)


@dataclass(frozen=True)
class Confidence:
    """Which points to keep: the released SceneScript model's filter by default."""

    max_inv_dist_std: float = 0.001
    max_dist_std: float = 0.01


@dataclass(frozen=True)
class PointCloud:
    """Semi-dense points: world xyz and their uncertainty (inverse depth and depth standard deviations)."""

    xyz: np.ndarray  # (N, 3) float64, metres
    inv_dist_std: np.ndarray  # (N,) 1/m
    dist_std: np.ndarray  # (N,) m
    uid: np.ndarray | None = None  # (N,) int64; None: 0..N-1
    graph_uid: str = "simulated"

    def __len__(self) -> int:
        return len(self.xyz)

    def filtered(self, confidence: Confidence | None = None) -> PointCloud:
        """The points that pass ``confidence`` (default: the released model's thresholds)."""
        c = confidence or Confidence()
        keep = (self.inv_dist_std <= c.max_inv_dist_std) & (self.dist_std <= c.max_dist_std)
        return self.subset(keep)

    def subset(self, keep: np.ndarray) -> PointCloud:
        uid = None if self.uid is None else self.uid[keep]
        return PointCloud(self.xyz[keep], self.inv_dist_std[keep], self.dist_std[keep], uid, self.graph_uid)


@dataclass
class AseFolder:
    """One scene folder: whatever of its language, points and trajectory it holds."""

    path: Path
    scene: Scene | None
    points: PointCloud | None
    trajectory: Trajectory | None


# -- points ----------------------------------------------------------------------


def _fixed(x: np.ndarray, decimals: int) -> np.ndarray:
    """Numbers as fixed-point ASCII, one row each, padded with zero bytes (dropped when joined)."""
    scaled = np.round(np.asarray(x, dtype=np.float64) * 10**decimals).astype(np.int64)
    neg = scaled < 0
    mag = np.abs(scaled)
    ip, fp = mag // 10**decimals, mag % 10**decimals
    width = max(1, len(str(int(ip.max())))) if len(ip) else 1
    pows = 10 ** np.arange(width - 1, -1, -1, dtype=np.int64)
    idig = (ip[:, None] // pows) % 10
    lead = np.cumsum(idig, axis=1) == 0
    lead[:, -1] = False  # keep one digit of 0.x
    ibytes = np.where(lead, 0, idig + 48).astype(np.uint8)
    cols = [np.where(neg, ord("-"), 0).astype(np.uint8)[:, None], ibytes]
    if decimals:
        fpows = 10 ** np.arange(decimals - 1, -1, -1, dtype=np.int64)
        cols += [np.full((len(x), 1), ord("."), np.uint8), ((fp[:, None] // fpows) % 10 + 48).astype(np.uint8)]
    return np.concatenate(cols, axis=1)


def _csv_bytes(columns: list[np.ndarray]) -> bytes:
    sep = np.full((len(columns[0]), 1), ord(","), np.uint8)
    parts = []
    for k, c in enumerate(columns):
        parts.append(c)
        parts.append(sep if k + 1 < len(columns) else np.full_like(sep, ord("\n")))
    m = np.concatenate(parts, axis=1).ravel()
    return m[m != 0].tobytes()


def write_points(path: str | Path, cloud: PointCloud) -> Path:
    """Write ``semidense_points.csv.gz`` (ASE columns), reproducibly (no time stamp in the gzip header)."""
    n = len(cloud)
    uid = np.arange(n, dtype=np.int64) if cloud.uid is None else np.asarray(cloud.uid, dtype=np.int64)
    header = ",".join(POINT_COLUMNS) + "\n"
    g = np.frombuffer(cloud.graph_uid.encode("ascii"), np.uint8)
    body = b""
    if n:
        body = _csv_bytes(
            [
                _fixed(uid, 0),
                np.broadcast_to(g, (n, len(g))),
                _fixed(cloud.xyz[:, 0], 5),
                _fixed(cloud.xyz[:, 1], 5),
                _fixed(cloud.xyz[:, 2], 5),
                _fixed(cloud.inv_dist_std, 8),
                _fixed(cloud.dist_std, 7),
            ]
        )
    buf = io.BytesIO()
    # level 1: the file is written once per scene; mtime 0 keeps the bytes reproducible
    with gzip.GzipFile(filename="", mode="wb", fileobj=buf, compresslevel=1, mtime=0) as gz:
        gz.write(header.encode("ascii") + body)
    return write_atomic(path, buf.getvalue())


def _read_table(path: Path) -> tuple[list[str], str]:
    opener = gzip.open if path.name.endswith(".gz") else open
    try:
        with opener(path, "rt", encoding="utf-8") as fh:  # type: ignore[operator]
            text = fh.read()
    except (OSError, EOFError, UnicodeDecodeError) as e:
        raise SslangError(f"{path}: cannot read ({e})") from e
    head, _, body = text.partition("\n")
    return [h.strip() for h in head.split(",")], body


def _columns(path: Path, want: tuple[str, ...], optional: tuple[str, ...] = ()) -> dict[str, np.ndarray]:
    """Numeric columns of a CSV (or CSV.GZ) file, by name, in C speed for well-formed files."""
    header, body = _read_table(path)
    missing = [c for c in want if c not in header]
    if missing:
        raise SslangError(f"{path}: no column {', '.join(missing)} (has {', '.join(header)})")
    body = body.strip()
    if not body:
        return {c: np.zeros(0) for c in (*want, *(o for o in optional if o in header))}
    first = body[: body.find("\n")] if "\n" in body else body
    cells = first.split(",")
    text_cols = [i for i, v in enumerate(cells) if not _is_number(v)]
    keep = [i for i in range(len(header)) if i not in text_cols]
    rows = body.count("\n") + 1
    if text_cols:  # (graph_uid): loadtxt skips them, about 2x faster than cutting them out of the text first
        if body.count(",") != rows * (len(header) - 1):
            raise SslangError(f"{path}: rows do not all have {len(header)} columns")
        try:
            table = np.loadtxt(io.StringIO(body), delimiter=",", usecols=keep, ndmin=2, comments=None)
        except ValueError as e:
            raise SslangError(f"{path}: malformed rows ({e})") from None
    else:
        values = np.fromstring(body.replace("\n", ","), sep=",")
        if values.size % len(keep):
            raise SslangError(f"{path}: rows do not all have {len(header)} columns")
        table = values.reshape(-1, len(keep))
    if table.shape[0] != rows:
        raise SslangError(f"{path}: malformed rows (a value that is not a number?)")
    out = {}
    for name in (*want, *optional):
        if name in header:
            i = header.index(name)
            if i in text_cols:
                raise SslangError(f"{path}: column {name} is not numeric")
            out[name] = table[:, keep.index(i)]
    return out


def _is_number(v: str) -> bool:
    try:
        float(v)
    except ValueError:
        return False
    return True


def read_points(path: str | Path, *, confidence: Confidence | None = Confidence()) -> PointCloud:
    """``semidense_points.csv[.gz]``: points with their uncertainty, filtered by ``confidence``
    (None keeps every point)."""
    path = Path(path)
    cols = _columns(path, ("px_world", "py_world", "pz_world", "inv_dist_std", "dist_std"), ("uid",))
    cloud = PointCloud(
        np.c_[cols["px_world"], cols["py_world"], cols["pz_world"]].reshape(-1, 3),
        cols["inv_dist_std"],
        cols["dist_std"],
        cols["uid"].astype(np.int64) if "uid" in cols else None,
    )
    return cloud if confidence is None else cloud.filtered(confidence)


def load_points(path: str | Path) -> np.ndarray:
    """A point cloud as an (N, 3) float array: PLY, XYZ (text), NPZ, or CSV / CSV.GZ with
    ``px_world, py_world, pz_world`` columns (all points, no confidence filter). Text rows and NPZ
    arrays need at least 3 columns; any after x y z (colours, normals) are dropped. An empty cloud
    is an empty array (the caller says whether that will do); anything else that is not a cloud is
    an :class:`SslangError` naming the file.

    >>> import tempfile, pathlib
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "c.csv"
    >>> _ = p.write_text("uid,px_world,py_world,pz_world\\n1,0.5,1.0,2.0\\n")
    >>> load_points(p).tolist()
    [[0.5, 1.0, 2.0]]
    """
    path = Path(path)
    name = path.name.lower()
    try:
        if name.endswith((".csv", ".csv.gz")):
            c = _columns(path, ("px_world", "py_world", "pz_world"))
            return np.c_[c["px_world"], c["py_world"], c["pz_world"]].astype(np.float64)
        if name.endswith(".ply"):
            return _ply_vertices(path)
        if name.endswith(".npz"):
            key, table = _npz_array(path)
            what = f"its array {key!r} has"
        else:
            with warnings.catch_warnings():
                # an empty file is an empty cloud, which the caller reports in its own words
                warnings.filterwarnings("ignore", "loadtxt: input contained no data", UserWarning)
                table = np.loadtxt(path, ndmin=2)
            what = "its rows have"
    except (OSError, ValueError, KeyError, SslangError) as e:
        raise SslangError(f"{path}: cannot read a point cloud ({e})") from e
    # rows of x y z and whatever follows (colours, normals): a flat reshape would scramble them
    if table.size == 0:
        return np.zeros((0, 3))
    if table.ndim != 2 or table.shape[1] < 3:
        has = f"{table.shape[1]} columns" if table.ndim == 2 else f"shape {table.shape}"
        raise SslangError(f"{path}: a point cloud needs 3 columns (x y z); {what} {has}")
    if not (np.issubdtype(table.dtype, np.integer) or np.issubdtype(table.dtype, np.floating)):
        raise SslangError(f"{path}: a point cloud needs numbers; {what} {table.dtype} values")
    return table[:, :3].astype(np.float64)


def _ply_vertices(path: Path) -> np.ndarray:
    import trimesh

    loaded = trimesh.load(path, process=False)
    if isinstance(loaded, trimesh.Scene):  # what trimesh makes of a PLY without vertices, or of several parts
        parts = [np.asarray(g.vertices) for g in loaded.geometry.values() if hasattr(g, "vertices")]
        return np.concatenate(parts) if parts else np.zeros((0, 3))
    return np.asarray(loaded.vertices)


def _npz_array(path: Path) -> tuple[str, np.ndarray]:
    """The points array of an NPZ archive (``points``, ``xyz``, ``pts``, or the first (N, 3+) one)."""
    try:
        z = np.load(path)
    except ValueError:  # numpy's word for it (pickled data, load it unsafely) would mislead
        raise SslangError("not an .npz archive") from None
    if not isinstance(z, np.lib.npyio.NpzFile):
        raise SslangError("a .npy array, not an .npz archive")
    with z:
        key = next((k for k in ("points", "xyz", "pts") if k in z), None)
        if key is None:
            key = next((k for k in z.files if z[k].ndim == 2 and z[k].shape[1] >= 3), None)
        if key is None:
            has = ", ".join(f"{k} {z[k].shape}" for k in z.files) or "none"
            raise SslangError(f"no array points, xyz or pts, nor any of shape (N, 3); arrays: {has}")
        return key, np.asarray(z[key])


# -- trajectory -----------------------------------------------------------------------


def write_trajectory(path: str | Path, traj: Trajectory) -> Path:
    """Write ``trajectory.csv`` as ASE does (floats as Python's repr, utc -1)."""
    lines = [",".join(TRAJECTORY_COLUMNS)]
    for t, p, q in zip(traj.timestamps_us.tolist(), traj.positions.tolist(), traj.quaternions.tolist(), strict=True):
        lines.append(",".join([traj.graph_uid, str(t), "-1", *map(repr, p), *map(repr, q)]))
    return write_atomic(path, ("\n".join(lines) + "\n").encode("ascii"))


def read_trajectory(path: str | Path) -> Trajectory:
    """``trajectory.csv``: device poses (columns by name)."""
    path = Path(path)
    names = ("tracking_timestamp_us", *TRAJECTORY_COLUMNS[3:])
    c = _columns(path, names)
    header, body = _read_table(path)
    uid = "simulated"
    if "graph_uid" in header and body.strip():
        uid = body.split("\n", 1)[0].split(",")[header.index("graph_uid")]
    return Trajectory(
        c["tracking_timestamp_us"].astype(np.int64),
        np.c_[c["tx_world_device"], c["ty_world_device"], c["tz_world_device"]].reshape(-1, 3),
        np.c_[c["qx_world_device"], c["qy_world_device"], c["qz_world_device"], c["qw_world_device"]].reshape(-1, 4),
        uid,
    )


# -- folders ----------------------------------------------------------------------------


def load_scene_folder(
    folder: str | Path,
    language: Language | None = None,
    *,
    confidence: Confidence | None = Confidence(),
    lenient: bool = False,
) -> AseFolder:
    """Read an ASE scene folder (real or generated); files that are absent come back as None.

    ``language`` defaults to the base language, or to the extensions the
    folder's dataset manifest records.
    """
    path = Path(folder)
    if not path.is_dir():
        raise SslangError(f"{path}: not a folder")
    if language is None:
        # The manifest is data: the .lark files it names load, their Python runs only on the user's word.
        language = load_language(_manifest_extensions(path), trusted=None if pragmas_trusted() else ())
    lang_file, pts_file, traj_file = path / LANGUAGE_FILE, path / POINTS_FILE, path / TRAJECTORY_FILE
    if not pts_file.exists() and (path / "semidense_points.csv").exists():
        pts_file = path / "semidense_points.csv"
    scene = read_scene_file(lang_file, language, lenient=lenient) if lang_file.exists() else None
    points = read_points(pts_file, confidence=confidence) if pts_file.exists() else None
    traj = read_trajectory(traj_file) if traj_file.exists() else None
    if scene is None and points is None and traj is None:
        raise SslangError(f"{path}: no {LANGUAGE_FILE}, {POINTS_FILE} or {TRAJECTORY_FILE}")
    return AseFolder(path, scene, points, traj)


def _manifest_extensions(folder: Path) -> tuple[str, ...]:
    import json

    for m in (folder / "manifest.json", folder.parent / "manifest.json"):
        if m.is_file():
            try:
                data = json.loads(m.read_text(encoding="utf-8"))
            except (OSError, ValueError):
                return ()
            if data.get("format", "").startswith("sslang-synth"):
                return tuple(data.get("extensions", ()))
    return ()
