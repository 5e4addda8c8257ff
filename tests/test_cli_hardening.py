"""Regression tests of issue 14 (what a fuzzing campaign found), each with the issue's reproducer:
outputs and data safety, tracebacks and unlocated messages, resources."""

from __future__ import annotations

import errno
import json
import os
import re
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from sslang.cli import main

ROOT = Path(__file__).resolve().parents[1]
ROOM = ROOT / "examples" / "room.ssl"
WALL = "make_wall, id={}, a_x=0.0, a_y=0.0, a_z=0.0, b_x=4.0, b_y=0.0, b_z=0.0, height=2.5, thickness=0.2"
LOCATED = re.compile(r"^\S+:\d+:\d+: error: ", re.M)


def run(*args: str, input: bytes | str | None = None):
    r = CliRunner().invoke(main, list(args), input=input, catch_exceptions=True)
    assert r.exception is None or isinstance(r.exception, SystemExit), f"traceback: {r.exception!r}"
    assert "Traceback" not in r.output
    return r


def _room(tmp_path: Path) -> Path:
    src = tmp_path / "room.ssl"
    src.write_bytes(ROOM.read_bytes())
    return src


def _no_space(monkeypatch) -> None:
    def fsync(fd: int) -> None:
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", fsync)


# -- outputs and data safety ---------------------------------------------------------------------


def test_tokenize_o_without_suffix_checks_the_file_numpy_writes(tmp_path: Path) -> None:
    src = _room(tmp_path)
    r = run("tokenize", str(src), "-o", str(tmp_path / "tok"))
    assert r.exit_code == 0, r.output
    assert (tmp_path / "tok.npz").is_file() and not (tmp_path / "tok").exists()
    before = (tmp_path / "tok.npz").read_bytes()
    r = run("tokenize", str(src), "-o", str(tmp_path / "tok"))
    assert r.exit_code == 1 and "tok.npz exists; use --force" in r.stderr
    assert (tmp_path / "tok.npz").read_bytes() == before
    assert run("tokenize", str(src), "-o", str(tmp_path / "tok"), "--force").exit_code == 0


def test_a_users_out_tmp_npz_is_never_touched(tmp_path: Path) -> None:
    scenes = tmp_path / "scenes"
    scenes.mkdir()
    (scenes / "a.ssl").write_bytes(ROOM.read_bytes())
    mine = tmp_path / "OUT.tmp.npz"
    mine.write_bytes(b"my file")
    r = run("tokenize", str(scenes), "-o", str(tmp_path / "OUT.npz"))
    assert r.exit_code == 0, r.output
    assert mine.read_bytes() == b"my file"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["OUT.npz", "OUT.tmp.npz", "scenes"]
    single = run("tokenize", str(scenes / "a.ssl"), "-o", str(tmp_path / "OUT"), "--force")
    assert single.exit_code == 0 and mine.read_bytes() == b"my file"


def test_force_never_destroys_the_input_through_a_hard_link(tmp_path: Path) -> None:
    src = _room(tmp_path)
    text = src.read_bytes()
    for name, args in (("x.glb", ["compile"]), ("x.png", ["render"]), ("x.npz", ["tokenize"])):
        link = tmp_path / name
        os.link(src, link)
        r = run(*args, str(src), "-o", str(link), "--force")
        assert r.exit_code == 1 and "refusing to overwrite the input" in r.stderr, r.output
        assert src.read_bytes() == text and link.read_bytes() == text


@pytest.mark.parametrize(
    ("args", "name"),
    [(["compile"], "out.glb"), (["compile"], "out.obj"), (["render"], "plan.png"), (["tokenize"], "tok.npz")],
)
def test_a_full_disk_is_a_message_and_leaves_no_file(tmp_path: Path, monkeypatch, args, name) -> None:
    src = _room(tmp_path)
    _no_space(monkeypatch)
    r = run(*args, str(src), "-o", str(tmp_path / name))
    assert r.exit_code == 1 and "no space left on the device; nothing was written" in r.stderr, r.output
    assert sorted(p.name for p in tmp_path.iterdir()) == ["room.ssl"]  # no partial file, no temporary one


