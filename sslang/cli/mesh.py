"""``sslang compile`` and ``sslang render``: scene programs to meshes, CAD/BIM files and pictures."""

from __future__ import annotations

import functools
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

import click
from click.core import ParameterSource

from ..errors import SceneError, SslangError
from ..output import OutputError, atomic_path, check_output
from .inputs import SCENE_SUFFIXES, ext_option, fail, language_of, read_or_exit

if TYPE_CHECKING:
    import numpy as np

    from ..mesh.compiler import CompileOptions

__all__ = ["compile_command", "render_command"]


def _options(
    thickness: float, no_leaves: bool, no_panes: bool, bboxes: str, slabs: bool, strict: bool
) -> CompileOptions:
    from ..mesh.compiler import CompileOptions

    try:
        return CompileOptions(
            default_thickness=thickness,
            door_leaves=not no_leaves,
            window_panes=not no_panes,
            bbox_style=bboxes,
            slabs=slabs,
            strict=strict,
        )
    except SslangError as e:
        raise click.BadParameter(str(e)) from None


def _compile(scene, options):
    from ..mesh.compiler import compile_scene

    try:
        model = compile_scene(scene, options)
    except SceneError as e:
        fail(str(e))
    except SslangError as e:
        fail(f"{scene.filename}: {e}")
    for w in model.warnings:
        click.echo(str(w), err=True)
    return model


def _guard_output(out: Path, force: bool, *inputs: str | None, what: str = "a mesh") -> None:
    """Refuse an output that is an input (a hard link or symlink to one included), an existing
    file without --force, or a scene file name; create its missing folders."""
    if out.suffix.lower() in SCENE_SUFFIXES:
        fail(f"{out}: refusing to write {what} over a scene file name (.ssl/.txt)")
    try:
        check_output(out, force=force, inputs=[i for i in inputs if i is not None])
    except OutputError as e:
        fail(str(e))


#: The compile options that change the solids only, which the floor plan does not draw from.
SOLID_ONLY = ("no_leaves", "no_panes", "slabs")


def _compile_opts(note: str = "") -> list[Callable[[Callable[..., None]], Callable[..., None]]]:
    """The compile options; ``note`` ends the help of those in :data:`SOLID_ONLY`."""
    return [
        click.option(
            "--thickness",
            type=float,
            default=0.1,
            show_default=True,
            help="Thickness (m) of walls written with thickness 0 (unspecified, as in ASE).",
        ),
        click.option("--no-leaves", is_flag=True, help="Leave door openings empty." + note),
        click.option("--no-panes", is_flag=True, help="Leave window openings empty." + note),
        click.option(
            "--bboxes",
            type=click.Choice(["solid", "wireframe", "none"]),
            default="solid",
            show_default=True,
            help="How object boxes are built.",
        ),
        click.option("--slabs", is_flag=True, help="Add floor and ceiling slabs under closed wall loops." + note),
        click.option("--strict", is_flag=True, help="Fail on degenerate entities instead of warning."),
    ]


def _with_compile_opts(note: str = "") -> Callable[[Callable[..., None]], Callable[..., None]]:
    """Add the compile options to a command, which receives them as one ``options`` argument:
    a function building their :class:`CompileOptions` (click.BadParameter when they are invalid).
    ``note`` ends the help of the options in :data:`SOLID_ONLY`."""
    return functools.partial(_add_compile_opts, note=note)


def _add_compile_opts(f: Callable[..., None], note: str) -> Callable[..., None]:
    @functools.wraps(f)
    def command(
        *args: object,
        thickness: float,
        no_leaves: bool,
        no_panes: bool,
        bboxes: str,
        slabs: bool,
        strict: bool,
        **kwargs: object,
    ) -> None:
        options = functools.partial(_options, thickness, no_leaves, no_panes, bboxes, slabs, strict)
        return f(*args, options=options, **kwargs)

    for opt in reversed(_compile_opts(note)):
        command = opt(command)
    return command


