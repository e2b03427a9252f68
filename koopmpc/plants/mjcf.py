"""MJCF (MuJoCo XML) of the helical arm, generated from :class:`ArmParameters`.

Layout (``docs/plant.md``): the base is the world origin, the arm hangs along -z. Body ``seg{i}``
(i = 0..14) spans arc length ``s = i h .. (i+1) h`` (``h = L / 15``); its frame sits at its top
end, where its joint ``j{i}`` (hinges ``j{i}_bx``, ``j{i}_by`` bending, ``j{i}_tw`` twisting, in
that order) connects it to its parent. Tendon ``muscle{j}`` runs through the sites ``t{j}_{k}``
at ``s = k h`` (k = 0..15; site 0 on the base, site k on the bottom end of segment k-1),
``tendon_radius_m`` off the axis at the helical angle ``phi_j(s)``. Marker ``marker{5 j + l}``
sits on the muscle surface (``marker_radius_m`` off the axis) at ``s = (l + 1) L / 5``. Site
``tip`` is the axis point at ``s = L``; the tip mass hangs just below it.

The muscle tension law of ``docs/plant.md``

    F = k p (1 - contraction / c_max) + F_0 + d * (d length / dt),   0 <= F <= F_max,
    contraction = (l_0 - l) / l_0,

is MuJoCo's affine gain and bias of a ``general`` tendon actuator with the pressure ``p`` (kPa)
as its activation. A tendon actuator's positive force lengthens the tendon and a muscle pulls,
so the actuator force is ``-F``: gain ``= -k (1 - 1/c_max) - k / (c_max l_0) * l``, bias
``= -F_0 - d * velocity``, force range ``[-F_max, 0]``. The activation follows ``filterexact``
dynamics, whose control and time constant the plant sets every sample to the exact pressure
solution (``p_inf`` and ``1 / (a + b)``).
"""

from __future__ import annotations

import math

import numpy as np

from koopmpc.plants.parameters import (
    MARKERS_PER_MUSCLE,
    N_MUSCLES,
    N_SEGMENTS,
    SAMPLE_PERIOD_S,
    SUBSTEPS,
    ArmParameters,
)


def marker_layout() -> tuple[tuple[int, int], ...]:
    """``(muscle, level)`` of each of the 15 markers, in output order.

    Marker ``k = 5 * muscle + level`` sits on muscle ``muscle`` at arc length
    ``s = (level + 1) L / 5``; its coordinates are ``y[3 k : 3 k + 3]`` (x, y, z in mm).
    """
    return tuple((j, level) for j in range(N_MUSCLES) for level in range(MARKERS_PER_MUSCLE))


def marker_arc_lengths_m(params: ArmParameters) -> np.ndarray:
    """Arc length ``s`` of each marker in output order, shape (15,), metres."""
    return np.array([(level + 1) * params.length_m / MARKERS_PER_MUSCLE for _, level in marker_layout()])


def _site_xyz(params: ArmParameters, muscle: int, k: int, radius: float) -> tuple[float, float, float]:
    """Rest position (m) of the point at ``s = k h`` on muscle ``muscle``, ``radius`` off the axis."""
    s = k * params.segment_length_m
    phi = params.muscle_angle_rad(muscle, s)
    return radius * math.cos(phi), radius * math.sin(phi), -s


def tendon_rest_lengths_m(params: ArmParameters) -> np.ndarray:
    """Length of each muscle's tendon path in the straight arm, shape (3,), metres.

    The path is the polyline through the 16 routing sites, as MuJoCo measures a spatial tendon.
    """
    out = np.empty(N_MUSCLES)
    for j in range(N_MUSCLES):
        pts = np.array([_site_xyz(params, j, k, params.tendon_radius_m) for k in range(N_SEGMENTS + 1)])
        out[j] = np.linalg.norm(np.diff(pts, axis=0), axis=1).sum()
    return out


def actuator_gain(params: ArmParameters, rest_length_m: float, scale: float = 1.0) -> tuple[float, float]:
    """Affine gain ``(g0, g1)`` of one muscle's actuator: force = ``(g0 + g1 * length) * p + bias``.

    Parameters
    ----------
    params : ArmParameters
    rest_length_m : float
        Rest length ``l_0`` of the tendon (m).
    scale : float
        Extra factor on the tension gain (muscle creep: ``1 - creep * c / ps``).
    """
    k = params.muscle_gain_N_per_kPa * params.muscle_gain_factor * scale
    cmax = params.max_contraction
    return -k * (1.0 - 1.0 / cmax), -k / (cmax * rest_length_m)


def _f(x: float) -> str:
    return f"{x:.17g}"


def _xyz(v: tuple[float, float, float]) -> str:
    return " ".join(_f(c) for c in v)


