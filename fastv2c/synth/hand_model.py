"""An articulated 21-joint synthetic hand (docs/design.md §6): skeleton, joint ranges, subjects, gestures.

Hand frame (mm): origin at the wrist joint, ``x`` toward the thumb, ``y`` toward the middle
knuckle, ``z = x cross y`` toward the back of the hand; fingers curl toward the palm, ``-z``.
Joint order is MSRA's (:data:`fastv2c.datasets.msra_format.JOINT_NAMES`): wrist; index, middle,
ring, little, thumb, each mcp, pip, dip, tip (for the thumb: base, mcp, ip, tip).

The joints are the axis points of the finger capsules, so they sit about one radius behind
the skin the camera sees, as MSRA's annotations do.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

FINGERS = ("index", "middle", "ring", "little")

#: Knuckle (mcp) positions in the hand frame, x and y (mm), docs/design.md §6.
KNUCKLES = {"index": (22.0, 80.0), "middle": (0.0, 84.0), "ring": (-18.0, 78.0), "little": (-34.0, 68.0)}
#: mcp->pip, pip->dip, dip->tip bone lengths (mm), docs/design.md §6.
BONES = {"index": (40.0, 22.0, 20.0), "middle": (45.0, 26.0, 21.0), "ring": (41.0, 26.0, 21.0),
         "little": (33.0, 18.0, 20.0)}
#: Capsule radius at the mcp, pip, dip and tip (mm): 7-10, tapering to the tip.
FINGER_RADII = {"index": (9.5, 8.6, 7.8, 7.0), "middle": (10.0, 9.0, 8.0, 7.2), "ring": (9.5, 8.6, 7.7, 7.0),
                "little": (8.6, 7.8, 7.2, 6.6)}
#: Resting spread of each finger about the palm normal (deg, + toward the thumb).
FINGER_SPREAD = {"index": 4.0, "middle": 0.0, "ring": -4.0, "little": -8.0}

THUMB_BASE = (20.0, 28.0)
THUMB_BONES = (46.0, 32.0, 27.0)
THUMB_RADII = (11.5, 10.0, 9.0, 8.0)
#: Direction of the resting thumb in the palm plane (deg from +y toward +x) and its tilt toward the palm.
THUMB_REST_ANGLE = 50.0
THUMB_REST_TILT = 20.0
#: The thumb's mcp and ip curl it across the palm (-x), tilted this much toward the palm per unit.
THUMB_BEND_PALMAR = 0.5

#: Palm: an ellipsoid (centre, semi-axes) plus one capsule per metacarpal; 28 mm thick.
PALM_CENTRE = (-5.0, 42.0, 0.0)
PALM_SEMI_AXES = (46.0, 50.0, 14.0)
METACARPAL_WRIST = {"index": (14.0, 6.0), "middle": (2.0, 8.0), "ring": (-10.0, 6.0), "little": (-20.0, 4.0)}
METACARPAL_RADII = (13.0, 11.5)
#: Forearm: a tapered capsule from the wrist toward the elbow.
FOREARM_RADII = (27.0, 33.0)
FOREARM_LENGTH = 260.0

#: Joint ranges (deg), docs/design.md §6.
MCP_FLEX = (-15.0, 90.0)
MCP_ABD = (-15.0, 15.0)
PIP_FLEX = (0.0, 105.0)
THUMB_FLEX = (-25.0, 35.0)
THUMB_ABD = (-30.0, 60.0)
THUMB_MCP = (-10.0, 55.0)
THUMB_IP = (-15.0, 80.0)
SUBJECT_SCALE = (0.86, 1.08)


@dataclass(frozen=True)
class HandShape:
    """One subject's hand: overall scale, per-finger length factors and a palm width factor."""

    scale: float = 1.0
    finger_length: tuple[float, float, float, float, float] = (1.0, 1.0, 1.0, 1.0, 1.0)  # I M R L thumb
    palm_width: float = 1.0
    thickness: float = 1.0

    @staticmethod
    def for_subject(seed: int, subject: int) -> "HandShape":
        """Proportions of subject ``subject`` (0-8), a pure function of ``(seed, subject)``."""
        rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, int(subject), 0x48414E44])
        lo, hi = SUBJECT_SCALE
        return HandShape(scale=float(rng.uniform(lo, hi)),
                         finger_length=tuple(float(x) for x in rng.uniform(0.95, 1.05, 5)),
                         palm_width=float(rng.uniform(0.95, 1.05)),
                         thickness=float(rng.uniform(0.92, 1.08)))


