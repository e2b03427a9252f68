"""The paper's open-loop LQR pose experiments with mode trimming (Figs. introFig, staticLQRpose,
transientLQRpose, 3dHardPose).

Paper, "Control with Reduced Dimension Model": two poses the robot reached in the data are chosen;
the LQR problem (eq. costFunc) is solved with the full model and with models reduced to the most
powerful Koopman modes; the input sequence of eq. optControl is computed on the model ("in
simulation") and deployed to the robot open loop, starting from rest. The paper reports the
RMS marker error over time; about 25% of the start error for the first pose, and reduced models
at or below the full model's error (for the second pose all but the 7-mode one, beyond 25 s).

Here:

* :func:`choose_poses` picks the two poses from the *verification* half by noise-robust criteria
  (window means of the noisy markers): a quasi-static pose of the smooth Gaussian regime (slow,
  reached slowly, far from rest) and the settled pose after one of the largest steps of the
  random-step regime (reached through a large overshoot).
* :func:`run_lqr_pose` lifts ``z0`` from the arm's rest history, plans with :class:`LQR`, plays the
  plan open loop on a fresh arm (same seed, so the same rest history) and measures the error
  ``e(t) = sqrt(mean_k ||marker_k(t) - target_k||^2)`` on the arm's *true* (noise-free) markers.
  As in the paper, the target ``z_ref`` is the lifted state of the arm resting at the pose and the
  plan is rolled out on the model without bounds, its commands clipped to the valves' active
  region when sent (``clip="deploy"``); the variants of :data:`VARIANTS` change one of these.

Found on the simulated arm (see the reproduction report): with the weights of docs/plant.md (Q = 1 per
mm^2, R = 10 per duty^2) the unconstrained LQR commands leave [0.3, 0.85] by far (duty cycles of
-11 to 17 for the full model); clipping them *inside* the rollout turns the law into a chattering
bang-bang plan that misses by more than the start error, while the paper's procedure (clip when
deploying) ended at 7-29% of it for every model in the reproduction with seed 0.
* :func:`run_pose_study` runs every (pose, model) pair for :mod:`koopmpc.reproduce`, writes the
  figures, a CSV/JSON of the numbers and the report section.
"""

from __future__ import annotations

import csv
import json
import time
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from koopmpc._validation import as_array, positive_float, positive_int
from koopmpc.control.input_map import InputMap
from koopmpc.control.lqr import LQR
from koopmpc.data import Dataset
from koopmpc.errors import KoopmpcError, NumericalWarning
from koopmpc.files import atomic_open, write_text_atomic
from koopmpc.loop import LoopResult, run_open_loop

__all__ = [
    "VARIANTS",
    "ArmFactory",
    "PoseRun",
    "TargetPose",
    "choose_poses",
    "count_bound_violations",
    "make_lqr",
    "model_label",
    "model_size",
    "pose_error_mm",
    "reduced_model_keys",
    "rest_history",
    "run_lqr_pose",
    "run_pose_study",
]

#: Output weight of the study, per mm^2 on every marker coordinate, and the command weight per
#: duty^2 (docs/plant.md, "Controller weights": with Q = 1 per mm^2, R = 10 the full model came to 13-28% of
#: the start error on the realistic arm; chosen once, not tuned per model or pose).
DEFAULT_Q_PER_MM2 = 1.0
DEFAULT_R_PER_DUTY2 = 10.0
#: Steady-state window (s) counted back from the end of a run, and the paper's "beyond 25 s".
STEADY_WINDOW_S = 2.0
LATE_AFTER_S = 25.0
#: Offset from the reproduction seed to the seed of the arm used for the pose experiments (the
#: data's arm gets seeds derived from ``seed`` itself).
ARM_SEED_OFFSET = 101


# ----------------------------------------------------------------------------- poses
@dataclass(frozen=True)
class TargetPose:
    """A pose the arm reached in the data, to be commanded to.

    Attributes
    ----------
    name : str
        ``"static"`` or ``"transient"``.
    y_ref : numpy.ndarray of shape (p,)
        Target marker coordinates (mm): the mean of the noisy markers over ``window``.
    episode : int
        Episode of the dataset it was found in.
    sample : int
        Sample index within that episode (the last sample of ``window``).
    window : (int, int)
        Samples ``[start, stop)`` of the episode that were averaged.
    t_s : float
        ``sample * dt`` (s from the start of the episode).
    u : numpy.ndarray of shape (m,)
        Mean command over the window.
    how : str
        How it was chosen (criteria and values), for the report.
    info : dict
        The criteria's values (speed, distance from rest, step size, overshoot, ...).
    """

    name: str
    y_ref: np.ndarray
    episode: int
    sample: int
    window: tuple[int, int]
    t_s: float
    u: np.ndarray
    how: str
    info: dict[str, float] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        """JSON-friendly description (``y_ref`` as a list)."""
        return {
            "name": self.name,
            "episode": self.episode,
            "sample": self.sample,
            "window": list(self.window),
            "t_s": self.t_s,
            "u": self.u.tolist(),
            "how": self.how,
            "info": dict(self.info),
            "y_ref_mm": self.y_ref.tolist(),
        }


def _rms_marker_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """RMS over markers of ``||a_k - b_k||`` along the last axis (xyz markers), mm."""
    d = a - b
    return np.sqrt(np.mean(np.sum(d.reshape(*d.shape[:-1], -1, 3) ** 2, axis=-1), axis=-1))


def _window_means(y: np.ndarray, w: int) -> np.ndarray:
    """Trailing window means: row ``t`` is the mean of ``y[t - w + 1 : t + 1]`` (rows ``t >= w - 1``)."""
    return sliding_window_view(y, w, axis=0).mean(axis=-1)


def _speed_mm_s(means: np.ndarray, w: int, dt: float) -> np.ndarray:
    """Marker speed (RMS over markers, mm/s) from window means ``w`` samples apart (robust to noise).

    ``out[i]`` belongs to ``means[i + w]``: the motion between two consecutive, non-overlapping
    windows, divided by their distance in time.
    """
    return _rms_marker_distance(means[w:], means[:-w]) / (w * dt)


def _is_step_regime(u: np.ndarray) -> bool:
    """Piecewise-constant inputs (random steps): most samples do not change the command."""
    if u.shape[0] < 3:
        return False
    return bool(np.mean(np.all(np.diff(u, axis=0) == 0.0, axis=1)) > 0.5)


def _separated_best(order: np.ndarray, positions: np.ndarray, count: int, min_gap: int) -> list[int]:
    """The first ``count`` entries of ``order`` whose ``positions`` are ``min_gap`` apart."""
    picked: list[int] = []
    for i in order:
        if all(abs(int(positions[i]) - int(positions[j])) >= min_gap for j in picked):
            picked.append(int(i))
            if len(picked) == count:
                break
    return picked


def _default_rest(episodes: Sequence[tuple[np.ndarray, np.ndarray]], w: int) -> np.ndarray:
    """The pose at the window where the commands were lowest (closest to rest) over all episodes."""
    best, pose = np.inf, None
    for y, u in episodes:
        if y.shape[0] < w:
            continue
        load = _window_means(u, w).sum(axis=1)
        i = int(np.argmin(load))
        if load[i] < best:
            best, pose = float(load[i]), np.nanmean(y[i : i + w], axis=0)
    if pose is None:
        raise KoopmpcError(f"verify has no episode of at least {w} samples to estimate the rest pose from")
    return pose