def arm_mjcf(params: ArmParameters | None = None) -> str:
    """The MJCF document of the arm for ``params`` (defaults: ``ArmParameters()``).

    Returns
    -------
    str
        XML text for ``mujoco.MjModel.from_xml_string``.
    """
    p = params or ArmParameters()
    h = p.segment_length_m
    kb, kt = p.bending_hinge_stiffness, p.twisting_hinge_stiffness
    rest = tendon_rest_lengths_m(p)
    lines: list[str] = [
        '<mujoco model="koopmpc_helical_arm">',
        '  <compiler angle="radian" autolimits="true"/>',
        f'  <option timestep="{SAMPLE_PERIOD_S / SUBSTEPS!r}" integrator="Euler" '
        f'gravity="0 0 {_f(-p.gravity_m_s2)}">',
        '    <flag contact="disable"/>',
        "  </option>",
        "  <visual>",
        '    <headlight ambient="0.45 0.45 0.45" diffuse="0.7 0.7 0.7" specular="0.1 0.1 0.1"/>',
        '    <rgba haze="1 1 1 1"/>',
        "  </visual>",
        "  <asset>",
        '    <texture type="skybox" builtin="gradient" rgb1="1 1 1" rgb2="0.75 0.8 0.88" width="64" height="64"/>',
        "  </asset>",
        "  <default>",
        '    <geom contype="0" conaffinity="0" rgba="0.85 0.85 0.8 1"/>',
        '    <site size="0.002"/>',
        "  </default>",
        "  <worldbody>",
        '    <light pos="0.6 -0.6 0.6" dir="-1 1 -1.2" diffuse="0.5 0.5 0.5"/>',
        '    <geom name="base" type="cylinder" size="0.02 0.005" pos="0 0 0.005" mass="0" rgba="0.3 0.3 0.3 1"/>',
    ]
    for j in range(N_MUSCLES):
        lines.append(f'    <site name="t{j}_0" pos="{_xyz(_site_xyz(p, j, 0, p.tendon_radius_m))}"/>')
    markers: dict[int, list[tuple[int, int]]] = {
        (level + 1) * (N_SEGMENTS // MARKERS_PER_MUSCLE) - 1: [] for level in range(MARKERS_PER_MUSCLE)
    }
    for k, (j, level) in enumerate(marker_layout()):
        markers[(level + 1) * (N_SEGMENTS // MARKERS_PER_MUSCLE) - 1].append((k, j))
    indent = "    "
    for i in range(N_SEGMENTS):
        pos = "0 0 0" if i == 0 else f"0 0 {_f(-h)}"
        lines.append(f'{indent}<body name="seg{i}" pos="{pos}">')
        ind = indent + "  "
        for name, axis, stiff in (("bx", "1 0 0", kb), ("by", "0 1 0", kb), ("tw", "0 0 1", kt)):
            lines.append(
                f'{ind}<joint name="j{i}_{name}" type="hinge" axis="{axis}" stiffness="{_f(stiff)}" '
                f'damping="{_f(p.damping_time_s * stiff)}" armature="{_f(p.armature_kgm2)}"/>'
            )
        lines.append(
            f'{ind}<geom name="seg{i}" type="cylinder" size="{_f(p.body_radius_m)} {_f(h / 2)}" '
            f'pos="0 0 {_f(-h / 2)}" mass="{_f(p.segment_mass_kg)}"/>'
        )
        # the bottom end of segment i is arc length s = (i + 1) h; its sites carry the polyline on
        for j in range(N_MUSCLES):
            x, y, _ = _site_xyz(p, j, i + 1, p.tendon_radius_m)
            lines.append(f'{ind}<site name="t{j}_{i + 1}" pos="{_xyz((x, y, -h))}"/>')
        for k, j in markers.get(i, []):
            x, y, _ = _site_xyz(p, j, i + 1, p.marker_radius_m)
            lines.append(f'{ind}<site name="marker{k}" pos="{_xyz((x, y, -h))}" size="0.004" rgba="1 0.2 0.2 1"/>')
        if i == N_SEGMENTS - 1:
            lines.append(f'{ind}<site name="tip" pos="0 0 {_f(-h)}"/>')
            if p.tip_mass_kg > 0:
                lines.append(
                    f'{ind}<geom name="tip_mass" type="cylinder" size="{_f(p.tip_radius_m)} '
                    f'{_f(p.tip_height_m / 2)}" pos="0 0 {_f(-h - p.tip_height_m / 2)}" '
                    f'mass="{_f(p.tip_mass_kg)}" rgba="0.4 0.4 0.45 1"/>'
                )
        indent = ind
    for i in reversed(range(N_SEGMENTS)):
        lines.append("    " + "  " * i + "</body>")
    lines.append("  </worldbody>")
    lines.append("  <tendon>")
    for j in range(N_MUSCLES):
        lines.append(f'    <spatial name="muscle{j}" width="0.004" rgba="0.2 0.4 0.9 1">')
        lines.extend(f'      <site site="t{j}_{k}"/>' for k in range(N_SEGMENTS + 1))
        lines.append("    </spatial>")
    lines.append("  </tendon>")
    lines.append("  <actuator>")
    for j in range(N_MUSCLES):
        g0, g1 = actuator_gain(p, float(rest[j]))
        lines.append(
            f'    <general name="muscle{j}" tendon="muscle{j}" dyntype="filterexact" dynprm="0.075" '
            f'gaintype="affine" gainprm="{_f(g0)} {_f(g1)} 0" biastype="affine" '
            f'biasprm="{_f(-p.pretension_N)} 0 {_f(-p.muscle_damping_Ns_per_m)}" '
            f'forcelimited="true" forcerange="{_f(-p.max_tension_N)} 0" ctrllimited="false"/>'
        )
    lines.append("  </actuator>")
    lines.append("</mujoco>")
    return "\n".join(lines) + "\n"
