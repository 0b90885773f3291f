"""Random creature skeletons with the primitives that flesh them out, one builder function per body plan.

Canonical frame while building: +Y up, +Z forward, +X the creature's left; a torso is about one unit long.
Every joint owns geometry: the capsule of each bone (parent -> child) moves with the parent, and every leaf joint
owns a tip segment or blob beyond it (as a head joint owns the head), so no joint ends up without skin weight.
Left/right parts are built in the left frame and mirrored (x -> -x). They share the plan-level proportions
(limb length, radius, splay), while segment splits and bend angles are drawn per side: pairs are near-mirror images
with a little asymmetry of pose and proportion, not exact copies.
"""
from __future__ import annotations

import numpy as np

from services.data.implicit import Primitives

UP, FWD, LEFT = np.array([0.0, 1.0, 0.0]), np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0])
SIDES = ((1, "L"), (-1, "R"))


def rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    """(3, 3) rotation by ``angle`` radians about ``axis`` (Rodrigues)."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / max(np.linalg.norm(a), 1e-12)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * (K @ K)


def direction(yaw_deg: float, pitch_deg: float) -> np.ndarray:
    """Unit vector: yaw about +Y from +Z toward +X, then pitch up from the horizontal."""
    y, p = np.deg2rad(yaw_deg), np.deg2rad(pitch_deg)
    return np.array([np.sin(y) * np.cos(p), np.sin(p), np.cos(y) * np.cos(p)])


class Builder:
    """Accumulates joints (parents first) and their primitives; ``side`` = -1 mirrors a given position in x."""

    def __init__(self, rng: np.random.Generator):
        self.rng = rng
        self.pos: list[np.ndarray] = []
        self.parent: list[int] = []
        self.names: list[str] = []
        self.radius: list[float] = []
        self.caps: list[tuple[np.ndarray, np.ndarray, float, float, int]] = []
        self.ells: list[tuple[np.ndarray, np.ndarray, np.ndarray, int]] = []

    def local(self, j: int, side: int) -> np.ndarray:
        """Position of joint j in the left frame of ``side``."""
        return self.pos[j] * np.array([side, 1.0, 1.0])

    def joint(self, parent: int, pos, name: str, radius: float, side: int = 1, start_radius: float | None = None) -> int:
        """Add a joint at ``pos`` (left frame) and the capsule of its bone from ``parent``; returns its index."""
        p = np.asarray(pos, dtype=np.float64) * np.array([side, 1.0, 1.0])
        base, n = name, 1
        while name in self.names:
            n += 1
            name = f"{base}_{n}"
        j = len(self.pos)
        self.pos.append(p)
        self.parent.append(parent)
        self.names.append(name)
        self.radius.append(radius)
        if parent >= 0:
            r0 = self.radius[parent] if start_radius is None else start_radius
            self.caps.append((self.pos[parent], p, r0, radius, parent))
        return j

    def tip(self, owner: int, end, radius: float, side: int = 1) -> None:
        """A capsule from joint ``owner`` to the point ``end`` (left frame) that moves with ``owner``."""
        e = np.asarray(end, dtype=np.float64) * np.array([side, 1.0, 1.0])
        self.caps.append((self.pos[owner], e, self.radius[owner], radius, owner))

    def blob(self, owner: int, center, axes, rot=np.eye(3), side: int = 1) -> None:
        """An ellipsoid (left frame ``center``, semi-axes ``axes`` along the columns of ``rot``) moving with ``owner``."""
        m = np.diag([side, 1.0, 1.0])
        self.ells.append((np.asarray(center, float) * m.diagonal(), m @ np.asarray(rot, float) @ m, np.asarray(axes, float), owner))

    def chain(
        self, parent: int, start, dirn, lengths, radii, name: str, side: int = 1,
        bend_axis=LEFT, bend_deg: float = 0.0, jitter_deg: float = 8.0, tip: float = 0.0, start_radius=None,
    ) -> list[int]:
        """Joints at ``start`` then along ``dirn``, turning ``bend_deg`` (+ jitter) about ``bend_axis`` per joint.

        lengths (n-1,) segment lengths, radii (n,) joint radii; ``tip`` > 0 adds a tip segment of that length
        beyond the last joint. Positions are in the left frame of ``side``. Returns the n joint indices.
        """
        d = np.asarray(dirn, float) / np.linalg.norm(dirn)
        p = np.asarray(start, float)
        out = [self.joint(parent, p, f"{name}0", radii[0], side, start_radius)]
        for i, L in enumerate(lengths):
            d = rotation(bend_axis, np.deg2rad(bend_deg + self.rng.normal(0, jitter_deg))) @ d
            d = rotation(self.rng.normal(size=3), np.deg2rad(self.rng.normal(0, jitter_deg / 2))) @ d
            p = p + L * d
            out.append(self.joint(out[-1], p, f"{name}{i + 1}", radii[i + 1], side))
        if tip > 0:
            self.tip(out[-1], p + tip * d, radii[-1] * 0.6, side)
        return out

    def primitives(self) -> Primitives:
        caps, ells = self.caps, self.ells
        return Primitives(
            cap_a=np.array([c[0] for c in caps]).reshape(-1, 3),
            cap_b=np.array([c[1] for c in caps]).reshape(-1, 3),
            cap_ra=np.array([c[2] for c in caps], float),
            cap_rb=np.array([c[3] for c in caps], float),
            cap_owner=np.array([c[4] for c in caps], np.int64),
            ell_c=np.array([e[0] for e in ells]).reshape(-1, 3),
            ell_rot=np.array([e[1] for e in ells]).reshape(-1, 3, 3),
            ell_axes=np.array([e[2] for e in ells]).reshape(-1, 3),
            ell_owner=np.array([e[3] for e in ells], np.int64),
        )


def _taper(r0: float, r1: float, n: int) -> np.ndarray:
    """(n,) radii linearly from r0 to r1."""
    return np.linspace(r0, r1, n)


def _seg(rng, total: float, n: int) -> np.ndarray:
    """n segment lengths summing to about ``total``, randomly unequal."""
    w = rng.uniform(0.7, 1.3, size=n)
    return total * w / w.sum()


def _head(b: Builder, parent: int, dirn, size: float, name: str, jaw: bool) -> int:
    """Head joint just past ``parent`` along ``dirn`` with an ellipsoid skull ahead of it (optionally a jaw)."""
    rng = b.rng
    d = np.asarray(dirn, float) / np.linalg.norm(dirn)
    h = b.joint(parent, b.pos[parent] + 0.3 * size * d, name, 0.5 * size)
    fwd = FWD - 0.5 * d[1] * UP
    skull_len = size * rng.uniform(0.9, 1.6)
    b.blob(h, b.pos[h] + 0.7 * size * d + 0.3 * skull_len * fwd,
           [size * rng.uniform(0.7, 1.0), size * rng.uniform(0.7, 1.0), skull_len * 0.6])
    if jaw:
        j = b.joint(h, b.pos[h] + 0.4 * size * d - 0.2 * size * UP, f"{name}_jaw", 0.3 * size)
        b.tip(j, b.pos[j] + 0.8 * skull_len * fwd - 0.2 * size * UP, 0.2 * size)
    return h


def _necks_and_heads(b: Builder, chest: int, n_heads: int, neck_len: float, n_neck: int, pitch: float, size: float,
                     r_neck: float) -> None:
    """``n_heads`` necks fanned across x from ``chest``, each ending in a head."""
    rng = b.rng
    spread = rng.uniform(15, 35)
    for k in range(n_heads):
        yaw = (k - (n_heads - 1) / 2) * spread
        d = direction(yaw, pitch + rng.normal(0, 5))
        neck = b.chain(chest, b.pos[chest] + 0.15 * neck_len * d, d, _seg(rng, neck_len, n_neck - 1),
                       _taper(r_neck, 0.7 * r_neck, n_neck), f"neck{k}_" if n_heads > 1 else "neck",
                       bend_axis=LEFT, bend_deg=rng.uniform(-12, 4) if pitch > 45 else rng.uniform(-4, 8))
        _head(b, neck[-1], b.pos[neck[-1]] - b.pos[neck[-2]] if n_neck > 1 else d, size,
              f"head{k}" if n_heads > 1 else "head", jaw=rng.random() < 0.35)


def _tail(b: Builder, root: int, dirn, length: float, n: int, r0: float, curl: float) -> None:
    rng = b.rng
    b.chain(root, b.pos[root] + 0.15 * length * np.asarray(dirn), dirn, _seg(rng, length, n - 1),
            _taper(r0, 0.25 * r0, n), "tail", bend_axis=LEFT, bend_deg=curl, jitter_deg=10, tip=0.3 * length / n)


def _tentacles(b: Builder, parent: int, count: int, length: float, r0: float, down: float) -> None:
    """``count`` tapering, curling chains in a ring around ``parent``, leaning ``down`` degrees below horizontal."""
    rng = b.rng
    n = int(rng.integers(4, 9))
    phase = rng.uniform(0, 360)
    for k in range(count):
        yaw = phase + 360.0 * k / count
        d = direction(yaw, -down)
        axis = np.cross(d, UP)
        b.chain(parent, b.pos[parent] + r0 * 1.5 * d, d, _seg(rng, length, n - 1), _taper(r0, 0.3 * r0, n),
                f"tentacle{k}_", bend_axis=axis, bend_deg=rng.uniform(-25, 25), jitter_deg=12,
                tip=0.5 * length / n)


def _wings(b: Builder, chest: int, span: float, r: float, feathered: bool) -> None:
    """A wing pair from ``chest``: shoulder, elbow, wrist joints with flat blades trailing behind each bone."""
    rng = b.rng
    spread = rng.uniform(-20, 40)  # pitch of the wing: folded low to raised
    sweep = rng.uniform(-30, 10)
    for side, tag in SIDES:
        start = b.local(chest, side) + np.array([0.6 * r, 0.5 * r, 0.0])
        d = direction(90 + sweep, spread)
        ids = b.chain(chest, start, d, _seg(rng, span, 3), _taper(r, 0.5 * r, 4), f"wing_{tag}", side,
                      bend_axis=UP, bend_deg=rng.uniform(-25, 5), jitter_deg=6, start_radius=r)
        chord = span * rng.uniform(0.25, 0.45) * (1.0 if feathered else 0.8)
        for a, c in zip(ids[:-1], ids[1:]):
            pa, pc = b.local(a, side), b.local(c, side)
            along = pc - pa
            mid = (pa + pc) / 2 - 0.5 * chord * FWD
            x = along / np.linalg.norm(along)
            z = np.cross(x, UP)
            z /= np.linalg.norm(z)
            rot = np.stack([x, np.cross(z, x), z], axis=1)
            b.blob(a, mid, [0.55 * np.linalg.norm(along), 0.25 * r, 0.5 * chord], rot, side)
        b.tip(ids[-1], b.local(ids[-1], side) + 0.3 * span / 3 * d, 0.3 * r, side)


def _leg(b: Builder, hip_parent: int, side: int, attach, length: float, n: int, r: float, splay: float,
         knee: float, name: str, foot: float) -> None:
    """A leg from ``attach`` (left frame): n joints pointing down and out by ``splay``; ``knee`` bends the chain
    about x (positive bends the knee forward) and a foot tip of length ``foot`` points forward."""
    rng = b.rng
    d = rotation(FWD, np.deg2rad(splay)) @ -UP
    ids = b.chain(hip_parent, attach, d, _seg(rng, length, n - 1), _taper(r, 0.6 * r, n), name, side,
                  bend_axis=LEFT, bend_deg=knee, jitter_deg=6, start_radius=r)
    end = b.local(ids[-1], side)
    b.tip(ids[-1], end + foot * FWD - 0.3 * r * UP, 0.5 * r, side)


def biped(b: Builder, mods: dict) -> None:
    rng = b.rng
    leg_len = rng.uniform(0.7, 1.3)
    torso = rng.uniform(0.6, 1.0)
    r_t = rng.uniform(0.12, 0.22)
    root = b.joint(-1, [0, leg_len, 0], "hips", r_t)
    n_sp = int(rng.integers(2, 5))
    spine = b.chain(root, [0, leg_len + 0.15 * torso, 0], direction(0, 88), _seg(rng, 0.75 * torso, n_sp - 1),
                    _taper(r_t, r_t * rng.uniform(0.9, 1.3), n_sp), "spine", jitter_deg=4)
    chest = spine[-1]
    b.blob(spine[0], (b.pos[root] + b.pos[chest]) / 2, [r_t * 1.3, 0.5 * torso, r_t * rng.uniform(0.8, 1.2)])
    _necks_and_heads(b, chest, mods["heads"], rng.uniform(0.1, 0.2) * (3 if mods["long_neck"] else 1),
                     int(rng.integers(1, 3)) + (3 if mods["long_neck"] else 0), 85, rng.uniform(0.12, 0.2),
                     0.45 * r_t)
    arm_len = rng.uniform(0.6, 1.1)
    drop = rng.uniform(-10, 60)  # T-pose (0) to A-pose and lower
    r_a = rng.uniform(0.04, 0.08)
    for side, tag in SIDES:
        sh = b.joint(chest, b.local(chest, side) + [0.6 * r_t, 0.0, 0.0], f"shoulder_{tag}", r_a * 1.2, side)
        arm = b.chain(sh, b.local(sh, side) + [0.8 * r_t, 0, 0], direction(90, -drop + rng.normal(0, 6)),
                      _seg(rng, arm_len, 2), _taper(r_a, 0.8 * r_a, 3), f"arm_{tag}", side, bend_axis=UP,
                      bend_deg=rng.uniform(0, 25), jitter_deg=8, tip=0.12 * arm_len)
        if mods["tentacles"]:
            b.chain(arm[-1], b.local(arm[-1], side) + [0.05, 0, 0], direction(90, -drop),
                    _seg(rng, 0.4 * arm_len, 3), _taper(0.7 * r_a, 0.3 * r_a, 4), f"arm_{tag}_tentacle", side,
                    bend_deg=rng.uniform(-30, 30), tip=0.05)
        _leg(b, root, side, [0.5 * r_t, leg_len - 0.05, 0], leg_len * 0.95, 3 + int(rng.random() < 0.5),
             rng.uniform(0.06, 0.11), rng.uniform(0, 12), rng.uniform(-5, 12), f"leg_{tag}", 0.15 * leg_len)
    if mods["tail"]:
        _tail(b, root, direction(180, rng.uniform(-40, 10)), rng.uniform(0.5, 1.5), int(rng.integers(3, 8)),
              0.6 * r_t, rng.uniform(-10, 15))
    if mods["wings"]:
        _wings(b, chest, rng.uniform(0.8, 1.6), 0.5 * r_a + 0.02, feathered=rng.random() < 0.5)


def quadruped(b: Builder, mods: dict) -> None:
    rng = b.rng
    leg_len = rng.uniform(0.4, 1.2)
    body = rng.uniform(0.8, 1.6)
    r_t = rng.uniform(0.14, 0.3)
    root = b.joint(-1, [0, leg_len + r_t, -0.45 * body], "hips", r_t)
    n_sp = int(rng.integers(3, 6))
    spine = b.chain(root, [0, leg_len + r_t, -0.3 * body], direction(0, rng.uniform(-8, 8)),
                    _seg(rng, 0.75 * body, n_sp - 1), _taper(r_t, r_t * rng.uniform(0.8, 1.2), n_sp), "spine",
                    jitter_deg=3)
    chest = spine[-1]
    b.blob(spine[n_sp // 2], (b.pos[root] + b.pos[chest]) / 2, [r_t * 1.1, r_t * 1.2, 0.55 * body])
    long_neck = mods["long_neck"]
    _necks_and_heads(b, chest, mods["heads"], body * rng.uniform(0.2, 0.35) * (2.5 if long_neck else 1),
                     int(rng.integers(2, 4)) + (3 if long_neck else 0), rng.uniform(20, 50) + (25 if long_neck else 0),
                     rng.uniform(0.12, 0.25), 0.6 * r_t)
    r_l = rng.uniform(0.05, 0.1) * (1 + r_t)
    n_leg = int(rng.integers(3, 5))
    knee = rng.uniform(-10, 10)
    for side, tag in SIDES:
        for where, attach in (("front", chest), ("back", root)):
            a = b.local(attach, side) + [0.6 * r_t, -0.3 * r_t, 0.0]
            bend = knee if where == "front" else -knee - rng.uniform(0, 10)
            _leg(b, attach, side, a, leg_len + 0.2 * r_t, n_leg, r_l, rng.uniform(-3, 8), bend, f"leg_{where}_{tag}",
                 0.12 * leg_len)
    if mods["tail"]:
        _tail(b, root, direction(180, rng.uniform(-50, 40)), rng.uniform(0.3, 1.5) * body, int(rng.integers(2, 10)),
              0.5 * r_t, rng.uniform(-15, 15))
    if mods["wings"]:
        _wings(b, chest, rng.uniform(1.0, 2.0) * body, 0.5 * r_l + 0.02, feathered=rng.random() < 0.5)
    if mods["tentacles"]:
        _tentacles(b, chest, int(rng.integers(2, 5)), 0.5 * body, 0.4 * r_l, rng.uniform(20, 60))


def _arthropod(b: Builder, mods: dict, pairs: int) -> None:
    """Insects (3 leg pairs) and spiders (4): small body, long jointed legs fanning out of the thorax."""
    rng = b.rng
    r_b = rng.uniform(0.12, 0.22)
    leg_len = rng.uniform(0.6, 1.6) * (1.3 if pairs == 4 else 1.0)
    height = rng.uniform(0.15, 0.45) * leg_len
    root = b.joint(-1, [0, height, 0], "thorax", r_b)
    b.blob(root, [0, height, 0], [r_b * 1.2, r_b * 0.9, r_b * rng.uniform(1.2, 1.8)])
    n_abd = int(rng.integers(1, 4))
    abd = b.chain(root, [0, height, -1.2 * r_b], direction(180, rng.uniform(-10, 25)),
                  _seg(rng, rng.uniform(1.5, 3.0) * r_b, n_abd), _taper(r_b, 0.7 * r_b, n_abd + 1), "abdomen",
                  jitter_deg=6)
    big = rng.uniform(1.3, 2.2)
    b.blob(abd[0], b.pos[abd[0]] + [0, 0.2 * r_b, -big * r_b], [big * r_b * 0.8, big * r_b * 0.7, big * r_b])
    head = _head(b, root, direction(0, rng.uniform(-10, 15)), r_b * rng.uniform(0.6, 1.0), "head", jaw=False)
    for side, tag in SIDES:
        if pairs == 3:  # insects carry antennae, spiders pedipalps
            b.chain(head, b.local(head, side) + [0.2 * r_b, 0.2 * r_b, 0.2 * r_b], direction(25, 35),
                    _seg(rng, rng.uniform(0.3, 1.0) * leg_len, 2), _taper(0.025, 0.015, 3), f"antenna_{tag}", side,
                    bend_deg=rng.uniform(-20, 10), tip=0.05 * leg_len)
        else:
            b.chain(head, b.local(head, side) + [0.3 * r_b, -0.2 * r_b, 0.3 * r_b], direction(20, -30),
                    _seg(rng, 0.3 * leg_len, 1), _taper(0.04, 0.03, 2), f"palp_{tag}", side, tip=0.05 * leg_len)
        for k in range(pairs):
            yaw = 90 + (k - (pairs - 1) / 2) * rng.uniform(25, 40)
            lift = rng.uniform(20, 50)
            d = direction(yaw, lift)
            attach = b.local(root, side) + 0.9 * r_b * direction(yaw, 0)
            r_leg = rng.uniform(0.025, 0.05)
            # femur rises, the knee turns the rest of the leg down toward the ground
            b.chain(root, attach, d, _seg(rng, leg_len, 3), _taper(r_leg, 0.5 * r_leg, 4), f"leg{k}_{tag}", side,
                    bend_axis=np.cross(d, UP), bend_deg=-rng.uniform(30, 55), jitter_deg=6, tip=0.1 * leg_len,
                    start_radius=r_leg)
    if mods["tail"]:
        _tail(b, abd[-1], direction(180, rng.uniform(10, 80)), rng.uniform(0.5, 1.2) * leg_len, int(rng.integers(3, 7)),
              0.5 * r_b, rng.uniform(5, 25))


def hexapod(b: Builder, mods: dict) -> None:
    _arthropod(b, mods, 3)


def octopod(b: Builder, mods: dict) -> None:
    _arthropod(b, mods, 4)


def serpent(b: Builder, mods: dict) -> None:
    rng = b.rng
    n = int(rng.integers(8, 22))
    length = rng.uniform(2.0, 5.0)
    r = rng.uniform(0.06, 0.15) * length / 3
    root = b.joint(-1, [0, r, -0.5 * length], "tail_base", r)
    # a sine in the ground plane for the body, optionally rearing up at the front (cobra)
    amp, waves, phase = rng.uniform(0.0, 0.25) * length, rng.uniform(0.5, 2.0), rng.uniform(0, 2 * np.pi)
    rear = rng.random() < 0.4
    ids, seg = [root], length / n
    for i in range(1, n):
        t = i / n
        x = amp * np.sin(2 * np.pi * waves * t + phase)
        y = r + (rng.uniform(0.2, 0.5) * length * max(0.0, (t - 0.75) / 0.25) if rear else 0.0)
        ids.append(b.joint(ids[-1], [x, y, -0.5 * length + t * length], f"body{i}", r * (0.7 + 0.3 * np.sin(np.pi * t)) + 0.3 * r))
    _necks_and_heads(b, ids[-1], mods["heads"], 1.5 * seg, 2, 30 if rear else 0, rng.uniform(1.2, 2.0) * r, 0.8 * r)
    # the tail tapers behind the root
    b.tip(root, b.pos[root] + [0, 0, -seg * rng.uniform(1.0, 3.0)], 0.2 * r)
    if mods["tentacles"]:
        _tentacles(b, ids[-1], int(rng.integers(2, 5)), 3 * seg, 0.4 * r, 30)


def fish(b: Builder, mods: dict) -> None:
    rng = b.rng
    length = rng.uniform(0.8, 2.0)
    height = length * rng.uniform(0.15, 0.5)
    width = height * rng.uniform(0.3, 0.9)
    root = b.joint(-1, [0, 0, 0], "body", 0.3 * width)
    b.blob(root, [0, 0, 0.05 * length], [0.5 * width, 0.5 * height, 0.4 * length])
    head = _head(b, root, FWD, 0.5 * min(height, 0.3 * length), "head", jaw=rng.random() < 0.3)
    n = int(rng.integers(2, 6))
    spine = b.chain(root, [0, 0, -0.15 * length], -FWD, _seg(rng, 0.45 * length, n - 1),
                    _taper(0.4 * width, 0.15 * width, n), "spine", bend_axis=UP, bend_deg=rng.uniform(-12, 12),
                    jitter_deg=4)
    tail = spine[-1]
    fin = height * rng.uniform(0.3, 0.6)
    back = b.pos[tail] - b.pos[spine[-2]]
    back /= np.linalg.norm(back)
    b.blob(tail, b.pos[tail] + 0.4 * fin * back, [0.08 * width + 0.01, fin, 0.5 * fin])  # overlaps the tail joint
    for i, j in enumerate(spine[:-1]):
        b.blob(j, (b.pos[j] + b.pos[spine[i + 1]]) / 2, [0.4 * width * (1 - i / n), 0.4 * height * (1 - i / n),
                                                         0.6 * np.linalg.norm(b.pos[spine[i + 1]] - b.pos[j])])
    if rng.random() < 0.7:
        b.blob(root, [0, height * 0.45, -0.05 * length], [0.05 * width + 0.01, 0.25 * height, 0.25 * length])
    for side, tag in SIDES:
        fin_j = b.joint(root, [0.4 * width, -0.15 * height, 0.1 * length], f"fin_{tag}", 0.1 * width, side)
        b.blob(fin_j, b.local(fin_j, side) + [0.15 * height, -0.05 * height, -0.1 * height],
               [0.2 * height, 0.02 * height + 0.01, 0.12 * height], side=side)
    if mods["tentacles"]:
        _tentacles(b, head, int(rng.integers(2, 5)), 0.4 * length, 0.1 * width + 0.01, 30)


def bird(b: Builder, mods: dict) -> None:
    rng = b.rng
    leg_len = rng.uniform(0.3, 1.0)
    r_t = rng.uniform(0.12, 0.22)
    root = b.joint(-1, [0, leg_len + r_t, 0], "hips", r_t)
    chest = b.chain(root, [0, leg_len + 1.2 * r_t, 0.3 * r_t], direction(0, rng.uniform(20, 60)),
                    _seg(rng, 3 * r_t, 1), _taper(r_t, 1.1 * r_t, 2), "spine")[-1]
    b.blob(root, (b.pos[root] + b.pos[chest]) / 2, [1.1 * r_t, 1.2 * r_t, 2.0 * r_t])
    n_neck = int(rng.integers(2, 4)) + (3 if mods["long_neck"] else 0)
    _necks_and_heads(b, chest, mods["heads"], r_t * rng.uniform(1.0, 2.0) * (2.5 if mods["long_neck"] else 1),
                     n_neck, rng.uniform(50, 80), r_t * rng.uniform(0.5, 0.8), 0.35 * r_t)
    _wings(b, chest, rng.uniform(4, 10) * r_t, rng.uniform(0.25, 0.4) * r_t, feathered=True)
    for side, tag in SIDES:
        _leg(b, root, side, [0.5 * r_t, leg_len + 0.5 * r_t, 0], leg_len, 3, 0.2 * r_t, rng.uniform(0, 8),
             -rng.uniform(10, 30), f"leg_{tag}", 0.3 * leg_len)
    tail = b.chain(root, [0, leg_len + r_t, -1.2 * r_t], direction(180, rng.uniform(-10, 40)),
                   _seg(rng, 1.0 * r_t, 1), _taper(0.5 * r_t, 0.3 * r_t, 2), "tail")[-1]
    fan = rng.uniform(2, 5) * r_t
    b.blob(tail, b.pos[tail] + [0, 0, -0.6 * fan], [0.5 * fan, 0.1 * r_t + 0.01, 0.7 * fan])
    if mods["tentacles"]:
        _tentacles(b, chest, int(rng.integers(2, 4)), 4 * r_t, 0.2 * r_t, 50)


def cephalopod(b: Builder, mods: dict) -> None:
    rng = b.rng
    size = rng.uniform(0.3, 0.7)
    base = size * rng.uniform(0.6, 1.2)
    root = b.joint(-1, [0, base, 0], "base", 0.5 * size)
    mantle = b.joint(root, [0, base + 0.6 * size, -0.1 * size], "mantle", 0.6 * size)
    b.blob(mantle, b.pos[mantle] + [0, 0.5 * size, -0.3 * size],
           [size * rng.uniform(0.6, 1.0), size * rng.uniform(0.8, 1.6), size * rng.uniform(0.6, 1.2)])
    _tentacles(b, root, int(rng.integers(4, 11)), rng.uniform(1.5, 4.0) * size, rng.uniform(0.08, 0.16) * size * 1.5,
               rng.uniform(10, 70))
    if mods["heads"] > 1:
        for k in range(1, mods["heads"]):
            _head(b, mantle, direction(rng.uniform(-60, 60), 40), 0.4 * size, f"head{k}", jaw=False)


PLANS = {
    "biped": biped, "quadruped": quadruped, "hexapod": hexapod, "octopod": octopod,
    "serpent": serpent, "fish": fish, "bird": bird, "cephalopod": cephalopod,
}


def random_modifiers(rng: np.random.Generator, plan: str) -> dict:
    """Optional features: extra heads, long neck, tail, wings, tentacles (each plan uses the ones that fit)."""
    return {
        "heads": int(rng.choice([1, 2, 3], p=[0.8, 0.14, 0.06])),
        "long_neck": bool(rng.random() < 0.25),
        "tail": bool(rng.random() < (0.7 if plan == "quadruped" else 0.3)),
        "wings": bool(rng.random() < 0.15),
        "tentacles": bool(rng.random() < 0.12),
    }


def build(plan: str, rng: np.random.Generator) -> Builder:
    """A filled Builder for ``plan`` (a key of PLANS) with random modifiers; joint 0 is the root."""
    b = Builder(rng)
    PLANS[plan](b, random_modifiers(rng, plan))
    return b
