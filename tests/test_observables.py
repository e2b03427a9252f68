import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from koopmpc import Chain, Dataset, Delays, Identity, KoopmpcError, Monomials, Polynomial
from koopmpc.observables import Projected, observable_from_config


def test_monomials_equal_stacked_powers():
    y = np.arange(1.0, 7.0).reshape(3, 2)
    z = Monomials(3).lift_episode(y, np.zeros((3, 1)))
    np.testing.assert_allclose(z, np.hstack([y, y**2, y**3]))


def test_delays_layout_matches_contract():
    y = np.arange(10.0).reshape(5, 2)
    u = 100 + np.arange(5.0)[:, None]
    z = Delays(2, input_delays=1).lift_episode(y, u)
    # z_t = [y_t; y_{t-1}; y_{t-2}; u_{t-1}] for t = 2..4
    np.testing.assert_array_equal(z[0], [4, 5, 2, 3, 0, 1, 101])
    np.testing.assert_array_equal(z[-1], [8, 9, 6, 7, 4, 5, 103])


def test_lift_uses_history_oldest_first():
    y = np.arange(10.0).reshape(5, 2)
    u = 100 + np.arange(5.0)[:, None]
    obs = Delays(2, input_delays=2)
    z = obs.lift(y, u[:4])  # inputs before y[4]: u_0..u_3
    np.testing.assert_array_equal(z, [8, 9, 6, 7, 4, 5, 103, 102])
    full = obs.lift_episode(y, u)
    np.testing.assert_array_equal(z, full[-1])


def test_lift_errors_name_the_argument():
    obs = Delays(3, input_delays=1)
    with pytest.raises(KoopmpcError, match="y_history must have at least 4 rows"):
        obs.lift(np.zeros((2, 2)), np.zeros((1, 1)))
    with pytest.raises(KoopmpcError, match="u_history"):
        obs.lift(np.zeros((4, 2)))


@pytest.mark.parametrize("bad", [-1, 1.5, "2", None])
def test_delays_reject_bad_counts(bad):
    with pytest.raises(KoopmpcError, match="n_delays"):
        Delays(bad)


@pytest.mark.parametrize("bad", [0, -2, 2.0])
def test_monomials_reject_bad_order(bad):
    with pytest.raises(KoopmpcError, match="order"):
        Monomials(bad)


def test_polynomial_contains_all_cross_terms():
    y = np.array([[2.0, 3.0]])
    z = Polynomial(2).lift_episode(y, np.zeros((1, 1)))[0]
    assert Polynomial(2).n_features(2, 1) == 5
    np.testing.assert_allclose(sorted(z), sorted([2, 3, 4, 6, 9]))
    np.testing.assert_allclose(z[:2], [2, 3])  # linear terms first: C selects y
    assert Polynomial(3).n_features(4, 1) == 34  # binom(7, 3) - 1


def test_chain_composes_and_keeps_output_selection():
    obs = Chain(Delays(1, input_delays=1), Polynomial(2))
    y = np.arange(6.0).reshape(3, 2)
    u = np.arange(3.0)[:, None]
    z = obs.lift_episode(y, u)
    inner = Delays(1, input_delays=1).lift_episode(y, u)
    np.testing.assert_allclose(z, Polynomial(2).lift_episode(inner, u[1:]))
    assert obs.n_features(2, 1) == Polynomial(2).n_features(5, 1)
    np.testing.assert_array_equal(obs.output_indices(2, 1), [0, 1])
    assert obs.history_length == 2 and obs.input_history_length == 1


def test_chain_of_delays_needs_summed_history():
    obs = Chain(Delays(1, input_delays=1), Delays(2))
    assert obs.history_length == 4
    assert obs.input_history_length == 3
    y = np.arange(12.0).reshape(6, 2)
    u = np.arange(6.0)[:, None]
    np.testing.assert_allclose(obs.lift(y, u[:5]), obs.lift_episode(y, u)[-1])


def test_pairs_never_straddle_episodes():
    a = Dataset(np.zeros((6, 1)), np.zeros((6, 1)), 1.0)
    b = Dataset(np.ones((6, 1)), np.ones((6, 1)), 1.0)
    Z, Zn, U = Delays(2).lift_dataset(Dataset.concat([a, b]))
    assert Z.shape == (2 * 3, 3)  # 6 samples - 2 window - 1 pair per episode
    # within an episode all entries equal the episode's constant
    mixed = (Z.min(axis=1) != Z.max(axis=1)) | (Zn.min(axis=1) != Zn.max(axis=1)) | (Z[:, 0] != Zn[:, 0])
    assert not mixed.any()


def test_nan_drops_every_pair_it_touches():
    y = np.arange(20.0).reshape(10, 2)
    y[5, 1] = np.nan
    d = Dataset(y, np.zeros((10, 1)), 1.0)
    chunks = list(Delays(1).snapshot_chunks(d))
    # windows containing sample 5: z_5, z_6; pairs touching them: (4,5), (5,6), (6,7)
    assert sum(c.n_dropped for c in chunks) == 3
    assert sum(c.Z.shape[0] for c in chunks) == 8 - 3


def test_chunking_does_not_change_pairs():
    rng = np.random.default_rng(0)
    d = Dataset(rng.normal(size=(50, 3)), rng.normal(size=(50, 2)), 0.1)
    obs = Delays(3, input_delays=2)
    whole = list(obs.snapshot_chunks(d, chunk_rows=1000))
    small = list(obs.snapshot_chunks(d, chunk_rows=7))
    np.testing.assert_array_equal(np.vstack([c.Z for c in whole]), np.vstack([c.Z for c in small]))
    np.testing.assert_array_equal(np.vstack([c.Z_next for c in whole]), np.vstack([c.Z_next for c in small]))


@pytest.mark.parametrize(
    "obs",
    [Identity(), Delays(3), Delays(2, input_delays=3), Monomials(4), Polynomial(2),
     Chain(Delays(1, input_delays=1), Polynomial(2)),
     Projected(Delays(1), np.arange(12.0).reshape(3, 4))],
)
def test_config_round_trip(obs):
    back = observable_from_config(obs.to_config())
    y = np.random.default_rng(1).normal(size=(6, 2))
    u = np.random.default_rng(2).normal(size=(6, 1))
    np.testing.assert_allclose(back.lift_episode(y, u), obs.lift_episode(y, u))


@settings(max_examples=40, deadline=None)
@given(d=st.integers(0, 5), du=st.integers(0, 4), p=st.integers(1, 4), m=st.integers(1, 3))
def test_delay_shapes_and_shift_structure(d, du, p, m):
    obs = Delays(d, input_delays=du)
    rng = np.random.default_rng(d * 100 + du * 10 + p + m)
    T = obs.offset + 6
    y, u = rng.normal(size=(T, p)), rng.normal(size=(T, m))
    z = obs.lift_episode(y, u)
    assert z.shape == (T - obs.offset, obs.n_features(p, m))
    s = obs.shift_structure(p, m)
    phi = np.hstack([z[:-1], u[obs.offset : -1]])
    known = s >= 0
    np.testing.assert_array_equal(z[1:, known], phi[:, s[known]])
    assert known.sum() == obs.n_features(p, m) - p
