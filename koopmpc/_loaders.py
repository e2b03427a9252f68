"""Reading koopmpc's NPZ files defensively: every malformed input becomes a :class:`ModelFileError`.

:func:`read_npz` reads a whole archive without pickle; the ``field_*`` helpers take one entry
out of it and check its type, shape and values, naming the file and the field when they refuse.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from koopmpc import _memory
from koopmpc.errors import ModelFileError

#: Archives larger than this are refused before reading (none of koopmpc's files come close).
MAX_NPZ_BYTES = 2**34


def where(path: Path, field: str | None = None) -> str:
    """``"file 'x.npz'"`` or ``"file 'x.npz', field 'dt'"`` for messages."""
    return f"file {str(path)!r}" + ("" if field is None else f", field {field!r}")


def read_npz(path: str | Path, kind: str) -> dict[str, np.ndarray]:
    """Every entry of the NPZ archive at ``path`` (read without pickle).

    Parameters
    ----------
    path : str or Path
        The file.
    kind : str
        What the file should be, for messages (e.g. ``"koopmpc model"``).

    Raises
    ------
    ModelFileError
        If the path is not a file or the archive is unreadable: truncated, not a zip archive,
        an entry that is not a plain numeric or text array (object arrays are never loaded).
    """
    path = Path(path)
    if not path.is_file():
        raise ModelFileError(f"{where(path)} does not exist or is not a file (expected a {kind} file)")
    if path.stat().st_size > MAX_NPZ_BYTES:
        raise ModelFileError(f"{where(path)} is larger than any {kind} file ({path.stat().st_size} bytes)")
    _check_declared_size(path, kind)
    try:
        npz = np.load(path, allow_pickle=False)
        if not isinstance(npz, np.lib.npyio.NpzFile):
            raise ModelFileError(f"{where(path)} is a single .npy array, not a {kind} NPZ archive")
        with npz:
            return {key: npz[key] for key in npz.files}
    except ModelFileError:
        raise
    except ValueError as exc:
        if "pickle" in str(exc):
            raise ModelFileError(
                f"{where(path)} is not a {kind} file: not an NPZ archive, or it holds an object entry "
                "(koopmpc files hold none)"
            ) from exc
        raise ModelFileError(f"{where(path)} is not a readable {kind} file (corrupt or truncated)") from exc
    except (RecursionError, MemoryError) as exc:
        raise ModelFileError(f"{where(path)} is not a readable {kind} file (corrupt entry sizes)") from exc
    except OSError as exc:
        raise ModelFileError(f"{where(path)} cannot be read: {exc.strerror or exc}") from exc
    except Exception as exc:  # zipfile.BadZipFile, zlib.error, EOFError, OSError, ... from a damaged file
        raise ModelFileError(
            f"{where(path)} is not a readable {kind} file ({type(exc).__name__}: corrupt or truncated)"
        ) from exc


def _check_declared_size(path: Path, kind: str) -> None:
    """Refuse an archive whose entries would not fit in memory once decompressed (a zip bomb)."""
    import zipfile

    try:
        with zipfile.ZipFile(path) as archive:
            total = sum(info.file_size for info in archive.infolist())
    except Exception:  # not a zip archive (np.load reports it) or a damaged directory
        return
    avail = _memory.available_bytes()  # looked up on the module: tests stand in a small machine
    if avail is not None and total > _memory.MEMORY_FRACTION * avail:
        raise ModelFileError(
            f"{where(path)} declares {_memory.format_bytes(total)} of content, more than the memory available "
            f"({_memory.format_bytes(avail)}); it is not a {kind} file this machine can read"
        )


def field(files: dict[str, np.ndarray], key: str, path: Path) -> np.ndarray:
    """Entry ``key`` or a ModelFileError saying it is missing."""
    if key not in files:
        raise ModelFileError(f"{where(path)} lacks the field {key!r}")
    return files[key]


def field_str(files: dict[str, np.ndarray], key: str, path: Path, *, default: str | None = None) -> str:
    """A text scalar entry."""
    if default is not None and key not in files:
        return default
    arr = field(files, key, path)
    if arr.shape != () or arr.dtype.kind != "U":
        raise ModelFileError(f"{where(path, key)} must be a text scalar, got {_describe(arr)}")
    return str(arr)


def field_str_list(files: dict[str, np.ndarray], key: str, path: Path, *, length: int | None = None) -> tuple[str, ...]:
    """A 1-D text entry, optionally of a given length."""
    arr = field(files, key, path)
    if arr.ndim != 1 or (arr.dtype.kind != "U" and arr.size):
        raise ModelFileError(f"{where(path, key)} must be a 1-D text array, got {_describe(arr)}")
    if length is not None and arr.size != length:
        raise ModelFileError(f"{where(path, key)} must have {length} entries, got {arr.size}")
    return tuple(str(s) for s in arr)


def field_int(files: dict[str, np.ndarray], key: str, path: Path, *, minimum: int | None = None,
              maximum: int | None = None) -> int:
    """An integer scalar entry in ``[minimum, maximum]``."""
    arr = field(files, key, path)
    if arr.shape != () or arr.dtype.kind not in "iu":
        raise ModelFileError(f"{where(path, key)} must be an integer scalar, got {_describe(arr)}")
    value = int(arr)
    if (minimum is not None and value < minimum) or (maximum is not None and value > maximum):
        lo = "-inf" if minimum is None else minimum
        hi = "inf" if maximum is None else maximum
        raise ModelFileError(f"{where(path, key)} must lie in [{lo}, {hi}], got {value}")
    return value


def field_float(files: dict[str, np.ndarray], key: str, path: Path, *, positive: bool = False) -> float:
    """A finite real scalar entry (optionally > 0)."""
    arr = field(files, key, path)
    if arr.shape != () or arr.dtype.kind not in "fiu":
        raise ModelFileError(f"{where(path, key)} must be a real scalar, got {_describe(arr)}")
    value = float(arr)
    if not np.isfinite(value) or (positive and value <= 0):
        raise ModelFileError(f"{where(path, key)} must be a finite number{' > 0' if positive else ''}, got {value}")
    return value


def field_array(files: dict[str, np.ndarray], key: str, path: Path, *, ndim: int | tuple[int, ...],
                allow_nan: bool = False) -> np.ndarray:
    """A real (float, int or bool) array entry of the given rank, finite unless NaN is allowed."""
    arr = field(files, key, path)
    return check_real(arr, where(path, key), ndim=ndim, allow_nan=allow_nan)


def check_real(arr: Any, name: str, *, ndim: int | tuple[int, ...], allow_nan: bool = False) -> np.ndarray:
    """``arr`` as a float array, refusing complex, text, object arrays, wrong rank and inf (and NaN)."""
    arr = np.asarray(arr)
    allowed = (ndim,) if isinstance(ndim, int) else tuple(ndim)
    if arr.dtype.kind not in "fiub" or arr.ndim not in allowed:
        raise ModelFileError(
            f"{name} must be a real {' or '.join(map(str, allowed))}-D array, got {_describe(arr)}"
        )
    out = arr.astype(float)
    bad = np.isinf(out) if allow_nan else ~np.isfinite(out)
    if bad.any():
        raise ModelFileError(f"{name} holds {'infinite' if allow_nan else 'NaN or infinite'} values")
    return out


def _describe(arr: np.ndarray) -> str:
    return f"dtype {arr.dtype} and shape {arr.shape}"


_LOOP_ROWS = {  # field -> (rows: "samples" = steps + 1 or "steps", NaN allowed)
    "t": ("samples", False), "y": ("samples", True), "u": ("steps", False), "valves": ("steps", False),
    "z_hat": ("samples", True), "disturbance_hat": ("samples", True), "y_ref": ("samples", True),
    "y_true": ("samples", True), "valves_effective": ("steps", True),
    "step_time_s": ("steps", False), "controller_time_s": ("steps", False), "estimator_time_s": ("steps", False),
}


def loop_result_fields(path: Path) -> dict[str, Any]:
    """Keyword arguments of :class:`koopmpc.loop.LoopResult` read from a ``to_npz`` file, every field checked."""
    files = read_npz(path, "koopmpc loop result")
    unknown = sorted(set(files) - set(_LOOP_ROWS) - {"dt", "status"})
    if unknown:
        raise ModelFileError(f"{where(path)} is not a koopmpc loop result: unknown fields {unknown}")
    out: dict[str, Any] = {"dt": field_float(files, "dt", path, positive=True)}
    u = field_array(files, "u", path, ndim=2)
    steps = u.shape[0]
    for key, (rows, nan) in _LOOP_ROWS.items():
        if key not in files and key not in ("t", "y", "u", "valves"):
            continue
        timing = key.endswith("_time_s")
        arr = field_array(files, key, path, ndim=1 if key == "t" or timing else 2, allow_nan=nan)
        want = steps + 1 if rows == "samples" else steps
        if arr.shape[0] != want and not (timing and arr.size == 0):
            raise ModelFileError(f"{where(path, key)} must have {want} rows ({steps} steps), got shape {arr.shape}")
        out[key] = arr
    if "status" in files:
        status = field_str_list(files, "status", path)
        if len(status) > steps:
            raise ModelFileError(f"{where(path, 'status')} has {len(status)} entries for {steps} steps")
        out["status"] = list(status)
    return out
