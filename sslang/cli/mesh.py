"""``sslang compile`` and ``sslang render``: scene programs to meshes, CAD/BIM files and pictures."""

from __future__ import annotations

import functools
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

import click

from ..errors import SceneError, SslangError
from ..output import OutputError, atomic_path, check_output
from .inputs import SCENE_SUFFIXES, ext_option, fail, language_of, read_or_exit

if TYPE_CHECKING:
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


def _guard_output(out: Path, force: bool, *inputs: str | None) -> None:
    """Refuse an output that is an input (a hard link or symlink to one included), an existing
    file without --force, or a scene file name; create its missing folders."""
    if out.suffix.lower() in SCENE_SUFFIXES:
        fail(f"{out}: refusing to write a mesh over a scene file name (.ssl/.txt)")
    try:
        check_output(out, force=force, inputs=[i for i in inputs if i is not None])
    except OutputError as e:
        fail(str(e))


_compile_opts = [
    click.option(
        "--thickness",
        type=float,
        default=0.1,
        show_default=True,
        help="Thickness (m) of walls written with thickness 0 (unspecified, as in ASE).",
    ),
    click.option("--no-leaves", is_flag=True, help="Leave door openings empty."),
    click.option("--no-panes", is_flag=True, help="Leave window openings empty."),
    click.option(
        "--bboxes",
        type=click.Choice(["solid", "wireframe", "none"]),
        default="solid",
        show_default=True,
        help="How object boxes are built.",
    ),
    click.option("--slabs", is_flag=True, help="Add floor and ceiling slabs under closed wall loops."),
    click.option("--strict", is_flag=True, help="Fail on degenerate entities instead of warning."),
]


def _with_compile_opts(f: Callable[..., None]) -> Callable[..., None]:
    """Add the compile options to a command, which receives them as one ``options`` argument:
    a function building their :class:`CompileOptions` (click.BadParameter when they are invalid),
    called only where the command compiles."""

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

    for opt in reversed(_compile_opts):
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
@_with_compile_opts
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
    click.echo(f"{out}: {len(model.nodes)} nodes, {n_tri} triangles", err=True)


@click.command("render")
@click.argument("path", metavar="FILE|DIR")
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False), help="Picture file (.png, .svg, .pdf).")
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
@_with_compile_opts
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
    that sslang synth wrote): its plan over its point cloud and trajectory.

    \b
    Examples:
      sslang render examples/apartment.ssl -o plan.png
      sslang render gt.ssl --compare pred.ssl -o compare.png
      sslang render scene.ssl --points semidense_points.csv.gz -o plan.png
      sslang render examples/apartment.ssl --view 3d -o view.png
      sslang render data/scene_000000 -o scene.png
    """
    from ..mesh import render

    out = Path(output)
    _guard_output(out, force, path, compare, cloud)
    lang = language_of(exts)
    if Path(path).is_dir():
        # an ASE scene folder (real or made by sslang synth): plan over its points and trajectory
        if view != "plan" or compare or cloud:
            raise click.UsageError("a scene folder draws as a floor plan (no --view 3d, --compare or --points)")
        try:
            with atomic_path(out) as tmp:
                render.render_folder(path, tmp, lang if exts else None, title=title)
        except SslangError as e:
            fail(str(e))
        click.echo(f"{out}: plan", err=True)
        return
    scene = read_or_exit(lang, path)
    if view == "3d" and compare:
        raise click.UsageError("--compare draws floor plans only (use --view plan)")
    model = _compile(scene, options()) if view == "3d" else None
    other = read_or_exit(lang, compare) if compare else None
    try:
        with atomic_path(out) as tmp:  # a failure or a kill leaves no partial picture
            if model is not None:
                render.render_3d(model, tmp, title=title or Path(scene.filename).name)
            else:
                render.render_plan(scene, tmp, compare=other, points=cloud, title=title or Path(scene.filename).name)
    except SslangError as e:
        fail(str(e))
    except ValueError as e:  # matplotlib: unknown picture format
        fail(f"{out}: {e}")
    click.echo(f"{out}: {view}", err=True)