def choose_poses(
    verify: Dataset,
    *,
    seed: int = 0,
    rest_y: Any = None,
    window_s: float = 0.5,
    candidates: int = 3,
    static_episode: int | None = None,
    transient_episode: int | None = None,
    min_hold_s: float = 2.0,
    settled_speed_mm_s: float = 3.0,
    settled_fraction: float = 0.05,
    min_overshoot: float = 0.2,
) -> dict[str, TargetPose]:
    """Choose the paper's two target poses from the verification data.

    * ``"static"``: in the smooth (Gaussian-sum) regime, a quasi-static pose far from rest. Every
      sample gets the mean of the noisy markers over the trailing ``window_s`` and a speed from
      two consecutive such windows. Candidates are samples slower than the episode's 10% speed
      quantile whose preceding 2 s were slower than its median (reached slowly); they are ranked
      by their distance from rest (RMS over markers), and one of the ``candidates`` farthest
      (at least 5 s apart) is picked with ``seed``.
    * ``"transient"``: in the random-step regime, the settled pose at the end of a hold after one
      of the largest steps. For each hold of at least ``min_hold_s`` (a hold ends when any
      muscle's command changes): the settled pose (window mean at its end), the pose before the
      step (window mean before it, which averages the ~2 Hz ringing out), the displacement
      between them (RMS over markers), the overshoot (peak progress along the displacement,
      minus 1, of the markers during the hold), the final speed and the residual motion in the
      last window (RMS of the samples about their mean). Holds that are settled (speed below
      ``settled_speed_mm_s``, residual motion below ``settled_fraction`` of the displacement:
      the 2% settling of a step takes ~3 s, longer than most holds), overshoot by at
      least ``min_overshoot`` and end at least as far from rest as the median hold are ranked
      by displacement; one of the ``candidates`` largest is picked with ``seed``. If no hold
      passes every test (a short recording), the tests are dropped in the order far from rest,
      overshoot, settled, and ``how`` says so.

    Parameters
    ----------
    verify : Dataset
        The verification half (e.g. both regimes of :func:`koopmpc.datasets.paper_dataset`).
    seed : int
        Picks among the best candidates (``candidates=1``: always the best).
    rest_y : array_like of shape (p,), optional
        The rest pose (mm), e.g. the arm's true markers after reset. Default: the window mean
        where the commands were lowest in the data.
    window_s : float
        Averaging window (s) against marker noise.
    candidates : int
        How many of the best candidates ``seed`` chooses from.
    static_episode, transient_episode : int, optional
        Episodes of each regime. Default: the first episode with smoothly varying inputs and the
        first with piecewise-constant inputs.
    min_hold_s, settled_speed_mm_s, settled_fraction, min_overshoot : float
        Criteria of the transient pose (see above). The random-step regime switches each muscle
        independently every 2-6 s, so holds of all three commands are mostly short.

    Returns
    -------
    dict of str to TargetPose
        Keys ``"static"`` and ``"transient"``.

    Raises
    ------
    KoopmpcError
        If a regime is missing or no sample/hold meets the criteria.
    """
    if not isinstance(verify, Dataset):
        raise KoopmpcError(f"verify must be a Dataset, got {type(verify).__name__}")
    if verify.n_outputs % 3:
        raise KoopmpcError(f"verify must have xyz marker outputs (a multiple of 3), got {verify.n_outputs}")
    dt = verify.dt
    w = max(2, round(positive_float(window_s, "window_s") / dt))
    candidates = positive_int(candidates, "candidates")
    episodes = list(verify.iter_arrays())
    kinds = [_is_step_regime(u) for _, u in episodes]
    static_episode = _episode(static_episode, kinds, False, "static_episode", len(episodes))
    transient_episode = _episode(transient_episode, kinds, True, "transient_episode", len(episodes))
    if rest_y is None:
        rest = _default_rest(episodes, w)
        rest_note = "rest estimated from the data (window with the lowest commands)"
    else:
        rest = as_array(rest_y, "rest_y", ndim=1)
        if rest.shape != (verify.n_outputs,):
            raise KoopmpcError(f"rest_y must have shape ({verify.n_outputs},), got {rest.shape}")
        rest_note = "rest = the arm's markers after reset"
    rng = np.random.default_rng(seed)
    y_s, u_s = episodes[static_episode]
    y_t, u_t = episodes[transient_episode]
    return {
        "static": _static_pose(y_s, u_s, dt, w, rest, rng, candidates, static_episode, rest_note),
        "transient": _transient_pose(
            y_t, u_t, dt, w, rest, rng, candidates, transient_episode, rest_note,
            min_hold=max(2 * w, round(positive_float(min_hold_s, "min_hold_s") / dt)),
            settled_speed=positive_float(settled_speed_mm_s, "settled_speed_mm_s"),
            settled_fraction=positive_float(settled_fraction, "settled_fraction"),
            min_overshoot=float(min_overshoot),
        ),
    }


def _episode(index: int | None, kinds: list[bool], steps: bool, name: str, n: int) -> int:
    if index is not None:
        if isinstance(index, bool) or not isinstance(index, (int, np.integer)) or not 0 <= index < n:
            raise KoopmpcError(f"{name} must be an episode index in 0..{n - 1}, got {index!r}")
        return int(index)
    for i, k in enumerate(kinds):
        if k == steps:
            return i
    regime = "piecewise-constant (random-step)" if steps else "smoothly varying (Gaussian-sum)"
    raise KoopmpcError(f"verify has no episode with {regime} inputs; pass {name}")


def _static_pose(
    y: np.ndarray, u: np.ndarray, dt: float, w: int, rest: np.ndarray, rng: np.random.Generator,
    candidates: int, episode: int, rest_note: str,
) -> TargetPose:
    approach = max(1, round(2.0 / dt))
    if y.shape[0] < 2 * w + approach + 1:
        raise KoopmpcError(f"the static pose's episode {episode} has only {y.shape[0]} samples; need more")
    means = _window_means(y, w)  # means[i] ends at sample i + w - 1
    speed = _speed_mm_s(means, w, dt)  # speed[j] belongs to means[j + w]
    # speed over the 2 s before: the pose was reached slowly
    approach_speed = np.convolve(speed, np.ones(approach) / approach, mode="full")[: speed.size]
    j = np.arange(speed.size)
    valid = j >= approach
    slow = speed <= np.quantile(speed[valid], 0.10)
    calm = approach_speed <= np.median(speed[valid])
    ok = np.flatnonzero(valid & slow & calm)
    if ok.size == 0:
        raise KoopmpcError(f"no quasi-static sample found in episode {episode}")
    distance = _rms_marker_distance(means[ok + w], rest)
    order = np.argsort(distance)[::-1]
    best = _separated_best(order, ok, candidates, round(5.0 / dt))
    pick = best[int(rng.integers(len(best)))]
    i = int(ok[pick]) + w  # index into means
    stop = i + w  # window [i, i + w)
    info = {
        "speed_mm_s": float(speed[ok[pick]]),
        "approach_speed_mm_s": float(approach_speed[ok[pick]]),
        "speed_threshold_mm_s": float(np.quantile(speed[valid], 0.10)),
        "distance_from_rest_mm": float(distance[pick]),
        "rank": int(best.index(pick)) + 1,
    }
    how = (
        f"smooth Gaussian-sum regime (episode {episode}), sample {stop - 1} ({(stop - 1) * dt:.1f} s): "
        f"mean of the noisy markers over {w} samples ({w * dt:.2f} s); speed {info['speed_mm_s']:.2f} mm/s "
        f"(candidates: below the episode's 10% quantile, {info['speed_threshold_mm_s']:.2f} mm/s, and slower "
        f"than its median over the 2 s before); {info['distance_from_rest_mm']:.1f} mm from rest (RMS over "
        f"markers), number {info['rank']} of the {len(best)} farthest such poses (5 s apart), picked with "
        f"the seed; {rest_note}"
    )
    return TargetPose(
        name="static", y_ref=means[i].copy(), episode=episode, sample=stop - 1, window=(i, stop),
        t_s=(stop - 1) * dt, u=u[i:stop].mean(axis=0), how=how, info=info,
    )


