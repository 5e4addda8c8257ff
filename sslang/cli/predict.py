"""``sslang predict INPUT... -o OUT``: point clouds in, grammar-constrained scene programs out.

INPUT is an ASE scene folder (real, or one that ``sslang synth`` wrote: its
``semidense_points.csv.gz`` is read with the released confidence filter), a point-cloud file (PLY,
XYZ, NPZ, or CSV[.gz] with ``px_world, py_world, pz_world``, as ``render --points`` reads), or a
folder of scene folders. Each cloud is voxelized as in training, decoded under the automaton of the
checkpoint's language, and written back in world coordinates (the voxel shift undone), one
``# logp=`` confidence per entity, so that ``sslang eval`` can rank detections.

One scene and ``-o NAME.txt`` (or ``.ssl``, or ``-`` for stdout) writes one file; otherwise ``OUT``
is a folder of ``OUT/<scene>.txt``, which ``sslang eval OUT GT`` reads as it is.
"""

from __future__ import annotations

import importlib.resources
import sys
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import click
import numpy as np

from ..ase import LANGUAGE_FILE, POINTS_FILE, Confidence, load_points, read_points
from ..errors import SslangError
from ..language import Language, available_extensions, load_language
from ..output import check_folder, check_output, write_atomic
from ..scene import Scene
from .inputs import SCENE_SUFFIXES, ext_option, fail, language_of, read_path, require_paths

__all__ = [
    "CLOUD_SUFFIXES",
    "MIN_POINTS",
    "Source",
    "coordinate_reach",
    "default_model",
    "find_sources",
    "load_cloud",
    "predict_command",
    "scene_text",
]

#: Point-cloud files ``sslang predict`` reads (the ones ``render --points`` reads).
CLOUD_SUFFIXES = (".ply", ".xyz", ".npz", ".csv", ".csv.gz")
#: Fewer points than this (after the filters) is an error: there is nothing to predict from.
MIN_POINTS = 50
#: The shipped model, package data of sslang.neural.
SHIPPED_MODEL = "shipped/small.safetensors"


@dataclass(frozen=True)
class Source:
    """One scene to predict: its name (the output file's stem), where its points are, and how to read them."""

    name: str
    path: Path
    kind: str  # "folder" (an ASE scene folder) or "cloud" (a point-cloud file)


def _points_file(folder: Path) -> Path | None:
    for name in (POINTS_FILE, "semidense_points.csv"):
        if (folder / name).is_file():
            return folder / name
    return None


def _cloud_stem(path: Path) -> str:
    name = path.name
    for suffix in CLOUD_SUFFIXES:
        if name.lower().endswith(suffix):
            return name[: -len(suffix)]
    return path.stem


def find_sources(paths: Sequence[str | Path]) -> list[Source]:
    """The scenes named by INPUT arguments, in order (a folder of scene folders: sorted by name).

    SslangError for a path that is none of the accepted inputs, and for two scenes of one name.

    >>> import tempfile, pathlib
    >>> root = pathlib.Path(tempfile.mkdtemp())
    >>> for s in ("b", "a"):
    ...     (root / s).mkdir(); _ = (root / s / "semidense_points.csv.gz").write_bytes(b"")
    >>> _ = (root / "c.ply").write_bytes(b"")
    >>> [(s.name, s.kind) for s in find_sources([root, root / "c.ply"])]
    [('a', 'folder'), ('b', 'folder'), ('c', 'cloud')]
    """
    out: list[Source] = []
    for p in map(Path, paths):
        if p.is_dir():
            if _points_file(p) is not None:
                out.append(Source(p.name, p, "folder"))
                continue
            if (p / LANGUAGE_FILE).is_file():
                raise SslangError(f"{p}: a scene folder without {POINTS_FILE}: there are no points to predict from")
            inner = [Source(c.name, c, "folder") for c in sorted(p.iterdir()) if c.is_dir() and _points_file(c)]
            if not inner:
                raise SslangError(
                    f"{p}: neither a scene folder nor a folder of scene folders (no {POINTS_FILE} in it or its folders)"
                )
            out.extend(inner)
        elif p.is_file():
            if not p.name.lower().endswith(CLOUD_SUFFIXES):
                raise SslangError(f"{p}: not a point cloud (expected {', '.join(CLOUD_SUFFIXES)} or a scene folder)")
            out.append(Source(_cloud_stem(p), p, "cloud"))
        else:
            raise SslangError(f"{p}: no such file or folder")
    seen: dict[str, Path] = {}
    for s in out:
        if s.name in seen:
            raise SslangError(f"two inputs would both write {s.name}.txt: {seen[s.name]} and {s.path}")
        seen[s.name] = s.path
    return out


