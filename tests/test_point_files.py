"""Point-cloud files that are not clouds (empty, 2 columns, 1-D or text arrays) are clear errors naming
the file, in load_points, ``sslang render --points`` and ``sslang predict``, never a traceback or a
scrambled cloud."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from sslang import SslangError
from sslang.ase import load_points
from sslang.cli import main

ROOT = Path(__file__).resolve().parents[1]
APARTMENT = ROOT / "examples" / "apartment.ssl"
EMPTY_PLY = (
    "ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
)


def _two_columns(rows: int) -> np.ndarray:
    return np.random.default_rng(0).uniform(0, 5, (rows, 2))


def _write(folder: Path, name: str) -> Path:
    """A cloud file that is no usable cloud, by name."""
    p = folder / name
    if name == "empty.ply":
        p.write_text(EMPTY_PLY)
    elif name == "empty.xyz":
        p.write_text("")
    elif name == "empty.csv":
        p.write_text("px_world,py_world,pz_world\n")
    elif name == "empty.npz":
        np.savez(p, points=np.zeros((0, 3)))
    elif name == "nan.xyz":
        p.write_text("nan nan nan\n1 inf 2\n")
    elif name == "twocol.xyz":
        np.savetxt(p, _two_columns(3000))  # 6000 values: a flat reshape made 2000 points of them
    elif name == "twocol_odd.xyz":
        np.savetxt(p, _two_columns(3001))
    elif name == "twocol.npz":
        np.savez(p, points=_two_columns(3000))
    elif name == "flat.npz":
        np.savez(p, points=np.arange(9.0))
    elif name == "text.npz":
        np.savez(p, points=np.array([["a", "b", "c"]]))
    else:
        raise AssertionError(name)
    return p


@pytest.mark.parametrize("name", ["empty.ply", "empty.xyz", "empty.csv", "empty.npz"])
def test_an_empty_file_is_an_empty_cloud(tmp_path, name):
    # no AttributeError from trimesh's empty Scene, no loadtxt warning (warnings are errors here)
    pts = load_points(_write(tmp_path, name))
    assert pts.shape == (0, 3) and pts.dtype == np.float64


@pytest.mark.parametrize(
    ("name", "message"),
    [
        ("twocol.xyz", "needs 3 columns (x y z); its rows have 2 columns"),
        ("twocol_odd.xyz", "needs 3 columns (x y z); its rows have 2 columns"),
        ("twocol.npz", "needs 3 columns (x y z); its array 'points' has 2 columns"),
        ("flat.npz", "needs 3 columns (x y z); its array 'points' has shape (9,)"),
        ("text.npz", "needs numbers; its array 'points' has <U1 values"),
    ],
)
def test_a_cloud_needs_three_numeric_columns(tmp_path, name, message):
    p = _write(tmp_path, name)
    with pytest.raises(SslangError) as e:
        load_points(p)
    assert str(e.value).startswith(f"{p}: ") and message in str(e.value)


def test_columns_after_xyz_are_dropped_and_npz_archives_are_checked(tmp_path):
    pts = np.random.default_rng(1).uniform(0, 5, (20, 6))  # x y z r g b
    np.savetxt(tmp_path / "c.xyz", pts)
    assert np.array_equal(load_points(tmp_path / "c.xyz"), np.loadtxt(tmp_path / "c.xyz")[:, :3])
    np.savez(tmp_path / "other.npz", colours=np.zeros((4, 2)))
    with pytest.raises(SslangError, match=r"other.npz: .*no array points, xyz or pts.*colours \(4, 2\)"):
        load_points(tmp_path / "other.npz")
    (tmp_path / "junk.npz").write_text("not a zip")
    with pytest.raises(SslangError, match=r"junk.npz: cannot read a point cloud \(not an \.npz archive\)"):
        load_points(tmp_path / "junk.npz")
    np.save(tmp_path / "a.npy", pts)
    (tmp_path / "a.npz").write_bytes((tmp_path / "a.npy").read_bytes())
    with pytest.raises(SslangError, match=r"a\.npz: .*a \.npy array"):
        load_points(tmp_path / "a.npz")


@pytest.mark.parametrize(
    ("name", "message"),
    [
        ("empty.ply", "an empty point cloud (no points)"),
        ("empty.xyz", "an empty point cloud (no points)"),
        ("empty.csv", "an empty point cloud (no points)"),
        ("empty.npz", "an empty point cloud (no points)"),
        ("nan.xyz", "every one of its 2 points is NaN or inf"),
        ("twocol.xyz", "needs 3 columns (x y z)"),
        ("twocol_odd.xyz", "needs 3 columns (x y z)"),
        ("flat.npz", "needs 3 columns (x y z)"),
        ("text.npz", "needs numbers"),
    ],
)
def test_render_refuses_a_cloud_without_points_naming_the_cloud(tmp_path, name, message):
    cloud = _write(tmp_path, name)
    out = tmp_path / f"r_{name}.png"
    res = CliRunner().invoke(main, ["render", str(APARTMENT), "--points", str(cloud), "-o", str(out)])
    assert res.exit_code == 1, res.output
    assert res.stderr.startswith(f"{cloud}: ") and message in res.stderr  # the input, not the picture
    assert "Traceback" not in res.output and not out.exists()


def test_render_draws_the_finite_points_and_says_how_many_were_not(tmp_path):
    cloud = tmp_path / "c.xyz"
    cloud.write_text("1 2 0.5\n3 4 1\nnan 1 1\n")
    res = CliRunner().invoke(main, ["render", str(APARTMENT), "--points", str(cloud), "-o", str(tmp_path / "p.png")])
    assert res.exit_code == 0, res.output
    assert f"{cloud}: warning: 1 of 3 points are NaN or inf" in res.stderr


@pytest.mark.parametrize("name", ["empty.ply", "twocol.xyz", "twocol.npz", "flat.npz", "text.npz", "empty.xyz"])
def test_predict_refuses_them_too(tmp_path, name):
    pytest.importorskip("torch")
    pytest.importorskip("safetensors")
    cloud = _write(tmp_path, name)
    res = CliRunner().invoke(main, ["predict", str(cloud), "-o", str(tmp_path / "out")])
    assert res.exit_code == 1, res.output
    assert f"error: {cloud}: " in res.stderr and "Traceback" not in res.output
    assert not list(tmp_path.glob("out/*"))  # no scene made of scrambled points
