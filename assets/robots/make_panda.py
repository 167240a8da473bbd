#!/usr/bin/env python3
"""Writes panda.urdf: a Panda-like arm built from the public facts of docs/method.md#franka-panda.

Kinematics: the published modified-DH table (a, d, alpha) of the Franka Emika Panda.
A modified-DH step T = RotX(alpha) TransX(a) RotZ(q) TransZ(d) becomes a URDF joint with
    origin xyz = RotX(alpha) (a, 0, d),  rpy = (alpha, 0, 0),  axis = (0, 0, 1),
because RotZ(q) and TransZ(d) commute. Limits, velocities and efforts: the table of
docs/method.md#franka-panda. Link masses: Gaz et al. 2019 (the same section). The hand is
0.73 kg including two 15 g fingers.

Centres of mass and inertias are DERIVED, not identified: each link is a union of simple
primitives (cylinders, boxes) drawn around its frame (they are also the visual and
collision geometry); the link mass is spread over them in proportion to their volume,
the COM is the volume-weighted centroid, and the inertia about the COM is the sum of the
primitives' inertias moved there with the parallel-axis theorem.

Joint friction (<dynamics damping friction>), which the simulator models as viscous damping
plus a Coulomb friction smoothed over 0.2 rad/s, `-damping qd - friction tanh(qd / 0.2)`:
- friction: the Coulomb level identified by C. Gaz, M. Cognetti, A. Oliva, P. Robuffo
  Giordano, A. De Luca, "Dynamic Identification of the Franka Emika Panda Robot With
  Retrieval of Feasible Parameters Using Penalty-Based Optimization", IEEE RA-L 4(4),
  4147-4154, 2019. Their per-joint friction is phi1 / (1 + exp(-phi2 (qd + phi3))) less its
  value at rest, i.e. (phi1 / 2) tanh(phi2 qd / 2) up to the offset phi3; friction = phi1 / 2
  with their phi1 (published with the authors' model, FrankaEmikaPandaDynModel).
- damping: their sigmoid has no viscous term; the viscous damping is franka_description's
  (Franka's own URDF, `<dynamics damping="0.003">` on every arm joint).

Run `python3 make_panda.py > panda.urdf` in this directory to regenerate.
"""
import math

import numpy as np

DH = [  # (a, d, alpha) of joints 1..7 and the flange (modified DH, docs/method.md#franka-panda)
    (0.0, 0.333, 0.0),
    (0.0, 0.0, -math.pi / 2),
    (0.0, 0.316, math.pi / 2),
    (0.0825, 0.0, math.pi / 2),
    (-0.0825, 0.384, -math.pi / 2),
    (0.0, 0.0, math.pi / 2),
    (0.088, 0.0, math.pi / 2),
    (0.0, 0.107, 0.0),
]
Q_MIN = [-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973]
Q_MAX = [2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973]
QD_MAX = [2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61]
TAU_MAX = [87, 87, 87, 87, 12, 12, 12]
DAMPING = [0.003] * 7  # N m s/rad, franka_description
GAZ_PHI1 = [0.54615, 0.87224, 0.64068, 1.2794, 0.83904, 0.30301, 0.56489]  # N m, Gaz et al. 2019
FRICTION = [round(p / 2, 5) for p in GAZ_PHI1]  # Coulomb level, N m
MASS = {
    "panda_link0": 0.629769,
    "panda_link1": 4.970684,
    "panda_link2": 0.646926,
    "panda_link3": 3.228604,
    "panda_link4": 3.587895,
    "panda_link5": 1.225946,
    "panda_link6": 1.666555,
    "panda_link7": 0.735522,
    "panda_hand": 0.70,
    "panda_leftfinger": 0.015,
    "panda_rightfinger": 0.015,
}