def coordinate_reach(language: Language, profile: str = "native") -> dict[str, tuple[float, str]]:
    """How far (m) from the cloud's minimum corner each axis can reach in the model's frame: the
    smallest upper bound of the language's coordinate parameters, with the type that sets it.

    >>> from sslang import load_language
    >>> coordinate_reach(load_language())["x"]
    (50.0, 'coord_x in [-50, 50] m')
    """
    reach: dict[str, tuple[float, str]] = {}
    tok = language.tokenizer(profile)
    for fields in tok.fields.values():
        for f in fields:
            t = f.param.type.as_dict() if f.param is not None else {}
            axis = t.get("axis")
            if axis in ("x", "y", "z") and "max" in t:
                hi = float(t["max"])
                if axis not in reach or hi < reach[axis][0]:
                    reach[axis] = (hi, f"{t['name']} in [{t['min']:g}, {t['max']:g}] {t.get('unit', 'm')}")
    return reach


def load_cloud(
    source: Source, reach: dict[str, tuple[float, str]] | None = None, *, min_points: int = MIN_POINTS
) -> tuple[np.ndarray, list[str]]:
    """The (N, 3) world points of ``source`` that pass the filters, and warnings about what was dropped.

    Filters: rows with NaN or inf are dropped; a scene folder's points (and a CSV with
    ``inv_dist_std, dist_std`` columns) keep the released confidence filter. SslangError, naming the
    file, for an empty cloud, one that is all NaN, fewer than ``min_points`` left, or a cloud wider
    than ``reach`` (:func:`coordinate_reach`) along an axis.

    >>> import tempfile, pathlib
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "c.xyz"
    >>> _ = p.write_text("".join(f"{i % 7} {i % 5} {i % 3}\\n" for i in range(60)) + "nan 0 0\\n")
    >>> pts, warnings = load_cloud(Source("c", p, "cloud"))
    >>> pts.shape, warnings
    ((60, 3), ['1 of 61 points are NaN or inf and were dropped'])
    """
    path = _points_file(source.path) if source.kind == "folder" else source.path
    assert path is not None
    warnings: list[str] = []
    conf: np.ndarray | None = None
    if path.name.lower().endswith((".csv", ".csv.gz")):
        try:
            cloud = read_points(path, confidence=None)
            pts = cloud.xyz
            c = Confidence()
            conf = (cloud.inv_dist_std <= c.max_inv_dist_std) & (cloud.dist_std <= c.max_dist_std)
        except SslangError:
            if source.kind == "folder":
                raise
            pts = load_points(path)
    else:
        pts = load_points(path)
    total = len(pts)
    if total == 0:
        raise SslangError(f"{path}: an empty point cloud (no points)")
    finite = np.isfinite(pts).all(axis=1)
    if not finite.any():
        raise SslangError(f"{path}: every one of its {total} points is NaN or inf")
    if not finite.all():
        warnings.append(f"{total - int(finite.sum())} of {total} points are NaN or inf and were dropped")
    keep = finite if conf is None else finite & conf
    pts = pts[keep]
    if len(pts) < min_points:
        raise SslangError(
            f"{path}: only {len(pts)} of its {total} points are left after the filters "
            f"(finite{', confident' if conf is not None else ''}); at least {min_points} are needed"
        )
    if reach:
        span = pts.max(axis=0) - pts.min(axis=0)
        for k, axis in enumerate("xyz"):
            if axis in reach and span[k] > reach[axis][0]:
                raise SslangError(
                    f"{path}: the cloud spans {span[k]:.2f} m along {axis}, more than the language's coordinates "
                    f"reach from its minimum corner ({reach[axis][0]:g} m: {reach[axis][1]}); "
                    f"crop it, or remove outliers"
                )
    return np.ascontiguousarray(pts, dtype=np.float64), warnings