def test_a_kill_before_the_rename_leaves_no_file_that_blocks_the_rerun(tmp_path: Path, monkeypatch) -> None:
    import sslang.output

    src = _room(tmp_path)
    out = tmp_path / "out.glb"

    def killed(a, b):
        raise KeyboardInterrupt

    with monkeypatch.context() as m:
        m.setattr(sslang.output.os, "replace", killed)
        r = CliRunner().invoke(main, ["compile", str(src), "-o", str(out)])
        assert r.exit_code == 1  # click: "Aborted!"
    assert list(tmp_path.iterdir()) == [src]  # neither the output nor the temporary file
    # a kill -9 leaves the temporary file (no cleanup runs): the rerun is not blocked by it
    (tmp_path / ".out.glb.tmp999999999.glb").write_bytes(b"half")
    r = run("compile", str(src), "-o", str(out))
    assert r.exit_code == 0 and out.stat().st_size > 1000, r.output


@pytest.mark.parametrize(
    ("args", "name"), [(["compile"], "a/b/out.glb"), (["render"], "a/b/plan.png"), (["tokenize"], "a/b/tok.npz")]
)
def test_an_output_in_a_missing_folder_creates_it(tmp_path: Path, args, name) -> None:
    src = _room(tmp_path)
    r = run(*args, str(src), "-o", str(tmp_path / name))
    assert r.exit_code == 0, r.output
    assert (tmp_path / name).is_file()


def test_read_only_folders_are_a_clear_message(tmp_path: Path, monkeypatch) -> None:
    src = _room(tmp_path)
    ro = tmp_path / "ro"
    ro.mkdir()
    real = os.access
    # (these tests may run as root, who can write anywhere: the kernel's answer for ro/ is simulated)
    monkeypatch.setattr(os, "access", lambda p, mode: real(p, mode) and ro not in (Path(p), *Path(p).parents))
    for args in (["compile", str(src), "-o", str(ro / "x.glb")], ["tokenize", str(src), "-o", str(ro / "t.npz")]):
        r = run(*args)
        assert r.exit_code == 1 and "permission denied" in r.stderr, r.output
    r = run("synth", "--out", str(ro / "data"), "--scenes", "1", "--no-points", "--quiet")
    assert r.exit_code == 1 and "permission denied" in r.stderr, r.output
    r = run("eval", str(src), str(src), "--plots", str(ro / "plots"))
    assert r.exit_code == 1 and "permission denied" in r.stderr, r.output


# -- synth resume --------------------------------------------------------------------------------


def test_synth_resumes_after_a_kill_during_the_first_manifest_write(tmp_path: Path) -> None:
    from sslang.synth.dataset import MANIFEST, synthesize

    root = tmp_path / "data"
    root.mkdir()
    (root / f".{MANIFEST}.tmp999999999").write_bytes(b'{"format": ')  # what the killed run left
    s = synthesize(root, 1, 0, points=False, progress=False)
    assert s.done == 1 and (root / MANIFEST).is_file()
    assert not [p for p in root.iterdir() if ".tmp" in p.name]


def test_synth_resume_removes_what_a_kill_mid_write_left(tmp_path: Path) -> None:
    from sslang.synth.dataset import MARKER, scene_dir, synthesize

    root = tmp_path / "data"
    synthesize(root, 2, 0, points=False, progress=False)
    folder = scene_dir(root, 1)
    (folder / MARKER).unlink()  # scene 1 was being written when the run was killed
    stale = folder / ".ase_scene_language.txt.tmp999999999"
    stale.write_bytes(b"half")
    mine = folder / "notes.tmp.txt"
    mine.write_text("a user's file")
    s = synthesize(root, 2, 0, points=False, progress=False)
    assert (s.done, s.skipped) == (1, 1)
    assert not stale.exists() and mine.read_text() == "a user's file"


# -- tracebacks and unlocated messages --------------------------------------------------------


@pytest.mark.parametrize("suffix", ["glb", "obj"])
def test_compile_of_an_empty_or_all_skipped_scene_is_a_message(tmp_path: Path, suffix: str) -> None:
    empty = tmp_path / "empty.ssl"
    empty.write_text("")
    r = run("compile", str(empty), "-o", str(tmp_path / f"e.{suffix}"))
    assert r.exit_code == 1 and "nothing to write" in r.stderr and "it has no entities" in r.stderr, r.output
    skipped = tmp_path / "skipped.ssl"
    skipped.write_text(WALL.format(0).replace("b_x=4.0", "b_x=0.0") + "\n")
    r = run("compile", str(skipped), "-o", str(tmp_path / f"s.{suffix}"))
    assert r.exit_code == 1 and "none of its 1 entities compiled to a solid" in r.stderr
    assert "skipped.ssl:1:" in r.stderr and "wall_0: zero-length wall" in r.stderr
    assert not list(tmp_path.glob("[es].*[bj]"))