@click.command("compile")
@click.argument("path", metavar="FILE")
@click.option(
    "-o",
    "--output",
    required=True,
    type=click.Path(dir_okay=False),
    help="Output file: .glb, .obj, .ply, .stl, .step (sslang[cad]) or .ifc (sslang[bim]).",
)
@click.option("--force", is_flag=True, help="Overwrite an existing output file.")
@_with_compile_opts()
@ext_option
def compile_command(
    path: str,
    output: str,
    force: bool,
    options: Callable[[], CompileOptions],
    exts: tuple[str, ...],
) -> None:
    """Compile a scene into watertight meshes (one named node per entity).

    \b
    Examples:
      sslang compile examples/apartment.ssl -o apartment.glb
      sslang compile scene.ssl -o scene.ifc --slabs
      sslang compile examples/extensions.ssl -o ext.glb --ext prim --ext curved_wall \\
          --ext wall_prim --ext door_state --ext pillar
    """
    from ..mesh.export import FORMATS, export, file_kind

    out = Path(output)
    _guard_output(out, force, path)
    kind = file_kind(out)
    if kind not in FORMATS:
        raise click.BadParameter(
            f"unknown output type '{out.suffix}' (use {', '.join('.' + k for k in FORMATS)})", param_hint="-o"
        )
    lang = language_of(exts)
    scene = read_or_exit(lang, path)
    for w in scene.warnings:
        click.echo(str(w), err=True)
    model = _compile(scene, options())
    try:
        export(model, out, kind)  # atomic: a failure or a kill leaves no partial file
    except ModuleNotFoundError as e:
        extra = FORMATS[kind]
        fail(f"writing .{kind} needs {e.name}: pip install 'sslang[{extra}]'")
    except SslangError as e:
        fail(str(e))
    n_tri = sum(len(n.faces) for n in model.nodes.values())
    # OBJ, PLY and STL hold one mesh: their union, triangulated again (its count differs).
    merged = " merged into one mesh" if kind in ("obj", "ply", "stl") else ""
    click.echo(f"{out}: {len(model.nodes)} nodes of {n_tri} triangles{merged}", err=True)


