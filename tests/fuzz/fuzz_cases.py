"""Mutation fuzzing of real-format scene files through every subcommand, in process.

A seeded mutator (:func:`mutate`) damages real files (the examples, the golden and bad-input
files of the tests, and the real ASE files when ../shared is there) the ways real files get
damaged: a byte flipped, a line cut or doubled, a number made extreme, an id repeated, line ends
changed, NUL and non-UTF-8 bytes, an ``# ext:`` comment. :func:`run_case` runs one mutated file
through check, fmt, tokenize, detokenize, compile, render and eval with click's CliRunner and
returns every broken promise:

- no traceback, and exit 0, 1 or 2;
- every error located: each ``error:`` line is ``FILE:LINE:COL: error: ...``, and a failure
  says something;
- no output without a message naming every dropped entity (``fmt --lenient``: every line left
  out has a warning at its line; ``compile``: every entity is a node, part of one, or named in
  a warning at its line);
- every written mesh watertight (as float32 readers merge vertices).

Cases are numbered: case ``k`` is the same file and the same commands on every machine, so a
failure is reproduced with :func:`case` and :func:`run_case` alone.
"""

from __future__ import annotations

import json
import random
import re
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
FIXTURES = ROOT.parent / "shared" / "fixtures"
ALL_EXTENSIONS = ("prim", "curved_wall", "wall_prim", "door_state", "pillar")

_SURROGATES = re.compile("[\udc80-\udcff]")
#: A located diagnostic line, as the reader writes it.
LOCATED = re.compile(r"^(?P<file>.+?):(?P<line>\d+):(?P<col>\d+): (?P<sev>error|warning): ")

_EXTREMES = [
    "nan",
    "inf",
    "-inf",
    "1e308",
    "-1e308",
    "1e-320",
    "-0.0",
    "0",
    "99999999999999999999",
    "-1",
    "+1",
    "1.2.3",
    "",
    "0x10",
    "1_000",
    "٣",
    "1e5",
    "-1e5",
    "3.4e38",
    "0.000001",
]
_BYTES = [b"\0", b"\r", b"\n", b"\r\n", b"\xff", b"\xe9", b"\xc3", b",", b"=", b"#", b" ", b"\t", b"\x1b"]
_BYTES.append(b"\xef\xbb\xbf")  # a byte-order mark
_ORIGINS = ["0,0,0", "-2.6,-3.3,0", "nan,0,0", "inf,0,0", "1e308,0,0", "1,2", "a,b,c", "-1e9,0,0", "100,100,100"]
_PRAGMAS = [b"# ext: pillar\n", b"# ext: prim door_state\n", b"# ext: pilar\n", b"# ext: nothere.lark\n", b"#ext:\n"]


def seeds() -> list[tuple[str, bytes]]:
    """The real-format files mutated: (name, bytes), sorted by name."""
    paths = [*ROOT.glob("examples/*.ssl"), *ROOT.glob("tests/golden/*.ssl"), *ROOT.glob("tests/bad_input/*")]
    if FIXTURES.is_dir():
        paths += [*FIXTURES.glob("ase/*/ase_scene_language.txt"), *FIXTURES.glob("released_model_outputs/*.txt")]
    return sorted((str(p.relative_to(ROOT.parent)), p.read_bytes()) for p in paths if p.is_file())


def mutate(data: bytes, rng: random.Random, others: list[bytes]) -> bytes:
    """``data`` with one to four mutations drawn by ``rng`` (``others``: files to splice from)."""
    for _ in range(rng.choice((1, 1, 1, 2, 2, 3, 4))):
        data = _one(data, rng, others)
    return data


