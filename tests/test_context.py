"""The studies' shared context and the arm's side load: hand-computed expectations."""

from __future__ import annotations

import pickle
from types import SimpleNamespace

import numpy as np
import pytest

from koopmpc.experiments.context import ARM_SEED_OFFSET, StudyContext, StudySection
from koopmpc.plants import ArmSpec, Push, side_load


def test_sections_merge_into_the_summary_and_report(tmp_path):
    ctx = StudyContext(config=SimpleNamespace(seed=4), out=tmp_path)
    ctx.add(StudySection("## A\n", poses={"static": {"open_loop_lqr": {"full": 5.0}}}, bounds_violations=2))
    ctx.add(StudySection("## B\n", summary={"tracking": {"rms": 1.0}},
                         poses={"static": {"closed_loop_mpc": {"full": 0.5}}, "transient": {"x": 1}},
                         bounds_violations=1))
    ctx.add(StudySection("## C\n", summary={"selection": 3}))
    assert ctx.summary == {
        "poses": {"static": {"open_loop_lqr": {"full": 5.0}, "closed_loop_mpc": {"full": 0.5}},
                  "transient": {"x": 1}},
        "bounds_violations": 3, "tracking": {"rms": 1.0}, "selection": 3}
    assert ctx.report == ["## A\n", "## B\n", "## C\n"]
    assert ctx.arm_seed == 4 + ARM_SEED_OFFSET


def test_figures_are_registered_relative_to_the_output_folder(tmp_path):
    ctx = StudyContext(config=SimpleNamespace(seed=0), out=tmp_path)
    assert ctx.figure("eig", tmp_path / "eigenvalues.png") == "eigenvalues.png"
    assert ctx.figures == {"eig": "eigenvalues.png"}
    with pytest.raises(ValueError):
        ctx.figure("elsewhere", tmp_path.parent / "x.png")


def test_side_load_is_horizontal_and_at_right_angles_to_the_tip_displacement():
    rest = np.zeros(45)
    target = rest.copy()
    target[-3:] = [30.0, 40.0, 12.0]  # the tip moves 50 mm sideways (and up)
    force = side_load(rest, target, 0.2)
    np.testing.assert_allclose(force, [-0.2 * 0.8, 0.2 * 0.6, 0.0], atol=1e-15)
    assert side_load(rest, rest, 0.1) == (0.1, 0.0, 0.0)  # no sideways motion: along +x


def test_arm_spec_with_a_push_pickles_and_keeps_the_plant_defaults():
    spec = ArmSpec(seed=5, dropout=0.0, push=Push((0.0, 0.1, 0.0), 2.0))
    assert pickle.loads(pickle.dumps(spec)) == spec and spec.label == "nominal+push"
    assert spec.parameters() == ArmSpec().parameters()  # a push changes no parameter
    assert ArmSpec.mismatched(overrides=(("creep", 0.0),)).parameters().creep == 0.0
    assert repr(ArmSpec(seed=101, dropout=0.0)) == "ArmSpec(seed=101, dropout=0.0)"
    assert eval(repr(spec), {"ArmSpec": ArmSpec, "Push": Push, "inf": np.inf}) == spec  # the constructor call


@pytest.mark.sim
def test_rest_markers_are_the_true_markers_of_the_reset_arm():
    from koopmpc.plants import HelicalArm

    arm = HelicalArm(seed=3, marker_noise_mm=0.0)
    arm.reset()
    rest = ArmSpec(seed=3, marker_noise_mm=0.5, dropout=0.5).rest_markers_mm()  # true markers: no noise, none lost
    np.testing.assert_array_equal(rest, arm.markers_mm)
    assert rest.shape == (45,) and np.all(np.isfinite(rest))
    pushed = ArmSpec(seed=3, push=Push((0.3, 0.0, 0.0), 0.0)).rest_markers_mm()  # a reset clears the push
    np.testing.assert_array_equal(pushed, rest)


def test_history_length_is_the_rows_the_lifting_needs():
    from koopmpc.errors import KoopmpcError
    from koopmpc.experiments.lqr_poses import history_length
    from koopmpc.model import KoopmanModel
    from koopmpc.observables import Delays

    A, B, C = 0.5 * np.eye(4), np.ones((4, 1)), np.eye(1, 4)
    assert history_length(KoopmanModel(A, B, C, 0.1, observables=Delays(3))) == 4  # 3 delays + the current row
    with pytest.raises(KoopmpcError, match="observables"):
        history_length(KoopmanModel(A, B, C, 0.1))
