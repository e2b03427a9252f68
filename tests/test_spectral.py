"""Koopman spectrum and mode reduction against known truth (exact linear systems)."""

import warnings

import numpy as np
import pytest
from conftest import simulate_lti, stable_matrix
from hypothesis import given, settings
from hypothesis import strategies as st

from koopmpc import Dataset, Delays, Identity, KoopmanModel, KoopmpcError, NumericalWarning, fit_hdmd
from koopmpc.metrics import reconstruct
from koopmpc.observables import Projected
from koopmpc.spectral import Spectrum, reduce, spectrum

DT = 0.1


def real_block_matrix(eigenvalues, rng, cond_target=5.0):
    """A real matrix with the given eigenvalues (complex ones given once, Im > 0), non-normal."""
    blocks = []
    for lam in eigenvalues:
        lam = complex(lam)
        if lam.imag:
            blocks.append(np.array([[lam.real, lam.imag], [-lam.imag, lam.real]]))
        else:
            blocks.append(np.array([[lam.real]]))
    n = sum(b.shape[0] for b in blocks)
    D = np.zeros((n, n))
    i = 0
    for b in blocks:
        k = b.shape[0]
        D[i : i + k, i : i + k] = b
        i += k
    # a well-conditioned, non-orthogonal similarity
    U, _, Vt = np.linalg.svd(rng.normal(size=(n, n)))
    S = U @ np.diag(np.geomspace(1.0, cond_target, n)) @ Vt
    return S @ D @ np.linalg.inv(S)


def expand(eigenvalues):
    """Chosen eigenvalues with conjugates, as a sorted complex array."""
    out = []
    for lam in eigenvalues:
        lam = complex(lam)
        out += [lam, lam.conjugate()] if lam.imag else [lam]
    return np.sort_complex(np.array(out))


CHOSEN = [0.95 + 0.2j, 0.7 + 0.5j, -0.3 + 0.6j, 0.9, -0.5, 0.3]  # n = 9


@pytest.fixture(scope="module")
def exact_system():
    """An exactly identified LTI system (Identity observables) with chosen eigenvalues."""
    rng = np.random.default_rng(11)
    A = real_block_matrix(CHOSEN, rng)
    n, m = A.shape[0], 2
    B = rng.normal(size=(n, m))
    u = rng.normal(size=(600, m))
    x = simulate_lti(A, B, u, rng.normal(size=n))
    data = Dataset(x, u, DT)
    model = fit_hdmd(data, Identity())
    return A, B, data, model


# ---------------------------------------------------------------------- spectrum
def test_chosen_eigenvalues_are_recovered(exact_system):
    _, _, data, model = exact_system
    spec = spectrum(model, data)
    assert isinstance(spec, Spectrum)
    np.testing.assert_allclose(np.sort_complex(spec.eigenvalues), expand(CHOSEN), atol=1e-8)
    # sorted by decreasing magnitude, pairs adjacent with Im > 0 first and exact conjugates
    assert np.all(np.diff(spec.magnitudes) <= 1e-12)
    for i, j in enumerate(spec.partners):
        assert spec.eigenvalues[j] == spec.eigenvalues[i].conjugate()
        np.testing.assert_array_equal(spec.V[:, j], spec.V[:, i].conj())
        if j == i + 1:
            assert spec.eigenvalues[i].imag > 0


def test_modes_left_modes_and_eigen_equations(exact_system):
    _, _, data, model = exact_system
    spec = spectrum(model, data)
    V, W, lam = spec.V, spec.W, spec.eigenvalues
    n = lam.size
    np.testing.assert_allclose(W.conj().T @ V, np.eye(n), atol=1e-10)
    np.testing.assert_allclose(np.linalg.norm(V, axis=0), 1.0, atol=1e-14)
    np.testing.assert_allclose(model.A @ V, V * lam, atol=1e-10)
    np.testing.assert_allclose(W.conj().T @ model.A, lam[:, None] * W.conj().T, atol=1e-10)
    # complex modes rotated so that Re v is orthogonal to Im v
    for i in np.flatnonzero(spec.partners > np.arange(n)):
        assert abs(V[:, i].real @ V[:, i].imag) < 1e-12
        assert np.linalg.norm(V[:, i].real) >= np.linalg.norm(V[:, i].imag)
    assert spec.condition_number < 1e3 and spec.biorthogonality_error < 1e-10
    assert spec.modes is spec.V and spec.left_modes is spec.W


