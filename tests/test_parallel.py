"""Executors (sequential / process pool / Dask) and the distributed HDMD fit.

Known truth: the sequential executor is the reference for every map; ``fit_hdmd`` is the
reference for every distributed fit. A Dask LocalCluster and a process pool are started once
per module (start-up is the slow part).
"""

import subprocess
import sys
import time
import warnings
from dataclasses import dataclass

import numpy as np
import pytest
from conftest import simulate_lti, stable_matrix
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from koopmpc import Chain, Dataset, Delays, KoopmpcError, Monomials, NumericalWarning, Polynomial, fit_hdmd
from koopmpc.distributed import fit_hdmd_distributed
from koopmpc.parallel import DaskExecutor, Executor, ProcessExecutor, SequentialExecutor, get_executor, run_tasks

distributed = pytest.importorskip("distributed")
da = pytest.importorskip("dask.array")


# ---------------------------------------------------------------------- sweep functions
# (top level, so that worker processes can import them)
def fit_from_seed(seed: int) -> tuple[np.ndarray, float]:
    """A small BLAS-heavy job whose result depends only on the item."""
    rng = np.random.default_rng(seed)
    data = Dataset(rng.normal(size=(300, 3)), rng.normal(size=(300, 2)), 0.1)
    model = fit_hdmd(data, Delays(3))
    return model.A, float(np.sort(np.abs(np.linalg.eigvals(model.A)))[-1])


def sleep_then_echo(item: tuple[int, float]) -> int:
    time.sleep(item[1])
    return item[0]


def fail_on_three(item: int) -> int:
    if item == 3:
        raise KoopmpcError(f"item {item} is bad")
    return item


@dataclass(frozen=True)
class SquareTask:
    """A study-style task: everything in its fields, ``run()`` gives the result (after ``delay_s``)."""

    x: int
    delay_s: float = 0.0

    def run(self) -> int:
        time.sleep(self.delay_s)
        if self.x < 0:
            raise KoopmpcError(f"task {self.x} is bad")
        return self.x * self.x


# ---------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def cluster():
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
    ) as cl:
        yield cl


@pytest.fixture(scope="module")
def dask_executor(cluster):
    ex = get_executor("dask", scheduler=cluster, progress=False)
    yield ex
    ex.close()


@pytest.fixture(scope="module")
def process_executor():
    with get_executor("process", max_workers=2, progress=False) as ex:
        yield ex


@pytest.fixture(scope="module")
def executors(process_executor, dask_executor):
    return {
        "sequential": get_executor("sequential", progress=False),
        "process": process_executor,
        "dask": dask_executor,
    }


def lti_episodes(seed=0, lengths=(700, 40, 4, 1300), noise=1.0, nan_at=None):
    """Episodes of a partially observed stable LTI system with output noise.

    The noise keeps the regressions well conditioned (scaled Gram condition < 1e4), so fits
    that differ only in the order of their sums agree to 1e-10.
    """
    rng = np.random.default_rng(seed)
    n, m, p = 4, 2, 3
    A, B, C = stable_matrix(rng, n, 0.9), rng.normal(size=(n, m)), rng.normal(size=(p, n))
    eps = []
    for T in lengths:
        u = rng.normal(size=(T, m))
        y = simulate_lti(A, B, u, rng.normal(size=n)) @ C.T + noise * rng.normal(size=(T, p))
        if nan_at is not None and T > nan_at[0]:
            y[nan_at] = np.nan
        eps.append(Dataset(y, u, 0.05))
    return eps


def assert_same_model(got, ref, atol=1e-10):
    np.testing.assert_allclose(got.A, ref.A, rtol=0, atol=atol)
    np.testing.assert_allclose(got.B, ref.B, rtol=0, atol=atol)
    np.testing.assert_allclose(got.C, ref.C, rtol=0, atol=atol)
    assert got.fit_info["n_pairs"] == ref.fit_info["n_pairs"]
    assert got.fit_info["n_dropped"] == ref.fit_info["n_dropped"]


# ---------------------------------------------------------------------- executors
def test_map_results_identical_on_every_executor(executors):
    seeds = list(range(6))
    ref = executors["sequential"].map(fit_from_seed, seeds, desc="reference")
    for kind in ("process", "dask"):
        got = executors[kind].map(fit_from_seed, seeds, desc=kind)
        assert len(got) == len(ref)
        for (A_got, r_got), (A_ref, r_ref) in zip(got, ref):
            np.testing.assert_array_equal(A_got, A_ref)  # bit for bit, not just close
            assert r_got == r_ref


