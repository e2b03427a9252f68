"""koopmpc's benchmark suite: one command runs every ``bench_*.py`` module side by side.

``python -m benchmarks [--quick] [--only NAME ...] [--out DIR]`` (or ``koopmpc bench`` from a
checkout) discovers the modules ``benchmarks/bench_<name>.py``, calls each one's
``run(quick: bool = False) -> list[dict]`` (one dict per measured case: ``"benchmark"``,
``"case"`` and metrics such as ``"median_us"``, ``"p95_us"``, ``"median_s"``, ``"ratio"``),
and writes into the results folder:

- ``results.json``: every record, the command, the date and the machine (CPU model, cores,
  Python, NumPy/SciPy, BLAS library and threads from threadpoolctl, package versions, load);
- ``results.md``: one Markdown table per benchmark;
- PNG plots: a module's own ``plot(records, out_dir) -> list[Path]`` if it has one, else a
  generic bar chart of its time metric (and of ``ratio``).

``python -m benchmarks.report RESULTS_DIR`` turns a results folder into the checked-in
``docs/benchmarks.md``.

Why not pytest-benchmark or asv: both time one function per test/benchmark and compare runs
across commits or saved baselines. Our questions are ratios *within one run* — koopmpc's fit
vs pykoop's on the same data, OSQP vs Clarabel vs DAQP on the same QP sequence, the plant
against the MuJoCo floor — where each case needs its own set-up (a model, a QP sequence, a
warm solver), correctness checks next to the timing (do the methods agree?), and memory peaks;
interleaving the cases of one comparison on the same machine at the same moment is what makes
the ratio trustworthy on a shared machine. A plain ``run() -> list[dict]`` per topic does that
with no plugin, stays runnable as a script, and its records are easy to tabulate and plot.
"""