def _one(data: bytes, rng: random.Random, others: list[bytes]) -> bytes:
    lines = data.split(b"\n")
    kind = rng.randrange(16)
    if kind == 0 and data:  # flip a byte
        i = rng.randrange(len(data))
        return data[:i] + bytes([data[i] ^ (1 << rng.randrange(8))]) + data[i + 1 :]
    if kind == 1 and data:  # cut a range
        i = rng.randrange(len(data))
        return data[:i] + data[i + rng.randrange(1, 40) :]
    if kind == 2:  # insert a byte that matters
        i = rng.randrange(len(data) + 1)
        return data[:i] + rng.choice(_BYTES) + data[i:]
    if kind == 3 and lines:  # double a line (duplicate ids)
        i = rng.randrange(len(lines))
        lines.insert(rng.randrange(len(lines) + 1), lines[i])
        return b"\n".join(lines)
    if kind == 4 and len(lines) > 1:  # drop a line (dangling references)
        del lines[rng.randrange(len(lines))]
        return b"\n".join(lines)
    if kind == 5 and len(lines) > 1:  # swap two lines
        i, j = rng.randrange(len(lines)), rng.randrange(len(lines))
        lines[i], lines[j] = lines[j], lines[i]
        return b"\n".join(lines)
    if kind in (6, 7):  # a value made extreme
        spots = [m for m in re.finditer(rb"=([^,\n]*)", data)]
        if spots:
            m = rng.choice(spots)
            return data[: m.start(1)] + rng.choice(_EXTREMES).encode() + data[m.end(1) :]
    if kind == 8:  # line ends
        return rng.choice([data.replace(b"\n", b"\r\n"), data.replace(b"\n", b"\r"), data.rstrip(b"\n")])
    if kind == 9:  # a key renamed or removed
        spots = [m for m in re.finditer(rb", ([a-z_0-9]+)=[^,\n]*", data)]
        if spots:
            m = rng.choice(spots)
            repl = rng.choice([b"", m.group(0).replace(b"=", b"x=", 1), m.group(0) + m.group(0)])
            return data[: m.start()] + repl + data[m.end() :]
    if kind == 10:  # an id or reference made another
        spots = [m for m in re.finditer(rb"(?:id|wall0_id|wall1_id|bbox_id)=(-?\d+)", data)]
        if spots:
            m = rng.choice(spots)
            return data[: m.start(1)] + str(rng.choice((-1, 0, 1, 999, 1000, 3000, 10**6))).encode() + data[m.end(1) :]
    if kind == 11:  # an extension comment
        return rng.choice(_PRAGMAS) + data if rng.random() < 0.7 else data + b"\n" + rng.choice(_PRAGMAS)
    if kind == 12 and others:  # splice a line from another file
        src = rng.choice(others).split(b"\n")
        lines.insert(rng.randrange(len(lines) + 1), rng.choice(src))
        return b"\n".join(lines)
    if kind == 13 and data:  # truncate
        return data[: rng.randrange(len(data) + 1)]
    if kind in (14, 15):  # a number moved, most often still in range: the geometry changes, not the validity
        spots = [m for m in re.finditer(rb"=(-?\d+\.\d+)", data)]
        if spots:
            m = rng.choice(spots)
            x = float(m.group(1)) * rng.choice((1.0, -1.0, 0.5, 2.0, 0.0)) + rng.choice((0.0, 1e-6, -1e-6, 0.05, 1.0))
            return data[: m.start(1)] + repr(round(x, rng.choice((1, 3, 6, 9)))).encode() + data[m.end(1) :]
    return data


@dataclass
class Case:
    """One fuzz case: a mutated file, and which subcommands it goes through."""

    number: int
    seed_name: str
    data: bytes
    exts: tuple[str, ...]
    heavy: bool  # also render and eval (slower)
    problems: list[str] = field(default_factory=list)


def case(number: int, pool: list[tuple[str, bytes]] | None = None) -> Case:
    """Case ``number``: the same everywhere."""
    pool = pool if pool is not None else seeds()
    rng = random.Random(number)
    valid = [p for p in pool if "bad_input" not in p[0]]
    source = valid if valid and rng.random() < 0.75 else pool  # mostly valid files: the mutations reach compile
    name, data = source[rng.randrange(len(source))]
    mutated = mutate(data, rng, [d for _, d in pool])
    exts = ALL_EXTENSIONS if rng.random() < 0.3 else ()
    return Case(number, name, mutated, exts, heavy=rng.random() < 0.08)