def test_eigenfunctions_evolve_linearly_on_data(exact_system):
    """phi(z+) = lambda phi(z) + w^H B u on every snapshot pair (paper's eigenfunction triplet)."""
    _, _, data, model = exact_system
    spec = spectrum(model)
    Z, Zn, U = model.observables.lift_dataset(data)
    phi, phi_next = spec.eigenfunctions(Z), spec.eigenfunctions(Zn)
    forcing = U @ (spec.W.conj().T @ model.B).T
    scale = np.abs(phi).max()
    np.testing.assert_allclose(phi_next, phi * spec.eigenvalues + forcing, atol=1e-9 * scale)
    # a Dataset is lifted for us; a single state works too
    np.testing.assert_allclose(spec.eigenfunctions(data), spec.eigenfunctions(model.observables.lifted_states(data)))
    np.testing.assert_allclose(spec.eigenfunctions(Z[0]), phi[0])
    # conjugate partners have conjugate eigenfunctions on real states
    np.testing.assert_allclose(phi[:, spec.partners], phi.conj(), atol=1e-12 * scale)


def test_power_is_mean_abs_eigenfunction_over_all_lifted_states():
    rng = np.random.default_rng(5)
    episodes = [Dataset(rng.normal(size=(T, 3)), rng.normal(size=(T, 1)), DT) for T in (60, 85, 40)]
    y = episodes[1].y.copy()
    y[30, 1] = np.nan  # a lost reading: lifted states touching it are dropped
    episodes[1] = Dataset(y, episodes[1].u, DT)
    data = Dataset.concat(episodes)
    obs = Delays(2)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NumericalWarning)
        model = fit_hdmd(data, obs)
        spec = spectrum(model, data)
        small_chunks = spectrum(model, data, chunk_rows=7)
    Z = obs.lifted_states(data)
    assert spec.n_power_samples == Z.shape[0] == (60 - 2) + (85 - 2 - 3) + (40 - 2)
    np.testing.assert_allclose(spec.power, np.abs(spec.eigenfunctions(Z)).mean(axis=0), rtol=1e-12)
    np.testing.assert_allclose(small_chunks.power, spec.power, rtol=1e-12)
    # independent reference: numpy's eigenvectors scaled to unit norm, phi = V^{-1} z
    lam_ref, V_ref = np.linalg.eig(model.A)
    power_ref = np.abs(Z @ np.linalg.inv(V_ref / np.linalg.norm(V_ref, axis=0)).T).mean(axis=0)
    match = [int(np.argmin(np.abs(lam_ref - lam))) for lam in spec.eigenvalues]
    np.testing.assert_allclose(spec.power, power_ref[match], rtol=1e-8)
    np.testing.assert_allclose(spec.power[spec.partners], spec.power)
    # lifted states given directly, and power on other data
    np.testing.assert_allclose(spectrum(model, Z).power, spec.power, rtol=1e-12)
    np.testing.assert_allclose(spec.mode_power(episodes[0]), np.abs(spec.eigenfunctions(episodes[0])).mean(axis=0))


def test_power_without_data_raises_clearly(exact_system):
    _, _, _, model = exact_system
    spec = spectrum(model)
    assert not spec.has_power and spec.n_power_samples == 0
    with pytest.raises(KoopmpcError, match="no mode power"):
        _ = spec.power
    with pytest.raises(ValueError, match="by='power' needs"):
        reduce(model, 3)
    with pytest.raises(ValueError, match="by='power' needs"):
        reduce(model, 3, spectrum=spec)
    assert spec.with_power(np.ones((4, model.n_lift))).has_power