@dataclass(frozen=True)
class Pose:
    """Joint angles in degrees.

    ``fingers``: ``(4, 4)`` rows index, middle, ring, little of (mcp flexion, mcp abduction,
    pip flexion, dip flexion); ``thumb``: (base flexion, base abduction, mcp flexion, ip flexion).
    """

    fingers: np.ndarray = field(default_factory=lambda: np.zeros((4, 4)))
    thumb: np.ndarray = field(default_factory=lambda: np.zeros(4))

    def clipped(self) -> "Pose":
        """The pose with every angle inside the joint ranges of docs/design.md §6."""
        f = np.array(self.fingers, dtype=np.float64).copy()
        f[:, 0] = np.clip(f[:, 0], *MCP_FLEX)
        f[:, 1] = np.clip(f[:, 1], *MCP_ABD)
        f[:, 2] = np.clip(f[:, 2], *PIP_FLEX)
        f[:, 3] = np.clip(f[:, 3], 0.0, PIP_FLEX[1] * 0.8)
        lo, hi = thumb_bounds()
        return Pose(f, np.clip(np.asarray(self.thumb, dtype=np.float64), lo, hi))

    def jittered(self, delta_fingers: np.ndarray, delta_thumb: np.ndarray) -> "Pose":
        return replace(self, fingers=self.fingers + delta_fingers, thumb=self.thumb + delta_thumb).clipped()


def thumb_bounds() -> tuple[np.ndarray, np.ndarray]:
    lo = np.array([THUMB_FLEX[0], THUMB_ABD[0], THUMB_MCP[0], THUMB_IP[0]])
    hi = np.array([THUMB_FLEX[1], THUMB_ABD[1], THUMB_MCP[1], THUMB_IP[1]])
    return lo, hi


@dataclass
class Capsule:
    """Tapered capsule (convex hull of two spheres): ends ``a``, ``b`` (mm), radii ``ra``, ``rb``."""

    a: np.ndarray
    b: np.ndarray
    ra: float
    rb: float


@dataclass
class Ellipsoid:
    """Ellipsoid with centre ``c``, orthonormal axes as the columns of ``R`` and semi-axes ``s``."""

    c: np.ndarray
    R: np.ndarray
    s: np.ndarray


@dataclass
class HandGeometry:
    """A posed hand: the 21 joints ``(21, 3)`` and the solid primitives that the renderer casts rays at."""

    joints: np.ndarray
    capsules: list[Capsule]
    ellipsoids: list[Ellipsoid]

    def transformed(self, R: np.ndarray, t: np.ndarray) -> "HandGeometry":
        """The geometry moved by ``p -> R p + t`` (hand frame -> camera frame)."""
        caps = [Capsule(R @ c.a + t, R @ c.b + t, c.ra, c.rb) for c in self.capsules]
        ells = [Ellipsoid(R @ e.c + t, R @ e.R, e.s) for e in self.ellipsoids]
        return HandGeometry(self.joints @ R.T + t, caps, ells)


def _rot(axis: np.ndarray, deg: float) -> np.ndarray:
    """Rotation matrix about the unit ``axis`` by ``deg`` degrees (Rodrigues)."""
    a = np.deg2rad(deg)
    k = np.asarray(axis, dtype=np.float64)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * (K @ K)


_PALMAR = np.array([0.0, 0.0, -1.0])  # fingers curl toward the palm


def _chain(base: np.ndarray, forward: np.ndarray, bend: np.ndarray, lengths, angles) -> list[np.ndarray]:
    """Planar chain: each joint flexes by its angle from ``forward`` toward ``bend``; returns the 4 points."""
    pts = [base]
    total = 0.0
    for length, angle in zip(lengths, angles):
        total += np.deg2rad(angle)
        pts.append(pts[-1] + length * (np.cos(total) * forward + np.sin(total) * bend))
    return pts