def _transient_pose(
    y: np.ndarray, u: np.ndarray, dt: float, w: int, rest: np.ndarray, rng: np.random.Generator,
    candidates: int, episode: int, rest_note: str, *, min_hold: int, settled_speed: float,
    settled_fraction: float, min_overshoot: float,
) -> TargetPose:
    onsets = np.flatnonzero(np.any(np.diff(u, axis=0) != 0.0, axis=1)) + 1  # u changes at these samples
    bounds = [0, *onsets.tolist(), y.shape[0]]
    holds = []
    for i in range(1, len(bounds) - 1):
        prev_start, a, b = bounds[i - 1], bounds[i], bounds[i + 1]
        # y[t] is measured before u[t]: the hold [a, b) shows its settled pose up to y[b] (if any)
        end = min(b + 1, y.shape[0])
        if end - a < min_hold or a + 1 - prev_start < w:
            continue  # too short to settle, or no full window before the step
        before = np.nanmean(y[a - w + 1 : a + 1], axis=0)
        after = np.nanmean(y[end - w : end], axis=0)
        prev = np.nanmean(y[end - 2 * w : end - w], axis=0)
        move = (after - before).ravel()
        norm2 = float(move @ move)
        if norm2 == 0.0:
            continue
        progress = (y[a:end] - before) @ move / norm2
        holds.append({
            "onset": a, "end": end, "after": after,
            "displacement_mm": float(_rms_marker_distance(after, before)),
            "overshoot": float(np.nanmax(progress) - 1.0),
            "final_speed_mm_s": float(_rms_marker_distance(after, prev) / (w * dt)),
            # residual ringing in the last window (marker noise alone gives ~sqrt(3) x its std)
            "final_ringing_mm": float(np.sqrt(np.nanmean(np.sum(
                (y[end - w : end] - after).reshape(w, -1, 3) ** 2, axis=2)))),
            "distance_from_rest_mm": float(_rms_marker_distance(after, rest)),
            "step_size": float(np.linalg.norm(u[a] - u[a - 1])),
        })
    if not holds:
        raise KoopmpcError(f"no hold of at least {min_hold} samples in episode {episode}")
    far = float(np.median([h["distance_from_rest_mm"] for h in holds]))
    tests = {
        "settled": lambda h: h["final_speed_mm_s"] <= settled_speed
        and h["final_ringing_mm"] <= settled_fraction * h["displacement_mm"],
        "overshoot": lambda h: h["overshoot"] >= min_overshoot,
        "far from rest": lambda h: h["distance_from_rest_mm"] >= far,
    }
    # short recordings may have no hold passing every test: drop them in this order and say so
    relaxed: list[str] = []
    ok: list[dict[str, Any]] = []
    for drop in ("far from rest", "overshoot", "settled", None):
        ok = [h for h in holds if all(test(h) for name, test in tests.items() if name not in relaxed)]
        if ok or drop is None:
            break
        relaxed.append(drop)
    ok.sort(key=lambda h: h["displacement_mm"], reverse=True)
    best = ok[:candidates]
    rank = int(rng.integers(len(best)))
    h = best[rank]
    info = {k: float(h[k]) for k in ("displacement_mm", "overshoot", "final_speed_mm_s", "final_ringing_mm",
                                      "distance_from_rest_mm", "step_size")}
    info.update(onset_sample=float(h["onset"]), hold_s=float((h["end"] - h["onset"]) * dt), rank=float(rank + 1),
                n_holds=float(len(holds)), n_candidates=float(len(ok)), n_relaxed=float(len(relaxed)))
    relax_note = f" (no hold passed every test: dropped {', '.join(relaxed)})" if relaxed else ""
    described = {
        "settled": f"settled: speed <= {settled_speed:g} mm/s, ringing <= {100 * settled_fraction:.0f}% of the step",
        "overshoot": f"overshoot >= {100 * min_overshoot:.0f}%",
        "far from rest": f"ending at least the median distance from rest, {far:.1f} mm",
    }
    kept = [text for name, text in described.items() if name not in relaxed]
    start, stop = h["end"] - w, h["end"]
    how = (
        f"random-step regime (episode {episode}), hold starting at sample {h['onset']} "
        f"({h['onset'] * dt:.1f} s, command step of norm {h['step_size']:.2f}, held {info['hold_s']:.1f} s): "
        f"settled pose = mean of the noisy markers over the last {w} samples of the hold (speed "
        f"{h['final_speed_mm_s']:.2f} mm/s, residual ringing {h['final_ringing_mm']:.2f} mm RMS); "
        f"the step moved the markers by {h['displacement_mm']:.1f} mm (RMS) "
        f"with {100 * h['overshoot']:.0f}% overshoot; number {rank + 1} by displacement of the "
        f"{len(best)} largest of {len(ok)} holds ({', '.join(kept) or 'no test'}) among {len(holds)} holds of "
        f"at least {min_hold * dt:.1f} s{relax_note}; "
        f"{info['distance_from_rest_mm']:.1f} mm from rest; {rest_note}"
    )
    return TargetPose(
        name="transient", y_ref=h["after"].copy(), episode=episode, sample=stop - 1, window=(start, stop),
        t_s=(stop - 1) * dt, u=u[h["onset"]].copy(), how=how, info=info,
    )


# ----------------------------------------------------------------------------- the arm
@dataclass(frozen=True)
class ArmFactory:
    """Picklable maker of identical simulated arms (same seed, noise and physics).

    Calling it returns a fresh :class:`koopmpc.plants.HelicalArm`; two arms from one factory
    given the same commands produce bit-identical data (same build).
    """

    seed: int = 0
    marker_noise_mm: float = 0.1
    params: Any = None

    def __call__(self) -> Any:
        from koopmpc.plants.helical_arm import HelicalArm

        return HelicalArm(seed=self.seed, marker_noise_mm=self.marker_noise_mm, params=self.params)


def rest_history(plant: Any, n_rows: int, u_rest: np.ndarray) -> np.ndarray:
    """Reset ``plant`` and hold ``u_rest`` until ``n_rows`` measurements exist.

    Parameters
    ----------
    plant : object
        ``.reset() -> y (p,)`` and ``.step(plant_input) -> y (p,)``.
    n_rows : int
        Rows wanted (the model's ``history_length``); ``n_rows - 1`` steps are taken.
    u_rest : numpy.ndarray of shape (k,)
        The plant signals held (e.g. the valves ``[0.3, 0.3, 0.3, 0.7, 0.7, 0.7]``).

    Returns
    -------
    numpy.ndarray of shape (n_rows, p)
        Measurements oldest first; the last row is the current one.
    """
    n_rows = positive_int(n_rows, "n_rows")
    rows = [np.asarray(plant.reset(), dtype=float)]
    for _ in range(n_rows - 1):
        rows.append(np.asarray(plant.step(u_rest), dtype=float))
    return np.vstack(rows)


def pose_error_mm(Y: np.ndarray, y_ref: np.ndarray, dt: float = 1.0) -> np.ndarray:
    """Per-sample error ``sqrt(mean over markers of ||marker_k - target_k||^2)`` (mm).

    Thin wrapper of :meth:`koopmpc.loop.LoopResult.marker_error_mm` (the one implementation).

    Parameters
    ----------
    Y : numpy.ndarray of shape (T, p)
        Marker coordinates (mm), ``p`` a multiple of 3.
    y_ref : numpy.ndarray of shape (p,) or (T, p)
        Target.
    dt : float
        Sample period (s), only stored.

    Returns
    -------
    numpy.ndarray of shape (T,)
    """
    Y = as_array(Y, "Y", ndim=2, allow_nan=True)
    ref = as_array(y_ref, "y_ref", ndim=(1, 2))
    ref = np.broadcast_to(ref, Y.shape)
    T = Y.shape[0]
    holder = LoopResult(t=np.arange(T) * dt, y=Y, u=np.zeros((max(T - 1, 0), 1)), valves=np.zeros((max(T - 1, 0), 1)),
                        dt=dt, y_ref=ref)
    return holder.marker_error_mm(Y)