def test_continuous_time_quantities():
    zeta, f_hz = 0.1, 2.0
    w = 2 * np.pi * f_hz
    s = -zeta * w + 1j * w * np.sqrt(1 - zeta**2)
    lam = np.exp(s * DT)
    A = np.zeros((5, 5))
    A[:2, :2] = [[lam.real, lam.imag], [-lam.imag, lam.real]]
    A[2, 2], A[3, 3], A[4, 4] = 1.0, -0.5, 0.0
    spec = spectrum(KoopmanModel(A, np.ones((5, 1)), np.eye(5), DT))
    i = int(np.argmin(np.abs(spec.eigenvalues - lam)))
    assert spec.frequencies_hz[i] == pytest.approx(f_hz * np.sqrt(1 - zeta**2), rel=1e-12)
    assert spec.damping_ratios[i] == pytest.approx(zeta, rel=1e-12)
    assert spec.time_constants_s[i] == pytest.approx(1 / (zeta * w), rel=1e-12)
    np.testing.assert_allclose(spec.continuous_eigenvalues[i], s, rtol=1e-12)
    one, neg, zero = (int(np.argmin(np.abs(spec.eigenvalues - v))) for v in (1.0, -0.5, 0.0))
    assert spec.frequencies_hz[one] == 0 and spec.damping_ratios[one] == 0 and spec.time_constants_s[one] == np.inf
    assert spec.frequencies_hz[neg] == pytest.approx(1 / (2 * DT))  # Nyquist
    assert spec.time_constants_s[neg] == pytest.approx(DT / np.log(2))
    assert spec.damping_ratios[zero] == 1 and spec.time_constants_s[zero] == 0
    assert np.all(np.isfinite(spec.damping_ratios))
    assert spec.unstable.size == 0


def test_unstable_modes_are_reported():
    A = np.diag([1.05, 0.5, 1.0 + 1e-9])
    with pytest.warns(NumericalWarning, match="1 unstable mode"):
        spec = spectrum(KoopmanModel(A, np.ones((3, 1)), np.eye(3), DT))
    np.testing.assert_allclose(spec.eigenvalues[spec.unstable], [1.05])
    assert spec.time_constants_s[spec.unstable][0] < 0  # growth


def test_ranking_orders():
    rng = np.random.default_rng(2)
    A = real_block_matrix([0.5 + 0.4j, 0.97, 0.8 + 0.05j, 0.2, -0.6], rng)
    spec = spectrum(KoopmanModel(A, np.ones((7, 1)), np.eye(7), DT))
    by_mag = spec.eigenvalues[spec.ranking("magnitude")]
    assert np.all(np.diff(np.abs(by_mag)) <= 1e-12)
    by_freq = spec.ranking("frequency")
    assert np.all(np.diff(spec.frequencies_hz[by_freq]) >= -1e-12)
    # ties at zero frequency: the positive real modes come by decreasing magnitude; a negative
    # real eigenvalue oscillates at the Nyquist frequency and comes last
    np.testing.assert_allclose(spec.eigenvalues[by_freq[:2]], [0.97, 0.2], atol=1e-12)
    np.testing.assert_allclose(spec.eigenvalues[by_freq[-1]], -0.6, atol=1e-12)
    for order in (by_freq, spec.ranking("magnitude")):
        assert sorted(order) == list(range(7))


# ---------------------------------------------------------------------- reduce
@pytest.mark.parametrize("projection", ["oblique", "least_squares"])
@pytest.mark.parametrize("basis", ["modal", "schur"])
def test_keeping_every_mode_reproduces_the_full_model(exact_system, projection, basis):
    _, _, data, model = exact_system
    full_n = model.n_lift
    reduced = reduce(model, full_n, data, projection=projection, basis=basis)
    assert reduced.n_lift == full_n and reduced.fit_info["basis"] == basis
    rng = np.random.default_rng(0)
    z0 = model.lift(data.y[:1])
    U = rng.normal(size=(60, model.n_inputs))
    Y_full = model.simulate(z0, U)
    Y_red = reduced.simulate(reduced.lift(data.y[:1]), U)
    np.testing.assert_allclose(Y_red, Y_full, atol=1e-8 * np.abs(Y_full).max())
    assert reduced.fit_info["kept_power_fraction"] == pytest.approx(1.0)


