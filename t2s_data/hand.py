"""Our robot hand: palm, three fingers and a thumb, two revolute joints each, a sensor pad at every tip.

The hand is generated from parameters (``HandConfig``) as a URDF string. Hand frame H: origin at
the centre of the palm's front face, z_H = approach direction (towards the object), fingers on
the +y side at x = −s, 0, +s, the thumb on the −y side. A finger's knuckle angle q is the angle
between the finger and z_H: q = π/2 (open) lays it flat and pointing radially outwards; closing
drives q towards ``q_close`` so the tip sweeps forwards onto the object. The distal joint carries a
DIGIT-sized sensor housing and is driven to π/2 − q (a parallel linkage), so the gel keeps facing
the approach direction while the finger sweeps. The housing's link frame *is* the sensor frame of
``t2s_data.sensor`` (origin at the gel centre, z out of the gel). Its collision box stops
``gel_indent`` behind the gel surface: the object may press that far into the gel (its compliance).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

FINGERS = ("index", "middle", "ring", "thumb")


@dataclass(frozen=True)
class HandConfig:
    palm_size: tuple[float, float, float] = (0.09, 0.07, 0.012)  # x, y, thickness (metres)
    knuckle_spacing: float = 0.025  # x distance between neighbouring fingers
    knuckle_radius: float = 0.02  # |y| of the knuckles
    finger_length: float = 0.06  # knuckle to the tip of the sensor housing
    finger_width: float = 0.016
    finger_thickness: float = 0.012
    pad_width: float = 0.020  # gel, across the finger
    pad_length: float = 0.022  # gel, along the finger
    gel_height: float = 0.008  # gel surface above the finger's centre line (palmar side)
    housing_depth: float = 0.026  # housing behind the gel (holds the camera, see SensorConfig.camera_offset)
    gel_indent: float = 0.0015  # how far an object can press into the gel (collision box recessed by this)
    q_open: float = float(np.pi / 2)
    q_close: float = -0.35
    max_velocity: float = 6.0  # rad/s
    max_torque: float = 2.0  # N·m
    finger_mass: float = 0.02  # kg per link

    def as_dict(self) -> dict:
        return asdict(self)

    def knuckles(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """(position in H, radial direction r in H) of the four knuckles, in FINGERS order."""
        s, r = self.knuckle_spacing, self.knuckle_radius
        up, down = np.array([0.0, 1.0, 0.0]), np.array([0.0, -1.0, 0.0])
        return [(np.array([-s, r, 0.0]), up), (np.array([0.0, r, 0.0]), up), (np.array([s, r, 0.0]), up),
                (np.array([0.0, -r, 0.0]), down)]


def _rpy(R: np.ndarray) -> tuple[float, float, float]:
    """URDF roll-pitch-yaw (R = Rz(yaw) Ry(pitch) Rx(roll)) of a rotation matrix."""
    pitch = float(np.arcsin(np.clip(-R[2, 0], -1.0, 1.0)))
    if abs(np.cos(pitch)) > 1e-9:
        roll = float(np.arctan2(R[2, 1], R[2, 2]))
        yaw = float(np.arctan2(R[1, 0], R[0, 0]))
    else:  # gimbal lock: put everything into yaw
        roll, yaw = 0.0, float(np.arctan2(-R[0, 1], R[1, 1]))
    return roll, pitch, yaw


def _fmt(v) -> str:
    return " ".join(f"{float(x):.9g}" for x in v)


def _box_link(name: str, size, xyz, mass: float, rgba: str) -> str:
    ix = mass / 12.0 * (size[1] ** 2 + size[2] ** 2)
    iy = mass / 12.0 * (size[0] ** 2 + size[2] ** 2)
    iz = mass / 12.0 * (size[0] ** 2 + size[1] ** 2)
    geom = f'<origin xyz="{_fmt(xyz)}" rpy="0 0 0"/><geometry><box size="{_fmt(size)}"/></geometry>'
    return (f'<link name="{name}"><inertial><origin xyz="{_fmt(xyz)}"/><mass value="{mass:.9g}"/>'
            f'<inertia ixx="{ix:.9g}" iyy="{iy:.9g}" izz="{iz:.9g}" ixy="0" ixz="0" iyz="0"/></inertial>'
            f'<visual>{geom}<material name="m_{name}"><color rgba="{rgba}"/></material></visual>'
            f'<collision>{geom}</collision></link>')


def _sensor_link(name: str, cfg: HandConfig) -> str:
    """The housing: visual up to the gel surface (z = 0), collision box recessed by gel_indent."""
    hd, ind, m = cfg.housing_depth, cfg.gel_indent, cfg.finger_mass
    vis = (cfg.pad_width, cfg.pad_length, hd)
    col = (cfg.pad_width, cfg.pad_length, hd - ind)
    ix = m / 12.0 * (vis[1] ** 2 + vis[2] ** 2)
    iy = m / 12.0 * (vis[0] ** 2 + vis[2] ** 2)
    iz = m / 12.0 * (vis[0] ** 2 + vis[1] ** 2)
    return (f'<link name="{name}"><inertial><origin xyz="0 0 {-hd / 2:.9g}"/><mass value="{m:.9g}"/>'
            f'<inertia ixx="{ix:.9g}" iyy="{iy:.9g}" izz="{iz:.9g}" ixy="0" ixz="0" iyz="0"/></inertial>'
            f'<visual><origin xyz="0 0 {-hd / 2:.9g}"/><geometry><box size="{_fmt(vis)}"/></geometry>'
            f'<material name="m_{name}"><color rgba="0.15 0.55 0.85 1"/></material></visual>'
            f'<collision><origin xyz="0 0 {-(hd + ind) / 2:.9g}"/><geometry><box size="{_fmt(col)}"/></geometry>'
            f'</collision></link>')


def hand_urdf(cfg: HandConfig = HandConfig()) -> str:
    """The hand as a URDF document (links ``palm``, ``<finger>_link``, ``<finger>_sensor``; joints
    ``<finger>_knuckle`` and ``<finger>_distal``)."""
    px, py, pt = cfg.palm_size
    parts = ['<?xml version="1.0"?>', '<robot name="t2s_hand">',
             _box_link("palm", (px, py, pt), (0, 0, -pt / 2), 0.3, "0.6 0.6 0.65 1")]
    bar = cfg.finger_length - cfg.pad_length
    for name, (pos, r) in zip(FINGERS, cfg.knuckles()):
        z = np.array([0.0, 0.0, 1.0])
        a = np.cross(z, r)
        frame = np.stack([a, -r, z], axis=1)  # finger frame: x = joint axis, y = palmar side, z = along the finger
        parts.append(_box_link(f"{name}_link", (cfg.finger_width, cfg.finger_thickness, bar), (0, 0, bar / 2),
                               cfg.finger_mass, "0.3 0.3 0.35 1"))
        parts.append(
            f'<joint name="{name}_knuckle" type="revolute"><parent link="palm"/><child link="{name}_link"/>'
            f'<origin xyz="{_fmt(pos)}" rpy="{_fmt(_rpy(frame))}"/><axis xyz="1 0 0"/>'
            f'<limit lower="{cfg.q_close:.9g}" upper="{cfg.q_open:.9g}" effort="{cfg.max_torque:.9g}" '
            f'velocity="{cfg.max_velocity:.9g}"/></joint>')
        # sensor link frame = sensor frame: x = joint axis, y = back along the finger, z = out of the gel
        parts.append(_sensor_link(f"{name}_sensor", cfg))
        gel = (0.0, cfg.gel_height, cfg.finger_length - cfg.pad_length / 2)
        parts.append(
            f'<joint name="{name}_distal" type="revolute"><parent link="{name}_link"/>'
            f'<child link="{name}_sensor"/><origin xyz="{_fmt(gel)}" rpy="{-np.pi / 2:.12g} 0 0"/>'
            f'<axis xyz="1 0 0"/><limit lower="{-np.pi:.9g}" upper="{np.pi:.9g}" '
            f'effort="{cfg.max_torque:.9g}" velocity="{2 * cfg.max_velocity:.9g}"/></joint>')
    parts.append("</robot>")
    return "\n".join(parts)


def link_boxes(cfg: HandConfig = HandConfig()) -> dict[str, tuple[tuple[float, ...], tuple[float, ...]]]:
    """The visual boxes of ``hand_urdf(cfg)``: ``{link name: (size, centre in the link frame)}``, metres.

    The link frames are the URDF's (``palm`` = hand frame H; a sensor link's frame = the sensor frame,
    so its box's +z face is the gel surface). Used to draw the hand at a stored pose (t2s_data.html_view)."""
    px, py, pt = cfg.palm_size
    bar = cfg.finger_length - cfg.pad_length
    out = {"palm": ((px, py, pt), (0.0, 0.0, -pt / 2))}
    for name in FINGERS:
        out[f"{name}_link"] = ((cfg.finger_width, cfg.finger_thickness, bar), (0.0, 0.0, bar / 2))
        out[f"{name}_sensor"] = ((cfg.pad_width, cfg.pad_length, cfg.housing_depth), (0.0, 0.0, -cfg.housing_depth / 2))
    return out
