"""Speed of the simulated arm: cost of one 30 Hz sample and real-time factor of the paper's dataset.

Target (docs/plant.md): ~0.3 ms per sample, a 30-minute dataset (54,000 samples) in 18-23 s on two
cores, i.e. >= 60x real time (results: docs/benchmarks.md). Cases, side by side in one run:

* ``mj_step x10``: MuJoCo alone, 10 substeps per call (the floor);
* ``HelicalArm.run``: the plant per sample (valves, pressure target, imperfections, markers),
  with imperfections on and on the clean arm; ``ratio`` = cost / the MuJoCo floor;
* ``paper_dataset``: the whole recipe (signals, two episodes, no cache); ``realtime_x`` =
  simulated seconds / wall seconds (``realtime_x_cpu``: / process CPU seconds, which is less
  disturbed by other work on a shared machine).

Run: ``PYTHONPATH=. python benchmarks/bench_plant.py [--quick]``.
"""

from __future__ import annotations

import sys
import time

import numpy as np


def _per_sample_us(fn, n_chunks: int, chunk: int) -> np.ndarray:
    out = np.empty(n_chunks)
    for i in range(n_chunks):
        t0 = time.perf_counter()
        fn(chunk)
        out[i] = (time.perf_counter() - t0) / chunk * 1e6
    return out


def run(quick: bool = False) -> list[dict]:
    """Measure the cases; one dict per case (``median_us``/``p95_us`` per sample, ratios)."""
    import mujoco

    from koopmpc.datasets import paper_dataset
    from koopmpc.plants import ArmParameters, HelicalArm
    from koopmpc.signals import gaussian_sum

    chunk, n_chunks = 300, (10 if quick else 40)
    results: list[dict] = []

    arm = HelicalArm(seed=0)
    arm.reset()
    model, data = arm.model, arm.data

    def bare(n: int) -> None:
        for _ in range(n):
            mujoco.mj_step(model, data, nstep=10)

    bare(100)
    floor = _per_sample_us(bare, n_chunks, chunk)
    results.append({"benchmark": "plant", "case": "mj_step x10 (MuJoCo floor)",
                    "median_us": float(np.median(floor)), "p95_us": float(np.percentile(floor, 95)),
                    "ratio": 1.0})
    U = gaussian_sum(chunk * n_chunks, 3, seed=0)
    for name, params in (("HelicalArm.run (imperfections on)", ArmParameters()),
                         ("HelicalArm.run (clean arm)", ArmParameters.clean())):
        plant = HelicalArm(seed=0, params=params)
        plant.reset()
        plant.run(U[:100])
        pos = iter(range(0, U.shape[0], chunk))

        def step_chunk(n: int, plant=plant, pos=pos) -> None:
            start = next(pos)
            plant.run(U[start : start + n])

        cost = _per_sample_us(step_chunk, n_chunks, chunk)
        med = float(np.median(cost))
        results.append({"benchmark": "plant", "case": name, "median_us": med,
                        "p95_us": float(np.percentile(cost, 95)), "ratio": med / float(np.median(floor)),
                        "realtime_x": 1e6 / 30 / med})
    duration_s = 120.0 if quick else 1800.0
    t0, c0 = time.perf_counter(), time.process_time()
    dataset = paper_dataset(duration_s, seed=0, progress=False)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    results.append({"benchmark": "plant", "case": f"paper_dataset({duration_s:g} s, {dataset.n_samples} samples)",
                    "median_us": wall / dataset.n_samples * 1e6, "wall_s": wall, "cpu_s": cpu,
                    "realtime_x": duration_s / wall, "realtime_x_cpu": duration_s / cpu})
    return results


def _table(rows: list[dict]) -> str:
    keys = ["case", "median_us", "p95_us", "ratio", "realtime_x", "wall_s", "cpu_s", "realtime_x_cpu"]
    lines = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    for r in rows:
        cells = []
        for k in keys:
            v = r.get(k, "")
            cells.append(f"{v:.3g}" if isinstance(v, float) else str(v))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


if __name__ == "__main__":
    print(_table(run(quick="--quick" in sys.argv)))
