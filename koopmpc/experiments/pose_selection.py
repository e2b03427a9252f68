"""Choosing the two target poses of the paper's open-loop LQR experiments (Figs. introFig, staticLQRpose,
transientLQRpose, 3dHardPose).

Paper, "Control with Reduced Dimension Model": two poses the robot reached in the data are chosen.
Here :func:`choose_poses` picks them from the *verification* half by noise-robust criteria (window
means of the noisy markers): a quasi-static pose of the smooth Gaussian regime (slow, reached
slowly, far from rest) and the settled pose after one of the largest steps of the random-step
regime (reached through a large overshoot).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from koopmpc._validation import as_array, positive_float, positive_int
from koopmpc.data import Dataset
from koopmpc.errors import KoopmpcError

__all__ = ["TargetPose", "choose_poses"]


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

