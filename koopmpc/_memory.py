"""Memory checks before large allocations: sizes are compared with the memory available."""

from __future__ import annotations

import os

from koopmpc.errors import ResourceError

#: Fraction of the available memory a single allocation may take.
MEMORY_FRACTION = 0.8


def available_bytes() -> int | None:
    """Memory available to new allocations in bytes (Linux ``MemAvailable``), or None if unknown."""
    try:
        with open("/proc/meminfo", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return int(os.sysconf("SC_AVPHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (AttributeError, ValueError, OSError):  # pragma: no cover - not POSIX
        return None


def format_bytes(n: float) -> str:
    """``n`` bytes as a short human-readable size, e.g. ``'298 GiB'``."""
    for unit in ("B", "KiB", "MiB", "GiB", "TiB", "PiB"):
        if abs(n) < 1024 or unit == "PiB":
            return f"{n:.3g} {unit}"
        n /= 1024
    return f"{n:.3g} PiB"  # pragma: no cover


def check_allocation(n_bytes: float, what: str, hint: str = "") -> None:
    """Raise :class:`ResourceError` if ``n_bytes`` exceed the usable memory.

    Parameters
    ----------
    n_bytes : float
        Size of the planned allocation(s) in bytes (a float, so that huge sizes do not overflow).
    what : str
        What needs it, for the message (e.g. ``"the Gram matrix of 225,048 regressors"``).
    hint : str
        How to need less, appended to the message.
    """
    avail = available_bytes()
    limit = float("inf") if avail is None else MEMORY_FRACTION * avail
    # beyond 2**62 bytes nothing can be allocated, whatever the machine reports
    if n_bytes > min(limit, 2.0**62):
        have = "" if avail is None else f", {format_bytes(avail)} available"
        raise ResourceError(
            f"{what} needs {format_bytes(n_bytes)} of memory{have}" + (f"; {hint}" if hint else "")
        )
