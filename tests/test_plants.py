"""The simulated arm against docs/plant.md: layout, time alignment, valves, and the measured behaviour."""

from __future__ import annotations

import math

import numpy as np
import pytest

from koopmpc import Dataset, KoopmpcError
from koopmpc.plants import ArmParameters, HelicalArm, SimulationError, arm_mjcf, marker_layout
from koopmpc.plants.mjcf import tendon_rest_lengths_m

pytestmark = pytest.mark.sim
mujoco = pytest.importorskip("mujoco")

REST, FULL = 0.3, 0.85


def hold(u, seconds):
    return np.tile(np.asarray(u, float), (round(seconds * 30), 1))


def one_muscle(j, level=FULL, rest=REST):
    u = np.full(3, rest)
    u[j] = level
    return u


@pytest.fixture(scope="module")
def clean_arm():
    return HelicalArm(seed=0, marker_noise_mm=0.0, params=ArmParameters.clean())


@pytest.fixture(scope="module")
def real_arm():
    return HelicalArm(seed=0, marker_noise_mm=0.0)


# ---------------------------------------------------------------------------- parameters, MJCF
def test_parameters_constructors_and_validation():
    p = ArmParameters()
    assert (p.valve_play, p.supply_std_kpa, p.creep) == (0.04, 3.0, 0.15)
    c = ArmParameters.clean()
    assert (c.valve_play, c.supply_std_kpa, c.creep) == (0.0, 0.0, 0.0)
    mm = ArmParameters.mismatched()
    assert mm.tip_mass_kg == 0.05 and mm.muscle_gain_factor == 0.85
    assert math.isclose(p.bending_hinge_stiffness, 7.8) and math.isclose(p.twisting_hinge_stiffness, 0.45)
    with pytest.raises(KoopmpcError, match="segment_mass_kg"):
        ArmParameters(segment_mass_kg=-1.0)
    with pytest.raises(KoopmpcError, match="muscle_dphi_deg"):
        ArmParameters(muscle_dphi_deg=(1.0, 2.0))
    with pytest.raises(ValueError, match="duty_min"):
        ArmParameters(duty_min=0.9)


def test_mjcf_masses_and_rest_lengths():
    model = mujoco.MjModel.from_xml_string(arm_mjcf(ArmParameters()))
    assert model.nv == 45 and model.nu == 3 and model.na == 3
    assert model.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER
    assert math.isclose(model.body_mass.sum(), 15 * 0.0008 + 0.040, rel_tol=1e-9)
    heavy = mujoco.MjModel.from_xml_string(arm_mjcf(ArmParameters.mismatched(tip_mass_kg=0.05)))
    assert math.isclose(heavy.body_mass.sum(), 15 * 0.0008 + 0.050, rel_tol=1e-9)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    # the analytic polyline length is what MuJoCo measures in the straight arm
    np.testing.assert_allclose(data.ten_length, tendon_rest_lengths_m(ArmParameters()), rtol=1e-12)


# ---------------------------------------------------------------------------- layout and shapes
def test_shapes_and_marker_order(clean_arm):
    p = ArmParameters()
    y = clean_arm.reset()
    assert y.shape == (45,) and clean_arm.n_outputs == 45 and clean_arm.n_inputs == 3
    assert clean_arm.dt == pytest.approx(1 / 30)
    layout = clean_arm.marker_layout
    assert layout == marker_layout() and len(layout) == 15
    assert layout[:5] == tuple((0, level) for level in range(5)) and layout[5] == (1, 0)
    markers = y.reshape(15, 3)
    for k, (j, level) in enumerate(layout):
        s = (level + 1) * 100.0  # mm
        phi = math.radians(p.muscle_phi0_deg[j] + p.muscle_dphi_deg[j] * s / 500.0)
        want = [22.5 * math.cos(phi), 22.5 * math.sin(phi), -s]
        # at rest the arm hangs straight to within ~3 mm (pretension of the helical tendons);
        # markers of different muscles or levels are >= 19 mm apart
        np.testing.assert_allclose(markers[k], want, atol=4.0)
    assert clean_arm.step([0.5, 0.5, 0.5]).shape == (45,)
    assert clean_arm.output_names[:4] == ("m0_l0_x", "m0_l0_y", "m0_l0_z", "m0_l1_x")


