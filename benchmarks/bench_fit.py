"""HDMD fit at the paper's scale: koopmpc vs pykoop vs plain ``numpy.linalg.lstsq``, side by side.

The paper fits ``Delays(10)`` on 27,000 samples of 45 marker coordinates and 3 inputs, i.e.
495 lifted states. The data here are synthetic with the same shapes: a random stable linear
system (30 real modes, inputs uniform in the duty-cycle range) observed with 5 % noise, which
makes the regression full rank and well enough conditioned (scaled Gram condition ~1e6) that
all three methods must agree on ``A`` and ``B`` to ~1e-10.

Cases (one run, same data, repeats interleaved so that a busy machine slows all alike):

* ``paper scale``: ``koopmpc.fit_hdmd`` (``ratio`` = 1), ``pykoop`` (``DelayLiftingFn`` +
  ``Edmd`` in a ``KoopmanPipeline``), ``numpy lstsq`` on the stacked snapshot matrices
  (lifting included), and ``fit_hdmd_distributed`` on a 2-process pool (warm pool); ``ratio``
  = method time / koopmpc time (target: pykoop >= 10); ``max_abs_diff_A/B`` and
  ``rel_diff_AB`` (Frobenius, relative) against koopmpc; ``peak_mib`` = tracemalloc peak.
* ``profile``: where koopmpc's time goes: ``HDMDAccumulator.add_dataset`` (the Gram sums, by
  the Hankel fast path for NaN-free delay data) and ``HDMDAccumulator.solve``, with ``share`` of
  their total; and, for comparison, the generic chunked path (``Observable.snapshot_chunks`` +
  ``HDMDAccumulator.add``) that episodes with lost samples take.
* ``samples``: time and peak memory vs number of samples (10^3 .. 10^5; 10^6 in full mode) at
  495 lifted states: koopmpc's memory stays O(n^2) while pykoop's grows O(T n).
* ``lifted size``: time and memory vs delays (n = 135 .. 945) at the paper's 27,000 samples.

Run: ``PYTHONPATH=. python benchmarks/bench_fit.py [--quick]``.
"""

from __future__ import annotations

import sys
import time
import tracemalloc
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

N_OUTPUTS, N_INPUTS, N_DELAYS, PAPER_SAMPLES = 45, 3, 10, 27_000
DT_S = 1.0 / 30.0
TARGET_RATIO = 10.0


def synthetic_data(
    n_samples: int,
    *,
    n_outputs: int = N_OUTPUTS,
    n_inputs: int = N_INPUTS,
    n_modes: int = 30,
    noise: float = 0.05,
    seed: int = 0,
) -> Any:
    """A random stable linear system observed with noise, as a koopmpc ``Dataset``.

    ``x_{t+1} = diag(lambda) x_t + B u_t`` with ``lambda`` uniform in [0.6, 0.99] (simulated mode
    by mode with ``scipy.signal.lfilter``, so 10^6 samples take a second), ``y = C x +
    noise * std(Cx) * N(0, 1)``, inputs uniform in [0.3, 0.85] (the valves' duty-cycle range).
    """
    from scipy.signal import lfilter

    from koopmpc import Dataset

    rng = np.random.default_rng(seed)
    lam = rng.uniform(0.6, 0.99, n_modes)
    B = rng.normal(size=(n_modes, n_inputs))
    C = rng.normal(size=(n_outputs, n_modes)) / np.sqrt(n_modes)
    u = rng.uniform(0.3, 0.85, size=(n_samples, n_inputs))
    drive = u @ B.T
    x = np.empty((n_samples, n_modes))
    for i in range(n_modes):
        x[:, i] = lfilter([0.0, 1.0], [1.0, -lam[i]], drive[:, i])
    y = x @ C.T
    y += noise * y.std() * rng.normal(size=y.shape)
    return Dataset(y, u, DT_S)


# ---------------------------------------------------------------------- the three fits
def fit_koopmpc(data: Any, n_delays: int) -> tuple[np.ndarray, np.ndarray]:
    from koopmpc import Delays, fit_hdmd

    model = fit_hdmd(data, Delays(n_delays))
    return model.A, model.B