@pytest.mark.parametrize("by", ["power", "magnitude", "frequency"])
@pytest.mark.parametrize("projection", ["oblique", "least_squares"])
def test_reduced_model_is_real_with_a_subset_of_eigenvalues(exact_system, by, projection):
    _, _, data, model = exact_system
    spec = spectrum(model, data)
    order = spec.ranking(by)
    r = 5 if spec.partners[order[4]] != order[5] else 6  # 6 when the 5th mode leads a pair
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        reduced = reduce(model, 5, data, by=by, projection=projection)
    for M in (reduced.A, reduced.B, reduced.C):
        assert M.dtype == np.float64
    assert reduced.A.shape == (r, r) and reduced.B.shape == (r, 2) and reduced.C.shape == (9, r)
    info = reduced.fit_info
    kept = np.array(info["kept_modes"])
    assert info["by"] == by and info["projection"] == projection
    assert info["n_modes"] == r and info["n_modes_requested"] == 5
    np.testing.assert_array_equal(kept, order[:r])
    reduced_eigs = np.sort_complex(np.linalg.eigvals(reduced.A))
    np.testing.assert_allclose(reduced_eigs, np.sort_complex(spec.eigenvalues[kept]), atol=1e-10)
    for lam in reduced_eigs:  # a subset of the full model's eigenvalues
        assert np.min(np.abs(spec.eigenvalues - lam)) < 1e-10
    stored = np.array([complex(re, im) for re, im in info["kept_eigenvalues"]])
    np.testing.assert_allclose(stored, spec.eigenvalues[kept])
    assert info["kept_power_fraction"] == pytest.approx(spec.power[kept].sum() / spec.power.sum())


@pytest.mark.parametrize("projection", ["oblique", "least_squares"])
def test_reduced_lift_is_the_projection_of_the_full_lift(exact_system, projection):
    _, _, data, model = exact_system
    reduced = reduce(model, 4, data, projection=projection)  # 0.95 +- 0.2j, 0.9, 0.3
    obs = reduced.observables
    assert isinstance(obs, Projected) and obs.base == model.observables
    P = obs.projection
    assert P.shape == (4, model.n_lift) and P.dtype == np.float64
    for t in (0, 17, 300):
        np.testing.assert_allclose(reduced.lift(data.y[t]), P @ model.lift(data.y[t]), atol=1e-12)
    Z = model.observables.lifted_states(data)
    np.testing.assert_allclose(reduced.observables.lifted_states(data), Z @ P.T, atol=1e-10)
    if projection == "oblique":
        # reduced coordinates are the kept eigenfunctions: phi for a real mode, (2 Re phi, -2 Im phi)
        spec = spectrum(model, data)
        phi = spec.eigenfunctions(Z)
        cols = []
        for i in reduced.fit_info["kept_modes"]:
            if spec.partners[i] == i:
                cols.append(phi[:, i].real)
            elif spec.partners[i] > i:
                cols += [2 * phi[:, i].real, -2 * phi[:, i].imag]
        np.testing.assert_allclose(Z @ P.T, np.column_stack(cols), atol=1e-9 * np.abs(phi).max())
        # and the oblique reduced model is exact on those coordinates
        Zr, Zr_next, U = reduced.observables.lift_dataset(data)
        np.testing.assert_allclose(Zr_next, Zr @ reduced.A.T + U @ reduced.B.T, atol=1e-9 * np.abs(Zr).max())