def test_rest_is_an_equilibrium(clean_arm):
    y0 = clean_arm.reset()
    data = clean_arm.run(hold([REST] * 3, 2.0))
    assert np.abs(data.y - y0).max() < 1e-3
    assert np.abs(clean_arm.pressures_kpa).max() < 1.0  # 0.3 gives ~0 kPa


# ---------------------------------------------------------------------------- determinism, noise
def test_determinism_per_seed():
    U = np.random.default_rng(5).uniform(0.3, 0.85, (60, 3))
    a = HelicalArm(seed=3).run(U)
    b = HelicalArm(seed=3).run(U)
    c = HelicalArm(seed=4).run(U)
    np.testing.assert_array_equal(a.y, b.y)
    assert not np.array_equal(a.y, c.y)


def test_noise_free_markers_are_the_true_markers():
    arm = HelicalArm(seed=1, marker_noise_mm=0.0)
    y = arm.reset()
    np.testing.assert_array_equal(y, arm.markers_mm)
    y = arm.step([0.7, 0.4, 0.3])
    np.testing.assert_array_equal(y, arm.markers_mm)


def test_marker_noise_level_and_independent_streams():
    U = hold([0.6, 0.3, 0.5], 3.0)
    quiet = HelicalArm(seed=2, marker_noise_mm=0.0).run(U)
    noisy = HelicalArm(seed=2, marker_noise_mm=0.5).run(U)
    # noise does not change the physics (separate random streams), only the measurement
    err = noisy.y - quiet.y
    assert err.std() == pytest.approx(0.5, rel=0.05)
    assert abs(err.mean()) < 0.02


def test_dropout_rate():
    arm = HelicalArm(seed=0, marker_noise_mm=0.0, dropout=0.2)
    data = arm.run(hold([0.5] * 3, 10.0))
    lost = np.isnan(data.y).reshape(-1, 15, 3)
    # a lost marker loses all three coordinates
    assert np.all(lost.all(axis=2) == lost.any(axis=2))
    assert lost[:, :, 0].mean() == pytest.approx(0.2, abs=0.02)
    assert data.missing_fraction == pytest.approx(0.2, abs=0.02)


# ---------------------------------------------------------------------------- time alignment
def test_run_time_alignment_matches_step_loop():
    U = np.random.default_rng(0).uniform(0.3, 0.85, (40, 3))
    loop_arm = HelicalArm(seed=7)
    ys = [loop_arm.reset()]
    for u in U:
        ys.append(loop_arm.step(u))
    data = HelicalArm(seed=7).run(U)  # never reset: reset first
    assert isinstance(data, Dataset) and data.y.shape == (40, 45) and data.u.shape == (40, 3)
    # y[t] is measured before U[t] is applied: y[0] at reset, y[t] after t steps
    np.testing.assert_array_equal(data.y, np.array(ys[:-1]))
    np.testing.assert_array_equal(data.u, U)


def test_successive_runs_join_seamlessly():
    U = np.random.default_rng(1).uniform(0.3, 0.85, (50, 3))
    whole = HelicalArm(seed=2).run(U)
    arm = HelicalArm(seed=2)
    first, second = arm.run(U[:20]), arm.run(U[20:])
    np.testing.assert_array_equal(np.vstack([first.y, second.y]), whole.y)
    assert arm.time_s == pytest.approx(50 / 30)


# ---------------------------------------------------------------------------- valves and commands
def test_pressures_of_the_clean_arm(clean_arm):
    clean_arm.reset()
    clean_arm.run(hold(one_muscle(0), 1.5))
    p = clean_arm.pressures_kpa
    assert p[0] == pytest.approx(200.0, abs=2.0)
    assert abs(p[1]) < 1.0 and abs(p[2]) < 1.0


def test_pressure_follows_the_exact_first_order_solution(clean_arm):
    clean_arm.reset()
    _, states = clean_arm.run_with_states(hold(one_muscle(1), 0.5))
    p = states["pressures_kpa"][:, 1]
    a, b = 12.98 * 0.85**1.262, 17.8 * 0.15**1.262
    p_inf, tau = (a * 240 - b * 60) / (a + b), 1 / (a + b)
    t = np.arange(p.size) / 30
    want = p_inf + (p[0] - p_inf) * np.exp(-t / tau)
    np.testing.assert_allclose(p, want, atol=1e-9)
    assert 0.07 < tau < 0.085