def fit_pykoop(X: np.ndarray, n_delays: int) -> tuple[np.ndarray, np.ndarray]:
    """pykoop on ``X = [y u]`` (one episode); ``coef_`` is ``[A B]^T``."""
    import pykoop

    pipeline = pykoop.KoopmanPipeline(
        lifting_functions=[("delay", pykoop.DelayLiftingFn(n_delays_state=n_delays, n_delays_input=0))],
        regressor=pykoop.Edmd(),
    )
    pipeline.fit(X, n_inputs=N_INPUTS, episode_feature=False)
    AB = pipeline.regressor_.coef_.T
    n = AB.shape[0]
    return AB[:, :n], AB[:, n:]


def fit_lstsq(data: Any, n_delays: int) -> tuple[np.ndarray, np.ndarray]:
    """``[A B] = Z+ [Z; U]^+`` by ``numpy.linalg.lstsq`` on the stacked snapshot matrices."""
    from koopmpc import Delays

    Z, Z_next, U = Delays(n_delays).lift_dataset(data)
    AB = np.linalg.lstsq(np.hstack([Z, U]), Z_next, rcond=None)[0].T
    n = Z.shape[1]
    return AB[:, :n], AB[:, n:]


def fit_distributed(data: Any, n_delays: int, executor: Any) -> tuple[np.ndarray, np.ndarray]:
    from koopmpc import Delays
    from koopmpc.distributed import fit_hdmd_distributed

    model = fit_hdmd_distributed(data, Delays(n_delays), executor=executor)
    return model.A, model.B


# ---------------------------------------------------------------------- measuring
def _timed(fn: Callable[[], Any]) -> tuple[float, float, Any]:
    """Wall and process-CPU seconds of one call, and its result."""
    t0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    return time.perf_counter() - t0, time.process_time() - c0, out


def _peak_mib(fn: Callable[[], Any]) -> float:
    """Peak of memory allocated while ``fn`` runs (tracemalloc sees NumPy's buffers), MiB."""
    tracemalloc.start()
    try:
        fn()
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    return peak / 2**20


def _agreement(ref: tuple[np.ndarray, np.ndarray], other: tuple[np.ndarray, np.ndarray]) -> dict[str, float]:
    A0, B0 = ref
    A1, B1 = other
    AB0, AB1 = np.hstack([A0, B0]), np.hstack([A1, B1])
    return {
        "max_abs_diff_A": float(np.abs(A1 - A0).max()),
        "max_abs_diff_B": float(np.abs(B1 - B0).max()),
        "rel_diff_AB": float(np.linalg.norm(AB1 - AB0) / np.linalg.norm(AB0)),
    }


def _paper_scale(quick: bool) -> list[dict]:
    from koopmpc.parallel import get_executor

    data = synthetic_data(PAPER_SAMPLES)
    X = np.hstack([data.y, data.u])
    d = N_DELAYS
    n = (d + 1) * N_OUTPUTS
    pool = get_executor("process", max_workers=2, progress=False)
    methods: dict[str, Callable[[], tuple[np.ndarray, np.ndarray]]] = {
        "koopmpc.fit_hdmd": lambda: fit_koopmpc(data, d),
        "pykoop KoopmanPipeline(DelayLiftingFn, Edmd)": lambda: fit_pykoop(X, d),
        "numpy.linalg.lstsq on [Z; U]": lambda: fit_lstsq(data, d),
        "fit_hdmd_distributed (2 processes)": lambda: fit_distributed(data, d, pool),
    }
    # timed repeats after a first (warm-up) call; the slow baselines are repeated less, and
    # with 0 repeats the first call is the measurement
    reps = dict(zip(methods, (3, 1, 0, 2) if quick else (7, 5, 2, 5)))
    times: dict[str, list[float]] = {name: [] for name in methods}
    cpu: dict[str, list[float]] = {name: [] for name in methods}
    outputs: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    try:
        for name, fn in methods.items():
            wall, cpu_s, outputs[name] = _timed(fn)
            if reps[name] == 0:
                times[name].append(wall)
                cpu[name].append(cpu_s)
        for r in range(max(reps.values())):  # interleaved, so that load changes hit all alike
            for name, fn in methods.items():
                if r < reps[name]:
                    wall, cpu_s, _ = _timed(fn)
                    times[name].append(wall)
                    cpu[name].append(cpu_s)
        traced = [n for n in methods if "distributed" not in n and (not quick or "lstsq" not in n)]
        peaks = {name: _peak_mib(methods[name]) for name in traced}
    finally:
        pool.close()
    t_ref = float(np.median(times["koopmpc.fit_hdmd"]))
    rows = []
    for name in methods:
        t = float(np.median(times[name]))
        row = {
            "benchmark": "fit",
            "case": f"paper scale: {name}",
            "samples": PAPER_SAMPLES,
            "n_lift": n,
            "median_s": t,
            "min_s": float(np.min(times[name])),
            "repeats": len(times[name]),
            "ratio": t / t_ref,
            "cpu_s": float(np.median(cpu[name])),
            "peak_mib": peaks.get(name),
            **_agreement(outputs["koopmpc.fit_hdmd"], outputs[name]),
        }
        # the target applies to the pykoop row; the other rows keep the columns (blank)
        is_pykoop = name.startswith("pykoop")
        row["target_ratio"] = TARGET_RATIO if is_pykoop else None
        row["meets_target"] = bool(row["ratio"] >= TARGET_RATIO) if is_pykoop else None
        rows.append(row)
    return rows