@dataclass
class PoseRun:
    """One open-loop LQR run to a pose (``t = 0`` at the lifted rest state, first planned command).

    Attributes
    ----------
    pose, model : str
        Names of the pose and the model (``"full"``, ``"35"``, ...).
    law : str
        ``"steady_state"`` or the paper's literal ``"paper"`` (see :class:`koopmpc.control.LQR`).
    n_lift : int
        The model's lifted dimension.
    t : numpy.ndarray of shape (T + 1,)
        Time (s).
    y, y_true : numpy.ndarray of shape (T + 1, p)
        Measured (noisy) and true markers (mm).
    u : numpy.ndarray of shape (T, m)
        Commands played (the plan).
    valves : numpy.ndarray of shape (T, k)
        Plant signals (inlets then exhausts).
    y_pred : numpy.ndarray of shape (T + 1, p)
        The model's predicted outputs for the commands sent (after clipping).
    y_ref : numpy.ndarray of shape (p,)
        Target.
    dt : float
        Sample period (s).
    error_mm, error_measured_mm, predicted_error_mm : numpy.ndarray of shape (T + 1,)
        ``e(t)`` on the true markers, on the measured ones, and on the model's prediction.
    start_error_mm, steady_state_error_mm : float
        ``e(0)``; RMS of ``e`` over the last :data:`STEADY_WINDOW_S` seconds.
    steady_state_ratio : float
        ``steady_state_error_mm / start_error_mm`` (paper: about 0.25 for pose 1).
    late_error_mm : float or None
        RMS of ``e`` beyond :data:`LATE_AFTER_S` s (the paper's "beyond 25 s"), if the run is longer.
    predicted_steady_state_mm : float
        The model's own steady-state error of the plan (what it believes it reaches).
    n_clipped : int
        Plan steps whose unconstrained command left the bounds.
    bound_violations : int
        Commands or plant signals outside the input map's bounds (must be 0).
    info : dict
        ``clip``, ``R``, ``target`` kind, ``u_ref``, ``target_output_error_mm`` (the model's own
        output at ``z_ref`` vs the pose, RMS over markers), ``target_dynamics_residual``,
        ``u_ref_within_bounds``, ``unclipped_command_range``, the closed loop's spectral radius,
        the Riccati method and time, whether the fresh plant reproduced the lifted history,
        planning time and the numerical warnings of the plan.
    """

    pose: str
    model: str
    law: str
    n_lift: int
    t: np.ndarray
    y: np.ndarray
    y_true: np.ndarray
    u: np.ndarray
    valves: np.ndarray
    y_pred: np.ndarray
    y_ref: np.ndarray
    dt: float
    error_mm: np.ndarray
    error_measured_mm: np.ndarray
    predicted_error_mm: np.ndarray
    start_error_mm: float
    steady_state_error_mm: float
    steady_state_ratio: float
    late_error_mm: float | None
    predicted_steady_state_mm: float
    n_clipped: int
    bound_violations: int
    info: dict[str, Any] = field(default_factory=dict)

    def summary(self) -> dict[str, Any]:
        """The scalar results (for CSV/JSON)."""
        return {
            "pose": self.pose, "model": self.model, "law": self.law, "n_lift": self.n_lift,
            "seconds": float(self.t[-1]),
            "start_error_mm": self.start_error_mm,
            "steady_state_error_mm": self.steady_state_error_mm,
            "steady_state_percent": 100.0 * self.steady_state_ratio,
            "late_error_mm": self.late_error_mm,
            "predicted_steady_state_mm": self.predicted_steady_state_mm,
            "min_error_mm": float(np.nanmin(self.error_mm)),
            "n_clipped": self.n_clipped, "bound_violations": self.bound_violations,
            **{k: v for k, v in self.info.items() if not isinstance(v, (list, np.ndarray))},
            "u_ref": [float(x) for x in np.asarray(self.info.get("u_ref", []))],
        }


def _plant_signal_bounds(im: InputMap) -> tuple[np.ndarray, np.ndarray]:
    """Range of each plant signal ``P u + p0`` over the command box (exact for an affine map)."""
    P, p0 = im.plant_matrix, im.plant_offset
    lo, hi = P * im.lower, P * im.upper
    return p0 + np.minimum(lo, hi).sum(axis=1), p0 + np.maximum(lo, hi).sum(axis=1)


def count_bound_violations(u: np.ndarray, valves: np.ndarray, im: InputMap, tol: float = 1e-12) -> int:
    """Entries of the commands ``u (T, m)`` and plant signals ``valves (T, k)`` outside their bounds."""
    lo, hi = _plant_signal_bounds(im)
    bad_u = (u < im.lower - tol) | (u > im.upper + tol)
    bad_v = (valves < lo - tol) | (valves > hi + tol)
    return int(bad_u.sum() + bad_v.sum())


def make_lqr(
    model: Any,
    *,
    Q: Any = DEFAULT_Q_PER_MM2,
    R: Any = DEFAULT_R_PER_DUTY2,
    law: Literal["steady_state", "paper"] = "steady_state",
    target: Literal["steady_state", "equilibrium", "natural"] = "natural",
    input_map: InputMap | None = None,
) -> LQR:
    """The study's LQR of ``model``: ``Q`` per mm^2, ``R`` per duty^2, valve bounds, the paper's target.

    ``target="natural"`` is the paper's ``z_ref``: the lifted state of the arm resting at the pose
    (the pose in every delay slot, projected onto the kept modes for a reduced model); see
    :class:`koopmpc.control.LQR` for the others.
    """
    im = input_map if input_map is not None else InputMap.valves()
    return LQR(model, Q, R, input_map=im, law=law, target=target)