def test_commands_are_clipped_by_the_valves():
    params = ArmParameters.clean()
    inside = HelicalArm(seed=0, marker_noise_mm=0.0, params=params).run(hold([0.85, 0.3, 0.6], 1.0))
    outside = HelicalArm(seed=0, marker_noise_mm=0.0, params=params).run(hold([1.2, -0.5, 0.6], 1.0))
    np.testing.assert_array_equal(inside.y, outside.y)
    six = HelicalArm(seed=0, marker_noise_mm=0.0, params=params).run(hold([0.85, 0.3, 0.6, 0.15, 0.7, 0.4], 1.0))
    np.testing.assert_array_equal(inside.y, six.y)
    assert six.u.shape[1] == 6


@pytest.mark.parametrize(
    "bad",
    [[0.5, np.nan, 0.5], [0.5, 0.5], [0.5] * 4, [[0.5, 0.5, 0.5]], [np.inf, 0.3, 0.3], "abc"],
)
def test_bad_commands_raise(clean_arm, bad):
    with pytest.raises(ValueError, match="u"):
        clean_arm.step(bad)


@pytest.mark.parametrize("bad", [np.zeros((5, 4)), np.zeros(5), np.zeros((0, 3)), np.full((3, 3), np.nan)])
def test_bad_runs_raise(clean_arm, bad):
    with pytest.raises(KoopmpcError, match="U"):
        clean_arm.run(bad)


def test_bad_constructor_arguments():
    with pytest.raises(KoopmpcError, match="marker_noise_mm"):
        HelicalArm(marker_noise_mm=-1)
    with pytest.raises(KoopmpcError, match="dropout"):
        HelicalArm(dropout=1.0)
    with pytest.raises(KoopmpcError, match="params"):
        HelicalArm(params={"tip_mass_kg": 0.04})


def test_instability_raises():
    arm = HelicalArm(seed=0)
    arm.reset()
    arm.data.qvel[:] = 1e12  # MuJoCo flags this and would silently reset the state
    with pytest.raises(SimulationError, match="BADQ"):
        arm.step([0.5, 0.5, 0.5])


# ------------------------------------------------------------------------- behaviour (docs/plant.md)
def _step(arm, j, after_s=5.0):
    from koopmpc.datasets import step_response

    return step_response(arm, j, after_s=after_s)


@pytest.mark.parametrize("j", [0, 2])
def test_step_overshoots_rings_and_settles(clean_arm, j):
    resp = _step(clean_arm, j)
    assert 0.30 <= resp.overshoot <= 0.70  # docs/plant.md: ~47%
    assert 1.5 <= resp.ringing_hz <= 2.5  # ~2.0 Hz
    assert resp.settling_time_s(0.02) <= 5.0  # ~3 s
    assert 180 <= np.linalg.norm(resp.final_displacement_mm) <= 260  # ~210 mm sideways + rise


def test_step_with_imperfections_still_overshoots(real_arm):
    resp = _step(real_arm, 1)
    assert resp.overshoot >= 0.30 and 1.5 <= resp.ringing_hz <= 2.5


def test_linearised_bending_frequency(clean_arm):
    clean_arm.reset()
    m, d = clean_arm.model, clean_arm.data
    n = 2 * m.nv + m.na
    A = np.zeros((n, n))
    mujoco.mjd_transitionFD(m, d, 1e-6, True, A, None, None, None)
    s = np.log(np.linalg.eigvals(A).astype(complex)) / m.opt.timestep
    osc = s[s.imag > 1e-6]
    slowest = osc[np.argmin(np.abs(osc))]
    assert abs(slowest) / (2 * np.pi) == pytest.approx(1.93, rel=0.05)
    assert -slowest.real / abs(slowest) == pytest.approx(0.09, abs=0.03)


