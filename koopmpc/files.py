"""Safe writing: every file koopmpc writes appears whole or not at all.

A file is written to a temporary file in the same folder, flushed and ``fsync``-ed, then moved
over the target with :func:`os.replace` (atomic on POSIX and Windows). If anything fails on the
way (a full disk, an interrupt, an exception while producing the content) the temporary file is
removed and the previous file at the target, if any, is left untouched. See ``docs/files.md``.

:class:`OutputFolder` adds the command-line policy on top: an output file that existed before
this run is not overwritten unless ``force`` is set, and an input of the run is never written over.

Examples
--------
>>> import tempfile, pathlib
>>> folder = pathlib.Path(tempfile.mkdtemp())
>>> write_text_atomic(folder / "note.txt", "hello").read_text()
'hello'
>>> with atomic_open(folder / "table.csv", "w", newline="") as fh:
...     _ = fh.write("a,b\\n1,2\\n")
>>> (folder / "table.csv").read_text()
'a,b\\n1,2\\n'
"""

from __future__ import annotations

import contextlib
import json
import os
import secrets
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import IO, Any

import numpy as np

from koopmpc._json import to_jsonable
from koopmpc.errors import KoopmpcError

__all__ = [
    "OutputExistsError",
    "OutputFolder",
    "atomic_open",
    "save_figure_atomic",
    "savez_atomic",
    "write_bytes_atomic",
    "write_json_atomic",
    "write_text_atomic",
]


class OutputExistsError(KoopmpcError):
    """An output file exists from before this run (and ``force`` is off), or would overwrite an input."""


def _temp_path(path: Path) -> tuple[int, Path]:
    """Create a new empty temporary file beside ``path``; returns its descriptor and path."""
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0)
    for _ in range(100):
        tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp")
        try:
            # mode 0o666 lets the umask decide the permissions, as for a plain open()
            return os.open(tmp, flags, 0o666), tmp
        except FileExistsError:  # pragma: no cover - 32 random bits collided
            continue
    raise OSError(f"could not create a temporary file beside {str(path)!r}")  # pragma: no cover


def _fsync_folder(folder: Path) -> None:
    """Make the rename itself durable (POSIX); silently skipped where folders cannot be opened."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:  # pragma: no cover - Windows
        return
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover - some file systems refuse fsync on folders
        pass
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_open(
    path: str | Path,
    mode: str = "w",
    *,
    encoding: str | None = "utf-8",
    newline: str | None = None,
) -> Iterator[IO[Any]]:
    """Open a temporary file for writing that replaces ``path`` when the block ends without error.

    Parameters
    ----------
    path : str or Path
        The target. Its folder must exist. A symbolic link at ``path`` is replaced by the new
        file (the file it pointed to is not changed).
    mode : {"w", "wb"}
        Text or binary writing.
    encoding, newline : optional
        As for :func:`open`, text mode only (default UTF-8).

    Yields
    ------
    file object
        Write the content to it; do not close it.

    Raises
    ------
    OSError
        If the folder is missing or read-only or the disk is full; the previous file at
        ``path`` is then unchanged and no temporary file is left behind.
    """
    if mode not in ("w", "wb"):
        raise KoopmpcError(f"mode must be 'w' or 'wb', got {mode!r}")
    path = Path(path)
    fd, tmp = _temp_path(path)
    fh: IO[Any]
    try:
        if mode == "wb":
            fh = os.fdopen(fd, "wb")
        else:
            fh = os.fdopen(fd, "w", encoding=encoding, newline=newline)
    except BaseException:  # pragma: no cover - fdopen of a fresh descriptor
        os.close(fd)
        tmp.unlink(missing_ok=True)
        raise
    try:
        with fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink(missing_ok=True)
        raise
    _fsync_folder(path.parent)


def write_bytes_atomic(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (see :func:`atomic_open`); returns the path."""
    with atomic_open(path, "wb") as fh:
        fh.write(data)
    return Path(path)


def write_text_atomic(path: str | Path, text: str, *, encoding: str = "utf-8") -> Path:
    """Write ``text`` to ``path`` atomically (newlines as given); returns the path."""
    with atomic_open(path, "w", encoding=encoding, newline="") as fh:
        fh.write(text)
    return Path(path)


def write_json_atomic(path: str | Path, obj: Any, *, indent: int | None = 2) -> Path:
    """Write ``obj`` as JSON atomically; numpy values become plain numbers, NaN/inf become null."""
    return write_text_atomic(path, json.dumps(to_jsonable(obj), indent=indent, allow_nan=False) + "\n")