def scene_text(scene: Scene, entity_logprobs: Sequence[float], header: Sequence[str] = ()) -> str:
    """The scene's canonical text with a ``# logp=`` comment per entity (what ``sslang eval`` reads as its
    confidence) and ``header`` comment lines on top.

    >>> from sslang import load_language
    >>> s = load_language().read("make_wall, id=0, a_x=0.0, a_y=0.0, a_z=0.0, b_x=4.0, b_y=0.0, "
    ...                          "b_z=0.0, height=2.5, thickness=0.0\\n")
    >>> print(scene_text(s, [-0.25], ["made by a test"]), end="")
    # made by a test
    make_wall, id=0, a_x=0.0, a_y=0.0, a_z=0.0, b_x=4.0, b_y=0.0, b_z=0.0, height=2.5, thickness=0.0  # logp=-0.25
    """
    if len(scene) != len(entity_logprobs):
        raise ValueError(f"{len(scene)} entities but {len(entity_logprobs)} log-probabilities")
    for entity, lp in zip(scene, entity_logprobs, strict=True):
        entity.comment = f" logp={float(lp):.4g}"
    scene.comments = tuple((0, " " + h) for h in header)
    return scene.write()


def default_model() -> Path:
    """The shipped model's file (package data of ``sslang.neural``); SslangError when this install lacks it."""
    try:
        ref = importlib.resources.files("sslang.neural").joinpath(SHIPPED_MODEL)
    except ModuleNotFoundError as e:
        raise SslangError(f"the shipped model needs sslang.neural ({e})") from None
    path = Path(str(ref))
    if not path.is_file():
        raise SslangError(f"this install has no shipped model ({SHIPPED_MODEL} in sslang.neural); pass --model CKPT")
    return path


def _language_difference(model_lang: Language, selected: Language) -> str:
    a, b = set(model_lang.extensions), set(selected.extensions)
    parts = [f"the model's extensions are [{', '.join(model_lang.extensions) or 'none'}]"]
    parts.append(f"--ext selects [{', '.join(selected.extensions) or 'none'}]")
    if a == b:
        parts.append("the same names, but their declarations differ (another version of an extension file?)")
    cmds_a, cmds_b = set(model_lang.commands), set(selected.commands)
    if cmds_b - cmds_a:
        parts.append("the model cannot write " + ", ".join(sorted(cmds_b - cmds_a)))
    if cmds_a - cmds_b:
        parts.append("--ext leaves out " + ", ".join(sorted(cmds_a - cmds_b)))
    return "; ".join(parts)


def _installed_language(meta: dict[str, Any]) -> Language | None:
    """The checkpoint's language loaded as installed (with its extensions' Python modules, and an
    extension loaded by path from that path when it is still there); None when it differs."""
    rec = meta["language"]
    known = set(available_extensions())
    names = []
    for e in rec["extensions"]:
        files = [f["name"] for f in rec["fragments"] if f.get("extension") == e and f["name"].endswith(".lark")]
        names.append(e if e in known or not files or not Path(files[0]).is_file() else files[0])
    try:
        lang = load_language(names)
    except SslangError:
        return None
    return lang if _same_language(lang, meta) else None