def test_single_muscle_poses_are_distinct_and_twist(clean_arm):
    from koopmpc.datasets import single_muscle_poses

    poses = single_muscle_poses(clean_arm, settle_s=5.0)
    rest = poses["rest"].tip_position_mm
    tips = [poses[f"muscle {j}"].tip_position_mm for j in range(3)]
    for a in range(3):
        lateral = np.linalg.norm(tips[a][:2] - rest[:2])
        assert 170 <= lateral <= 250  # ~210 mm
        assert 40 <= tips[a][2] - rest[2] <= 95  # rises ~60-75 mm
        for b in range(a + 1, 3):
            assert np.linalg.norm(tips[a] - tips[b]) >= 100
    twists = [poses[f"muscle {j}"].tip_twist_deg for j in range(3)]
    assert twists[0] < 0 < twists[1] and twists[2] < twists[0]  # -4.7, +7.6, -12.6 deg
    # nonlinear superposition: ~78 mm together against ~197 mm predicted by the sum
    together = poses["all muscles"].tip_position_mm - rest
    predicted = sum(t - rest for t in tips)
    assert np.linalg.norm(together - predicted) / np.linalg.norm(predicted) > 0.30


def test_valve_play_gives_hysteresis(real_arm, clean_arm):
    from koopmpc.datasets import settled_pose

    gaps = {}
    for name, arm in (("real", real_arm), ("clean", clean_arm)):
        below = settled_pose(arm, one_muscle(0, 0.575), settle_s=5.0).tip_position_mm
        arm.reset()
        arm.run(hold(one_muscle(0), 2.0))
        above = settled_pose(arm, one_muscle(0, 0.575), settle_s=5.0, reset=False).tip_position_mm
        gaps[name] = np.linalg.norm(below - above)
    assert gaps["real"] > 10.0  # docs/plant.md: ~31 mm
    assert gaps["clean"] < 1.0


def test_state_access(real_arm):
    real_arm.reset()
    real_arm.run(hold([0.7, 0.3, 0.3], 1.0))
    st = real_arm.state()
    assert st["qpos"].shape == (45,) and st["pressures_kpa"].shape == (3,)
    assert st["valve_duty"][0] == pytest.approx(0.66)  # play of 0.04 below the command
    assert st["valve_duty"][3] == pytest.approx(0.34)
    assert 200 < st["supply_kpa"] < 280
    np.testing.assert_array_equal(real_arm.joint_angles, st["qpos"])
    assert real_arm.tip_position_mm.shape == (3,)


# ---------------------------------------------------------------------------- figures
def test_snapshot_and_behaviour_figures(tmp_path, clean_arm):
    pytest.importorskip("matplotlib")
    from koopmpc.plants.render import plot_arm_snapshots

    y0 = clean_arm.reset()
    y1 = clean_arm.run(hold(one_muscle(2), 2.0)).y[-1]
    y1[:6] = np.nan  # lost markers are left out
    out = plot_arm_snapshots({"rest": y0, "muscle 2": y1}, tmp_path / "snap.png", title="test")
    assert out.is_file() and out.stat().st_size > 5000
    with pytest.raises(KoopmpcError, match="y"):
        plot_arm_snapshots({"bad": np.zeros(44)}, tmp_path / "bad.png")


@pytest.mark.slow
def test_plant_behaviour_figure(tmp_path):
    pytest.importorskip("matplotlib")
    from koopmpc.plotting.plant import plot_plant_behaviour

    out = plot_plant_behaviour(tmp_path / "plant.png", after_s=3.0)
    assert out.is_file() and out.stat().st_size > 10000


def test_mujoco_render_headless(tmp_path):
    """Optional MuJoCo image; needs EGL, so it runs in a subprocess with MUJOCO_GL=egl."""
    import os
    import subprocess
    import sys

    pytest.importorskip("matplotlib")
    out = tmp_path / "mj.png"
    code = (
        "import numpy as np\n"
        "from koopmpc.plants import HelicalArm\n"
        "from koopmpc.plants.render import render_mujoco\n"
        "arm = HelicalArm(marker_noise_mm=0.0)\n"
        "arm.reset()\n"
        f"render_mujoco(arm, {str(out)!r}, width=160, height=120)\n"
    )
    import koopmpc

    root = str(os.path.dirname(os.path.dirname(koopmpc.__file__)))
    path = os.pathsep.join(filter(None, [root, os.environ.get("PYTHONPATH")]))
    env = {**os.environ, "MUJOCO_GL": "egl", "PYTHONPATH": path}
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    if proc.returncode != 0:
        if "OpenGL" in proc.stderr or "EGL" in proc.stderr or "egl" in proc.stderr:
            pytest.skip(f"no headless OpenGL here: {proc.stderr.strip().splitlines()[-1]}")
        raise AssertionError(proc.stderr)
    assert out.is_file() and out.stat().st_size > 1000