@pytest.mark.parametrize("origin", ["nan,0,0", "inf,0,0", "0,-inf,0", "1e308,0,0"])
@pytest.mark.parametrize("profile", ["native", "ase"])
def test_bad_origins_are_refused(tmp_path: Path, origin: str, profile: str) -> None:
    r = run("tokenize", str(_room(tmp_path)), "--profile", profile, "--origin", origin, "--json")
    assert r.exit_code == 2 and "the origin must be three finite numbers" in r.stderr, r.output


def test_bad_origins_are_refused_by_the_tokenizers() -> None:
    from sslang import TokenizeError, load_language

    lang = load_language()
    scene = lang.read(WALL.format(0))
    for profile in ("native", "ase"):
        tok = lang.tokenizer(profile)
        for o in ((float("nan"), 0, 0), (1e308, 0, 0), (0, float("inf"), 0)):
            with pytest.raises(TokenizeError, match="finite numbers"):
                tok.tokenize(scene, origin=o)
            with pytest.raises(TokenizeError, match="finite numbers"):
                tok.detokenize(tok.tokenize(scene).tokens, origin=o)


def test_non_utf8_stdin_is_read_as_bytes() -> None:
    data = (WALL.format(0) + "\n# caf\xe9\n").encode("latin-1")
    r = run("check", "-", input=data)
    assert r.exit_code == 1 and "<stdin>:2:6: error: the line is not UTF-8 text (byte 0xe9)" in r.stderr
    assert not re.search("[\udc80-\udcff]", r.stderr)
    r = run("fmt", "--lenient", "-", input=data)
    assert r.exit_code == 0 and r.stdout == WALL.format(0) + "\n"
    assert "(line skipped)" in r.stderr and not re.search("[\udc80-\udcff]", r.stdout + r.stderr)


def test_detokenize_of_a_missing_file_or_a_folder(tmp_path: Path) -> None:
    r = run("detokenize", str(tmp_path / "nope.json"))
    assert r.exit_code == 2 and "nope.json: No such file or directory" in r.stderr  # a usage error
    r = run("detokenize", str(tmp_path))
    assert r.exit_code == 1 and "Is a directory" in r.stderr
    (tmp_path / "t.json").write_text('{"tokens": "abc", "origin": 5}')
    r = run("detokenize", str(tmp_path / "t.json"))
    assert r.exit_code == 1 and 'a "tokens" list of integers' in r.stderr


def test_check_dev_zero_and_the_size_cap(tmp_path: Path, monkeypatch) -> None:
    r = run("check", "/dev/zero")
    assert r.exit_code == 1 and "/dev/zero:1:1: error: a NUL byte: this is not a scene file" in r.stderr
    import sslang.reader

    monkeypatch.setattr(sslang.reader, "MAX_FILE_BYTES", 100)
    big = tmp_path / "big.ssl"
    big.write_text((WALL.format(0) + "\n") * 3)
    r = run("fmt", str(big))
    assert r.exit_code == 1 and "big.ssl:1:1: error: the file is larger than 100 bytes" in r.stderr


def test_check_of_an_unreadable_folder_fails(tmp_path: Path, monkeypatch) -> None:
    folder = tmp_path / "locked"
    folder.mkdir()
    real = os.walk

    def walk(top, onerror=None, **kwargs):  # what os.walk does where it may not list (tests may run as root)
        if onerror is not None:
            onerror(PermissionError(errno.EACCES, "Permission denied", str(top)))
        return iter(())

    monkeypatch.setattr(os, "walk", walk)
    r = run("check", str(folder))
    monkeypatch.setattr(os, "walk", real)
    assert r.exit_code == 2 and "locked: cannot read the folder: Permission denied" in r.stderr, r.output


def test_tokenizer_range_errors_are_located_with_a_caret(tmp_path: Path) -> None:
    src = _room(tmp_path)
    r = run("tokenize", str(src), "--profile", "ase", "--origin", "100,0,0", "--json")
    assert r.exit_code == 1
    lines = r.stderr.splitlines()
    assert re.match(r"^\S+room.ssl:2:22: error: make_wall 0 \(line 2\): a_x=0.0 is outside the ase range", lines[0])
    assert lines[1].strip().startswith("make_wall, id=0") and lines[2] == " " * (4 + 21) + "^"