def _profile(quick: bool) -> list[dict]:
    """Where koopmpc's fit time goes, from public pieces of :class:`HDMDAccumulator`.

    ``add_dataset`` + ``solve`` is what ``fit_hdmd`` runs (``share`` is of their sum); the
    generic chunked path (lift the snapshot chunks, add them) is what an episode takes when
    the fast path does not apply (e.g. it has NaN), timed for comparison.
    """
    from koopmpc import Delays
    from koopmpc.fit import HDMDAccumulator

    data = synthetic_data(PAPER_SAMPLES)
    obs = Delays(N_DELAYS)
    keys = ("add_dataset", "solve", "generic path: lift snapshot chunks", "generic path: add chunks")
    parts: dict[str, list[float]] = {k: [] for k in keys}
    for _ in range(3 if quick else 7):
        acc = HDMDAccumulator(obs, data.n_outputs, data.n_inputs)
        parts["add_dataset"].append(_timed(lambda acc=acc: acc.add_dataset(data))[0])
        parts["solve"].append(_timed(lambda acc=acc: acc.solve(data.dt))[0])
        t_lift, _, chunks = _timed(lambda: list(obs.snapshot_chunks(data)))
        generic = HDMDAccumulator(obs, data.n_outputs, data.n_inputs)

        def add_all(acc: HDMDAccumulator = generic, chunks: list = chunks) -> None:
            for c in chunks:
                acc.add(c)

        parts["generic path: lift snapshot chunks"].append(t_lift)
        parts["generic path: add chunks"].append(_timed(add_all)[0])
    med = {k: float(np.median(v)) for k, v in parts.items()}
    total = med["add_dataset"] + med["solve"]
    return [
        {
            "benchmark": "fit",
            "case": f"profile: {key}",
            "samples": PAPER_SAMPLES,
            "n_lift": (N_DELAYS + 1) * N_OUTPUTS,
            "median_s": med[key],
            "share": med[key] / total,
        }
        for key in keys
    ]


def _measure_pair(data: Any, n_delays: int, with_pykoop: bool, repeats: int) -> list[tuple[str, float, float]]:
    """``(method, median wall s, peak MiB)`` of koopmpc (and pykoop) on one dataset."""
    X = np.hstack([data.y, data.u]) if with_pykoop else None
    cases: list[tuple[str, Callable[[], Any]]] = [("koopmpc", lambda: fit_koopmpc(data, n_delays))]
    if X is not None:
        cases.append(("pykoop", lambda: fit_pykoop(X, n_delays)))
    out = []
    for name, fn in cases:
        first = _timed(fn)[0]  # warm-up; the measurement itself when repeats == 0
        ts = [_timed(fn)[0] for _ in range(repeats)] or [first]
        out.append((name, float(np.median(ts)), _peak_mib(fn)))
    return out