# Primitives per link, in the link frame: ("cyl", radius, length, axis, centre) or
# ("box", (sx, sy, sz), centre). Frames at q = 0 (world = root, z up):
# link1 at z 0.333 (z up); link2 z = +y world, y = -z world; link3 at z 0.649 (aligned
# with the root); link4 at x 0.0825, z = -y world, y = +z world; link5 at z 1.033
# (aligned); link6 z = -y world, y = +z world; link7 at x 0.088, z = -z world.
SHAPES = {
    "panda_link0": [("cyl", 0.08, 0.14, "z", (0, 0, 0.07)), ("box", (0.12, 0.14, 0.04), (-0.09, 0, 0.02))],
    "panda_link1": [("cyl", 0.06, 0.193, "z", (0, 0, -0.0965)), ("cyl", 0.06, 0.12, "y", (0, 0, 0))],
    "panda_link2": [("cyl", 0.06, 0.12, "z", (0, 0, 0)), ("cyl", 0.06, 0.10, "y", (0, -0.11, 0))],
    "panda_link3": [("cyl", 0.06, 0.156, "z", (0, 0, -0.078)), ("cyl", 0.055, 0.11, "y", (0.0825, 0, 0)),
                    ("box", (0.0825, 0.08, 0.08), (0.04125, 0, -0.03))],
    "panda_link4": [("cyl", 0.055, 0.11, "z", (0, 0, 0)), ("box", (0.0825, 0.08, 0.08), (-0.04125, 0.03, 0)),
                    ("cyl", 0.055, 0.10, "y", (-0.0825, 0.09, 0))],
    "panda_link5": [("cyl", 0.05, 0.26, "z", (0, 0, -0.13)), ("box", (0.06, 0.06, 0.12), (0, 0.05, -0.19))],
    "panda_link6": [("cyl", 0.05, 0.10, "z", (0, 0, 0)), ("cyl", 0.045, 0.088, "x", (0.044, 0, 0))],
    "panda_link7": [("cyl", 0.045, 0.107, "z", (0, 0, 0.0535))],
    "panda_hand": [("box", (0.05, 0.20, 0.065), (0, 0, 0.0325))],
    "panda_leftfinger": [("box", (0.02, 0.02, 0.045), (0, 0.01, 0.0225))],
    "panda_rightfinger": [("box", (0.02, 0.02, 0.045), (0, -0.01, 0.0225))],
}
COLOR = {"panda_link0": "white", "panda_hand": "grey", "panda_leftfinger": "dark", "panda_rightfinger": "dark"}


def volume(s):
    if s[0] == "cyl":
        return math.pi * s[1] ** 2 * s[2]
    return s[1][0] * s[1][1] * s[1][2]


def own_inertia(s, m):
    """Inertia of one primitive of mass m about its own centre, in the link frame."""
    if s[0] == "cyl":
        r, l, ax = s[1], s[2], s[3]
        perp, axial = m * (3 * r * r + l * l) / 12, m * r * r / 2
        d = {"x": (axial, perp, perp), "y": (perp, axial, perp), "z": (perp, perp, axial)}[ax]
        return np.diag(d)
    x, y, z = s[1]
    return np.diag([m * (y * y + z * z) / 12, m * (x * x + z * z) / 12, m * (x * x + y * y) / 12])


def inertial(link):
    shapes, mass = SHAPES[link], MASS[link]
    vols = np.array([volume(s) for s in shapes])
    masses = mass * vols / vols.sum()
    centres = np.array([s[-1] for s in shapes], dtype=float)
    com = (masses[:, None] * centres).sum(0) / mass
    inertia = np.zeros((3, 3))
    for s, m, c in zip(shapes, masses, centres):
        r = c - com
        inertia += own_inertia(s, m) + m * (r @ r * np.eye(3) - np.outer(r, r))
    assert np.all(np.linalg.eigvalsh(inertia) > 0)
    return com, inertia


def f(x):
    return f"{x:.15g}" if abs(x) > 1e-12 else "0"


def v(xs):
    return " ".join(f(x) for x in xs)


def geometry(s):
    if s[0] == "cyl":
        rpy = {"x": (0, math.pi / 2, 0), "y": (math.pi / 2, 0, 0), "z": (0, 0, 0)}[s[3]]
        return f'<origin xyz="{v(s[4])}" rpy="{v(rpy)}"/><geometry><cylinder radius="{f(s[1])}" length="{f(s[2])}"/></geometry>'
    return f'<origin xyz="{v(s[2])}" rpy="0 0 0"/><geometry><box size="{v(s[1])}"/></geometry>'