def _same_language(lang: Language, meta: dict[str, Any]) -> bool:
    """Whether ``lang`` is the checkpoint's language: the same hash, or the same declarations and the
    same meaning of every token and slot (a hash made by another sslang version)."""
    from ..neural.checkpoint import vocabulary_tables

    rec = meta["language"]
    if lang.hash == rec["hash"]:
        return True
    texts = sorted((f.name, f.text) for f in lang.fragments)
    if texts != sorted((f["name"], f["text"]) for f in rec["fragments"]):
        return False
    return vocabulary_tables(lang.tokenizer(meta["profile"])) == meta["vocabulary"]


def _pragma(lang: Language) -> str | None:
    """``ext: ...`` naming the extensions, so that check/eval/compile select them from the file."""
    if not lang.extensions:
        return None
    known = set(available_extensions())
    names = []
    for e in lang.extensions:
        if e in known:
            names.append(e)
        else:
            files = [f.name for f in lang.fragments if f.extension == e and f.name.endswith(".lark")]
            path = Path(files[0]) if files else None
            names.append(str(path.resolve()) if path is not None and path.is_file() else e)
    return "ext: " + " ".join(names)


def _sampling(top_p: float | None, temperature: float | None, samples: int, beam: int):
    from ..decoding import GREEDY, Sampling

    if top_p is not None and temperature is not None:
        raise click.UsageError("give --top-p or --temperature, not both")
    if beam > 1 and (top_p is not None or (temperature or 0) > 0 or samples > 1):
        raise click.UsageError("--beam N searches for the likeliest scene: no --top-p, --temperature or --samples")
    if top_p is not None:
        return Sampling(temperature=1.0, top_p=top_p)
    if temperature is not None and temperature > 0:
        return Sampling(temperature=temperature)
    if samples > 1:
        why = " (--temperature 0 is greedy)" if temperature is not None else ""
        raise click.UsageError(f"--samples K needs sampling: add --top-p P or --temperature T > 0{why}")
    return GREEDY


def _prefix_file(prefix: Path, source: Source) -> Path | None:
    """The known part of ``source``'s scene: the --prefix file, or ``<scene>.txt``/``.ssl`` (or an ASE
    ``<scene>/ase_scene_language.txt``) in the --prefix folder."""
    if not prefix.is_dir():
        return prefix
    for candidate in (
        prefix / f"{source.name}.txt",
        prefix / f"{source.name}.ssl",
        prefix / source.name / LANGUAGE_FILE,
    ):
        if candidate.is_file():
            return candidate
    return None


def _batches(items: Sequence[Any], size: int) -> Iterator[Sequence[Any]]:
    for a in range(0, len(items), size):
        yield items[a : a + size]