def run_case(c: Case, workdir: Path | None = None) -> list[str]:
    """Run case ``c`` through the subcommands; the promises it broke (empty: none)."""
    from click.testing import CliRunner

    from sslang.cli import main

    runner = CliRunner()
    with tempfile.TemporaryDirectory(dir=workdir) as tmp:
        d = Path(tmp)
        src = d / "scene.ssl"
        src.write_bytes(c.data)
        ext = [a for e in c.exts for a in ("--ext", e)]
        problems = c.problems

        def run(*args: str, stdin: bytes | None = None) -> tuple[int, str, str]:
            r = runner.invoke(main, [*args], input=stdin, catch_exceptions=True)
            _judge(c, args, r, problems)
            return r.exit_code, r.stdout, r.stderr

        code, _, _ = run("check", str(src), *ext)
        run("check", "--json", "--lenient", str(src), *ext)
        run("check", "-", *ext, stdin=c.data)
        _stream_agrees(c, src, problems)
        fcode, out, ferr = run("fmt", "--lenient", str(src), *ext)
        if fcode == 0:
            _fmt_names_dropped(c, out, ferr, problems)
            g = d / "formatted.ssl"
            g.write_text(out, encoding="utf-8")
            # what fmt writes reads back as valid
            gcode, _, gerr = run("check", str(g), *ext)
            if gcode != 0:
                problems.append(f"fmt --lenient wrote a file that check rejects:\n{gerr[:2000]}")
        for profile in ("native", "ase"):
            tcode, tout, _ = run("tokenize", str(src), "--profile", profile, "--json", *ext)
            if tcode == 0:
                j = d / f"tok_{profile}.json"
                j.write_text(tout, encoding="utf-8")
                run("detokenize", str(j), *ext)
                payload = json.loads(tout)
                payload["tokens"] = payload["tokens"][: max(1, len(payload["tokens"]) // 2)]
                j.write_text(json.dumps(payload), encoding="utf-8")
                run("detokenize", str(j), *ext)
        run("tokenize", str(src), "-o", str(d / "tok"), *ext)
        origin = _ORIGINS[c.number % len(_ORIGINS)]
        run("tokenize", str(src), "--profile", ("native", "ase")[c.number % 2], "--origin", origin, "--json", *ext)
        run("tokenize", str(d), "-o", str(d / "corpus.npz"), "--skip-invalid", *ext)  # the folder: a corpus
        for out_name in ("scene.glb", "scene.obj"):
            target = d / out_name
            ccode, _, cerr = run("compile", str(src), "-o", str(target), *ext)
            if ccode == 0:
                if not target.is_file():
                    problems.append(f"compile exited 0 and wrote no {out_name}")
                else:
                    _mesh_watertight(c, target, problems)
                    if out_name == "scene.glb":
                        _compile_names_dropped(c, target, cerr, problems)
            elif target.exists():
                problems.append(f"compile failed (exit {ccode}) and left {out_name} behind")
            if code != 0 and ccode == 0:
                problems.append("compile accepted a file that check rejects")
        if c.heavy:
            run("render", str(src), "-o", str(d / "plan.png"), *ext)
            run("compile", str(src), "-o", str(d / "w.glb"), "--bboxes", "wireframe", *ext)
            w = d / "w.glb"
            if w.is_file():
                _mesh_watertight(c, w, problems)
            gt = d / "gt.ssl"
            gt.write_bytes(c.data)
            run("eval", str(src), str(gt), *ext)
        leftovers = [p.name for p in d.iterdir() if ".tmp" in p.name]
        if leftovers:
            problems.append(f"temporary files left behind: {leftovers}")
    return problems


def _judge(c: Case, args: tuple[str, ...], r, problems: list[str]) -> None:
    cmd = "sslang " + " ".join(args)
    exc = r.exception
    if exc is not None and not isinstance(exc, SystemExit):
        import traceback

        tb = "".join(traceback.format_exception(exc))
        problems.append(f"{cmd}: traceback\n{tb[-3000:]}")
        return
    if r.exit_code not in (0, 1, 2):
        problems.append(f"{cmd}: exit code {r.exit_code}")
    err = r.stderr
    if "Traceback (most recent call last)" in err or "Traceback (most recent call last)" in r.stdout:
        problems.append(f"{cmd}: a traceback was printed\n{err[-2000:]}")
    for line in err.splitlines():
        if " error: " in line and not line.startswith(" ") and not LOCATED.match(line):
            problems.append(f"{cmd}: an error without FILE:LINE:COL: {line[:300]}")
    if "--json" in args and args[0] == "check":
        for line in r.stdout.splitlines():
            d = json.loads(line)
            if not (d.get("file") and int(d.get("line", 0)) >= 1 and int(d.get("column", 0)) >= 1):
                problems.append(f"{cmd}: a JSON diagnostic without a location: {line[:300]}")
    if r.exit_code != 0 and not err.strip() and not ("--json" in args and r.stdout.strip()):
        problems.append(f"{cmd}: exit {r.exit_code} without a message")
    if _SURROGATES.search(err) or _SURROGATES.search(r.stdout):
        problems.append(f"{cmd}: undecodable bytes echoed as surrogates")


def _stream_agrees(c: Case, src: Path, problems: list[str]) -> None:
    """``check`` streams a file in chunks: it must say what reading the whole file says."""
    from sslang import SceneError, load_language
    from sslang.language import scene_language
    from sslang.reader import line_chunks

    if b"\0" in c.data:
        return  # files are refused at their NUL byte, streamed or not (line_chunks, read_scene_bytes)
    base = load_language(c.exts)
    try:
        lang = scene_language(base, c.data.decode("utf-8", "surrogateescape"), src)
    except SceneError:
        return  # a bad '# ext:' comment stops both the same way (the CLI runs show it)
    for lenient in (False, True):
        try:
            scene = lang.reader.read_bytes(c.data, str(src), lenient=lenient)
            # (less the note on an '# ext:' comment kept as '## ext:', which is about writing the scene back)
            want = [str(d) for d in scene.warnings if "kept as '## ext:'" not in d.message]
            kept = len(scene)
        except SceneError as e:
            want, kept = [str(d) for d in e.diagnostics], None
        except Exception:
            return  # the CLI runs report it
        try:
            n, diags = lang.reader.check_chunks(line_chunks(src, size=97), str(src), lenient=lenient)
        except SceneError as e:
            n, diags = None, list(e.diagnostics)
        got = [str(d) for d in diags]
        if got != want or (kept is not None and n != kept):
            problems.append(
                f"streamed check (lenient={lenient}) differs from reading the whole file:\n{got[:5]}\n{want[:5]}"
            )


def _fmt_names_dropped(c: Case, out: str, err: str, problems: list[str]) -> None:
    """Every command line of the input that fmt --lenient left out has a warning at its line."""
    text = c.data.decode("utf-8", "surrogateescape").replace("\r\n", "\n").replace("\r", "\n")
    commands = [n for n, line in enumerate(text.split("\n"), 1) if line.split("#", 1)[0].strip() and "\0" not in line]
    written = [line for line in out.split("\n") if line.strip() and not line.startswith("#")]
    warned = {int(m["line"]) for m in map(LOCATED.match, err.splitlines()) if m and m["sev"] == "warning"}
    unnamed = [n for n in commands if n not in warned]
    if len(written) < len(unnamed):
        problems.append(
            f"fmt --lenient wrote {len(written)} of {len(commands)} command lines; "
            f"lines without a warning: {unnamed[:20]}\n{err[:2000]}"
        )


def _compile_names_dropped(c: Case, glb: Path, err: str, problems: list[str]) -> None:
    """Every entity is a node of the GLB, a member of one, or named in a warning at its line."""
    import trimesh

    from sslang import load_language
    from sslang.language import scene_language

    text = c.data.decode("utf-8")
    lang = scene_language(load_language(c.exts), text, None)
    scene = lang.read(text, "scene.ssl")
    tm = trimesh.load(glb, force="scene")
    names = set(tm.geometry)
    members: set[str] = set()
    for g in tm.geometry.values():
        extras = g.metadata.get("extras") or {}
        members.update(extras.get("members", []))
    warned = {int(m["line"]) for m in map(LOCATED.match, err.splitlines()) if m}
    from sslang.mesh.context import node_name

    ordinals: dict[str, int] = {}
    for e in scene.entities:
        k = ordinals[e.command] = ordinals.get(e.command, -1) + 1
        label = node_name(e, k)
        if label not in names and label not in members and e.line not in warned:
            problems.append(f"compile dropped {label} (line {e.line}) without a warning\n{err[:1500]}")


def _mesh_watertight(c: Case, path: Path, problems: list[str]) -> None:
    import trimesh

    from sslang.mesh.kernel import check_watertight

    loaded = trimesh.load(path, force="scene", process=False)
    meshes = {name: (g.vertices, g.faces) for name, g in loaded.geometry.items()}
    bad = check_watertight(meshes)
    if bad:
        problems.append(f"{path.name}: not watertight once read back: {bad[:10]}")
