"""sslang.output: atomic writes and the output guard (issue 14, "Outputs and data safety")."""

from __future__ import annotations

import errno
import os
from pathlib import Path

import pytest

from sslang.output import (
    OutputError,
    atomic_path,
    check_folder,
    check_output,
    is_temporary,
    remove_stale_temporaries,
    write_atomic,
)


def _no_space(monkeypatch) -> None:
    def fsync(fd: int) -> None:
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", fsync)


def test_a_full_disk_leaves_neither_a_partial_file_nor_a_temporary_one(tmp_path: Path, monkeypatch) -> None:
    _no_space(monkeypatch)
    with pytest.raises(OutputError, match=r"out.glb: cannot write: no space left on the device; nothing was written"):
        write_atomic(tmp_path / "out.glb", b"x" * 1000)
    assert list(tmp_path.iterdir()) == []


def test_a_full_disk_keeps_the_old_file(tmp_path: Path, monkeypatch) -> None:
    target = tmp_path / "out.glb"
    target.write_bytes(b"old")
    _no_space(monkeypatch)
    with pytest.raises(OutputError):
        write_atomic(target, b"new")
    assert target.read_bytes() == b"old" and [p.name for p in tmp_path.iterdir()] == ["out.glb"]


def test_a_failing_writer_leaves_nothing(tmp_path: Path) -> None:
    with pytest.raises(ValueError), atomic_path(tmp_path / "plan.png") as tmp:
        tmp.write_bytes(b"half a pic")
        raise ValueError("the writer failed")
    assert list(tmp_path.iterdir()) == []


def test_the_temporary_file_keeps_the_suffix_and_never_takes_a_users_file(tmp_path: Path) -> None:
    user = tmp_path / "OUT.tmp.npz"
    user.write_bytes(b"mine")
    taken = tmp_path / f".OUT.npz.tmp{os.getpid()}.npz"
    taken.write_bytes(b"also mine")
    with atomic_path(tmp_path / "OUT.npz") as tmp:
        assert tmp.suffix == ".npz" and tmp not in (user, taken) and is_temporary(tmp.name)
        tmp.write_bytes(b"new")
    assert user.read_bytes() == b"mine" and taken.read_bytes() == b"also mine"
    assert (tmp_path / "OUT.npz").read_bytes() == b"new"


def test_no_overwrite_refuses_a_file_made_meanwhile(tmp_path: Path) -> None:
    target = tmp_path / "t.npz"
    with pytest.raises(OutputError, match="exists; use --force"), atomic_path(target, overwrite=False) as tmp:
        tmp.write_bytes(b"new")
        target.write_bytes(b"made meanwhile")
    assert target.read_bytes() == b"made meanwhile" and len(list(tmp_path.iterdir())) == 1


def test_check_output_refuses_the_input_through_a_hard_link_and_a_symlink(tmp_path: Path) -> None:
    src = tmp_path / "scene.ssl"
    src.write_text("make_wall")
    hard = tmp_path / "hard.glb"
    os.link(src, hard)
    soft = tmp_path / "soft.glb"
    soft.symlink_to(src)
    for out in (src, hard, soft):
        with pytest.raises(OutputError, match="refusing to overwrite the input"):
            check_output(out, force=True, inputs=[str(src)])
    assert src.read_text() == "make_wall"


def test_check_output_existing_file_folder_and_missing_parents(tmp_path: Path) -> None:
    (tmp_path / "a.glb").write_bytes(b"")
    with pytest.raises(OutputError, match=r"a\.glb exists; use --force to overwrite it"):
        check_output(tmp_path / "a.glb")
    assert check_output(tmp_path / "a.glb", force=True) == tmp_path / "a.glb"
    with pytest.raises(OutputError, match="is a folder"):
        check_output(tmp_path, force=True)
    assert check_output(tmp_path / "new" / "deeper" / "x.glb").parent.is_dir()
    (tmp_path / "file").write_text("")
    with pytest.raises(OutputError, match="is not a folder"):
        check_output(tmp_path / "file" / "x.glb")


def test_read_only_folders_are_a_clear_message(tmp_path: Path, monkeypatch) -> None:
    # (tests may run as root, for whom no folder is read-only: the kernel's answer is simulated)
    monkeypatch.setattr(os, "access", lambda path, mode: False)
    with pytest.raises(OutputError, match=r"cannot write into .*permission denied"):
        check_output(tmp_path / "x.glb")
    with pytest.raises(OutputError, match="cannot write into the folder: permission denied"):
        check_folder(tmp_path / "plots")


def test_stale_temporaries_are_removed_live_ones_and_user_files_kept(tmp_path: Path) -> None:
    dead = tmp_path / ".points.csv.gz.tmp999999999"
    live = tmp_path / f".scene.txt.tmp{os.getpid()}"
    user = tmp_path / "notes.tmp123"
    for p in (dead, live, user):
        p.write_text("")
    assert remove_stale_temporaries(tmp_path) == [dead]
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([live.name, user.name])