def test_conjugate_pairs_are_never_split(exact_system):
    _, _, data, model = exact_system
    spec = spectrum(model, data)
    order = spec.ranking("magnitude")
    assert spec.partners[order[0]] == order[1]  # 0.95 +- 0.2j leads
    with pytest.warns(UserWarning, match="split a complex-conjugate pair"):
        reduced = reduce(model, 1, by="magnitude")
    assert reduced.n_lift == 2
    assert reduced.fit_info["n_modes_requested"] == 1 and reduced.fit_info["n_modes"] == 2
    lam = spec.eigenvalues[order[0]]
    np.testing.assert_allclose(reduced.A, [[lam.real, lam.imag], [-lam.imag, lam.real]], atol=1e-12)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no pair split: no warning
        assert reduce(model, 2, by="magnitude").n_lift == 2


def test_schur_and_modal_bases_give_the_same_input_output_model(exact_system):
    _, _, data, model = exact_system
    rng = np.random.default_rng(3)
    U = rng.normal(size=(40, 2))
    for projection in ("oblique", "least_squares"):
        outs = []
        for basis in ("modal", "schur"):
            r = reduce(model, 4, data, projection=projection, basis=basis)
            assert r.fit_info["basis"] == basis
            outs.append(r.simulate(r.lift(data.y[100]), U))
        np.testing.assert_allclose(outs[1], outs[0], atol=1e-9 * np.abs(outs[0]).max())


def test_schur_fallback_for_defective_kept_modes():
    """A Jordan block has no eigenbasis: the auto basis falls back to the Schur form."""
    A = np.array([[0.9, 1.0, 0.0], [0.0, 0.9, 0.0], [0.0, 0.0, 0.3]])
    B = np.array([[1.0], [1.0], [0.0]])  # the dropped mode (0.3) is not excited
    model = KoopmanModel(A, B, np.eye(3), DT, observables=Identity())
    with pytest.warns(NumericalWarning, match="ill-conditioned"):
        spec = spectrum(model)
    assert spec.condition_number > 1e8
    with pytest.warns(NumericalWarning, match="Schur basis"):
        reduced = reduce(model, 2, by="magnitude", spectrum=spec)
    info = reduced.fit_info
    assert info["basis"] == "schur" and "condition number" in info["basis_check"]
    assert info["condition_number_basis"] == pytest.approx(1.0)
    np.testing.assert_allclose(np.linalg.eigvals(reduced.A), [0.9, 0.9], atol=1e-7)
    P = reduced.observables.projection
    np.testing.assert_allclose(P @ A, reduced.A @ P, atol=1e-12)  # exact invariant subspace
    z0 = np.array([1.0, -1.0, 0.0])  # in the kept invariant subspace
    U = np.random.default_rng(1).normal(size=(30, 1))
    Y_full = model.simulate(z0, U)
    np.testing.assert_allclose(reduced.simulate(reduced.lift(z0), U), Y_full, atol=1e-10 * np.abs(Y_full).max())
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        reduce(model, 2, by="magnitude", spectrum=spec, basis="modal")
    messages = " | ".join(str(w.message) for w in caught)
    assert "inaccurate" in messages and "projector onto the kept modes has norm" in messages


def test_defective_delay_model_reduces_to_its_true_order():
    """Input-delay observables make the HDMD matrix defective (nilpotent shift blocks, cond(V) = inf);
    the paper's power ranking still finds the four true modes and the oblique reduction is exact."""
    rng = np.random.default_rng(0)
    A = stable_matrix(rng, 4, 0.95)
    B, C = rng.normal(size=(4, 1)), rng.normal(size=(2, 4))
    u = rng.normal(size=(800, 1))
    y = simulate_lti(A, B, u, rng.normal(size=4)) @ C.T
    data = Dataset(y, u, DT)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NumericalWarning)  # rank deficient, ill-conditioned V
        model = fit_hdmd(data, Delays(4, input_delays=4))
        spec = spectrum(model, data)
        reduced = reduce(model, 4, data, spectrum=spec)
    assert spec.condition_number > 1e12
    np.testing.assert_allclose(
        np.sort_complex(np.linalg.eigvals(reduced.A)), np.sort_complex(np.linalg.eigvals(A)), atol=1e-8
    )
    _, y_full = reconstruct(model, data.head(200), start=10)
    _, y_red = reconstruct(reduced, data.head(200), start=10)
    np.testing.assert_allclose(y_red, y_full, atol=1e-8 * np.abs(y_full).max())
    np.testing.assert_allclose(y_red, y[10:200], atol=1e-8 * np.abs(y).max())


