"""The exported library's templates, and the C compiler helpers (:mod:`koopmpc.control._ccompile`)."""

from __future__ import annotations

from pathlib import Path

from koopmpc.control._ccompile import (
    CSRC,
    DEFAULT_CFLAGS,
    NATIVE_CFLAGS,
    CompilerNotFoundError,
    build_shared,
    cached_solver_library,
    find_compiler,
)

__all__ = ["CSRC", "DEFAULT_CFLAGS", "NATIVE_CFLAGS", "TEMPLATES", "CompilerNotFoundError", "build_shared",
           "cached_solver_library", "find_compiler"]

#: The library's own sources (``kmpc.*``, build files, example); the QP solver's are in :data:`CSRC`.
TEMPLATES = Path(__file__).resolve().parent / "templates"