def savez_atomic(path: str | Path, *, compressed: bool = True, **arrays: Any) -> Path:
    """Write ``arrays`` to an NPZ file at exactly ``path`` (no ``.npz`` appended), atomically.

    Parameters
    ----------
    path : str or Path
        The target file.
    compressed : bool
        Use :func:`numpy.savez_compressed` (default) or :func:`numpy.savez`.
    **arrays : array_like
        Entries of the archive; object arrays are refused, so the file loads without pickle.
    """
    for name, value in arrays.items():
        if np.asarray(value).dtype == object:
            raise KoopmpcError(f"entry {name!r} is an object array; NPZ files are written without pickle")
    save = np.savez_compressed if compressed else np.savez
    with atomic_open(path, "wb") as fh:
        save(fh, allow_pickle=False, **arrays)
    return Path(path)


def save_figure_atomic(fig: Any, path: str | Path, **savefig_kwargs: Any) -> Path:
    """``fig.savefig`` to ``path`` atomically; the format follows the suffix (default PNG)."""
    path = Path(path)
    savefig_kwargs.setdefault("format", path.suffix.lstrip(".").lower() or "png")
    with atomic_open(path, "wb") as fh:
        fig.savefig(fh, **savefig_kwargs)
    return path


class OutputFolder:
    """The output folder of one command run, which refuses to overwrite what it did not write.

    Parameters
    ----------
    root : str or Path
        The folder; created (with its parents) by :meth:`prepare`.
    force : bool
        Allow overwriting files that existed before this run (never an input).
    inputs : iterable of path
        Files the run reads; no output may be one of them (compared by resolved path and
        :func:`os.path.samefile`, so links and ``..`` do not get round it).

    Examples
    --------
    >>> import tempfile, pathlib
    >>> out = OutputFolder(pathlib.Path(tempfile.mkdtemp()) / "run").prepare()
    >>> _ = write_text_atomic(out.claim("a.txt"), "1")
    >>> out.claim("a.txt").name  # written in this run: may be rewritten
    'a.txt'
    """

    def __init__(self, root: str | Path, *, force: bool = False, inputs: Iterable[str | Path] = ()) -> None:
        self.root = Path(root)
        self.force = bool(force)
        self.inputs = [Path(p) for p in inputs if p is not None]
        self._claimed: set[Path] = set()
        self._created: list[Path] = []

    def prepare(self) -> OutputFolder:
        """Create the folder and check that files can be written in it; returns ``self``.

        Raises
        ------
        KoopmpcError
            If ``root`` or one of its parents is a file, or the folder is not writable.
        """
        for parent in [self.root, *self.root.parents]:
            if parent.exists() and not parent.is_dir():
                raise KoopmpcError(f"--out {str(self.root)!r}: {str(parent)!r} is a file, not a folder")
        self._created = [p for p in [self.root, *self.root.parents] if not p.exists()]
        try:
            self.root.mkdir(parents=True, exist_ok=True)
            fd, tmp = _temp_path(self.root / "write-test")
            os.close(fd)
            tmp.unlink()
        except OSError as exc:
            self.discard_if_empty()
            raise KoopmpcError(f"--out {str(self.root)!r} is not a writable folder: {_os_reason(exc)}") from exc
        return self

    def claim(self, name: str | Path) -> Path:
        """The path of output ``name`` inside the folder, after checking that it may be written.

        Raises
        ------
        OutputExistsError
            If the path is one of the inputs, or existed before this run and ``force`` is off.
        """
        path = self.root / name
        key = path.resolve()
        for src in self.inputs:
            same = src.resolve() == key
            if not same and path.exists() and src.exists():
                same = os.path.samefile(src, path)
            if same:
                raise OutputExistsError(
                    f"output {str(path)!r} is also an input of this command; choose another --out"
                )
        if key not in self._claimed and (path.exists() or path.is_symlink()):
            if not self.force:
                raise OutputExistsError(
                    f"{str(path)!r} already exists; pass --force to overwrite it or choose another --out"
                )
            if path.is_dir():
                raise OutputExistsError(f"{str(path)!r} is a folder; it cannot be overwritten by a file")
        self._claimed.add(key)
        return path

    def discard_if_empty(self) -> None:
        """Remove the folders :meth:`prepare` created if they are still empty (after a failed run)."""
        for folder in self._created:
            with contextlib.suppress(OSError):
                folder.rmdir()  # only succeeds when empty

    def require_empty(self) -> None:
        """For commands that write a whole folder of results: refuse a non-empty folder unless ``force``.

        Raises
        ------
        OutputExistsError
            If the folder holds any entry and ``force`` is off.
        """
        entries = sorted(p.name for p in self.root.iterdir()) if self.root.is_dir() else []
        if entries and not self.force:
            shown = ", ".join(entries[:3]) + (", ..." if len(entries) > 3 else "")
            raise OutputExistsError(
                f"--out {str(self.root)!r} already holds files ({shown}); this command writes a whole "
                "folder of results: choose a new --out or pass --force to overwrite them"
            )

    def check_all(self, names: Iterable[str | Path]) -> None:
        """Claim every name now, so a refusal comes before any expensive work."""
        for name in names:
            self.claim(name)


def _os_reason(exc: OSError) -> str:
    return exc.strerror or str(exc)