def run_lqr_pose(
    model: Any,
    arm_factory: Any,
    pose: TargetPose | Any,
    *,
    seconds: float,
    Q: Any = DEFAULT_Q_PER_MM2,
    R: Any = DEFAULT_R_PER_DUTY2,
    law: Literal["steady_state", "paper"] = "steady_state",
    target: Literal["steady_state", "equilibrium", "natural"] = "natural",
    clip: Literal["deploy", "rollout"] = "deploy",
    input_map: InputMap | None = None,
    controller: LQR | None = None,
    model_label: str = "",
    history: np.ndarray | None = None,
) -> PoseRun:
    """Command a plant from rest to a pose with the open-loop LQR plan (paper eq. optControl).

    1. A plant from ``arm_factory()`` is reset and held at the rest command (the input map's
       lower bound, 0 kPa) for ``history_length - 1`` samples to fill the delay window; ``z0`` is
       lifted from those measurements (noisy, as a real controller would see them).
    2. The LQR law is rolled out on the model for ``seconds`` (the plan).
    3. The plan is played open loop on a *fresh* plant from ``arm_factory()`` (same seed: the same
       rest history), after the same rest hold.

    Parameters
    ----------
    model : KoopmanModel
        With observables (its ``lift`` maps the history to ``z0``; reduced models included).
    arm_factory : callable
        ``arm_factory()`` returns a fresh plant with ``reset()``, ``step(plant_input)``, ``dt``
        and (for the true error) ``markers_mm``; e.g. :class:`ArmFactory`.
    pose : TargetPose or array_like of shape (p,)
        Target (mm).
    seconds : float
        Length of the plan (s).
    Q : float or array_like
        Output weight, per mm^2 (default 1: every marker coordinate alike).
    R : float or array_like
        Command weight, per duty^2 (default 10; see :data:`DEFAULT_R_PER_DUTY2`).
    law, target : str
        Passed to :class:`LQR` (default: ``u = u_ref - K (z - z_ref)`` with the paper's target
        ``z_ref``, the pose in every delay slot; ``law="paper"`` is the literal
        ``u = -K (z - z_ref)``, ``target="steady_state"`` the least-squares steady state).
    clip : {"deploy", "rollout"}
        ``"deploy"`` (the paper's procedure): eq. optControl is rolled out on the model without
        bounds ("determined in simulation") and the commands are clipped to the valves' active
        region when sent. ``"rollout"``: :meth:`LQR.plan` with the bounds, so the model follows
        the clipped commands and the law reacts to them. Either way the plant receives commands
        within the bounds.
    input_map : InputMap, optional
        Bounds and plant signals; default :meth:`InputMap.valves` (inlets in [0.3, 0.85],
        exhausts ``1 - u``). Ignored when ``controller`` is given (its map is used).
    controller : LQR, optional
        A prebuilt, bounded LQR of this model (saves the Riccati solve when planning several
        poses or variants); its ``law`` is used.
    model_label : str
        Name recorded in the result.
    history : numpy.ndarray of shape (h, p), optional
        The rest history measured by a previous call (saves a simulation).

    Returns
    -------
    PoseRun
        ``n_clipped`` counts the plan steps whose command was clipped (by the rollout or at
        deployment); ``y_pred`` is the model's prediction of the commands actually sent.
    """
    seconds = positive_float(seconds, "seconds")
    if clip not in ("deploy", "rollout"):
        raise KoopmpcError(f"clip must be 'deploy' or 'rollout', got {clip!r}")
    observables = getattr(model, "observables", None)
    if observables is None:
        raise KoopmpcError("model must have observables (to lift the rest history), got none")
    if controller is None:
        controller = make_lqr(model, Q=Q, R=R, law=law, target=target, input_map=input_map)
    im = controller.input_map
    if im is None:
        raise KoopmpcError("controller must have an input_map (bounds and the plant signals)")
    y_ref = pose.y_ref if isinstance(pose, TargetPose) else as_array(pose, "pose", ndim=1)
    pose_name = pose.name if isinstance(pose, TargetPose) else "pose"
    t_start = time.perf_counter()

    h = observables.history_length
    u_rest = im.lower
    first = arm_factory()
    dt = positive_float(getattr(first, "dt", None), "plant.dt")
    if history is None:
        history = rest_history(first, h, im.plant_inputs(u_rest))
    M, c = im.model_input_map(int(np.asarray(model.B).shape[1]))
    k_u = observables.input_history_length
    u_hist = np.tile(M @ u_rest + c, (k_u, 1)) if k_u else None
    z0 = model.lift(history, u_hist)

    steps = max(1, round(seconds / dt))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", NumericalWarning)
        U = controller.plan(z0, y_ref, steps, clip=clip)  # paper eq. optControl, limited to the bounds
        z_ref, u_ref = controller.target(y_ref)
    n_clipped = controller.last_plan_info.n_clipped
    U_raw = controller.last_plan_info.u_unclipped if clip == "deploy" else U
    y_pred = model.simulate(z0, U @ M.T + c)  # what the model expects of the commands sent
    # how well the model holds its own target: its output there (RMS over markers, mm) and the
    # fixed-point residual |z_ref - A z_ref - B (M u_ref + c)| (lifted units)
    A_m, B_m, C_m = (np.asarray(getattr(model, k), dtype=float) for k in ("A", "B", "C"))
    target_output_error = float(pose_error_mm((C_m @ z_ref)[None, :], y_ref)[0])
    target_residual = float(np.linalg.norm(z_ref - A_m @ z_ref - B_m @ (M @ u_ref + c)))
    t_plan = time.perf_counter() - t_start

    # play on a fresh plant: the same rest hold, then the plan (run_open_loop resets it)
    warm = np.tile(u_rest, (h - 1, 1))
    result = run_open_loop(arm_factory(), np.vstack([warm, U]) if h > 1 else U, input_map=im)
    k0 = h - 1
    y = result.y[k0:]
    y_true = result.y_true[k0:] if result.y_true is not None else y
    reproduced = bool(np.array_equal(np.nan_to_num(result.y[:h]), np.nan_to_num(history)))
    if not reproduced:
        warnings.warn(
            "the fresh plant did not reproduce the rest history the plan was lifted from (is arm_factory "
            "deterministic?); the plan starts from a slightly different state",
            NumericalWarning,
            stacklevel=2,
        )
    t = np.arange(y.shape[0]) * dt
    error = pose_error_mm(y_true, y_ref, dt)
    error_meas = pose_error_mm(y, y_ref, dt)
    error_pred = pose_error_mm(y_pred, y_ref, dt)
    k_ss = max(1, min(error.size, round(STEADY_WINDOW_S / dt)))
    late = t > LATE_AFTER_S
    start_err = float(error[0])
    ss_err = float(np.sqrt(np.nanmean(error[-k_ss:] ** 2)))
    info: dict[str, Any] = {
        "clip": clip,
        "R": float(np.mean(np.diag(controller.R))),
        "u_ref": u_ref.tolist(),
        "target": controller.target_kind,
        "target_output_error_mm": target_output_error,
        "target_dynamics_residual": target_residual,
        "u_ref_within_bounds": bool(im.contains(u_ref)),
        "unclipped_command_range": [float(U_raw.min()), float(U_raw.max())],
        "closed_loop_spectral_radius": controller.spectral_radius,
        "riccati_method": controller.riccati_info.get("method"),
        "riccati_time_s": controller.riccati_info.get("time_s"),
        "history_reproduced": reproduced,
        "plan_time_s": t_plan,
        "warnings": [str(w.message) for w in caught],
    }
    return PoseRun(
        pose=pose_name, model=model_label, law=controller.law, n_lift=int(np.asarray(model.A).shape[0]),
        t=t, y=y, y_true=y_true, u=result.u[k0:], valves=result.valves[k0:], y_pred=y_pred, y_ref=y_ref,
        dt=dt, error_mm=error, error_measured_mm=error_meas, predicted_error_mm=error_pred,
        start_error_mm=start_err, steady_state_error_mm=ss_err,
        steady_state_ratio=ss_err / start_err if start_err > 0 else float("nan"),
        late_error_mm=float(np.sqrt(np.nanmean(error[late] ** 2))) if late.sum() >= k_ss else None,
        predicted_steady_state_mm=float(np.sqrt(np.mean(error_pred[-k_ss:] ** 2))),
        n_clipped=int(n_clipped),
        bound_violations=count_bound_violations(result.u[k0:], result.valves[k0:], im),
        info=info,
    )


# ----------------------------------------------------------------------------- the study
#: Variants of a run: name -> (law, target, clip). "deploy" is the main result: the paper's target
#: z_ref (the pose in every delay slot) and procedure (rolled out unbounded, clipped when sent),
#: with the steady-state-corrected law.
VARIANTS: dict[str, tuple[str, str, str]] = {
    "deploy": ("steady_state", "natural", "deploy"),
    "least_squares_target": ("steady_state", "steady_state", "deploy"),
    "rollout": ("steady_state", "natural", "rollout"),
    "literal": ("paper", "natural", "deploy"),
}
#: Command weights of the sensitivity check (full run only; not used to choose R).
R_SENSITIVITY = (1e3, 1e5)


@dataclass(frozen=True)
class _Task:
    """One model and one R: its Riccati solve and every (pose, variant) run with it (picklable)."""

    label: str
    model: Any
    poses: tuple[TargetPose, ...]
    arm_factory: Any
    seconds: float
    Q: float
    R: float
    variants: tuple[str, ...]


