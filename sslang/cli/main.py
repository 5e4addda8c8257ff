"""The ``sslang`` command line: a thin layer over the library.

Exit status: 0 on success, 1 when an input is invalid (messages on stderr, each
``FILE:LINE:COL: message``), 2 on a usage error (an unknown option or --ext
extension, an input path that does not exist). No traceback is ever shown for
bad input. ``--ext NAME`` (repeatable) selects extensions on every subcommand.

Each group of subcommands lives in its own module of this package and is loaded
when it is used, so that ``sslang check`` never imports the mesh compiler or torch.
"""

from __future__ import annotations

import importlib
import importlib.util

import click

from ..errors import suggest

#: Subcommands that live in their own modules (one feature each), loaded on use.
#: name -> "module:attribute" of a click.Command.
LAZY_COMMANDS = {
    "check": "sslang.cli.language:check",
    "fmt": "sslang.cli.language:fmt",
    "commands": "sslang.cli.language:commands",
    "grammar": "sslang.cli.language:grammar",
    "extensions": "sslang.cli.language:extensions",
    "tokenize": "sslang.cli.tokens:tokenize",
    "detokenize": "sslang.cli.tokens:detokenize",
    "compile": "sslang.cli.mesh:compile_command",
    "render": "sslang.cli.mesh:render_command",
    "eval": "sslang.cli.eval:eval_command",
    "synth": "sslang.cli.synth:synth_command",
    "stats": "sslang.cli.stats:stats_command",
    "scan": "sslang.cli.stats:scan_command",
    "predict": "sslang.cli.predict:predict_command",
    "train": "sslang.cli.neural:train_command",
    "model": "sslang.cli.neural:model_group",
}


#: The optional extra (``pip install 'sslang[EXTRA]'``) that brings a lazily loaded command's dependencies,
#: by command, then by the missing module for the others.
COMMAND_EXTRAS = {"train": "neural", "model": "neural", "predict": "neural"}
MODULE_EXTRAS = {
    "torch": "neural",
    "safetensors": "neural",
    "build123d": "cad",
    "ifcopenshell": "bim",
    "embreex": "synth",
}


def missing_dependency(command: str, module: str) -> str:
    """What to tell a user whose ``sslang COMMAND`` cannot import ``module``.

    >>> missing_dependency("train", "torch")
    "'sslang train' needs torch: pip install 'sslang[neural]'"
    >>> missing_dependency("compile", "build123d.topology")
    "'sslang compile' needs build123d: pip install 'sslang[cad]'"
    """
    top = module.split(".")[0]
    extra = COMMAND_EXTRAS.get(command) or MODULE_EXTRAS.get(top)
    how = f"pip install 'sslang[{extra}]'" if extra else f"pip install {top}"
    return f"'sslang {command}' needs {top}: {how}"


class _Group(click.Group):
    def list_commands(self, ctx: click.Context) -> list[str]:
        names = set(super().list_commands(ctx))
        for name, target in LAZY_COMMANDS.items():
            if importlib.util.find_spec(target.split(":")[0]) is not None:
                names.add(name)
        return sorted(names)

    def get_command(self, ctx: click.Context, name: str) -> click.Command | None:
        cmd = super().get_command(ctx, name)
        if cmd is not None or name not in LAZY_COMMANDS:
            return cmd
        module, _, attr = LAZY_COMMANDS[name].partition(":")
        try:
            return getattr(importlib.import_module(module), attr)
        except ModuleNotFoundError as e:
            # A missing optional dependency is a clear message, not a traceback.
            raise click.UsageError(missing_dependency(name, e.name or "")) from None

    def resolve_command(self, ctx: click.Context, args: list[str]):
        try:
            return super().resolve_command(ctx, args)
        except click.UsageError:
            if args and args[0] in LAZY_COMMANDS:
                raise  # a known command that cannot load (a missing dependency): get_command's message
            hint = suggest(args[0], self.list_commands(ctx)) if args else ""
            raise click.UsageError(f"no such command '{args[0]}'" + (f"; {hint}" if hint else "")) from None


@click.group(cls=_Group, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="sslang")
@click.option("--debug", is_flag=True, help="Show the full traceback of an error (e.g. in an extension's code).")
def main(debug: bool) -> None:
    """sslang: the SceneScript language toolchain.

    A scene is a short program, one command per line:

    \b
      make_wall, id=0, a_x=0.0, a_y=0.0, a_z=0.0, b_x=4.0, b_y=0.0, b_z=0.0, height=2.5, thickness=0.0

    Every command is declared once in a .lark file; the reader, writer,
    tokenizers (and the rest of the toolchain) derive from the declarations.
    Select extensions with --ext (prim, curved_wall, wall_prim, door_state,
    pillar, or a path to your own .lark file); a scene file may also name the
    extensions it needs in a leading comment: "# ext: prim door_state".

    \b
    Examples:
      sslang check scene.ssl            validate (exit 1 on errors)
      sslang fmt scene.ssl              canonical text on stdout
      sslang tokenize scene.ssl --json  tokens and slots
      sslang commands --ext prim        the declared commands

    A "# ext:" comment never runs code: the Python beside a .lark that only a
    comment names is imported after --ext PATH (or SSLANG_TRUST_PRAGMAS=1).
    """
    from .inputs import set_debug

    set_debug(debug)


if __name__ == "__main__":  # pragma: no cover
    main()