def thumb_joints(shape: HandShape, thumb_angles) -> np.ndarray:
    """The 4 thumb joints ``(4, 3)`` (base, mcp, ip, tip) for angles (flex, abd, mcp, ip) in degrees."""
    flex, abd, mcp, ip = (float(x) for x in thumb_angles)
    s = shape.scale
    base = np.array([THUMB_BASE[0] * shape.palm_width, THUMB_BASE[1], 0.0]) * s
    ang = np.deg2rad(THUMB_REST_ANGLE + abd)
    in_plane = np.array([np.sin(ang), np.cos(ang), 0.0])
    # Rest tilt toward the palm, then base flexion about the thumb's lateral axis.
    lateral = np.cross(in_plane, _PALMAR)
    lateral /= np.linalg.norm(lateral)
    forward = _rot(lateral, THUMB_REST_TILT + flex) @ in_plane
    # The thumb curls across the palm: toward the palm and toward the little finger.
    across = THUMB_BEND_PALMAR * _PALMAR + np.array([-1.0, 0.0, 0.0])
    bend = across - (across @ forward) * forward
    bend /= np.linalg.norm(bend)
    lengths = [b * s * shape.finger_length[4] for b in THUMB_BONES]
    return np.array(_chain(base, forward, bend, lengths, [0.0, mcp, ip]))


def finger_joints(shape: HandShape, finger: int, angles) -> np.ndarray:
    """The 4 joints ``(4, 3)`` (mcp, pip, dip, tip) of finger 0-3 for (mcp flex, abd, pip, dip)."""
    name = FINGERS[finger]
    s = shape.scale
    kx, ky = KNUCKLES[name]
    mcp = np.array([kx * shape.palm_width, ky, 0.0]) * s
    wrist_pt = np.array([METACARPAL_WRIST[name][0] * shape.palm_width, METACARPAL_WRIST[name][1], 0.0]) * s
    rest = mcp - wrist_pt
    rest /= np.linalg.norm(rest)
    flex, abd, pip, dip = (float(x) for x in angles)
    forward = _rot(np.array([0.0, 0.0, 1.0]), -(FINGER_SPREAD[name] + abd)) @ rest
    lengths = [b * s * shape.finger_length[finger] for b in BONES[name]]
    return np.array(_chain(mcp, forward, _PALMAR, lengths, [flex, pip, dip]))


def pose_hand(shape: HandShape, pose: Pose) -> HandGeometry:
    """Forward kinematics: the joints ``(21, 3)`` and primitives of ``shape`` in ``pose`` (hand frame, mm).

    The hand ends at the wrist; :func:`forearm` adds the arm in camera coordinates.
    """
    s = shape.scale
    joints = [np.zeros(3)]
    capsules: list[Capsule] = []
    th = shape.thickness
    for f in range(4):
        pts = finger_joints(shape, f, pose.fingers[f])
        joints.extend(pts)
        radii = [r * s * th for r in FINGER_RADII[FINGERS[f]]]
        for k in range(3):
            capsules.append(Capsule(pts[k], pts[k + 1], radii[k], radii[k + 1]))
        name = FINGERS[f]
        wrist_pt = np.array([METACARPAL_WRIST[name][0] * shape.palm_width, METACARPAL_WRIST[name][1], 0.0]) * s
        capsules.append(Capsule(wrist_pt, pts[0], METACARPAL_RADII[0] * s * th, METACARPAL_RADII[1] * s * th))
    tpts = thumb_joints(shape, pose.thumb)
    joints.extend(tpts)
    tradii = [r * s * th for r in THUMB_RADII]
    for k in range(3):
        capsules.append(Capsule(tpts[k], tpts[k + 1], tradii[k], tradii[k + 1]))
    # Thenar eminence: the thumb's fleshy base over the palm.
    capsules.append(Capsule(np.array([6.0, 12.0, -2.0]) * s, 0.5 * (tpts[0] + tpts[1]), 14.0 * s * th, 11.5 * s * th))
    semi = np.array(PALM_SEMI_AXES) * np.array([shape.palm_width, 1.0, th]) * s
    palm = Ellipsoid(np.array(PALM_CENTRE) * s, np.eye(3), semi)
    return HandGeometry(np.array(joints), capsules, [palm])