def _scaling(quick: bool) -> list[dict]:
    rows = []
    n = (N_DELAYS + 1) * N_OUTPUTS
    pykoop_max = 10_000 if quick else 100_000
    for T in [1_000, 10_000] + ([] if quick else [100_000, 1_000_000]):
        data = synthetic_data(T)
        for method, t, peak in _measure_pair(data, N_DELAYS, T <= pykoop_max, 0 if T >= 100_000 else 3):
            rows.append({"benchmark": "fit", "case": f"samples: {method} T={T}", "method": method,
                         "samples": T, "n_lift": n, "median_s": t, "peak_mib": peak})
    data = synthetic_data(PAPER_SAMPLES)
    for d in [2, 20] if quick else [2, 5, 10, 20]:
        for method, t, peak in _measure_pair(data, d, not quick or d <= 2, 1 if quick else 3):
            rows.append({"benchmark": "fit", "case": f"lifted size: {method} n={(d + 1) * N_OUTPUTS}",
                         "method": method, "samples": PAPER_SAMPLES, "n_lift": (d + 1) * N_OUTPUTS,
                         "median_s": t, "peak_mib": peak})
    return rows


def run(quick: bool = False) -> list[dict]:
    """Measure every case; one dict per case (times in s, memory in MiB, agreement, ratios)."""
    with warnings.catch_warnings():
        # pykoop and sklearn may warn about feature names / conditioning; not what is measured
        warnings.simplefilter("ignore")
        return _paper_scale(quick) + _profile(quick) + _scaling(quick)


def plot(records: list[dict], out_dir: Path) -> list[Path]:
    """Time and memory vs samples and vs lifted size (log-log), koopmpc and pykoop."""
    from koopmpc.plotting._common import pyplot, save_figure

    plt = pyplot()
    paths = []
    for prefix, key, xlabel, fname in (
        ("samples:", "samples", "samples T", "fit_vs_samples.png"),
        ("lifted size:", "n_lift", "lifted states n", "fit_vs_lifted_size.png"),
    ):
        rows = [r for r in records if str(r.get("case", "")).startswith(prefix)]
        if not rows:
            continue
        fig, axes = plt.subplots(1, 2, figsize=(9, 3.4))
        for method, style in (("koopmpc", "o-"), ("pykoop", "s--")):
            sel = sorted((r for r in rows if r.get("method") == method), key=lambda r: r[key])
            if sel:
                x = [r[key] for r in sel]
                axes[0].plot(x, [r["median_s"] for r in sel], style, label=method)
                axes[1].plot(x, [r["peak_mib"] for r in sel], style, label=method)
        ticks = sorted({r[key] for r in rows})
        for ax, ylabel in zip(axes, ("fit time [s]", "peak memory [MiB]")):
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.set_xticks(ticks, [f"{t:g}" for t in ticks])
            ax.xaxis.set_minor_formatter(plt.NullFormatter())
            ax.set_xlabel(xlabel)
            ax.set_ylabel(ylabel)
            ax.grid(True, which="both", alpha=0.3)
            ax.legend()
        fig.suptitle(f"HDMD fit, {N_OUTPUTS} outputs, {N_INPUTS} inputs")
        paths.append(save_figure(fig, Path(out_dir) / fname))
    rows = [r for r in records if str(r.get("case", "")).startswith("paper scale:")]
    if rows:
        fig, ax = plt.subplots(figsize=(7, 2.6))
        names = [r["case"].split(": ", 1)[1] for r in rows]
        ax.barh(names, [r["median_s"] for r in rows])
        for i, r in enumerate(rows):
            ax.text(r["median_s"], i, f"  {r['median_s']:.3g} s (x{r['ratio']:.3g})", va="center")
        ax.set_xlim(0, 1.35 * max(r["median_s"] for r in rows))
        ax.set_xlabel("median fit time [s], 27,000 samples, 495 lifted states")
        ax.invert_yaxis()
        paths.append(save_figure(fig, Path(out_dir) / "fit_paper_scale.png"))
    return paths


def _table(rows: list[dict]) -> str:
    keys = ["case", "median_s", "ratio", "peak_mib", "share", "max_abs_diff_A", "max_abs_diff_B", "rel_diff_AB"]
    lines = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    for r in rows:
        cells = [f"{r[k]:.4g}" if isinstance(r.get(k), float) else str(r.get(k, "")) for k in keys]
        lines.append("| " + " | ".join(c if c != "None" else "" for c in cells) + " |")
    return "\n".join(lines)


if __name__ == "__main__":
    print(_table(run(quick="--quick" in sys.argv)))
