"""sslang: the open toolchain for the SceneScript structured scene language.

>>> import sslang
>>> lang = sslang.load_language()
>>> scene = lang.read("make_wall, id=0, a_x=0.0, a_y=0.0, a_z=0.0, b_x=3.0, b_y=0.0, b_z=0.0, "
...                   "height=2.5, thickness=0.0")
>>> scene[0]["b_x"]
3.0
"""

from .declarations import CommandDecl, Param
from .errors import DeclarationError, Diagnostic, SceneError, SslangError, TokenizeError
from .language import Language, available_extensions, load_language
from .scene import Entity, Scene
from .writer import write_entity, write_scene


def __getattr__(name: str):
    # The decoding API, imported on first use (sslang.decoding needs torch at call time only).
    if name == "build_automaton":
        from .automaton import build_automaton

        return build_automaton
    if name in ("decode", "Sampling"):
        from . import decoding

        return getattr(decoding, name)
    raise AttributeError(f"module 'sslang' has no attribute {name!r}")


__version__ = "0.1.0"

__all__ = [
    "CommandDecl",
    "DeclarationError",
    "Diagnostic",
    "Entity",
    "Language",
    "Param",
    "Sampling",
    "Scene",
    "SceneError",
    "SslangError",
    "TokenizeError",
    "available_extensions",
    "build_automaton",
    "decode",
    "load_language",
    "write_entity",
    "write_scene",
]
