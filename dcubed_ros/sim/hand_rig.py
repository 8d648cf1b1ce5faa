"""Kinematic LEAP hands in the simulator: actions -> joint targets and base motion -> primitive poses.

Per hand an action is 22 numbers in [-1, 1] (16 joint-position deltas, 3 base translation deltas,
3 base rotation deltas as an axis-angle), or 16 for a fixed base (see DESIGN.md "Contracts"). One env step
moves joints by `joint_delta_rad * a`, clipped to the joint limits, and the base by
`base_translation * a` and `base_rotation_rad * a` (rotation in the world frame about the wrist). Within
the env step the motion is spread linearly over the substeps, and every substep boundary gets its own
forward kinematics, so primitives move smoothly and their velocities at grid nodes are exact.

The hand is placed in the unit-cube domain by a base pose and a scale: a palm-frame point p (metres) sits at
base_R @ (scale * p) + base_t.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..hand import LOWER, UPPER, NUM_JOINTS
from ..hand.rotations import axis_angle_to_matrix
from ..hand.collision import PRIMITIVE_KIND, PRIMITIVE_SIZE, primitive_poses

JOINT_ACTIONS = NUM_JOINTS
BASE_ACTIONS = 6


@dataclass
class HandPlacement:
    """Where one hand starts: side, base pose in the domain, initial joint angles (sim convention)."""
    side: str = "right"
    position: tuple = (0.5, 0.3, 0.5)
    rotation: np.ndarray | None = None  # 3x3; identity when None
    joints: np.ndarray | None = None  # (16,); zeros (open hand) when None


class HandRig:
    """Joint angles and base poses of H hands in each of B environments."""

    def __init__(self, n_envs: int, placements: list[HandPlacement], scale: float, fixed_base: bool,
                 substeps: int, joint_delta_rad: float, base_translation: float, base_rotation_rad: float):
        self.B, self.H, self.S = n_envs, len(placements), substeps
        self.placements = placements
        self.sides = [p.side for p in placements]
        self.scale = float(scale)
        self.fixed_base = bool(fixed_base)
        self.joint_delta = float(joint_delta_rad)
        self.base_translation = 0.0 if fixed_base else float(base_translation)
        self.base_rotation = 0.0 if fixed_base else float(base_rotation_rad)
        self.per_hand = JOINT_ACTIONS + (0 if fixed_base else BASE_ACTIONS)
        self.action_dim = self.H * self.per_hand
        n_prim = len(PRIMITIVE_KIND)
        self.prim_kind = np.tile(PRIMITIVE_KIND, self.H)
        self.prim_size = np.tile(PRIMITIVE_SIZE * self.scale, (self.H, 1))
        self.prim_size[:, 2][self.prim_kind == 0] = 0.0  # capsules use (radius, half length, -)
        self.n_primitives = self.H * n_prim
        self.reset()

    # ------------------------------------------------------------------ state
    def reset(self):
        q = np.stack([np.zeros(NUM_JOINTS) if p.joints is None else np.asarray(p.joints, float)
                      for p in self.placements])
        R = np.stack([np.eye(3) if p.rotation is None else np.asarray(p.rotation, float) for p in self.placements])
        t = np.stack([np.asarray(p.position, float) for p in self.placements])
        self.q = np.broadcast_to(np.clip(q, LOWER, UPPER), (self.B, self.H, NUM_JOINTS)).copy()
        self.base_R = np.broadcast_to(R, (self.B, self.H, 3, 3)).copy()
        self.base_t = np.broadcast_to(t, (self.B, self.H, 3)).copy()

    def get_state(self) -> dict:
        return {"q": self.q.copy(), "base_R": self.base_R.copy(), "base_t": self.base_t.copy()}

    def set_state(self, state: dict):
        self.q = np.broadcast_to(state["q"], (self.B, self.H, NUM_JOINTS)).copy()
        self.base_R = np.broadcast_to(state["base_R"], (self.B, self.H, 3, 3)).copy()
        self.base_t = np.broadcast_to(state["base_t"], (self.B, self.H, 3)).copy()

    # ------------------------------------------------------------------ motion
    def split(self, actions: np.ndarray):
        """(n, action_dim) clipped actions -> joint deltas (n,H,16), translation (n,H,3), rotation (n,H,3)."""
        a = actions.reshape(len(actions), self.H, self.per_hand)
        dq = a[..., :JOINT_ACTIONS] * self.joint_delta
        if self.fixed_base:
            zeros = np.zeros((len(actions), self.H, 3))
            return dq, zeros, zeros
        return dq, a[..., 16:19] * self.base_translation, a[..., 19:22] * self.base_rotation

    def step(self, actions: np.ndarray):
        """Advance the hands of environments 0 .. n - 1 by one env step (actions (n, action_dim), n <= B; the
        others keep their pose, as the simulator leaves them unstepped); return those n environments' primitive
        poses at the S + 1 substep boundaries: R (S+1, n, H*P, 3, 3) and t (S+1, n, H*P, 3) in the domain frame.
        (The batch simulator steps a few of its environments for most rollouts, a scoring rollout one: the
        forward kinematics of the idle ones was a tenth of a plan's time on the two-hand tasks.)
        """
        n = len(actions)
        if not 1 <= n <= self.B:
            raise ValueError(f"the hand rig steps 1 to {self.B} environments, got actions for {n}")
        q, base_t, base_R = self.q[:n], self.base_t[:n], self.base_R[:n]
        dq, dt, daa = self.split(actions)
        q1 = np.clip(q + dq, LOWER, UPPER)
        frac = (np.arange(self.S + 1) / self.S)[:, None, None, None]  # (S+1, 1, 1, 1)
        q_k = q[None] + frac * (q1 - q)[None]  # (S+1, n, H, 16)
        t_k = base_t[None] + frac * dt[None]
        R_k = axis_angle_to_matrix(frac * daa[None]) @ base_R[None]  # (S+1, n, H, 3, 3)
        R, t = self.primitive_world_poses(q_k, R_k, t_k)
        self.q[:n], self.base_t[:n], self.base_R[:n] = q1, t_k[-1], R_k[-1]
        return R, t

    def current_poses(self):
        """Primitive poses of the current state, shaped like one substep boundary: (B, H*P, ...)."""
        R, t = self.primitive_world_poses(self.q[None], self.base_R[None], self.base_t[None])
        return R[0], t[0]

    def primitive_world_poses(self, q, base_R, base_t):
        """q (..., H, 16), base (..., H, 3, 3)/(..., H, 3) -> primitive R (..., H*P, 3, 3), t (..., H*P, 3).
        numpy arrays or torch tensors (differentiable: the differentiable simulator's hands)."""
        concatenate = np.concatenate
        if not isinstance(q, np.ndarray):
            import torch

            concatenate = torch.cat
        Rs, ts = [], []
        for h, side in enumerate(self.sides):
            local = primitive_poses(q[..., h, :], side)  # (..., P, 4, 4) in the palm frame
            bR = base_R[..., h, None, :, :]
            Rs.append(bR @ local[..., :3, :3])
            ts.append((bR @ (self.scale * local[..., :3, 3])[..., None])[..., 0] + base_t[..., h, None, :])
        return concatenate(Rs, -3), concatenate(ts, -2)