def link(name):
    out = [f'  <link name="{name}">']
    com, inertia = inertial(name)
    out.append("    <inertial>")
    out.append(f'      <origin xyz="{v(com)}" rpy="0 0 0"/>')
    out.append(f'      <mass value="{f(MASS[name])}"/>')
    i = inertia
    out.append(f'      <inertia ixx="{f(i[0,0])}" ixy="{f(i[0,1])}" ixz="{f(i[0,2])}" iyy="{f(i[1,1])}" iyz="{f(i[1,2])}" izz="{f(i[2,2])}"/>')
    out.append("    </inertial>")
    for s in SHAPES[name]:
        out.append(f'    <visual>{geometry(s)}<material name="{COLOR.get(name, "white")}"/></visual>')
        out.append(f"    <collision>{geometry(s)}</collision>")
    out.append("  </link>")
    return "\n".join(out)


def main():
    print('<?xml version="1.0"?>')
    print("<!-- Generated by make_panda.py from the public Panda facts (docs/method.md#franka-panda);")
    print("     see that script for how the centres of mass and inertias were derived, and the")
    print("     sources of the joint friction: Gaz et al., IEEE RA-L 2019 (Coulomb) and")
    print("     franka_description (viscous damping). -->")
    print('<robot name="panda">')
    print('  <material name="white"><color rgba="0.92 0.92 0.92 1"/></material>')
    print('  <material name="grey"><color rgba="0.55 0.55 0.58 1"/></material>')
    print('  <material name="dark"><color rgba="0.2 0.2 0.22 1"/></material>')
    for i in range(8):
        print(link(f"panda_link{i}"))
    for i, (a, d, alpha) in enumerate(DH):
        xyz = (a, -math.sin(alpha) * d, math.cos(alpha) * d)  # RotX(alpha) (a, 0, d)
        parent, child = f"panda_link{i}", f"panda_link{i + 1}"
        if i < 7:
            print(f'  <joint name="panda_joint{i + 1}" type="revolute">')
            print(f'    <origin xyz="{v(xyz)}" rpy="{v((alpha, 0, 0))}"/>')
            print(f'    <parent link="{parent}"/>\n    <child link="{child}"/>\n    <axis xyz="0 0 1"/>')
            print(f'    <limit lower="{Q_MIN[i]}" upper="{Q_MAX[i]}" effort="{TAU_MAX[i]}" velocity="{QD_MAX[i]}"/>')
            print(f'    <dynamics damping="{DAMPING[i]}" friction="{FRICTION[i]}"/>')
            print("  </joint>")
        else:
            print('  <link name="panda_link8"/>')
            print('  <joint name="panda_joint8" type="fixed">')
            print(f'    <origin xyz="{v(xyz)}" rpy="0 0 0"/>')
            print(f'    <parent link="{parent}"/>\n    <child link="{child}"/>')
            print("  </joint>")
    print(link("panda_hand"))
    print('  <joint name="panda_hand_joint" type="fixed">')
    print(f'    <origin xyz="0 0 0" rpy="0 0 {f(-math.pi / 4)}"/>')
    print('    <parent link="panda_link8"/>\n    <child link="panda_hand"/>\n  </joint>')
    print('  <link name="panda_hand_tcp"/>')
    print('  <joint name="panda_hand_tcp_joint" type="fixed">')
    print('    <origin xyz="0 0 0.1034" rpy="0 0 0"/>')
    print('    <parent link="panda_hand"/>\n    <child link="panda_hand_tcp"/>\n  </joint>')
    for side, sign in (("left", 1), ("right", -1)):
        print(link(f"panda_{side}finger"))
        print(f'  <joint name="panda_finger_joint{1 if sign > 0 else 2}" type="prismatic">')
        print('    <origin xyz="0 0 0.0584" rpy="0 0 0"/>')
        print(f'    <parent link="panda_hand"/>\n    <child link="panda_{side}finger"/>\n    <axis xyz="0 {sign} 0"/>')
        print('    <limit lower="0" upper="0.04" effort="100" velocity="0.2"/>')
        if sign < 0:
            print('    <mimic joint="panda_finger_joint1"/>')
        print("  </joint>")
    print("</robot>")


main()