def test_reduced_model_saves_and_loads(exact_system, tmp_path):
    _, _, data, model = exact_system
    reduced = reduce(model, 4, data)
    loaded = KoopmanModel.load(reduced.save(tmp_path / "reduced.npz"))
    np.testing.assert_array_equal(loaded.A, reduced.A)
    np.testing.assert_allclose(loaded.lift(data.y[5]), reduced.lift(data.y[5]))
    assert loaded.fit_info == reduced.fit_info


def test_precomputed_spectrum_is_reused_and_checked(exact_system):
    _, _, data, model = exact_system
    spec = spectrum(model, data)
    a = reduce(model, 4, data)
    b = reduce(model, 4, spectrum=spec)
    np.testing.assert_allclose(b.A, a.A)
    other = KoopmanModel(model.A * 0.5, model.B, model.C, DT, observables=model.observables)
    with pytest.raises(KoopmpcError, match="does not belong"):
        reduce(other, 4, spectrum=spec)
    with pytest.raises(KoopmpcError, match="modes but"):
        reduce(KoopmanModel(np.eye(2) * 0.5, np.ones((2, 1)), np.eye(2), DT), 1, spectrum=spec)
    # a spectrum without power gets it from data
    c = reduce(model, 4, data, spectrum=spectrum(model))
    np.testing.assert_allclose(c.A, a.A)


@pytest.mark.parametrize(
    "kwargs, word",
    [
        ({"n_modes": 0}, "n_modes must be an integer >= 1"),
        ({"n_modes": -2}, "n_modes must be an integer >= 1"),
        ({"n_modes": 10}, "at most the lifted dimension n = 9"),
        ({"n_modes": 2.5}, "n_modes must be an integer"),
        ({"n_modes": 3, "by": "energy"}, "by must be"),
        ({"n_modes": 3, "projection": "galerkin"}, "projection must be"),
        ({"n_modes": 3, "basis": "qr"}, "basis must be"),
        ({"n_modes": 3, "spectrum": "not a spectrum"}, "spectrum must be"),
    ],
)
def test_bad_reduce_arguments_raise(exact_system, kwargs, word):
    _, _, data, model = exact_system
    with pytest.raises(ValueError, match=word):
        reduce(model, data=data, **kwargs)


def test_bad_spectrum_arguments_raise(exact_system):
    _, _, data, model = exact_system
    with pytest.raises(KoopmpcError, match="lift to"):
        spectrum(model, Dataset(np.zeros((20, 3)), np.zeros((20, 2)), DT))
    with pytest.raises(KoopmpcError, match="columns"):
        spectrum(model).eigenfunctions(np.zeros((3, 4)))
    with pytest.raises(KoopmpcError, match="unstable_tol"):
        spectrum(model, unstable_tol=-1)
    with pytest.raises(KoopmpcError, match="no observables"):
        spectrum(KoopmanModel(model.A, model.B, model.C, DT), data)
    with pytest.raises(KoopmpcError, match="model must be a KoopmanModel"):
        reduce(model.A, 2, by="magnitude")


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    n_real=st.integers(0, 4),
    n_pairs=st.integers(0, 3),
    frac=st.floats(0.01, 1.0),
)
def test_property_random_diagonalisable_models(seed, n_real, n_pairs, frac):
    if n_real + n_pairs == 0:
        n_real = 1
    rng = np.random.default_rng(seed)
    eigs = [complex(r) for r in rng.uniform(-0.95, 0.95, n_real)]
    eigs += list(rng.uniform(0.2, 0.95, n_pairs) * np.exp(1j * rng.uniform(0.1, 3.0, n_pairs)))
    A = real_block_matrix(eigs, rng)
    n = A.shape[0]
    model = KoopmanModel(A, rng.normal(size=(n, 2)), np.eye(n), DT, observables=Identity())
    Z = rng.normal(size=(50, n))
    spec = spectrum(model, Z)
    np.testing.assert_allclose(np.sort_complex(spec.eigenvalues), expand(eigs), atol=1e-8)
    np.testing.assert_allclose(spec.W.conj().T @ spec.V, np.eye(n), atol=1e-9)
    n_modes = max(1, round(frac * n))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # a pair may add one state
        reduced = reduce(model, n_modes, spectrum=spec)
    r = reduced.n_lift
    assert r in (n_modes, n_modes + 1) and np.isrealobj(reduced.A)
    P = reduced.observables.projection
    for lam in np.linalg.eigvals(reduced.A):
        assert np.min(np.abs(spec.eigenvalues - lam)) < 1e-8
    # invariance of the oblique projection: P A = A~ P, P B = B~
    np.testing.assert_allclose(P @ A, reduced.A @ P, atol=1e-8 * max(1.0, np.abs(P).max()))
    np.testing.assert_allclose(P @ model.B, reduced.B)


