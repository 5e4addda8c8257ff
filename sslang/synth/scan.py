"""Scanning a given scene: the simulated point cloud of a scene folder along its own trajectory.

The shipped model is judged on real ASE scans, so its training data should be
compared with, and it can be evaluated on, real ground truth scanned by the same
simulator. :func:`scan_folder` reads a folder's ``ase_scene_language.txt`` and
``trajectory.csv`` (a real ASE scene: poses in the device frame, the RGB camera
38° off its z axis), simulates ``semidense_points.csv.gz`` with a style's scanner
and writes the three files to a new folder (``sslang scan``). Real ASE ground
truth has no furniture, so the scan has none of the clutter a real one has.

>>> import tempfile, pathlib
>>> from sslang.synth.dataset import synthesize, scene_dir
>>> root = pathlib.Path(tempfile.mkdtemp())
>>> _ = synthesize(root / "d", 1, seed=4, points=False, progress=False)
>>> out = scan_folder(scene_dir(root / "d", 0), root / "scan")
>>> sorted(p.name for p in out.iterdir())
['ase_scene_language.txt', 'semidense_points.csv.gz', 'trajectory.csv']
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from ..ase import LANGUAGE_FILE, POINTS_FILE, TRAJECTORY_FILE, load_scene_folder, write_atomic, write_points
from ..errors import SslangError
from .draft import scene_rng
from .simulate import simulate_points
from .styles import DEFAULT_STYLE, get_style

if TYPE_CHECKING:
    from ..language import Language

__all__ = ["scan_folder"]


def scan_folder(
    source: str | Path,
    out: str | Path,
    *,
    style: str = DEFAULT_STYLE,
    seed: int = 0,
    language: Language | None = None,
    force: bool = False,
) -> Path:
    """Scan the scene of folder ``source`` along its trajectory with ``style``'s scanner into ``out``.

    ``out`` must be new or empty (``force``: overwrite its three files). The scan depends only on
    the two input files, the style and ``seed``.
    """
    src, dst = Path(source), Path(out)
    f = load_scene_folder(src, language)
    if f.scene is None or f.trajectory is None:
        raise SslangError(f"{src}: needs {LANGUAGE_FILE} and {TRAJECTORY_FILE} to be scanned")
    if dst.exists() and (not dst.is_dir() or (any(dst.iterdir()) and not force)):
        raise SslangError(f"{dst}: exists and is not an empty folder (use --force to overwrite its files)")
    st = get_style(style)
    cloud = simulate_points(f.scene, f.trajectory, scene_rng(seed, 0, 3), st.sim)
    dst.mkdir(parents=True, exist_ok=True)
    write_atomic(dst / LANGUAGE_FILE, (src / LANGUAGE_FILE).read_bytes())
    write_atomic(dst / TRAJECTORY_FILE, (src / TRAJECTORY_FILE).read_bytes())
    write_points(dst / POINTS_FILE, cloud)
    return dst
