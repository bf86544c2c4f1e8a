"""A scripted pick-and-place expert for LIBERO from the simulator's privileged state.

The task's objects of interest (from its BDDL file) are ``[object, target]``: the expert picks the first and
places it on (or in) the second through the 7-D delta actions of LIBERO's OSC_POSE controller, in waypoints:
above the grasp point, down to it, close, lift, above the target, down, open, up. A proportional controller
drives the end effector to each waypoint while the gripper's yaw turns so that the fingers close along the grasp
direction.

A grasp is a direction ``theta`` (the fingers close along it) and a ``radius``: bowls are taken by the rim, at
``radius`` from their centre on the side ``theta``; other objects at their centre. Which direction works depends
on what stands around the object (a cookie box on one side, a cabinet above a drawer), so ``LiberoEnv`` tries the
candidate grasps in simulation first (cameras off, state restored afterwards) and the recorded episode follows
the first that succeeds: the expert may use the simulator, the policy learning from it may not.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

RIM_RADIUS = {"akita_black_bowl": 0.034, "white_bowl": 0.045, "black_bowl": 0.034}
"""Rim radius (m) of bowl-like objects, grasped by the rim wall; anything else is grasped at its centre."""
APPROACH = 0.15  # height above the grasp / release point to approach from
GRASP_DEPTH = 0.025  # grip-site height above the object's base at the grasp
RELEASE = 0.08  # grip-site height above the target's base when opening
GAIN = 15.0  # action per metre of position error (1.0 = the controller's 5 cm step limit)
YAW_GAIN = 2.0
CENTRE_GRIP = 0.03  # how far below an object's top the fingers close in a centre grasp


@dataclass(frozen=True)
class Grasp:
    theta: float
    radius: float


def _wrap(a: float) -> float:
    return (a + np.pi) % (2 * np.pi) - np.pi


def object_category(name: str) -> str:
    """'akita_black_bowl_1' -> 'akita_black_bowl' (LIBERO names instances <category>_<n>)."""
    head, _, tail = name.rpartition("_")
    return head if tail.isdigit() else name


def body_top(sim, body: str) -> float:
    """World height of the highest point of a body's collision geoms and those of its descendants
    (the geoms' axis-aligned boxes, rotated into the world)."""
    m, d = sim.model, sim.data
    root = m.body_name2id(body)

    def under(b: int) -> bool:
        while b > 0:
            if b == root:
                return True
            b = int(m.body_parentid[b])
        return False

    top = -np.inf
    for g in range(m.ngeom):
        if not under(int(m.geom_bodyid[g])):
            continue
        c, h = m.geom_aabb[g][:3], m.geom_aabb[g][3:]
        rot = d.geom_xmat[g].reshape(3, 3)
        top = max(top, float(d.geom_xpos[g][2] + rot[2] @ c + np.abs(rot[2]) @ h))
    return top


class PickPlaceExpert:
    def __init__(self, obj: str, target: str):
        self.obj, self.target = obj, target
        self.radius = RIM_RADIUS.get(object_category(obj), 0.0)
        self.heights: tuple[float, float] | None = None
        """(object top, target top) above their bases, from the simulator (set by LiberoEnv); None: bowl defaults."""
        self.waypoints: list[tuple[str, np.ndarray | None, float, int]] = []
        self.phase = 0
        self.count = 0
        self.yaw_target = 0.0

    def candidates(self, raw: dict) -> list[Grasp]:
        """Grasp directions, the freest first (distance from the grasp point to the other objects)."""
        angles = np.radians([-90, 90, 180, 0, -135, 135, -45, 45])
        c = raw[f"{self.obj}_pos"][:2]
        others = [v[:2] for k, v in raw.items() if k.endswith("_pos") and "_to_" not in k
                  and not k.startswith(("robot0", self.obj))]

        def free(t: float) -> float:
            q = c + self.radius * np.array([np.cos(t), np.sin(t)])
            return min([float(np.linalg.norm(q - o)) for o in others] + [1.0])

        order = sorted(angles, key=lambda t: -free(t)) if self.radius > 0 else angles[[0, 2, 4, 6]]
        return [Grasp(float(t), self.radius) for t in order]

    def start(self, raw: dict, grasp: Grasp, yaw: float) -> None:
        b, p = raw[f"{self.obj}_pos"].copy(), raw[f"{self.target}_pos"].copy()
        off = grasp.radius * np.array([np.cos(grasp.theta), np.sin(grasp.theta), 0.0])
        up = np.array([0.0, 0.0, 1.0])
        g_h, r_h, approach = GRASP_DEPTH, RELEASE, APPROACH  # grip-site heights above the object's / target's base
        if self.heights is not None and grasp.radius == 0:  # a centre grasp: close a little below the top
            obj_h, tgt_h = self.heights
            g_h = max(obj_h - CENTRE_GRIP, 0.0)  # flat objects (a cream cheese box): at their centre
            r_h = tgt_h + obj_h - g_h + 0.02  # the object's bottom just above the target's top
            approach = g_h + APPROACH
        lift = approach + 0.03
        carry = max(b[2], p[2] + r_h - RELEASE) + lift - p[2]  # carry high over both, then descend
        self.waypoints = [("move", b + off + approach * up, -1.0, 120), ("move", b + off + g_h * up, -1.0, 120),
                          ("hold", None, 1.0, 15), ("move", b + off + lift * up, 1.0, 120),
                          ("move", p + off + carry * up, 1.0, 120), ("move", p + off + r_h * up, 1.0, 120),
                          ("hold", None, -1.0, 10), ("move", p + off + (r_h + 0.10) * up, -1.0, 120)]
        self.base_z = float(b[2])
        self.yaw_target = min((grasp.theta, grasp.theta + np.pi, grasp.theta - np.pi), key=lambda t: abs(_wrap(t - yaw)))
        self.phase, self.count = 0, 0

    def act(self, raw: dict, yaw: float) -> np.ndarray:
        rz = float(np.clip(YAW_GAIN * _wrap(self.yaw_target - yaw), -1, 1))
        while self.phase < len(self.waypoints):
            kind, tgt, g, limit = self.waypoints[self.phase]
            if kind == "move":
                err = tgt - raw["robot0_eef_pos"]
                tol = 0.008 if tgt[2] < self.base_z + 0.05 else 0.02
                if (np.linalg.norm(err) < tol and abs(rz) < 0.1) or self.count >= limit:
                    self.phase, self.count = self.phase + 1, 0
                    continue
                self.count += 1
                return np.concatenate([np.clip(GAIN * err, -1, 1), [0.0, 0.0, rz], [g]]).astype(np.float32)
            if self.count >= limit:
                self.phase, self.count = self.phase + 1, 0
                continue
            self.count += 1
            return np.array([0, 0, 0, 0, 0, rz, g], dtype=np.float32)
        return np.array([0, 0, 0, 0, 0, 0, -1.0], dtype=np.float32)  # done: stay, gripper open