@pytest.mark.filterwarnings("ignore:1 unstable mode:koopmpc.errors.NumericalWarning")  # the offset's lambda ~ 1
def test_realistic_delay_model_runs(tmp_path):
    """A Delays(4) model of 15 noisy outputs (n = 75): the realistic pipeline and its figures."""
    rng = np.random.default_rng(4)
    k, p, m, T = 8, 15, 3, 3000
    blocks = [
        np.array([[c, s], [-s, c]]) * r
        for r, c, s in (
            (0.98, np.cos(0.3), np.sin(0.3)),
            (0.95, np.cos(0.9), np.sin(0.9)),
            (0.9, np.cos(1.7), np.sin(1.7)),
            (0.99, np.cos(0.05), np.sin(0.05)),
        )
    ]
    A = np.zeros((k, k))
    for i, b in enumerate(blocks):
        A[2 * i : 2 * i + 2, 2 * i : 2 * i + 2] = b
    Bx, Cx = rng.normal(size=(k, m)), rng.normal(size=(p, k)) * 10
    u = rng.uniform(0.3, 0.85, size=(T, m))
    y = simulate_lti(A, Bx, u - 0.575) @ Cx.T + 100.0 + 0.1 * rng.normal(size=(T, p))
    data = Dataset(y, u, 1 / 30)
    model = fit_hdmd(data, Delays(4))
    spec = spectrum(model, data)
    fractions = []
    for n_modes in (35, 16, 7):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            reduced = reduce(model, n_modes, spectrum=spec)
        assert reduced.n_lift in (n_modes, n_modes + 1)
        assert reduced.lift(y[-5:]).shape == (reduced.n_lift,)
        fractions.append(reduced.fit_info["kept_power_fraction"])
    assert fractions[0] >= fractions[1] >= fractions[2] > 0

    from koopmpc.plotting.spectral import plot_eigenvalues, plot_mode_power

    for path in (
        plot_eigenvalues(spec, tmp_path / "eig.png", kept=reduced),
        plot_eigenvalues(spectrum(model), tmp_path / "eig_nopower.png", zoom=None),
        plot_mode_power(spec, tmp_path / "power.png", kept=reduced.fit_info["kept_modes"], top=40),
    ):
        assert path.is_file() and path.stat().st_size > 1000
    with pytest.raises(KoopmpcError, match="kept holds indices"):
        plot_eigenvalues(spec, tmp_path / "bad.png", kept=[spec.n_modes])
    with pytest.raises(KoopmpcError, match="zoom"):
        plot_eigenvalues(spec, tmp_path / "bad.png", zoom=-1.0)
    with pytest.raises(KoopmpcError, match="no mode power"):
        plot_mode_power(spectrum(model), tmp_path / "bad.png")