def forearm(shape: HandShape, wrist: np.ndarray, axis: np.ndarray) -> Capsule:
    """The forearm: a tapered capsule from ``wrist`` along the unit ``axis`` toward the elbow."""
    s, th = shape.scale, shape.thickness
    return Capsule(wrist, wrist + np.asarray(axis) * FOREARM_LENGTH * s, FOREARM_RADII[0] * s * th,
                   FOREARM_RADII[1] * s * th)


# --- gestures -------------------------------------------------------------------------------

_EXT = (5.0, 0.0, 8.0)      # extended finger: mcp flexion, abduction, pip
_CURL = (82.0, 0.0, 100.0)  # curled into a fist
_PINCH = (48.0, 0.0, 45.0)  # bent toward the thumb tip
_THUMB_OPEN = (-15.0, 45.0, 0.0, 5.0)
_THUMB_FOLDED = (30.0, -25.0, 45.0, 35.0)   # across the palm, holding curled fingers
_THUMB_SIDE = (10.0, 0.0, 15.0, 10.0)       # alongside the index


@dataclass(frozen=True)
class Gesture:
    """Joint-angle target: 4 finger rows (mcp, abd, pip) and a thumb pose or a contact target.

    ``contact`` names where the thumb tip goes: ``(finger, joint)`` with finger 0-3 and joint
    1 (pip) .. 3 (tip), or ``("palm", finger)`` for the palm below that finger's knuckle;
    ``None`` keeps ``thumb`` as given.
    """

    fingers: tuple
    thumb: tuple = _THUMB_FOLDED
    spread: float = 1.0
    contact: tuple | None = None


def _g(i, m, r, l, **kw) -> Gesture:
    return Gesture(fingers=(i, m, r, l), **kw)


#: The 17 MSRA gestures as joint-angle targets (fingers index, middle, ring, little).
GESTURE_TARGETS = {
    "1": _g(_EXT, _CURL, _CURL, _CURL),
    "2": _g(_EXT, _EXT, _CURL, _CURL, spread=2.0),
    "3": _g(_EXT, _EXT, _EXT, _CURL, spread=1.5),
    "4": _g(_EXT, _EXT, _EXT, _EXT, spread=1.5, thumb=(35.0, -28.0, 50.0, 40.0)),
    "5": _g(_EXT, _EXT, _EXT, _EXT, spread=3.0, thumb=_THUMB_OPEN),
    "6": _g(_EXT, _EXT, _EXT, _PINCH, spread=1.5, contact=(3, 3)),
    "7": _g(_EXT, _EXT, _PINCH, _EXT, spread=1.5, contact=(2, 3)),
    "8": _g(_EXT, _PINCH, _EXT, _EXT, spread=1.5, contact=(1, 3)),
    "9": _g((0.0, 0.0, 95.0), _CURL, _CURL, _CURL),  # hooked index
    "I": _g(_CURL, _CURL, _CURL, _EXT, spread=2.0),
    "IP": _g(_PINCH, _CURL, _CURL, _CURL, contact=(0, 3)),
    "L": _g(_EXT, _CURL, _CURL, _CURL, thumb=(-20.0, 58.0, 0.0, 0.0)),
    "MP": _g(_CURL, _PINCH, _CURL, _CURL, contact=(1, 3)),
    "RP": _g(_CURL, _CURL, _PINCH, _CURL, contact=(2, 3)),
    "T": _g(_CURL, _CURL, _CURL, _CURL, contact=(0, 1)),
    "TIP": _g(_PINCH, _EXT, _EXT, _EXT, spread=1.5, contact=(0, 3)),  # thumb tip on index tip
    "Y": _g(_CURL, _CURL, _CURL, _EXT, spread=3.0, thumb=(-20.0, 55.0, -5.0, 0.0)),
}