def _run_task(task: _Task) -> list[tuple[str, PoseRun]] | str:
    """``[(variant, run), ...]``, or a text saying why the LQR could not be built."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NumericalWarning)
        try:
            lqr = make_lqr(task.model, Q=task.Q, R=task.R)
        except KoopmpcError as exc:
            return f"LQR failed: {exc}"
    im = lqr.input_map
    history = rest_history(task.arm_factory(), task.model.observables.history_length, im.plant_inputs(im.lower))
    out = []
    for pose in task.poses:
        for name in task.variants:
            law, target, clip = VARIANTS.get(name, VARIANTS["deploy"])
            controller = lqr.with_options(law=law, target=target)
            run = run_lqr_pose(task.model, task.arm_factory, pose, seconds=task.seconds, controller=controller,
                               clip=clip, model_label=task.label, history=history)
            out.append((name, run))
    return out


def model_label(key: str) -> str:
    """Readable name of a model key: ``"full"``, ``"35"`` (the paper's 35 modes) -> ``"35 modes"``,
    ``"balanced16"`` (``f"{method}{n}"``, docs/reproduction.md) -> ``"balanced 16"``."""
    if key == "full" or not key:
        return key
    if key.isdigit():
        return f"{key} modes"
    head = key.rstrip("0123456789")
    return f"{head} {key[len(head):]}" if head != key else key


def model_size(key: str) -> int | None:
    """The state count in a reduced model's key (``"35"``, ``"balanced16"``), None for ``"full"``."""
    digits = key[len(key.rstrip("0123456789")):]
    return int(digits) if digits else None


def reduced_model_keys(models: Mapping[str, Any], mode_counts: Sequence[int]) -> list[str]:
    """``"full"``, the paper's reductions ``str(n)`` then every other reduced model of ``models``, by method."""
    paper = [str(n) for n in mode_counts if str(n) in models]
    other = sorted((k for k in models if k != "full" and k not in paper and model_size(k) is not None),
                   key=lambda k: (k.rstrip("0123456789"), -(model_size(k) or 0)))
    return (["full"] if "full" in models else []) + paper + other


def _model_name(key: str, n_lift: int) -> str:
    return f"{model_label(key)} (n={n_lift})"


def _pick_key(keys: Sequence[str], wanted: str) -> str:
    """``wanted`` if present, else the paper's reduced model nearest to it in size, else ``"full"``."""
    if wanted in keys:
        return wanted
    reduced = [k for k in keys if k != "full" and k.isdigit()] or [k for k in keys if model_size(k) is not None]
    if not reduced:
        return "full"
    return min(reduced, key=lambda k: abs((model_size(k) or 0) - (model_size(wanted) or 0)))


def _rest_markers(plant: Any) -> np.ndarray:
    """The plant's true markers after a reset (its measurement if it has no ``markers_mm``)."""
    y = np.asarray(plant.reset(), dtype=float)
    true = getattr(plant, "markers_mm", None)
    return y if true is None else np.asarray(true, dtype=float)


def run_pose_study(ctx: Any) -> dict[str, Any]:
    """The pose experiments of the reproduction (step 5 of :mod:`koopmpc.reproduce`).

    Uses ``ctx.config`` (``mode_counts``, ``control_seconds``, ``seed``, ``quick_mode``,
    ``marker_noise_mm``), ``ctx.data["verify"]``, ``ctx.models["full"]`` and the reduced models
    ``ctx.models[str(n)]``, ``ctx.out``, ``ctx.figure`` and ``ctx.executor``. Quick mode runs the
    full model and one reduced model (the middle mode count), in this process, in the main
    variant only (and the literal law with the full model). A plant factory already in
    ``ctx.shared["arm_factory"]`` is used instead of the default :class:`ArmFactory` (seed
    ``seed + ARM_SEED_OFFSET``, the config's marker noise).

    Every (pose, model) pair runs in the variants of :data:`VARIANTS`: ``"deploy"`` (the paper's
    target and procedure, the main result), ``"least_squares_target"`` (koopmpc's default
    steady-state target), ``"rollout"`` (bounds inside the rollout) and, for the full model only,
    ``"literal"`` (the paper's literal law); in a full run also ``"deploy"`` with each R of
    :data:`R_SENSITIVITY`.

    Leaves for later steps in ``ctx.shared``: ``"poses"`` (name -> :class:`TargetPose`),
    ``"arm_factory"``, ``"lqr_settings"`` (Q, R, seconds, warm-up samples, rest command, clip),
    ``"lqr_plans"`` (pose -> model -> commands ``(T, 3)`` sent to the arm, main variant) and
    ``"pose_runs"`` (pose -> model -> :class:`PoseRun`, main variant).

    Returns
    -------
    dict
        ``{"poses": {pose: {"open_loop_lqr": {model: steady-state error mm}, ...}},
        "bounds_violations": int, "report": markdown}``.
    """
    from koopmpc.plotting.control import plot_control_run, plot_error_curves

    c = ctx.config
    out = Path(ctx.out)
    seconds = float(c.control_seconds)
    arm_factory = ctx.shared.get("arm_factory") or ArmFactory(
        seed=int(c.seed) + ARM_SEED_OFFSET, marker_noise_mm=float(c.marker_noise_mm)
    )
    poses = choose_poses(ctx.data["verify"], seed=int(c.seed), rest_y=_rest_markers(arm_factory()))

    keys = reduced_model_keys(ctx.models, c.mode_counts)
    if c.quick_mode and len(keys) > 2:
        # the full model, the paper's middle reduction and the other methods' model of that size
        paper = [k for k in keys[1:] if k.isdigit()]
        middle = paper[(len(paper) - 1) // 2] if paper else keys[1]
        keys = ["full", middle] + [k for k in keys[1:] if not k.isdigit() and model_size(k) == model_size(middle)]
    R0 = DEFAULT_R_PER_DUTY2
    tasks = []
    for k in keys:
        variants = ("deploy",) if c.quick_mode else ("deploy", "least_squares_target", "rollout")
        variants += ("literal",) if k == "full" else ()
        tasks.append(_Task(k, ctx.models[k], tuple(poses.values()), arm_factory, seconds, DEFAULT_Q_PER_MM2, R0,
                           variants))
    if not c.quick_mode:
        tasks += [_Task(k, ctx.models[k], tuple(poses.values()), arm_factory, seconds, DEFAULT_Q_PER_MM2, R,
                        (f"R={R:g}",)) for R in R_SENSITIVITY for k in keys]
    t0 = time.perf_counter()
    if c.quick_mode or getattr(ctx, "executor", None) is None:
        # in this process (a pool's start-up would cost more than it saves), with one BLAS thread
        # like the pool's workers: same numbers, and OpenBLAS threads spin badly on a busy machine
        from koopmpc.parallel import get_executor

        with get_executor("sequential", progress=False) as sequential:
            outcomes = sequential.map(_run_task, tasks)
    else:
        # the full model's tasks first: they take longest (a Riccati solve of n = 495)
        order = sorted(range(len(tasks)), key=lambda i: -tasks[i].model.n_lift)
        done = ctx.executor.map(_run_task, [tasks[i] for i in order], desc="open-loop LQR poses")
        outcomes = [None] * len(tasks)
        for i, o in zip(order, done):
            outcomes[i] = o
    elapsed = time.perf_counter() - t0

    runs: dict[str, dict[str, dict[str, PoseRun]]] = {}  # variant -> pose -> model -> run
    failures: dict[str, str] = {}
    for task, outcome in zip(tasks, outcomes):
        if isinstance(outcome, str):
            failures[f"{task.label} (R = {task.R:g})"] = outcome
            continue
        for variant, r in outcome:
            runs.setdefault(variant, {}).setdefault(r.pose, {})[task.label] = r
    main = runs.get("deploy", {name: {} for name in poses})
    for name in poses:
        main.setdefault(name, {})

    # numbers next to the figures
    rows = [{"variant": v, **r.summary()} for v, per_pose in runs.items() for per in per_pose.values()
            for r in per.values()]
    write_rows_csv(out / "poses_lqr.csv", rows)
    _write_error_curves(out / "poses_lqr_errors.csv", runs)
    from koopmpc._json import to_jsonable

    write_text_atomic(out / "poses_lqr.json", json.dumps(to_jsonable({
        "poses": {k: p.as_dict() for k, p in poses.items()},
        "runs": rows, "failures": failures,
        "settings": {"Q_per_mm2": DEFAULT_Q_PER_MM2, "R_per_duty2": R0, "seconds": seconds,
                     "variants": {k: list(v) for k, v in VARIANTS.items()},
                     "arm": repr(arm_factory), "steady_window_s": STEADY_WINDOW_S,
                     "late_after_s": LATE_AFTER_S, "runtime_s": elapsed},
    }), indent=2))

    figures: dict[str, str] = {}
    fig_key = {"static": "staticLQRpose", "transient": "transientLQRpose"}
    for name in poses:
        curves = {_model_name(k, r.n_lift): (r.t, r.error_mm) for k, r in main[name].items()}
        styles = {}
        for k, r in runs.get("literal", {}).get(name, {}).items():
            label = f"{_model_name(k, r.n_lift)}, paper's literal law"
            curves[label] = (r.t, r.error_mm)
            styles[label] = {"color": "0.5", "ls": "--", "lw": 1.0}
        if curves:
            path = plot_error_curves(curves, out / f"lqr_pose_{name}.png",
                                     f"Open-loop LQR to the {name} pose (R = {R0:g}, clipped at deployment)",
                                     styles=styles, steady_window_s=STEADY_WINDOW_S)
            figures[name] = ctx.figure(fig_key.get(name, f"lqr_pose_{name}"), path)
    snapshots = {"transient": ("16", "3dHardPose"), "static": ("35", "introFig")}
    for name, (wanted, key) in snapshots.items():
        if not main.get(name):
            continue
        k = _pick_key(list(main[name]), wanted)
        r = main[name][k]
        path = plot_control_run(r, out / f"lqr_pose_{name}_{k}_3d.png", r.y_ref, prediction=r.y_pred,
                                input_bounds=InputMap.valves(), title=f"{name} pose, {_model_name(k, r.n_lift)}")
        figures[f"{name}_3d"] = ctx.figure(key, path)

    full_model = ctx.models["full"]
    ctx.shared["poses"] = poses
    ctx.shared["arm_factory"] = arm_factory
    ctx.shared["lqr_settings"] = {"Q": DEFAULT_Q_PER_MM2, "R": R0, "seconds": seconds, "clip": "deploy",
                                  "law": VARIANTS["deploy"][0], "target": VARIANTS["deploy"][1],
                                  "warmup_steps": full_model.observables.history_length - 1,
                                  "u_rest": InputMap.valves().lower}
    ctx.shared["lqr_plans"] = {p: {k: r.u for k, r in per.items()} for p, per in main.items()}
    ctx.shared["pose_runs"] = main

    def per_model(variant: str, name: str, attr: str, scale: float = 1.0) -> dict[str, Any]:
        return {k: (None if getattr(r, attr) is None else scale * getattr(r, attr))
                for k, r in runs.get(variant, {}).get(name, {}).items()}

    summary = {
        name: {
            "open_loop_lqr": per_model("deploy", name, "steady_state_error_mm"),
            "open_loop_lqr_percent_of_start": per_model("deploy", name, "steady_state_ratio", 100.0),
            "open_loop_lqr_late_mm": per_model("deploy", name, "late_error_mm"),
            "open_loop_lqr_predicted_mm": per_model("deploy", name, "predicted_steady_state_mm"),
            "open_loop_lqr_bounded_rollout": per_model("rollout", name, "steady_state_error_mm"),
            "open_loop_lqr_least_squares_target": per_model("least_squares_target", name, "steady_state_error_mm"),
            "open_loop_lqr_paper_law": per_model("literal", name, "steady_state_error_mm"),
            "open_loop_lqr_R_sensitivity": {f"R={R:g}": per_model(f"R={R:g}", name, "steady_state_error_mm")
                                            for R in R_SENSITIVITY if f"R={R:g}" in runs},
            "start_error_mm": next((r.start_error_mm for r in main[name].values()), None),
            "pose": {k: v for k, v in poses[name].as_dict().items() if k != "y_ref_mm"},
        }
        for name in poses
    }
    violations = sum(r.bound_violations for per_pose in runs.values() for per in per_pose.values()
                     for r in per.values())
    report = _report(poses, runs, keys, failures, figures, seconds, elapsed, violations, arm_factory,
                     quick=bool(c.quick_mode))
    return {"poses": summary, "bounds_violations": violations, "report": report}


# ----------------------------------------------------------------------------- files and report
def write_rows_csv(path: Path, rows: list[dict[str, Any]]) -> Path:
    """One CSV row per dict, the union of their keys as columns (None and NaN as empty cells)."""
    keys: list[str] = []
    for r in rows:
        keys += [k for k in r if k not in keys]
    with atomic_open(path, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=keys)
        writer.writeheader()
        for r in rows:
            writer.writerow({k: _cell(r.get(k)) for k in keys})
    return path


def _cell(v: Any) -> Any:
    if isinstance(v, float):
        return "" if not np.isfinite(v) else repr(float(v))  # float(): numpy 2 reprs np.float64(...)
    if isinstance(v, (list, tuple)):
        return " ".join(f"{x:.6g}" if isinstance(x, float) else str(x) for x in v)
    return "" if v is None else v


def _write_error_curves(path: Path, runs: Mapping[str, Mapping[str, Mapping[str, PoseRun]]]) -> Path:
    """One column of e(t) (mm) per run: ``{pose}_{model}_{variant}_mm``, rows by time."""
    columns: list[tuple[str, np.ndarray]] = []
    dt = 1.0
    for variant, per_pose in runs.items():
        for pose, per in per_pose.items():
            for key, r in per.items():
                columns.append((f"{pose}_{key}_{variant}_mm", r.error_mm))
                dt = r.dt
    if not columns:
        write_text_atomic(path, "")
        return path
    n = max(col.size for _, col in columns)
    with atomic_open(path, "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["t_s", *(name for name, _ in columns)])
        for i in range(n):
            writer.writerow([f"{i * dt:.6f}", *(repr(float(col[i])) if i < col.size else "" for _, col in columns)])
    return path


def _pct(r: PoseRun | None) -> str:
    return "n/a" if r is None else f"{r.steady_state_error_mm:.1f} ({100 * r.steady_state_ratio:.0f}%)"


def _report(
    poses: Mapping[str, TargetPose],
    runs: Mapping[str, Mapping[str, Mapping[str, PoseRun]]],
    keys: Sequence[str],
    failures: Mapping[str, str],
    figures: Mapping[str, str],
    seconds: float,
    elapsed: float,
    violations: int,
    arm_factory: Any,
    *,
    quick: bool,
) -> str:
    main = runs.get("deploy", {})
    late = seconds > LATE_AFTER_S + STEADY_WINDOW_S
    names = list(poses)
    lines = [
        "## 5. Open-loop LQR to two poses with mode trimming (Figs. introFig, staticLQRpose, transientLQRpose, "
        "3dHardPose)\n",
        "**Paper:** two poses the robot reached in the data; the LQR input sequence of eq. optControl "
        "\"determined in simulation\" with the full and with reduced models, and deployed to the robot open loop "
        "from rest. About 25% RMS error of the start error for the first pose; the full model does worse than the "
        "trimmed ones there (\"possibly due to noise\"), and for the second pose all but the 7-mode controller "
        "beat it at steady state (beyond 25 s).\n",
        f"**Here:** the realistic simulated arm ({arm_factory!r}: valve play, supply fluctuation, creep), started "
        "at rest and held at u = 0.3 to fill the delay window; z0 lifted from those noisy samples. The target "
        "z_ref is the paper's: the lifted state of the arm resting at the pose (the pose in every delay slot, "
        "projected onto the kept modes for a reduced model), u_ref the command that holds it best (least squares "
        "on the model's dynamics); the law u = u_ref - K (z - z_ref) is rolled out on the model for "
        f"{seconds:g} s without bounds, as the paper's input sequence was \"determined in simulation\", and the "
        "commands are clipped to the valves' active region [0.3, 0.85] when sent (exhausts 1 - u). Weights: Q = "
        f"{DEFAULT_Q_PER_MM2:g} per mm^2 on every marker coordinate, R = {DEFAULT_R_PER_DUTY2:g} per duty^2, "
        "chosen once (docs/plant.md, \"Controller weights\"; the table below shows what they reach "
        "with these weights), not tuned per model or pose. Error e(t) = RMS over the 15 markers of the distance "
        "to the target, on the arm's true (noise-free) markers; steady state = RMS of e over the last "
        f"{STEADY_WINDOW_S:g} s" + (f"; the paper's \"beyond {LATE_AFTER_S:g} s\" too" if late else "") + ". "
        + ("Quick run: the full model and one reduced model, main variant and literal law only. " if quick else "")
        + f"Runtime {elapsed:.1f} s.\n",
        "Poses (from the verification half):\n",
    ]
    for name, p in poses.items():
        lines.append(f"- **{name}**: {p.how}.")
    lines.append("")
    header = ["model"]
    for n in names:
        header += [f"{n}: steady mm", f"{n}: % of start"]
        if late:
            header.append(f"{n}: beyond {LATE_AFTER_S:g} s mm")
        header += [f"{n}: model's prediction mm", f"{n}: clipped steps"]
    lines += ["| " + " | ".join(header) + " |", "|---" * len(header) + "|"]
    for k in keys:
        cells = []
        r0 = next((per[k] for per in main.values() if k in per), None)
        if r0 is None:
            continue
        cells.append(_model_name(k, r0.n_lift))
        for n in names:
            r = main.get(n, {}).get(k)
            if r is None:
                cells += ["n/a"] * (5 if late else 4)
                continue
            cells += [f"{r.steady_state_error_mm:.1f}", f"{100 * r.steady_state_ratio:.0f}%"]
            if late:
                cells.append("n/a" if r.late_error_mm is None else f"{r.late_error_mm:.1f}")
            cells += [f"{r.predicted_steady_state_mm:.1f}", f"{r.n_clipped} of {r.u.shape[0]}"]
        lines.append("| " + " | ".join(cells) + " |")
    starts = {n: next((r.start_error_mm for r in main.get(n, {}).values()), float("nan")) for n in names}
    lines.append("")
    lines.append("Start errors (at rest): " + ", ".join(f"{n} {v:.1f} mm" for n, v in starts.items()) + ". "
                 "\"Model's prediction\": the steady-state error the model itself expects of the commands sent; "
                 "the gap to the arm's is the model's error at the target.\n")
    # the other variants: bounded rollout, literal law, R sensitivity
    other = [v for v in ("least_squares_target", "rollout", "literal", *(f"R={R:g}" for R in R_SENSITIVITY))
             if v in runs]
    if other:
        titles = {"rollout": "bounds in the rollout", "literal": "paper's literal law u = -K (z - z_ref)",
                  "least_squares_target": "least-squares steady-state target"}
        header = ["model", *(f"{n}: {titles.get(v, v + ', clipped at deployment')}" for v in other for n in names)]
        lines += ["Other variants, steady-state error in mm (% of start error):\n",
                  "| " + " | ".join(header) + " |", "|---" * len(header) + "|"]
        for k in keys:
            r0 = next((per[k] for per in main.values() if k in per), None)
            label = _model_name(k, r0.n_lift) if r0 is not None else k
            cells = [label] + [_pct(runs[v].get(n, {}).get(k)) for v in other for n in names]
            lines.append("| " + " | ".join(cells) + " |")
        lines.append(
            "\nThe least-squares target is koopmpc's default (`LQR(target=\"steady_state\")`): the (z_ref, u_ref) "
            "that best satisfy the model's fixed-point and output equations together; a reduced model cannot hold "
            "a measured pose exactly, and that compromise is not the state the arm has at the pose. \"Bounds in "
            "the rollout\" is `LQR.plan` with the input map: the model follows the clipped commands and the law "
            "reacts to them. The literal law u = -K (z - z_ref) has no u_ref: its closed loop settles where "
            "-K (z - z_ref) holds the model, which is not z_ref unless the model holds z_ref at zero input. The R "
            "columns show how sensitive the open-loop result is to the command weight; they were not used to "
            "choose R.\n"
        )
    for k, msg in failures.items():
        lines.append(f"Model {k}: {msg}.")
    lines.append(f"Commands or valve signals outside their bounds in all runs: {violations}.\n")
    lines.append(_findings(main))
    for name in names:
        if name in figures:
            lines.append(f"\n![{name} pose error]({figures[name]})")
    for name in names:
        if f"{name}_3d" in figures:
            lines.append(f"\n![{name} pose 3-D]({figures[name + '_3d']})")
    lines.append("")
    return "\n".join(lines)


def _findings(main: Mapping[str, Mapping[str, PoseRun]]) -> str:
    """Sentences comparing our numbers with the paper's two findings."""
    out = []
    for name, per in main.items():
        if "full" not in per or len(per) < 2:
            continue
        full = per["full"].steady_state_error_mm
        reduced = {k: r.steady_state_error_mm for k, r in per.items() if k != "full"}
        better = [k for k, v in reduced.items() if v <= full]
        worse = [k for k, v in reduced.items() if v > full]
        text = (f"**{name.capitalize()} pose:** full model {full:.1f} mm; "
                + ", ".join(f"{model_label(k)} {v:.1f} mm" for k, v in reduced.items()) + ". ")
        if better and not worse:
            text += "Every reduced model is at or below the full model's error, as in the paper."
        elif better:
            text += (f"At or below the full model's error: {', '.join(map(model_label, better))}; above it: "
                     f"{', '.join(map(model_label, worse))} (paper: the reduced models at or below the full model).")
        else:
            text += "No reduced model reaches the full model's error here, unlike the paper."
        out.append(text)
    static = main.get("static", {})
    if static:
        best_key = min(static, key=lambda k: static[k].steady_state_ratio)
        which = "the full model" if best_key == "full" else model_label(best_key)
        text = (f"**Static pose (the paper's first):** best run {100 * static[best_key].steady_state_ratio:.0f}% "
                f"of the start error ({which}); paper: about 25%.")
        out.append(text)
    misses = {k: r.info.get("target_output_error_mm") for k, r in static.items() if k.isdigit()}
    if misses and all(v is not None for v in misses.values()):
        out.append(
            "For the reduced models the model's own predicted error can exceed the arm's: their output map "
            "C V_N leaves out the dropped modes' share of the pose, so their output at the target z_ref already "
            "misses the static pose by " + ", ".join(f"{v:.1f} mm ({model_label(k)})" for k, v in misses.items())
            + ", while their coordinates, the kept eigenfunctions, still steer the arm."
        )
    other = {k: r.info.get("target_output_error_mm") for k, r in static.items() if k != "full" and not k.isdigit()}
    if other and all(v is not None for v in other.values()):
        out.append("The other reduction's output at the same target misses the static pose by "
                   + ", ".join(f"{v:.2f} mm ({model_label(k)})" for k, v in other.items()) + ".")
    out.append(
        "Differences to the paper come from the plant (a simulated arm with valve play, supply fluctuation and "
        "creep instead of the paper's physical arm), the pose choice (by the criteria above, not by hand), the law "
        "(the steady-state-corrected form; the literal one is in the second table) and the modes kept (ranked by "
        "mean |phi| over the training data as in the paper; an open-loop plan depends most on the model's steady "
        "state at the target, which the most powerful modes need not carry). An open-loop plan cannot correct "
        "what the model gets wrong, nor the hysteresis of valve play and creep, which no linear model holds; "
        "the spread between variants and weights in the second table is of the same size as the differences "
        "between mode counts, so single runs rank the models only roughly."
    )
    return "\n\n".join(out)
