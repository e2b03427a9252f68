"""Figure of the simulated arm's behaviour: step responses, pressures, single-muscle poses."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from koopmpc.plants.parameters import N_MUSCLES, ArmParameters
from koopmpc.plotting._common import pyplot, save_figure

__all__ = ["plot_plant_behaviour"]


def plot_plant_behaviour(
    path: str | Path,
    *,
    seed: int = 0,
    params: ArmParameters | None = None,
    after_s: float = 6.0,
    level: float = 0.85,
) -> Path:
    """Write a three-panel PNG showing how the arm behaves.

    (a) Tip displacement (mm, true position) after a step of each muscle from 0.3 to
    ``level`` at t = 0.5 s: strong overshoot and ~2 Hz ringing; (b) the stepping muscle's
    pressure (kPa); (c) 3-D poses at rest and with each muscle alone at ``level``, drawn
    from the marker vector.

    Parameters
    ----------
    path : str or Path
        Output PNG.
    seed : int
        Arm seed (supply fluctuation).
    params : ArmParameters, optional
        The arm's physics (default: imperfections on).
    after_s : float
        Recorded time after each step (s).
    level : float
        Command of the active muscle.

    Returns
    -------
    Path
        The file written.
    """
    from koopmpc.datasets import single_muscle_poses, step_response
    from koopmpc.plants.helical_arm import HelicalArm
    from koopmpc.plants.render import draw_arm_snapshots

    params = params or ArmParameters()
    arm = HelicalArm(seed=seed, marker_noise_mm=0.0, params=params)
    plt = pyplot()
    fig = plt.figure(figsize=(14, 4.6))
    ax_tip = fig.add_subplot(1, 3, 1)
    ax_p = fig.add_subplot(1, 3, 2)
    ax_3d = fig.add_subplot(1, 3, 3, projection="3d")
    for j in range(N_MUSCLES):
        resp = step_response(arm, j, end=level, after_s=after_s)
        moved = np.linalg.norm(resp.tip_position_mm - resp.tip_position_mm[0], axis=1)
        ax_tip.plot(resp.t_s, moved, color=f"C{j}",
                    label=f"muscle {j}: overshoot {100 * resp.overshoot:.0f}%, {resp.ringing_hz:.1f} Hz")
        ax_p.plot(resp.t_s, resp.pressures_kpa[:, j], color=f"C{j}", label=f"muscle {j}")
    ax_tip.set_xlabel("time (s)")
    ax_tip.set_ylabel("tip displacement (mm)")
    ax_tip.set_title(f"(a) step 0.3 -> {level:g} of one muscle")
    ax_tip.legend(fontsize=8)
    ax_p.set_xlabel("time (s)")
    ax_p.set_ylabel("muscle pressure (kPa)")
    ax_p.set_title("(b) pressure of the stepping muscle")
    ax_p.legend(fontsize=8)
    poses = single_muscle_poses(arm, level=level, include_all=False)
    draw_arm_snapshots(ax_3d, {k: v.markers_mm for k, v in poses.items()}, params=params,
                       colors=["0.4", "C0", "C1", "C2"])
    ax_3d.set_title(f"(c) settled poses, one muscle at {level:g}")
    fig.tight_layout()
    return save_figure(fig, path)