def test_compile_errors_are_located_with_a_caret(tmp_path: Path, monkeypatch) -> None:
    from sslang.mesh import compiler

    monkeypatch.setattr(compiler, "check_watertight", lambda meshes: [n for n in meshes if n == "wall_1"])
    monkeypatch.setattr(compiler, "repair_slivers", lambda solid, v, f, e: (v, f, e, solid))
    r = run("compile", str(_room(tmp_path)), "-o", str(tmp_path / "x.glb"))
    assert r.exit_code == 1
    assert re.search(r"room.ssl:3:1: error: wall_1: not watertight after compiling \(a bug", r.stderr), r.stderr
    assert "\n    make_wall, id=1," in r.stderr and "\n    ^" in r.stderr
    assert not (tmp_path / "x.glb").exists()


def test_lenient_skips_a_line_with_a_non_utf8_byte(tmp_path: Path) -> None:
    f = tmp_path / "latin.ssl"
    f.write_bytes((WALL.format(0) + "\n" + WALL.format(1).replace("b_x", "b_\xe9") + "\n").encode("latin-1"))
    r = run("check", "--lenient", str(f))
    assert r.exit_code == 0 and "latin.ssl:2:" in r.stderr and "(line skipped)" in r.stderr
    assert "1 file(s), 1 entities: ok" in r.stderr
    r = run("check", str(f))
    assert r.exit_code == 1 and LOCATED.search(r.stderr)


def test_fmt_lenient_never_promotes_a_later_comment_into_a_pragma(tmp_path: Path) -> None:
    f = tmp_path / "p.ssl"
    f.write_text("make_wal, id=0\n# ext: pillar\n" + WALL.format(0) + "\n")
    r = run("fmt", "--lenient", str(f))
    assert r.exit_code == 0 and "kept as '## ext:'" in r.stderr
    out = tmp_path / "out.ssl"
    out.write_text(r.stdout)
    assert r.stdout == "## ext: pillar\n" + WALL.format(0) + "\n"
    assert run("check", str(out)).exit_code == 0
    # a leading pragma stays one
    g = tmp_path / "g.ssl"
    g.write_text("# ext: pillar\nmake_wal, id=0\n" + WALL.format(0) + "\n")
    assert run("fmt", "--lenient", str(g)).stdout.startswith("# ext: pillar\n")


def test_cr_only_line_ends_are_line_ends(tmp_path: Path) -> None:
    f = tmp_path / "mac.ssl"
    f.write_bytes(ROOM.read_bytes().replace(b"\n", b"\r"))
    r = run("check", str(f))
    assert r.exit_code == 0 and "1 file(s), 7 entities: ok" in r.stderr, r.output
    r = run("fmt", str(f))
    assert r.stdout.encode() == ROOM.read_bytes()


# -- resources -----------------------------------------------------------------------------------


def test_errors_per_line_are_capped_and_long_lines_shortened(tmp_path: Path) -> None:
    f = tmp_path / "long.ssl"
    f.write_text("make_wall, id=0, " + ", ".join(f"zz{i}=1" for i in range(8000)) + "\n")
    assert f.stat().st_size > 40_000
    r = run("check", str(f))
    assert r.exit_code == 1
    assert len(r.stderr) < 5000, len(r.stderr)
    assert r.stderr.count("error: unknown key") == 10 and "7991 more error(s) on this line not shown" in r.stderr
    assert max(len(line) for line in r.stderr.splitlines()) < 200


def test_check_streams_a_large_file(tmp_path: Path) -> None:
    """Memory grows with the ids kept (16 bytes an entity), not with the file (100 bytes a line)."""
    import tracemalloc

    from sslang import load_language
    from sslang.reader import line_chunks

    reader = load_language().reader
    reader.check_chunks([WALL.format(0).encode()], "warm-up")
    peaks, sizes = [], []
    for n in (40_000, 80_000):
        f = tmp_path / f"big{n}.ssl"
        with f.open("w") as fh:
            for i in range(n):
                fh.write(WALL.format(i) + "\n")
        tracemalloc.start()
        kept, diags = reader.check_chunks(line_chunks(f, size=1 << 18), str(f))
        peaks.append(tracemalloc.get_traced_memory()[1])
        tracemalloc.stop()
        sizes.append(f.stat().st_size)
        assert (kept, diags) == (n, [])
    assert peaks[1] - peaks[0] < 0.25 * (sizes[1] - sizes[0]), (peaks, sizes)
    assert peaks[1] < sizes[1], (peaks, sizes)


