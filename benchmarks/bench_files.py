"""Atomic writes (koopmpc.files) vs plain overwrites: what the temporary file and the two fsyncs cost.

Cases, each file overwritten in place repeatedly (plain ``open(path, "w")`` vs ``koopmpc.files``,
repeats interleaved so that a busy disk slows both alike):

* ``small text``: a 1 kB JSON summary (``write_text`` vs ``write_text_atomic``);
* ``table``: a 2,000-row CSV of 8 columns (``csv.writer`` on ``open`` vs ``atomic_open``);
* ``model``: a ``Delays(10)`` model of the arm's size (495 states; ``np.savez_compressed`` on
  ``open`` vs ``savez_atomic``), where compression dominates.

``ratio`` = atomic time / plain time. Run: ``PYTHONPATH=. python benchmarks/bench_files.py [--quick]``.
"""

from __future__ import annotations

import csv
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from koopmpc.files import atomic_open, savez_atomic, write_text_atomic


def _cases(folder: Path) -> dict[str, tuple[Callable[[Path], None], Callable[[Path], None]]]:
    rng = np.random.default_rng(0)
    text = '{"rms_mm": 1.25, "note": "' + "x" * 1000 + '"}\n'
    rows = rng.normal(size=(2000, 8)).tolist()
    arrays = {"A": rng.normal(size=(495, 495)), "B": rng.normal(size=(495, 3)), "C": rng.normal(size=(45, 495))}

    def table(fh) -> None:
        writer = csv.writer(fh)
        writer.writerows(rows)

    def plain_table(p: Path) -> None:
        with open(p, "w", newline="") as fh:
            table(fh)

    def atomic_table(p: Path) -> None:
        with atomic_open(p, "w", newline="") as fh:
            table(fh)

    def plain_model(p: Path) -> None:
        with open(p, "wb") as fh:
            np.savez_compressed(fh, **arrays)

    return {
        "small text": (lambda p: p.write_text(text), lambda p: write_text_atomic(p, text)),
        "table": (plain_table, atomic_table),
        "model": (plain_model, lambda p: savez_atomic(p, **arrays)),
    }


def run(quick: bool = False) -> list[dict]:
    """Median time (ms) to overwrite each kind of file, plain vs atomic."""
    reps = {"small text": 20 if quick else 100, "table": 10 if quick else 40, "model": 3 if quick else 10}
    out = []
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        for case, (plain, atomic) in _cases(folder).items():
            times: dict[str, list[float]] = {"plain": [], "atomic": []}
            for i in range(reps[case]):
                for name, fn in (("plain", plain), ("atomic", atomic))[:: 1 if i % 2 else -1]:
                    path = folder / f"{name}.out"
                    t0 = time.perf_counter()
                    fn(path)
                    times[name].append(time.perf_counter() - t0)
            plain_ms, atomic_ms = (1e3 * float(np.median(times[k])) for k in ("plain", "atomic"))
            out.append({"benchmark": "files", "case": case, "plain_ms": plain_ms, "atomic_ms": atomic_ms,
                        "ratio": atomic_ms / plain_ms, "reps": reps[case]})
    return out


if __name__ == "__main__":  # pragma: no cover - manual use
    for row in run("--quick" in sys.argv):
        print(f"{row['case']:>10}: plain {row['plain_ms']:8.2f} ms  atomic {row['atomic_ms']:8.2f} ms  "
              f"ratio {row['ratio']:.2f}  ({row['reps']} repeats)")
