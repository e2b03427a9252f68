"""Tests of the open-loop LQR pose experiments (koopmpc.experiments.poses) and their figures.

Known truth: poses planted in synthetic data; an exact linear "plant" whose Koopman model is
itself, so the open-loop plan reaches a reachable target exactly and the model's prediction of
the commands sent equals the plant's response.
"""

from __future__ import annotations

import os
import subprocess
import sys
import warnings
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from koopmpc.control import InputMap
from koopmpc.data import Dataset
from koopmpc.errors import KoopmpcError
from koopmpc.experiments.context import StudyContext
from koopmpc.experiments.poses import (
    DEFAULT_R_PER_DUTY2,
    VARIANTS,
    PoseRun,
    TargetPose,
    choose_poses,
    count_bound_violations,
    make_lqr,
    pose_error_mm,
    run_lqr_pose,
    run_pose_study,
)
from koopmpc.model import KoopmanModel
from koopmpc.observables import Delays, Identity

DT = 1.0 / 30.0
REPO = Path(__file__).resolve().parents[1]


# ----------------------------------------------------------------------------- synthetic data
def _direction(p: int, rng: np.random.Generator) -> np.ndarray:
    """A (p,) direction whose every marker (xyz triple) has unit length: distance = amplitude."""
    d = rng.normal(size=(p // 3, 3))
    return (d / np.linalg.norm(d, axis=1, keepdims=True)).ravel()


def _smooth_episode(rest: np.ndarray, d: np.ndarray, rng: np.random.Generator, noise: float):
    """Fast sweeps (20 mm/s) with three quasi-static plateaus at 30, 60 and 45 mm (slow approach)."""
    segments: list[np.ndarray] = []

    def ramp(a0: float, a1: float, speed: float) -> None:
        n = max(2, round(abs(a1 - a0) / speed / DT))
        segments.append(np.linspace(a0, a1, n, endpoint=False))

    plateaus = {}
    a = 0.0
    for level in (30.0, 60.0, 45.0):
        ramp(a, 85.0, 20.0)  # fast sweep to far away (far but never slow)
        ramp(85.0, level + 4.0, 20.0)
        ramp(level + 4.0, level, 1.5)  # slow approach: 4 mm in ~2.7 s
        start = sum(s.size for s in segments)
        segments.append(np.full(round(3.0 / DT), level))
        plateaus[level] = (start, start + round(3.0 / DT))
        a = level
    ramp(a, 10.0, 20.0)
    amp = np.concatenate(segments)
    T = amp.size
    y = rest + amp[:, None] * d + noise * rng.normal(size=(T, d.size))
    t = np.arange(T) * DT
    u = 0.5 + 0.2 * np.column_stack([np.sin(0.3 * t), np.cos(0.21 * t), np.sin(0.17 * t + 1)])  # never constant
    return Dataset(y, u, DT), plateaus


def _step_episode(rest: np.ndarray, d: np.ndarray, rng: np.random.Generator, noise: float, *, zeta: float = 0.2):
    """Holds of 3 s of muscle 0 at levels; markers follow 100 mm/duty * (u0 - 0.3) along d with ringing.

    The step 0.45 -> 0.85 (40 mm, ending 55 mm from rest) is the largest one that ends far from rest;
    the release 0.85 -> 0.3 is larger but ends at rest.
    """
    levels = [0.35, 0.4, 0.5, 0.45, 0.85, 0.3, 0.6, 0.55, 0.7, 0.65]
    hold = round(3.0 / DT)
    u0 = np.repeat(levels, hold)
    T = u0.size
    u = np.column_stack([u0, np.full(T, 0.3), np.full(T, 0.3)])
    target = 100.0 * (u0 - 0.3)
    # second-order response (natural frequency 1.5 Hz, damping zeta), 20 substeps per sample
    w = 2 * np.pi * 1.5
    x, v = target[0], 0.0
    amp = np.empty(T)
    h = DT / 20
    for k in range(T):
        amp[k] = x
        for _ in range(20):
            acc = w**2 * (target[k] - x) - 2 * zeta * w * v
            v += h * acc
            x += h * v
    y = rest + amp[:, None] * d + noise * rng.normal(size=(T, d.size))
    big = levels.index(0.85)
    return Dataset(y, u, DT), (big * hold, (big + 1) * hold)


@pytest.fixture
def synthetic_verify():
    rng = np.random.default_rng(3)
    p = 6
    rest = rng.normal(scale=50.0, size=p)
    d = _direction(p, rng)
    smooth, plateaus = _smooth_episode(rest, d, rng, 0.1)
    steps, big_hold = _step_episode(rest, d, rng, 0.1)
    return Dataset.concat([smooth, steps]), rest, d, plateaus, big_hold


def test_choose_poses_finds_planted_static_and_transient(synthetic_verify):
    verify, rest, d, plateaus, (h0, h1) = synthetic_verify
    poses = choose_poses(verify, seed=0, rest_y=rest, candidates=1)
    static, transient = poses["static"], poses["transient"]
    # static: the farthest quasi-static plateau (60 mm), not the fast sweeps to 85 mm
    a, b = plateaus[60.0]
    assert static.episode == 0
    assert a <= static.window[0] and static.window[1] <= b
    np.testing.assert_allclose(static.y_ref, rest + 60.0 * d, atol=0.15)
    assert static.info["distance_from_rest_mm"] == pytest.approx(60.0, abs=0.15)
    # transient: the settled pose after the largest step that ends far from rest (0.45 -> 0.85)
    assert transient.episode == 1
    assert h0 < transient.window[0] and transient.window[1] <= h1 + 1
    np.testing.assert_allclose(transient.y_ref, rest + 55.0 * d, atol=0.5)
    assert transient.info["displacement_mm"] == pytest.approx(40.0, abs=0.5)
    assert transient.info["overshoot"] == pytest.approx(np.exp(-np.pi * 0.2 / np.sqrt(1 - 0.04)), abs=0.05)
    assert transient.info["n_relaxed"] == 0
    np.testing.assert_allclose(transient.u, [0.85, 0.3, 0.3])
    for pose in poses.values():
        assert pose.how and pose.y_ref.shape == (6,)
        assert pose.as_dict()["window"] == list(pose.window)


def test_choose_poses_seed_picks_among_the_best(synthetic_verify):
    verify, rest, d, plateaus, _ = synthetic_verify
    picked = set()
    for seed in range(8):
        static = choose_poses(verify, seed=seed, rest_y=rest, candidates=3)["static"]
        level = min(plateaus, key=lambda lv: abs(static.info["distance_from_rest_mm"] - lv))
        a, b = plateaus[level]
        assert a <= static.window[0] and static.window[1] <= b  # always one of the three plateaus
        picked.add(level)
    assert len(picked) > 1
    # same seed, same choice
    p1 = choose_poses(verify, seed=5, rest_y=rest)
    p2 = choose_poses(verify, seed=5, rest_y=rest)
    assert p1["static"].sample == p2["static"].sample and p1["transient"].sample == p2["transient"].sample


def test_choose_poses_relaxes_criteria_on_poor_data():
    rng = np.random.default_rng(0)
    p = 6
    rest = np.zeros(p)
    d = _direction(p, rng)
    smooth, _ = _smooth_episode(rest, d, rng, 0.1)
    steps, _ = _step_episode(rest, d, rng, 0.1, zeta=1.5)  # overdamped: no overshoot anywhere
    poses = choose_poses(Dataset.concat([smooth, steps]), seed=0, rest_y=rest)
    assert poses["transient"].info["n_relaxed"] >= 2
    assert "dropped" in poses["transient"].how and "overshoot" in poses["transient"].how


def test_choose_poses_rejects_bad_input(synthetic_verify):
    verify, rest, *_ = synthetic_verify
    with pytest.raises(KoopmpcError, match="rest_y"):
        choose_poses(verify, seed=0, rest_y=np.zeros(5))
    with pytest.raises(KoopmpcError, match="verify must be a Dataset"):
        choose_poses(np.zeros((10, 6)), seed=0)
    smooth_only = verify.episodes[0]
    with pytest.raises(KoopmpcError, match="transient_episode"):
        choose_poses(smooth_only, seed=0, rest_y=rest)
    with pytest.raises(KoopmpcError, match="static_episode"):
        choose_poses(verify, seed=0, rest_y=rest, static_episode=7)


# ----------------------------------------------------------------------------- an exact linear plant
class LinearPlant:
    """``x+ = A x + B u_inlets``, markers ``y = x`` (mm), resting at the equilibrium of ``u_rest``."""

    def __init__(self, A, B, *, u_rest=0.3, noise_mm=0.0, seed=0, dt=0.1):
        self.A, self.B = np.asarray(A, float), np.asarray(B, float)
        self.dt = dt
        self.noise_mm = noise_mm
        self.seed = seed
        n, m = self.B.shape
        self.x_rest = np.linalg.solve(np.eye(n) - self.A, self.B @ np.full(m, u_rest))
        self.x = self.x_rest.copy()
        self.inputs: list[np.ndarray] = []

    def reset(self):
        self.x = self.x_rest.copy()
        self._rng = np.random.default_rng(self.seed)
        return self._measure()

    def step(self, u):
        u = np.asarray(u, float)
        self.inputs.append(u.copy())
        self.x = self.A @ self.x + self.B @ u[: self.B.shape[1]]  # the inlets; exhausts 1 - u unused
        return self._measure()

    def _measure(self):
        return self.x + self.noise_mm * self._rng.normal(size=self.x.shape)

    @property
    def markers_mm(self):
        return self.x.copy()


class PlantFactory:
    def __init__(self, A, B, **kw):
        self.A, self.B, self.kw = A, B, kw

    def __call__(self):
        return LinearPlant(self.A, self.B, **self.kw)


def _linear_system(n: int = 6, m: int = 3, seed: int = 1):
    """A stable A with ringing (rotation blocks, radius <= 0.9) and a B that moves the markers ~10 mm/duty."""
    rng = np.random.default_rng(seed)
    D = np.zeros((n, n))
    for k in range(n // 2):
        r, th = 0.9 - 0.4 * k / max(1, n // 2), 0.3 + 0.2 * k
        D[2 * k : 2 * k + 2, 2 * k : 2 * k + 2] = r * np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    if n % 2:
        D[-1, -1] = 0.8
    Q, _ = np.linalg.qr(rng.normal(size=(n, n)))
    return Q @ D @ Q.T, 10.0 * rng.normal(size=(n, m))


def _exact_model(A, B, dt, delays: int = 0) -> KoopmanModel:
    """The plant itself as a Koopman model (Identity observables, or exact delay coordinates)."""
    n, m = B.shape
    if delays == 0:
        return KoopmanModel(A, B, np.eye(n), dt, observables=Identity())
    N = n * (delays + 1)
    Az = np.zeros((N, N))
    Az[:n, :n] = A
    Az[n:, :-n] = np.eye(n * delays)  # shift: the older slots take the newer ones
    Bz = np.zeros((N, m))
    Bz[:n] = B
    Cz = np.zeros((n, N))
    Cz[:, :n] = np.eye(n)
    return KoopmanModel(Az, Bz, Cz, dt, observables=Delays(delays))


def _hand_error(Y: np.ndarray, ref: np.ndarray) -> np.ndarray:
    out = np.empty(Y.shape[0])
    for t in range(Y.shape[0]):
        total = 0.0
        for k in range(Y.shape[1] // 3):
            total += sum((Y[t, 3 * k + j] - ref[3 * k + j]) ** 2 for j in range(3))
        out[t] = np.sqrt(total / (Y.shape[1] // 3))
    return out


@pytest.mark.parametrize("delays", [0, 2])
@pytest.mark.parametrize("clip", ["deploy", "rollout"])
def test_lqr_plan_reaches_a_reachable_target_on_the_exact_plant(delays, clip):
    A, B = _linear_system()
    factory = PlantFactory(A, B, dt=0.1)
    model = _exact_model(A, B, 0.1, delays)
    u_star = np.array([0.5, 0.6, 0.7])
    y_ref = np.linalg.solve(np.eye(6) - A, B @ u_star)  # the plant's steady state under u_star
    run = run_lqr_pose(model, factory, y_ref, seconds=30.0, R=1.0, clip=clip)
    assert run.t.shape == (301,) and run.error_mm.shape == (301,)
    assert run.error_mm[-1] < 1e-6 and run.steady_state_error_mm < 1e-6
    np.testing.assert_allclose(run.u[-1], u_star, atol=1e-6)
    assert run.start_error_mm > 10.0
    assert run.bound_violations == 0
    assert run.info["history_reproduced"]
    # the model's prediction of the commands sent is the plant's response (exact model)
    np.testing.assert_allclose(run.y_pred, run.y_true, atol=1e-8)
    # error metric = hand computation; steady state = RMS over the last 2 s
    np.testing.assert_allclose(run.error_mm, _hand_error(run.y_true, y_ref), rtol=1e-12, atol=1e-12)
    k = round(2.0 / 0.1)
    assert run.steady_state_error_mm == pytest.approx(np.sqrt(np.mean(run.error_mm[-k:] ** 2)), rel=1e-12)
    assert run.late_error_mm == pytest.approx(np.sqrt(np.mean(run.error_mm[run.t > 25.0] ** 2)), rel=1e-12)
    assert run.steady_state_ratio == pytest.approx(run.steady_state_error_mm / run.start_error_mm)
    x_rest = np.linalg.solve(np.eye(6) - A, B @ np.full(3, 0.3))
    assert run.start_error_mm == pytest.approx(_hand_error(x_rest[None], y_ref)[0], rel=1e-12)


def test_unbounded_plan_is_the_lqr_law_and_clipping_happens_at_deployment():
    A, B = _linear_system()
    factory = PlantFactory(A, B, dt=0.1)
    model = _exact_model(A, B, 0.1)
    y_ref = np.linalg.solve(np.eye(6) - A, B @ np.array([0.84, 0.31, 0.8]))  # near the bounds: clips
    lqr = make_lqr(model, R=1e-3, target="steady_state")
    run = run_lqr_pose(model, factory, y_ref, seconds=5.0, controller=lqr, clip="deploy")
    assert run.n_clipped > 0
    # eq. optControl rolled out without bounds, then clipped: the first command is clip(u_ref - K (z0 - z_ref))
    z_ref, u_ref = lqr.target(y_ref)
    z0 = np.linalg.solve(np.eye(6) - A, B @ np.full(3, 0.3))
    np.testing.assert_allclose(run.u[0], np.clip(u_ref - lqr.K @ (z0 - z_ref), 0.3, 0.85), atol=1e-12)
    # the plant received exactly the commands and their exhausts
    np.testing.assert_allclose(run.valves, InputMap.valves().plant_inputs(run.u))


def test_literal_law_and_variants_share_one_gain():
    A, B = _linear_system()
    model = _exact_model(A, B, 0.1)
    factory = PlantFactory(A, B, dt=0.1)
    y_ref = np.linalg.solve(np.eye(6) - A, B @ np.array([0.5, 0.6, 0.7]))
    lqr = make_lqr(model, R=1.0)

    literal = lqr.with_options(law="paper")
    assert literal.K is lqr.K and literal.law == "paper" and lqr.law == "steady_state"
    run = run_lqr_pose(model, factory, y_ref, seconds=10.0, controller=literal)
    assert run.law == "paper" and run.bound_violations == 0
    ls = lqr.with_options(target="steady_state")
    np.testing.assert_allclose(ls.target(y_ref)[0], lqr.target(y_ref)[0], atol=1e-8)  # reachable: targets agree
    assert set(VARIANTS) >= {"deploy", "literal", "rollout", "least_squares_target"}


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    offset=st.lists(st.floats(-300.0, 300.0), min_size=6, max_size=6),
    log_r=st.floats(-3.0, 4.0),
    clip=st.sampled_from(["deploy", "rollout"]),
    law=st.sampled_from(["steady_state", "paper"]),
)
def test_bounds_are_never_violated(offset, log_r, clip, law):
    A, B = _linear_system()
    model = _exact_model(A, B, 0.1)
    factory = PlantFactory(A, B, dt=0.1, noise_mm=0.1)
    y_ref = np.linalg.solve(np.eye(6) - A, B @ np.full(3, 0.5)) + np.asarray(offset)  # often unreachable
    run = run_lqr_pose(model, factory, y_ref, seconds=3.0, R=10.0**log_r, clip=clip, law=law)
    assert run.bound_violations == 0
    assert np.all(run.u >= 0.3) and np.all(run.u <= 0.85)
    np.testing.assert_allclose(run.valves[:, 3:], 1.0 - run.u)
    assert np.isfinite(run.error_mm).all()


def test_count_bound_violations_counts_each_entry():
    im = InputMap.valves()
    u = np.array([[0.5, 0.5, 0.5], [0.9, 0.2, 0.5]])
    valves = im.plant_inputs(u)
    assert count_bound_violations(u, valves, im) == 6  # two commands, their two inlets and two exhausts
    assert count_bound_violations(im.project(u), im.plant_inputs(im.project(u)), im) == 0


def test_pose_error_matches_hand_computation():
    rng = np.random.default_rng(0)
    Y = rng.normal(size=(7, 9))
    ref = rng.normal(size=9)
    np.testing.assert_allclose(pose_error_mm(Y, ref), _hand_error(Y, ref), rtol=1e-12)
    Y[2, 3:6] = np.nan  # a lost marker is left out of the mean
    expected = np.sqrt((np.sum((Y[2, :3] - ref[:3]) ** 2) + np.sum((Y[2, 6:] - ref[6:]) ** 2)) / 2)
    assert pose_error_mm(Y, ref)[2] == pytest.approx(expected)


def test_run_lqr_pose_validates_arguments():
    A, B = _linear_system()
    factory = PlantFactory(A, B, dt=0.1)
    with pytest.raises(KoopmpcError, match="observables"):
        run_lqr_pose(KoopmanModel(A, B, np.eye(6), 0.1), factory, np.zeros(6), seconds=1.0)
    with pytest.raises(KoopmpcError, match="clip"):
        run_lqr_pose(_exact_model(A, B, 0.1), factory, np.zeros(6), seconds=1.0, clip="never")
    with pytest.raises(KoopmpcError, match="seconds"):
        run_lqr_pose(_exact_model(A, B, 0.1), factory, np.zeros(6), seconds=-1.0)


# ----------------------------------------------------------------------------- the study and figures
def _linear_study_context(tmp_path: Path):
    """A reproduction context around an exact 45-output linear plant (15 markers), its model and a reduction."""
    from koopmpc.signals import gaussian_sum, random_steps
    from koopmpc.spectral import reduce

    n = 45
    rng = np.random.default_rng(7)
    A, _ = _linear_system(n=n, seed=7)
    A = 0.97 * A / np.max(np.abs(np.linalg.eigvals(A)))
    B = 5.0 * rng.normal(size=(n, 3))
    factory = PlantFactory(A, B, dt=DT, noise_mm=0.1)
    plant = factory()
    episodes = []
    for U in (gaussian_sum(1800, 3, 20, seed=1), random_steps(1800, 3, seed=2, synchronous=True)):
        y = [plant.reset()]
        for u in U[:-1]:
            y.append(plant.step(u))
        episodes.append(Dataset(np.array(y), U, DT))
    data = Dataset.concat(episodes)
    train, verify = data.split(0.5, per_episode=True)
    full = _exact_model(A, B, DT)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # a conjugate pair may add a fifth state
        models = {"full": full, "4": reduce(full, 4, train)}
    out = tmp_path / "out"
    out.mkdir()
    config = SimpleNamespace(mode_counts=(4,), control_seconds=6.0, seed=0, quick_mode=True, marker_noise_mm=0.1)
    ctx = StudyContext(config=config, data={"verify": verify, "train": train}, models=models, out=out)
    return ctx, factory


def test_run_pose_study_on_an_exact_linear_plant(tmp_path):
    ctx, factory = _linear_study_context(tmp_path)
    result, handoff = run_pose_study(ctx, arm=factory)
    assert result.bounds_violations == 0
    assert set(result.poses) == {"static", "transient"}
    for entry in result.poses.values():
        assert set(entry["open_loop_lqr"]) == {"full", "4"}
        assert entry["open_loop_lqr"]["full"] >= 0.0
        assert entry["start_error_mm"] > 0.0
        assert "full" in entry["open_loop_lqr_paper_law"]
    for f in ("poses_lqr.csv", "poses_lqr.json", "poses_lqr_errors.csv", "lqr_pose_static.png",
              "lqr_pose_transient.png"):
        assert (ctx.out / f).is_file(), f
    assert set(ctx.figures) >= {"staticLQRpose", "transientLQRpose", "3dHardPose", "introFig"}
    report = result.report
    assert "Open-loop LQR" in report and "% of start" in report and "paper" in report.lower()
    assert set(handoff.poses) == {"static", "transient"} and handoff.arm is factory
    assert handoff.plans["static"]["full"].shape == (180, 3)
    assert isinstance(handoff.runs["transient"]["4"], PoseRun)
    assert handoff.lqr.R_per_duty2 == DEFAULT_R_PER_DUTY2 and handoff.lqr.clip == "deploy"


def test_plot_functions_write_pngs(tmp_path):
    from koopmpc.plotting.control import choose_mid_transient, plot_control_run, plot_error_curves

    t = np.arange(61) * 0.1
    curves = {"a": (t, 10 * np.exp(-t)), "b": (t, 8 * np.exp(-0.5 * t))}
    path = plot_error_curves(curves, tmp_path / "curves.png", "title", steady_window_s=2.0,
                             styles={"b": {"ls": "--"}})
    assert path.is_file() and path.stat().st_size > 1000
    assert plot_error_curves(curves, tmp_path / "pct.png", percent_of_start=True).is_file()
    with pytest.raises(KoopmpcError, match="at least one"):
        plot_error_curves({}, tmp_path / "none.png")
    # a run-like object with 45 outputs: start -> overshoot -> end
    rng = np.random.default_rng(0)
    start, end = rng.normal(scale=20, size=45), rng.normal(scale=20, size=45)
    s = 1 - np.exp(-t) * np.cos(3 * t)
    y = start + s[:, None] * (end - start)
    run = SimpleNamespace(t=t, y=y + 0.1 * rng.normal(size=y.shape), y_true=y, u=np.full((60, 3), 0.5))
    k = choose_mid_transient(y)
    assert k == int(np.argmax(np.minimum(np.abs(s), np.abs(1 - s))))
    path = plot_control_run(run, tmp_path / "run.png", end, prediction=y, input_bounds=InputMap.valves(),
                            title="run")
    assert path.is_file() and path.stat().st_size > 1000
    with pytest.raises(KoopmpcError, match="target_y"):
        plot_control_run(run, tmp_path / "bad.png", np.zeros(44))


def test_target_pose_as_dict_is_json_ready():
    import json

    pose = TargetPose(name="static", y_ref=np.arange(6.0), episode=0, sample=10, window=(5, 11), t_s=1.0,
                      u=np.array([0.5, 0.5, 0.5]), how="planted", info={"speed_mm_s": 0.1})
    assert json.loads(json.dumps(pose.as_dict()))["y_ref_mm"] == list(range(6))


@pytest.mark.sim
def test_example_script_quick_runs_on_the_arm(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(REPO), "MPLBACKEND": "Agg"}
    proc = subprocess.run([sys.executable, str(REPO / "examples" / "lqr_pose.py"), "--quick"],
                          capture_output=True, text=True, timeout=300, cwd=tmp_path, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "steady-state error" in proc.stdout
    assert "bound violations: 0" in proc.stdout


def test_model_keys_names_sizes_and_order():
    from koopmpc.experiments.model_keys import (
        model_display_name,
        model_label,
        model_size,
        pick_model_key,
        reduced_model_keys,
    )

    assert [model_label(k) for k in ("full", "35", "balanced16", "pod")] == ["full", "35 modes", "balanced 16", "pod"]
    assert [model_size(k) for k in ("full", "7", "balanced16")] == [None, 7, 16]
    assert model_display_name("16", 16) == "16 modes (n=16)"
    models = dict.fromkeys(["pod8", "16", "full", "balanced16", "7", "balanced8", "35"])
    # full, the paper's counts in the given order, then the others by method and decreasing size
    assert reduced_model_keys(models, (35, 16, 7, 3)) == ["full", "35", "16", "7", "balanced16", "balanced8", "pod8"]
    assert pick_model_key(["full", "35", "7"], "16") == "7"  # |7 - 16| = 9 < |35 - 16| = 19
    assert pick_model_key(["full", "pod8"], "16") == "pod8"
    assert pick_model_key(["full"], "16") == "full"


def test_write_rows_csv_union_of_columns_and_empty_cells(tmp_path):
    import csv

    from koopmpc.experiments.poses_report import write_rows_csv

    path = write_rows_csv(tmp_path / "rows.csv", [{"a": 1.5, "b": None}, {"b": float("nan"), "c": [0.25, 2]}])
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    assert rows == [["a", "b", "c"], ["1.5", "", ""], ["", "", "0.25 2"]]