def gesture_pose(gesture: str, shape: HandShape, offsets: np.ndarray | None = None) -> Pose:
    """The target pose of ``gesture`` for ``shape``; ``offsets`` ``(5, 4)`` degrees perturb it.

    Thumb-contact gestures solve the thumb angles (inside their ranges) so that the thumb
    tip touches its target, surfaces meeting, for this subject's proportions.
    """
    if gesture not in GESTURE_TARGETS:
        raise ValueError(f"gesture must be one of {tuple(GESTURE_TARGETS)}, got {gesture!r}")
    g = GESTURE_TARGETS[gesture]
    offsets = np.zeros((5, 4)) if offsets is None else np.asarray(offsets, dtype=np.float64)
    fingers = np.zeros((4, 4))
    for f, (flex, abd, pip) in enumerate(g.fingers):
        fingers[f] = (flex, abd + g.spread * FINGER_SPREAD[FINGERS[f]], pip, pip * 2.0 / 3.0)
    fingers += offsets[:4]
    thumb = np.array(g.thumb, dtype=np.float64)
    pose = Pose(fingers, thumb).clipped()
    if g.contact is not None:
        pose = solve_thumb_contact(shape, pose, g.contact, start=thumb)
    return Pose(pose.fingers, pose.thumb + offsets[4]).clipped()


def _contact_target(shape: HandShape, fingers: np.ndarray, contact) -> tuple[np.ndarray, float]:
    """Point the thumb tip should reach, and the distance it should keep from it (radii sum)."""
    s, th = shape.scale, shape.thickness
    r_tip = THUMB_RADII[3] * s * th
    if contact[0] == "palm":
        knuckle = finger_joints(shape, int(contact[1]), fingers[int(contact[1])])[0]
        point = knuckle * np.array([1.0, 0.8, 0.0]) + _PALMAR * PALM_SEMI_AXES[2] * s * th
        return point, r_tip
    finger, joint = int(contact[0]), int(contact[1])
    pts = finger_joints(shape, finger, fingers[finger])
    return pts[joint], r_tip + FINGER_RADII[FINGERS[finger]][joint] * s * th


def solve_thumb_contact(shape: HandShape, pose: Pose, contact, start) -> Pose:
    """Damped Gauss-Newton: thumb angles (and the touched finger's mcp flexion and abduction),
    all inside their ranges, that bring the thumb tip onto ``contact``, surfaces meeting."""
    finger = None if contact[0] == "palm" else int(contact[0])
    lo_t, hi_t = thumb_bounds()
    lo = np.concatenate([lo_t, [MCP_FLEX[0], MCP_ABD[0]]])
    hi = np.concatenate([hi_t, [MCP_FLEX[1], MCP_ABD[1]]])
    base_f = np.array(pose.fingers, dtype=np.float64)
    x = np.concatenate([np.asarray(start, dtype=np.float64), base_f[finger, :2] if finger is not None else [0, 0]])
    x = np.clip(x, lo, hi)
    prior = x.copy()
    n_free = 6 if finger is not None else 4

    def unpack(q):
        f = base_f.copy()
        if finger is not None:
            f[finger, :2] = q[4:6]
        return q[:4], f

    def residual(q):
        thumb, f = unpack(q)
        point, dist = _contact_target(shape, f, contact)
        off = thumb_joints(shape, thumb)[3] - point
        n = np.linalg.norm(off)
        # Reach the contact sphere; a weak pull toward the start keeps the pose natural.
        return np.concatenate([(n - dist) * (off / max(n, 1e-9)), 0.02 * (q[:n_free] - prior[:n_free])])

    lam = 1e-2
    r = residual(x)
    for _ in range(80):
        J = np.empty((r.size, n_free))
        for k in range(n_free):
            dq = np.zeros(6)
            dq[k] = 1e-3
            J[:, k] = (residual(x + dq) - r) / 1e-3
        step = np.zeros(6)
        step[:n_free] = np.linalg.solve(J.T @ J + lam * np.eye(n_free), -J.T @ r)
        x_new = np.clip(x + step, lo, hi)
        r_new = residual(x_new)
        if r_new @ r_new < r @ r:
            x, r, lam = x_new, r_new, lam * 0.3
        else:
            lam *= 10.0
        if np.abs(step).max() < 1e-4 or lam > 1e8:
            break
    thumb, f = unpack(x)
    return Pose(f, thumb)


def contact_error(shape: HandShape, pose: Pose, gesture: str) -> float:
    """Gap (mm) between the thumb tip's surface and its contact target; 0 for a gesture without one."""
    g = GESTURE_TARGETS[gesture]
    if g.contact is None:
        return 0.0
    point, dist = _contact_target(shape, pose.fingers, g.contact)
    return abs(float(np.linalg.norm(thumb_joints(shape, pose.thumb)[3] - point)) - dist)