@click.command("predict")
@click.argument("inputs", nargs=-1, required=True, metavar="INPUT...")
@click.option(
    "-o",
    "--output",
    required=True,
    help="A folder (OUT/<scene>.txt per scene), or with one input a .txt/.ssl file, or - for stdout.",
)
@click.option("--model", "model_path", type=click.Path(dir_okay=False), help="Checkpoint (default: the shipped model).")
@click.option(
    "--prefix",
    "prefix_path",
    type=click.Path(exists=True),
    help="Known entities (say, the walls) to complete: a scene file, or a folder of <scene>.txt.",
)
@click.option("--top-p", type=click.FloatRange(0, 1, min_open=True), help="Nucleus sampling (default: greedy).")
@click.option("--temperature", type=click.FloatRange(min=0), help="Sampling temperature (0: greedy).")
@click.option(
    "--samples",
    default=1,
    show_default=True,
    type=click.IntRange(min=1),
    help="Draw K samples a scene and keep the one of the highest mean token log-probability.",
)
@click.option("--beam", default=1, show_default=True, type=click.IntRange(min=1), help="Beam search with N beams.")
@click.option(
    "--batch",
    "batch_size",
    default=8,
    show_default=True,
    type=click.IntRange(min=1),
    help="Scenes decoded together; when one ends, the next input takes its row (--beam/--samples: fixed).",
)
@click.option("--max-tokens", type=click.IntRange(min=2), help="Cap on each sequence (default: the model's).")
@click.option("--seed", default=0, show_default=True, type=int, help="Seed of the sampling.")
@click.option("--device", default="cpu", show_default=True, help="Torch device (cpu, cuda, ...).")
@click.option(
    "--int8",
    is_flag=True,
    help="Int8 weights in the decoder's linear layers: about 2.4x faster decoding for a large "
    "(paper-size) model on a CPU; none for the shipped small model.",
)
@click.option(
    "--draft",
    default=6,
    show_default=True,
    type=click.IntRange(min=0),
    help="Tokens drafted ahead of each decoder call and checked in that one call (speculative "
    "decoding: the same output in 2.3x fewer calls, 1.0-1.4x faster for the shipped model on 2 CPU "
    "cores), where a scene "
    "decodes alone (one input, or --batch 1). 0: off.",
)
@click.option(
    "--no-refine",
    is_flag=True,
    help="Keep the decoder's own sizes and centres of openings and objects: skip the model's refiner "
    "(which reads them again from the scan around each one), where the model has one.",
)
@click.option(
    "--no-find",
    is_flag=True,
    help="Write the openings the decoder wrote, all of them and only them: skip the model's finder "
    "(which searches along each decoded wall for the doors and windows the decoder missed, and drops "
    "the decoded ones it does not see there), where the model has one.",
)
@click.option("--force", is_flag=True, help="Overwrite existing output files.")
@click.option("--quiet", "-q", is_flag=True, help="No progress bar and no summary.")
@ext_option
def predict_command(
    inputs: tuple[str, ...],
    output: str,
    model_path: str | None,
    prefix_path: str | None,
    top_p: float | None,
    temperature: float | None,
    samples: int,
    beam: int,
    batch_size: int,
    max_tokens: int | None,
    seed: int,
    device: str,
    int8: bool,
    draft: int,
    no_refine: bool,
    no_find: bool,
    force: bool,
    quiet: bool,
    exts: tuple[str, ...],
) -> None:
    """Predict scene programs from point clouds with a trained model.

    INPUT is an ASE scene folder (real, or made by sslang synth), a point
    cloud (PLY, XYZ, NPZ, or CSV[.gz] with px_world,py_world,pz_world), or a
    folder of scene folders. The output is in world coordinates, one
    '# logp=' confidence per entity, and always valid in the model's
    language (extensions come from the checkpoint; --ext must agree).
    With a model that has a refiner (the shipped one does), each opening's
    and box's centre and sizes and each wall endpoint are then read again
    from the scan around them, also from a picture of the scan (an opening
    on its wall, a wall's end from above) where the model has a view
    (--no-refine keeps the decoder's values).
    With a model that has a finder (the shipped one does), each decoded wall
    is first searched for the doors and windows the decoder missed, and those
    found are added (their '# logp=' is the log of the finder's probability);
    a decoded one it does not see along its wall, or one off its wall or
    beyond its ends, or a repeat, is dropped (--no-find turns it off).

    \b
    Examples:
      sslang predict data/scene_000001 -o pred.txt
      sslang predict data/ -o preds/ && sslang eval preds/ data/
      sslang predict cloud.ply -o - --top-p 0.5 --samples 4
      sslang predict scan/ -o full.txt --prefix walls.ssl      # complete known walls
      sslang predict scans/ -o preds/ --model run/model.safetensors --beam 4
    """
    sampling = _sampling(top_p, temperature, samples, beam)
    require_paths(*(i for i in inputs if i != "-"))
    try:
        sources = find_sources(inputs)
    except SslangError as e:
        fail(str(e))
    out = Path(output)
    single_file = output == "-" or out.suffix.lower() in SCENE_SUFFIXES
    if single_file and len(sources) != 1:
        raise click.UsageError(f"{len(sources)} scenes need an output folder, not {output}")
    if single_file:
        targets = {sources[0].name: None if output == "-" else out}
    else:
        targets = {s.name: out / f"{s.name}.txt" for s in sources}
    existing = [t for t in targets.values() if t is not None and t.exists()]
    if existing and not force:
        more = f" (and {len(existing) - 1} more)" if len(existing) > 1 else ""
        fail(f"{existing[0]} exists{more}; use --force to overwrite")
    prefix_root = Path(prefix_path) if prefix_path else None
    try:
        if not single_file:
            check_folder(out)
        for s in sources:
            if targets[s.name] is not None:
                # What the user wrote is never written over, even with --force: the cloud, a scene
                # folder's ground truth, and the known entities of --prefix.
                read = [s.path] if s.kind == "cloud" else [s.path / LANGUAGE_FILE]
                known = None if prefix_root is None else _prefix_file(prefix_root, s)
                check_output(targets[s.name], force=force, inputs=read + ([known] if known else []))
    except SslangError as e:
        fail(str(e))
    if prefix_root is not None and not prefix_root.is_dir() and len(sources) != 1:
        raise click.UsageError(
            f"--prefix {prefix_root} is one scene; {len(sources)} inputs need a folder of <scene>.txt"
        )

    try:
        from ..neural.checkpoint import read_metadata, stored_language
        from ..neural.inference import Predictor
    except ModuleNotFoundError as e:
        fail(f"'sslang predict' needs {e.name}: pip install 'sslang[neural]'")
    try:
        ckpt = Path(model_path) if model_path else default_model()
        meta = read_metadata(ckpt)
        trained = stored_language(meta)
        if exts:
            selected = language_of(exts)
            if not _same_language(selected, meta):
                fail(
                    f"{ckpt}: the model's language is not the one --ext selects: "
                    f"{_language_difference(trained, selected)}"
                )
        else:
            selected = _installed_language(meta)
        predictor = Predictor.from_checkpoint(
            ckpt, language=selected, device=device, int8=int8, refine=not no_refine, find=not no_find
        )
    except (SslangError, OSError) as e:
        fail(str(e))
    lang = predictor.language
    if max_tokens is not None and max_tokens > predictor.model.config.max_length:
        fail(f"--max-tokens {max_tokens} is more than the model's {predictor.model.config.max_length}")
    reach = coordinate_reach(lang, predictor.profile)
    step = predictor.info.get("step", "?")
    how = _describe(sampling, samples, beam, seed) + (", int8 decoder" if int8 else "")
    if predictor.find:
        how += ", openings found"
    if predictor.refine:
        how += ", refined"
    header = [f"predicted by sslang predict: {ckpt.name} (step {step}), {how}"]
    if (p := _pragma(lang)) is not None:
        header.insert(0, p)

    from tqdm import tqdm

    bar = tqdm(total=len(sources), unit="scene", desc="predict", disable=quiet, file=sys.stderr, dynamic_ncols=True)
    failures: list[str] = []
    written = 0
    t0 = time.perf_counter()

    def load(s: Source) -> tuple[np.ndarray, Scene | None] | None:
        """The cloud and prefix of ``s``, or None (reported) when they cannot be read."""
        try:
            pts, warnings = load_cloud(s, reach)
            known = None
            if prefix_root is not None:
                pf = _prefix_file(prefix_root, s)
                if pf is None:
                    raise SslangError(f"{s.path}: no {s.name}.txt (or .ssl) in the --prefix folder {prefix_root}")
                known = read_path(lang, pf)
        except (SslangError, OSError) as e:
            failures.append(str(e))
            bar.write(f"error: {e}", file=sys.stderr)
            return None
        for w in warnings:
            bar.write(f"{s.path}: warning: {w}", file=sys.stderr)
        return pts, known

    cap = min(max_tokens or predictor.model.config.max_length, predictor.model.config.max_length)
    tok = predictor.automaton.tokenizer
    longest = 2 + max((len(f) for f in getattr(tok, "fields", {}).values()), default=0)  # PART, command, values

    def cut(tokens: np.ndarray, token_logprobs: np.ndarray) -> bool:
        """The length budget ended the scene: its STOP was forced (log-probability 0: nothing else
        fitted) with too few tokens left for another entity."""
        return len(tokens) > 0 and float(token_logprobs[-1]) == 0.0 and len(tokens) + longest > cap

    def write(s: Source, pred: Any) -> None:
        """Write ``pred`` (a Prediction) for ``s``, warning when the length budget cut it."""
        nonlocal written
        scene, logps = pred.scene, pred.entity_logprobs
        if cut(pred.tokens, pred.token_logprobs):
            bar.write(
                f"{s.path}: warning: cut at {cap} tokens (--max-tokens or the model's length), before the "
                f"model ended the scene: {len(scene.entities)} entities written, more may be missing",
                file=sys.stderr,
            )
        text = scene_text(scene, logps, [*header, f"input: {s.path}"])
        target = targets[s.name]
        if target is None:
            click.echo(text, nl=False)
        else:
            write_atomic(target, text.encode("utf-8"))
        written += 1

    if beam == 1 and samples == 1:
        # Continuous batching: each scene is written the moment it ends, and the next one is read
        # then, into the freed row (the batch stays full until the inputs run out).
        ok: list[Source] = []
        done: set[int] = set()

        def loaded() -> Iterator[tuple[np.ndarray, Scene | None]]:
            for s in sources:
                got = load(s)
                if got is None:
                    bar.update(1)
                    continue
                ok.append(s)
                yield got

        try:
            for k, pred in predictor.predict_stream(
                loaded(),
                sampling=sampling,
                max_tokens=max_tokens,
                seed=seed,
                batch_size=min(batch_size, len(sources)),
                draft=draft,
            ):
                write(ok[k], pred)
                done.add(k)
                bar.update(1)
        except SslangError as e:
            running = ", ".join(str(s.path) for i, s in enumerate(ok) if i not in done)
            fail(f"{e} (while predicting {running})")
    else:
        for group in _batches(sources, batch_size):
            got = [(s, load(s)) for s in group]
            ok = [s for s, g in got if g is not None]
            pairs = [g for _, g in got if g is not None]
            if pairs:
                try:
                    preds = predictor.predict(
                        [g[0] for g in pairs],
                        sampling=sampling,
                        samples=samples,
                        beam=beam,
                        max_tokens=max_tokens,
                        seed=seed + written,
                        prefix=[g[1] for g in pairs] if prefix_root is not None else None,
                        batch_size=len(pairs),
                        draft=draft,
                    )
                except SslangError as e:
                    fail(f"{', '.join(str(s.path) for s in ok)}: {e}")
                for s, pred in zip(ok, preds, strict=True):
                    write(s, pred)
            bar.update(len(group))
    bar.close()
    seconds = time.perf_counter() - t0
    if not quiet:
        where = "stdout" if output == "-" else str(out)
        each = seconds / max(written, 1)
        click.echo(f"{where}: {written} scenes in {seconds:.1f} s ({each:.2f} s a scene)", err=True)
    if failures:
        fail(f"{len(failures)} of {len(sources)} inputs failed (see above)")


def _describe(sampling: Any, samples: int, beam: int, seed: int) -> str:
    if beam > 1:
        return f"beam search, {beam} beams"
    if sampling.greedy:
        return "greedy"
    what = f"temperature {sampling.temperature:g}" + (f", top-p {sampling.top_p:g}" if sampling.top_p < 1 else "")
    return what + (f", best of {samples} samples" if samples > 1 else "") + f", seed {seed}"