@pytest.mark.parametrize("kind", ["process", "dask"])
def test_map_keeps_item_order_when_items_finish_out_of_order(executors, kind):
    items = [(i, 0.12 if i == 0 else 0.0) for i in range(5)]  # the first item finishes last
    assert executors[kind].map(sleep_then_echo, items) == [0, 1, 2, 3, 4]


@pytest.mark.parametrize("kind", ["sequential", "process", "dask"])
def test_map_reraises_the_workers_exception(executors, kind):
    with pytest.raises(KoopmpcError, match="item 3 is bad"):
        executors[kind].map(fail_on_three, range(6))
    assert executors[kind].map(fail_on_three, [0, 1]) == [0, 1]  # still usable afterwards


def test_process_executor_rejects_unpicklable_functions(process_executor):
    with pytest.raises(KoopmpcError, match="top level of an importable module"):
        process_executor.map(lambda x: x, [1])


@pytest.mark.parametrize("kind", [None, "sequential", "process", "dask"])
def test_run_tasks_returns_every_run_in_task_order(executors, kind):
    tasks = [SquareTask(i, 0.12 if i == 0 else 0.0) for i in range(5)]  # the first task finishes last
    executor = None if kind is None else executors[kind]
    assert run_tasks(tasks, executor, desc="squares") == [0, 1, 4, 9, 16]
    assert run_tasks([], executor) == []
    with pytest.raises(KoopmpcError, match="task -1 is bad"):
        run_tasks([SquareTask(2), SquareTask(-1)], executor)


def test_map_of_nothing_is_empty(executors):
    for ex in executors.values():
        assert ex.map(fit_from_seed, []) == []


def test_get_executor_kinds_and_errors(cluster):
    assert isinstance(get_executor("sequential"), SequentialExecutor)
    ex = get_executor("process", max_workers=3)
    assert isinstance(ex, ProcessExecutor) and ex.n_workers == 3
    ex.close()  # never started: nothing to release
    seq = SequentialExecutor()
    assert get_executor(seq) is seq
    with pytest.raises(KoopmpcError, match="kind must be"):
        get_executor("threads")
    with pytest.raises(KoopmpcError, match="scheduler is only used"):
        get_executor("process", scheduler="tcp://127.0.0.1:1")
    with pytest.raises(KoopmpcError, match="max_workers"):
        get_executor("process", max_workers=0)
    with pytest.raises(KoopmpcError, match="scheduler must be"):
        DaskExecutor(scheduler=3.5)


def test_dask_executor_from_address_and_client(cluster):
    with get_executor("dask", scheduler=cluster.scheduler_address, progress=False) as ex:
        assert isinstance(ex, Executor) and ex.n_workers == 2
        assert ex.map(abs, [-1, 2, -3]) == [1, 2, 3]
    with distributed.Client(cluster) as client:
        ex = get_executor("dask", scheduler=client, progress=False)
        ex.close()  # a borrowed client stays open
        assert client.status == "running"
        assert ex.map(abs, [-4]) == [4]


def test_import_koopmpc_does_not_import_dask():
    code = (
        "import sys, koopmpc, koopmpc.parallel, koopmpc.distributed;"
        "bad = [m for m in ('dask', 'distributed', 'matplotlib', 'mujoco') if m in sys.modules];"
        "sys.exit(1 if bad else 0)"
    )
    assert subprocess.run([sys.executable, "-c", code], check=False).returncode == 0


# ---------------------------------------------------------------------- distributed fit
@pytest.mark.parametrize(
    "observables",
    [Delays(3), Delays(2, input_delays=2), Monomials(2), Chain(Delays(1, input_delays=1), Polynomial(2))],
    ids=repr,
)
def test_distributed_fit_equals_fit_hdmd(observables):
    eps = lti_episodes(nan_at=(500, 1))  # windows cut every 37 pairs, short episodes grouped
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NumericalWarning)
        ref = fit_hdmd(eps, observables)
        got = fit_hdmd_distributed(eps, observables, executor="sequential", partition_rows=37)
    assert got.fit_info["n_tasks"] > 10
    assert ref.fit_info["n_dropped"] > 0  # the NaN sample removed pairs in both fits alike
    assert_same_model(got, ref)


def test_distributed_fit_identical_on_every_executor(executors):
    eps = lti_episodes(seed=1)
    models = {
        kind: fit_hdmd_distributed(eps, Delays(4), executor=ex, partition_rows=150) for kind, ex in executors.items()
    }
    assert_same_model(models["sequential"], fit_hdmd(eps, Delays(4)))
    for kind in ("process", "dask"):
        np.testing.assert_array_equal(models[kind].A, models["sequential"].A)
        np.testing.assert_array_equal(models[kind].B, models["sequential"].B)
        assert models[kind].fit_info["executor"] == kind


