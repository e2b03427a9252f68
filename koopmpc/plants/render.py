"""3-D snapshots of the arm drawn from its marker vector (matplotlib; the ``plot`` extra).

A pose is the 45-vector of marker coordinates in mm (marker-major, ``y[3k:3k+3]`` is marker
``k = 5 * muscle + level``, see :func:`koopmpc.plants.marker_layout`). Each muscle is drawn as a
line from its base point through its five markers, so poses from the simulation, from a
model's prediction or from a lab's motion capture look alike. :func:`render_mujoco` also offers
MuJoCo's own image of the simulated arm; it needs an OpenGL context, which on a headless
machine means setting ``MUJOCO_GL=egl`` (or ``osmesa``) before MuJoCo is first imported.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from koopmpc._validation import as_array, check_shape
from koopmpc.errors import KoopmpcError
from koopmpc.plants.parameters import MARKERS_PER_MUSCLE, N_MUSCLES, ArmParameters

__all__ = ["draw_arm", "draw_arm_snapshots", "plot_arm_snapshots", "render_mujoco"]

_MUSCLE_MARKERS = ("o", "s", "^")


def _base_points_mm(params: ArmParameters) -> np.ndarray:
    """Where each muscle's marker line starts at the base (3, 3), mm."""
    r = params.marker_radius_m * 1000.0
    phi = np.array([params.muscle_angle_rad(j, 0.0) for j in range(N_MUSCLES)])
    return np.column_stack([r * np.cos(phi), r * np.sin(phi), np.zeros(N_MUSCLES)])


def draw_arm(
    ax: Any,
    y: Any,
    *,
    color: str | None = None,
    label: str | None = None,
    params: ArmParameters | None = None,
    alpha: float = 1.0,
) -> None:
    """Draw one pose on a 3-D matplotlib axes.

    Parameters
    ----------
    ax : mpl_toolkits.mplot3d.Axes3D
        Target axes (``projection="3d"``).
    y : array_like of shape (45,)
        Marker coordinates (mm); NaN markers (lost readings) are left out.
    color : str, optional
        Line colour of this pose (all three muscles).
    label : str, optional
        Legend entry.
    params : ArmParameters, optional
        Where the muscles start at the base (default geometry).
    """
    arr = as_array(y, "y", ndim=1, allow_nan=True)
    check_shape(arr, (3 * N_MUSCLES * MARKERS_PER_MUSCLE,), "y")
    markers = arr.reshape(N_MUSCLES, MARKERS_PER_MUSCLE, 3)
    base = _base_points_mm(params or ArmParameters())
    line = None
    for j in range(N_MUSCLES):
        pts = np.vstack([base[j], markers[j]])
        (line,) = ax.plot(pts[:, 0], pts[:, 1], pts[:, 2], "-", color=color if line is None else line.get_color(),
                          alpha=alpha, lw=1.6, label=label if j == 0 else None)
        ax.plot(markers[j, :, 0], markers[j, :, 1], markers[j, :, 2], _MUSCLE_MARKERS[j], ms=4,
                color=line.get_color(), alpha=alpha)


def _equal_axes(ax: Any, poses: Sequence[np.ndarray]) -> None:
    pts = np.vstack([p.reshape(-1, 3) for p in poses] + [np.zeros((1, 3))])
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    centre = 0.5 * (pts.max(axis=0) + pts.min(axis=0))
    half = 0.5 * float((pts.max(axis=0) - pts.min(axis=0)).max()) * 1.05 + 1.0
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_zlim(centre[2] - half, centre[2] + half)
    ax.set_box_aspect((1, 1, 1))


def draw_arm_snapshots(
    ax: Any,
    poses: Mapping[str, Any],
    *,
    colors: Sequence[str] | None = None,
    params: ArmParameters | None = None,
    elev: float = 18.0,
    azim: float = -40.0,
) -> None:
    """Overlay several labelled poses on a 3-D axes with equal scaling (mm)."""
    if not poses:
        raise KoopmpcError("poses must hold at least one pose, got none")
    arrays = []
    for i, (name, y) in enumerate(poses.items()):
        color = colors[i % len(colors)] if colors else f"C{i}"
        draw_arm(ax, y, color=color, label=name, params=params)
        arrays.append(np.asarray(y, float))
    ax.scatter([0.0], [0.0], [0.0], marker="X", s=40, color="k")
    _equal_axes(ax, arrays)
    ax.view_init(elev=elev, azim=azim)
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_zlabel("z (mm)")
    ax.legend(loc="upper left", fontsize=8)


def plot_arm_snapshots(
    poses: Mapping[str, Any],
    path: str | Path,
    *,
    title: str | None = None,
    colors: Sequence[str] | None = None,
    params: ArmParameters | None = None,
    elev: float = 18.0,
    azim: float = -40.0,
) -> Path:
    """Write a PNG of several arm poses overlaid in 3-D.

    Parameters
    ----------
    poses : mapping of str to array_like of shape (45,)
        Label -> marker vector (mm), e.g. ``{"rest": y0, "muscle 0": y1}``.
    path : str or Path
        Output PNG.
    title : str, optional
    colors : sequence of str, optional
        One colour per pose (cycled); default matplotlib's colour cycle.
    params : ArmParameters, optional
        Geometry of the muscles' base points.
    elev, azim : float
        View angles (deg).

    Returns
    -------
    Path
        The file written.
    """
    from koopmpc.plotting._common import pyplot, save_figure

    plt = pyplot()
    fig = plt.figure(figsize=(5.5, 5.5))
    ax = fig.add_subplot(projection="3d")
    draw_arm_snapshots(ax, poses, colors=colors, params=params, elev=elev, azim=azim)
    if title:
        ax.set_title(title)
    return save_figure(fig, path)


def render_mujoco(
    arm: Any,
    path: str | Path,
    *,
    width: int = 480,
    height: int = 480,
    azimuth: float = 135.0,
    elevation: float = -10.0,
    distance_m: float = 1.1,
) -> Path:
    """Write MuJoCo's rendering of the arm's current state as a PNG (optional, needs OpenGL).

    Parameters
    ----------
    arm : HelicalArm
        The arm, in the state to draw.
    path : str or Path
        Output PNG.
    width, height : int
        Image size (pixels, at most 640 x 480 by the model's offscreen buffer).
    azimuth, elevation : float
        Camera angles (deg).
    distance_m : float
        Camera distance from the middle of the hanging arm (m).

    Raises
    ------
    KoopmpcError
        If no OpenGL context can be created (set ``MUJOCO_GL=egl`` before importing MuJoCo).
    """
    import mujoco

    from koopmpc.plotting._common import pyplot

    try:
        renderer = mujoco.Renderer(arm.model, height, width)
    except Exception as exc:  # any GL failure means "no rendering here"
        raise KoopmpcError(
            "MuJoCo could not create an OpenGL context for offscreen rendering; on a headless "
            f"machine set MUJOCO_GL=egl (or osmesa) before importing mujoco ({exc})"
        ) from exc
    try:
        camera = mujoco.MjvCamera()
        camera.lookat[:] = [0.0, 0.0, -0.25]
        camera.distance, camera.azimuth, camera.elevation = distance_m, azimuth, elevation
        renderer.update_scene(arm.data, camera=camera)
        image = renderer.render()
    finally:
        renderer.close()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    pyplot().imsave(path, image)
    return path