@click.command("render")
@click.argument("path", metavar="FILE|DIR")
@click.option(
    "-o", "--output", required=True, type=click.Path(dir_okay=False), help="Picture file (.png, .svg, .pdf, ...)."
)
@click.option("--view", type=click.Choice(["plan", "3d"]), default="plan", show_default=True)
@click.option(
    "--points",
    "cloud",
    type=click.Path(exists=True, dir_okay=False),
    help="Overlay a point cloud (PLY, XYZ, NPZ, CSV[.gz] with px_world,py_world,pz_world).",
)
@click.option(
    "--compare",
    type=click.Path(exists=True, dir_okay=False),
    help="Overlay a second scene in red (e.g. a prediction) over FILE in blue (e.g. its ground truth).",
)
@click.option("--title", help="Title (default: the file name).")
@click.option("--force", is_flag=True, help="Overwrite an existing picture.")
@_with_compile_opts(" 3d view only.")
@ext_option
def render_command(
    path: str,
    output: str,
    view: str,
    cloud: str | None,
    compare: str | None,
    title: str | None,
    force: bool,
    options: Callable[[], CompileOptions],
    exts: tuple[str, ...],
) -> None:
    """Draw a scene: a floor plan (default) or a 3D view; a scene folder (ASE's, or one
    that sslang synth wrote): its plan over its point cloud and trajectory. Every view
    compiles the scene, to warn about (or, with --strict, fail on) degenerate entities
    as sslang compile does.

    \b
    Examples:
      sslang render examples/apartment.ssl -o plan.png
      sslang render gt.ssl --compare pred.ssl -o compare.png
      sslang render scene.ssl --points semidense_points.csv.gz -o plan.png
      sslang render examples/apartment.ssl --view 3d -o view.png
      sslang render data/scene_000000 -o scene.png
    """
    from ..ase import load_scene_folder
    from ..mesh import render

    out = Path(output)
    _guard_output(out, force, path, compare, cloud, what="a picture")
    kinds = _picture_kinds()
    if out.suffix.lower().lstrip(".") not in kinds:
        raise click.BadParameter(
            f"unknown picture type '{out.suffix}' (use {', '.join('.' + k for k in kinds)})", param_hint="-o"
        )
    opts = options()  # invalid options are refused whatever the view
    if view == "plan":
        _note_solid_only()
    lang = language_of(exts)
    if Path(path).is_dir():
        # an ASE scene folder (real or made by sslang synth): plan over its points and trajectory
        if view != "plan" or compare or cloud:
            raise click.UsageError("a scene folder draws as a floor plan (no --view 3d, --compare or --points)")
        try:
            f = load_scene_folder(path, lang if exts else None)
        except SslangError as e:
            fail(str(e))
        if f.scene is not None:
            _compile(f.scene, opts)
        try:
            with atomic_path(out) as tmp:
                render.render_loaded_folder(path, f, tmp, title, options=opts)
        except SslangError as e:
            fail(str(e))
        click.echo(f"{out}: plan", err=True)
        return
    if view == "3d" and (compare or cloud):
        raise click.UsageError("--compare and --points draw on floor plans only (use --view plan)")
    scene = read_or_exit(lang, path)
    other = read_or_exit(lang, compare) if compare else None
    pts = _cloud(cloud) if cloud else None  # before drawing, so that its errors name it
    model = _compile(scene, opts)
    if other is not None:
        _compile(other, opts)
    try:
        with atomic_path(out) as tmp:  # a failure or a kill leaves no partial picture
            if view == "3d":
                render.render_3d(model, tmp, title=title or Path(scene.filename).name)
            else:
                render.render_plan(
                    scene, tmp, compare=other, points=pts, title=title or Path(scene.filename).name, options=opts
                )
    except SslangError as e:
        fail(str(e))
    except ValueError as e:  # matplotlib: a picture it cannot write
        fail(f"{out}: {e}")
    click.echo(f"{out}: {view}", err=True)


def _picture_kinds() -> list[str]:
    """The picture types matplotlib writes, the usual ones first (not .pgf: LaTeX code that needs a TeX
    installation to write)."""
    from matplotlib.backend_bases import FigureCanvasBase

    usual = ["png", "svg", "pdf"]
    return usual + sorted(set(FigureCanvasBase.get_supported_filetypes()) - {*usual, "pgf"})


def _note_solid_only() -> None:
    """Say so when an option given changes nothing in the plan (it changes only the solids)."""
    ctx = click.get_current_context()
    given = [n for n in SOLID_ONLY if ctx.get_parameter_source(n) is not ParameterSource.DEFAULT]
    if given:
        names = ", ".join("--" + n.replace("_", "-") for n in given)
        click.echo(f"warning: {names}: 3d view only; the plan does not change", err=True)


def _cloud(path: str) -> np.ndarray:
    """The finite points of the cloud at ``path``, or exit 1 naming it (an unreadable cloud, an
    empty one, or one with no finite point: a picture without the points asked for is no answer)."""
    import numpy as np

    from ..ase import load_points

    try:
        pts = load_points(path)
    except SslangError as e:
        fail(str(e))
    total = len(pts)
    if total == 0:
        fail(f"{path}: an empty point cloud (no points)")
    finite = np.isfinite(pts).all(axis=1)
    if not finite.any():
        fail(f"{path}: every one of its {total} points is NaN or inf")
    if not finite.all():
        click.echo(
            f"{path}: warning: {total - int(finite.sum())} of {total} points are NaN or inf; not drawn", err=True
        )
    return pts[finite]