def test_distributed_fit_of_dask_array_handles_chunk_overlap(dask_executor):
    (data,) = lti_episodes(seed=2, lengths=(2000,))
    y, u = data.y, data.u
    ref = fit_hdmd(data, Delays(5))
    # chunks shorter than the delay window, a chunk ending at the last row, uneven sizes
    chunks = ((2, 3, 1, 400, 593, 1000, 1),)
    y_lazy = da.from_array(y, chunks=(chunks[0], 3))
    seq = fit_hdmd_distributed(y_lazy, Delays(5), u=u, dt=data.dt, executor="sequential")
    assert_same_model(seq, ref)
    on_cluster = fit_hdmd_distributed(
        y_lazy, Delays(5), u=da.from_array(u, chunks=(700, 2)), dt=data.dt, executor=dask_executor
    )
    assert on_cluster.fit_info["executor"] == "dask"
    np.testing.assert_array_equal(on_cluster.A, seq.A)


def test_distributed_fit_of_dask_array_uses_the_active_client(cluster):
    (data,) = lti_episodes(seed=3, lengths=(600,))
    with distributed.Client(cluster):
        got = fit_hdmd_distributed(da.from_array(data.y, chunks=(100, 3)), Delays(2), u=data.u, dt=data.dt)
    assert got.fit_info["executor"] == "dask"
    assert_same_model(got, fit_hdmd(data, Delays(2)))


def test_distributed_fit_from_files(tmp_path, process_executor):
    eps = lti_episodes(seed=4, lengths=(300, 500, 250))
    paths = [ep.save(tmp_path / f"episode_{i}.npz") for i, ep in enumerate(eps)]
    got = fit_hdmd_distributed(paths, Delays(2), executor=process_executor)
    assert got.fit_info["n_tasks"] == 3
    assert_same_model(got, fit_hdmd(eps, Delays(2)))


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    lengths=st.lists(st.integers(min_value=1, max_value=120), min_size=1, max_size=5),
    n_delays=st.integers(min_value=0, max_value=4),
    partition_rows=st.integers(min_value=1, max_value=90),
)
def test_distributed_fit_matches_for_any_partition(lengths, n_delays, partition_rows):
    eps = lti_episodes(seed=5, lengths=(200, *lengths))
    obs = Delays(n_delays)
    got = fit_hdmd_distributed(eps, obs, executor="sequential", partition_rows=partition_rows)
    assert_same_model(got, fit_hdmd(eps, obs), atol=1e-9)


def test_distributed_fit_bad_arguments(tmp_path):
    eps = lti_episodes(seed=6, lengths=(100,))
    with pytest.raises(KoopmpcError, match="observables"):
        fit_hdmd_distributed(eps, "delays")
    with pytest.raises(KoopmpcError, match="u and dt are only"):
        fit_hdmd_distributed(eps, Delays(1), dt=0.1)
    with pytest.raises(KoopmpcError, match="at least one"):
        fit_hdmd_distributed([], Delays(1))
    with pytest.raises(KoopmpcError, match="not a mixture"):
        fit_hdmd_distributed([eps[0], tmp_path / "x.npz"], Delays(1))
    with pytest.raises(KoopmpcError, match="is not a file"):
        fit_hdmd_distributed([eps[0].save(tmp_path / "a.npz"), tmp_path / "missing.npz"], Delays(1))
    other = Dataset(np.zeros((50, 2)), np.zeros((50, 2)), 0.05)
    with pytest.raises(KoopmpcError, match="outputs"):
        fit_hdmd_distributed([eps[0], other], Delays(1))
    with pytest.raises(KoopmpcError, match="needs the inputs u"):
        fit_hdmd_distributed(da.zeros((50, 3), chunks=10), Delays(1))
    with pytest.raises(KoopmpcError, match="u must have shape"):
        fit_hdmd_distributed(da.zeros((50, 3), chunks=10), Delays(1), u=np.zeros((40, 1)), dt=0.1)
    with pytest.raises(KoopmpcError, match="no usable snapshot pairs"):
        fit_hdmd_distributed(lti_episodes(lengths=(3, 2)), Delays(3))
    with pytest.raises(KoopmpcError, match="executor must be"):
        fit_hdmd_distributed(eps, Delays(1), executor=4)
