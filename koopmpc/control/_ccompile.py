"""Find the system C compiler and build shared libraries from the package's C sources.

Used by the ``"kqp"`` QP backend (:mod:`koopmpc.control.kqp`, its solver ``csrc/kqp.c``) and by
:func:`koopmpc.export.load_c`. The default flags are the portable ones of the exported
library's Makefile (``docs/embedded.md``); :data:`NATIVE_CFLAGS` adds ``-march=native`` for a
library that runs only on the machine that built it.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from koopmpc.errors import KoopmpcError

__all__ = ["CSRC", "DEFAULT_CFLAGS", "NATIVE_CFLAGS", "CompilerNotFoundError", "build_shared",
           "cached_solver_library", "find_compiler"]

#: The QP solver's C sources (``kqp.h``/``kqp.c``, ``kbox.h``/``kbox.c``), package data.
CSRC = Path(__file__).resolve().parent / "csrc"

#: Flags of the shared libraries built here: the exported Makefile's (portable C99, ``-O3``), with
#: ``-ffp-contract=fast`` (fused multiply-adds where the target has them: rounding differs from
#: separate operations by an ulp, far inside the 1e-6 agreement with Python) and ``-fPIC``.
DEFAULT_CFLAGS = ("-std=c99", "-O3", "-ffp-contract=fast", "-fPIC", "-Wall", "-Wextra")
#: :data:`DEFAULT_CFLAGS` for the building machine's own instruction set (not portable).
NATIVE_CFLAGS = (*DEFAULT_CFLAGS, "-march=native")


class CompilerNotFoundError(KoopmpcError):
    """No C compiler was found (set ``CC`` or install gcc/clang)."""


def find_compiler() -> str:
    """The C compiler: ``$CC`` if set, else the first of ``cc``, ``gcc``, ``clang`` on the PATH.

    Raises
    ------
    CompilerNotFoundError
        When none is found.
    """
    env = os.environ.get("CC")
    candidates = [env] if env else ["cc", "gcc", "clang"]
    for name in candidates:
        path = shutil.which(name) if name else None
        if path:
            return path
    raise CompilerNotFoundError(
        f"no C compiler found (tried {', '.join(c for c in candidates if c)} on the PATH); "
        "install gcc or clang, or set the CC environment variable"
    )


def build_shared(sources: list[Path], out: Path, *, defines: tuple[str, ...] = (),
                 cflags: tuple[str, ...] = DEFAULT_CFLAGS) -> Path:
    """Compile ``sources`` into the shared library ``out`` (suffix set per platform); returns its path.

    Raises
    ------
    CompilerNotFoundError
        Without a compiler.
    KoopmpcError
        When the compiler fails (its output is in the message).
    """
    cc = find_compiler()
    suffix = ".dll" if sys.platform == "win32" else ".so"
    out = Path(out).with_suffix(suffix)
    out.parent.mkdir(parents=True, exist_ok=True)
    cmd = [cc, *cflags, "-shared", *(f"-D{d}" for d in defines), *map(str, sources), "-o", str(out), "-lm"]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise KoopmpcError(f"the C compiler failed ({' '.join(cmd)}):\n{proc.stdout}{proc.stderr}")
    return out


def cached_solver_library(float_build: bool = False, cflags: tuple[str, ...] = DEFAULT_CFLAGS) -> Path:
    """The QP solver alone (``csrc/kqp.c``, ``csrc/kbox.c``) as a shared library, built once per source version and
    flags in a cache folder (``$KOOPMPC_CACHE``, default the system's temporary folder)."""
    src = [CSRC / "kqp.c", CSRC / "kbox.c"]
    digest = hashlib.sha256(b"".join((CSRC / f).read_bytes() for f in ("kqp.c", "kqp.h", "kbox.c", "kbox.h"))
                            + " ".join(cflags).encode()).hexdigest()[:16]
    cache = Path(os.environ.get("KOOPMPC_CACHE", Path(tempfile.gettempdir()) / f"koopmpc-{os.getuid()}"))
    out = cache / f"kqp-{digest}{'-float' if float_build else ''}.so"
    if not out.exists():
        tmp = out.with_name(f"{out.stem}-{os.getpid()}.so")
        built = build_shared(src, tmp, defines=("KOOPMPC_FLOAT",) if float_build else (), cflags=cflags)
        os.replace(built, out)
    return out