def test_streamed_check_says_what_the_whole_file_reader_says(tmp_path: Path) -> None:
    from sslang import SceneError, load_language
    from sslang.reader import line_chunks

    lines = [WALL.format(i) for i in range(30)]
    lines[3] = lines[3].replace("height=2.5", "height=-1.0")
    lines.insert(
        5,
        "make_door, id=1000, wall0_id=29, wall1_id=-1, position_x=1.0, position_y=0.0, "
        "position_z=1.0, width=0.9, height=2.0",
    )  # a reference forward, into a later chunk
    lines.insert(
        7,
        "make_window, id=2000, wall0_id=77, wall1_id=-1, position_x=1.0, position_y=0.0, "
        "position_z=1.0, width=0.9, height=1.0",
    )  # dangling
    lines.append(WALL.format(2))  # a duplicate id, far from the first
    data = ("\n".join(lines) + "\n").encode() + b"# caf\xe9\n"
    f = tmp_path / "s.ssl"
    f.write_bytes(data)
    reader = load_language().reader
    for lenient in (False, True):
        try:
            whole = list(reader.read_bytes(data, str(f), lenient=lenient).warnings)
        except SceneError as e:
            whole = list(e.diagnostics)
        n, streamed = reader.check_chunks(line_chunks(f, size=300), str(f), lenient=lenient)
        assert [str(d) for d in streamed] == [str(d) for d in whole]
        assert len(whole) == 4
        if lenient:
            assert n == len(reader.read_bytes(data, str(f), lenient=True))


def test_check_json_of_a_stream_is_located(tmp_path: Path) -> None:
    f = tmp_path / "s.ssl"
    f.write_text(WALL.format(0) + "\n" + WALL.format(0) + "\n")
    r = run("check", "--json", str(f))
    (d,) = [json.loads(line) for line in r.stdout.splitlines()]
    assert r.exit_code == 1 and (d["line"], d["column"]) == (2, 15) and "duplicate id 0" in d["message"]


def test_tokenize_writes_what_it_says(tmp_path: Path) -> None:
    r = run("tokenize", str(_room(tmp_path)), "-o", str(tmp_path / "t.npz"))
    with np.load(tmp_path / "t.npz") as z:
        assert f"t.npz: {len(z['tokens'])} tokens" in r.stderr


def test_streamed_check_takes_ids_beyond_int64(tmp_path: Path) -> None:
    """(found by the fuzz harness) ids are unbounded integers; the streamed check keeps them exactly."""
    big = 99999999999999999999
    f = tmp_path / "s.ssl"
    f.write_text("\n".join([WALL.format(5), WALL.format(big), WALL.format(big)]) + "\n")
    r = run("check", str(f))
    assert r.exit_code == 1 and f"s.ssl:3:15: error: duplicate id {big}" in r.stderr, r.output
    f.write_text("\n".join([WALL.format(5), WALL.format(big)]) + "\n")
    assert run("check", str(f)).exit_code == 0


def test_check_finds_the_pragma_after_a_first_line_in_a_chunk_of_its_own(tmp_path: Path) -> None:
    """(found by the fuzz harness, case 1002120) LF after the first line, lone CRs after: check read
    the first chunk (one line) for the '# ext:' comment, while compile read the whole file."""
    ext = ROOT / "examples" / "extensions.ssl"
    f = tmp_path / "mixed.ssl"
    f.write_bytes(b"# a comment\n" + ext.read_bytes().replace(b"\n", b"\r"))
    r = run("check", str(f))
    assert r.exit_code == 0, r.output
    assert run("compile", str(f), "-o", str(tmp_path / "m.glb")).exit_code == 0


def test_a_cr_only_file_streams_in_chunks(tmp_path: Path) -> None:
    from sslang import load_language
    from sslang.reader import line_chunks

    f = tmp_path / "mac.ssl"
    f.write_bytes(("\r".join(WALL.format(i) for i in range(50)) + "\r").encode())
    chunks = list(line_chunks(f, size=500))
    assert len(chunks) > 5 and all(c.endswith(b"\r") for c in chunks)
    assert load_language().reader.check_chunks(chunks, str(f)) == (50, [])
    crlf = tmp_path / "dos.ssl"
    crlf.write_bytes(("\r\n".join(WALL.format(i) for i in range(50)) + "\r\n").encode())
    assert all(c.endswith(b"\r\n") for c in line_chunks(crlf, size=333))  # a CRLF is never split
    g = tmp_path / "nul.ssl"
    g.write_bytes(b"# a\r# b\r\n# c\x00")
    r = run("check", str(g))
    assert "nul.ssl:3:4: error: a NUL byte" in r.stderr, r.output
