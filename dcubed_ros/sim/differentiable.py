"""The simulator as a differentiable torch function: actions (B, T, A) -> final particles (B, N, 3).

    dsim = DifferentiableSimulator(scene, n_envs=1, profile="quick")
    actions = torch.zeros(1, 150, 22, dtype=torch.float64, requires_grad=True)
    x = dsim.final_particles(actions)      # torch (B, N, 3)
    loss(x).backward()                     # actions.grad: through the MPM and the hand kinematics

Two halves, as DexDeform's torch bridge: the hands are kinematic, so actions -> primitive poses at every
substep boundary is torch code (HandRig.step written with torch ops, through the differentiable FK), and
poses -> particles is the Taichi program diff_mpm.py, wrapped in a torch.autograd.Function.

Memory is checkpointed per env step: the forward pass keeps only the state at the start of every env step
(about 43 floats per particle); the backward pass re-simulates one env step at a time from its checkpoint
and differentiates its substeps in reverse. A backward pass therefore costs about two forward passes of
simulation plus the gradient kernels.
"""
from __future__ import annotations

import numpy as np
import torch

from ..hand import LOWER, UPPER
from ..hand.rotations import axis_angle_to_matrix_torch
from . import backend
from .hand_rig import JOINT_ACTIONS
from .simulator import Scene, build_hands_and_mpm


class DifferentiableSimulator:
    """B environments of one scene whose final state is differentiable in the actions."""

    def __init__(self, scene: Scene, n_envs: int = 1, profile: str = "quick", arch: str | None = None,
                 sim_overrides: dict | None = None):
        from .diff_mpm import DiffMPM  # Taichi kernels are defined on import; start the backend first

        self.arch = backend.init(arch)
        self.scene, self.B, self.profile = scene, int(n_envs), profile
        self.N = len(scene.particles)
        self.hands, self.mpm = build_hands_and_mpm(DiffMPM, scene, self.B, profile, sim_overrides)
        self.S = self.mpm.S
        self.rest = self.mpm.rest_state(scene.particles)

    @property
    def action_dim(self) -> int:
        return self.hands.action_dim

    def close(self):
        self.mpm.destroy()

    # ------------------------------------------------------------------ hands (torch)
    def primitive_poses(self, actions: torch.Tensor):
        """Actions (B, T, A) -> primitive poses R (T, S+1, B, P, 3, 3), t (T, S+1, B, P, 3) at every substep
        boundary, from the scene's initial hand state: HandRig.step, differentiable (float64)."""
        rig, S = self.hands, self.S
        B, T, _ = actions.shape
        a = actions.to(torch.float64).clamp(-1.0, 1.0).reshape(B, T, rig.H, rig.per_hand).transpose(0, 1)
        lower, upper = torch.as_tensor(LOWER), torch.as_tensor(UPPER)
        q = [torch.as_tensor(rig.q)]
        for k in range(T):  # joints move by their deltas, clipped to the limits step by step
            q.append(torch.minimum(torch.maximum(q[-1] + a[k, ..., :JOINT_ACTIONS] * rig.joint_delta, lower), upper))
        q = torch.stack(q)  # (T+1, B, H, 16)
        frac = (torch.arange(S + 1, dtype=torch.float64) / S).reshape(1, S + 1, 1, 1, 1)
        q_k = q[:-1, None] + frac * (q[1:] - q[:-1])[:, None]  # (T, S+1, B, H, 16)
        R0, t0 = torch.as_tensor(rig.base_R), torch.as_tensor(rig.base_t)
        if rig.fixed_base:
            R_k = R0.expand(T, S + 1, *R0.shape)
            t_k = t0.expand(T, S + 1, *t0.shape)
        else:
            step_t = a[..., 16:19] * rig.base_translation  # (T, B, H, 3)
            step_aa = a[..., 19:22] * rig.base_rotation
            t_start = t0 + torch.cat([torch.zeros_like(step_t[:1]), torch.cumsum(step_t, 0)[:-1]])
            R_start = [R0]
            for k in range(T - 1):  # rotations compose in the world frame, about the wrist
                R_start.append(axis_angle_to_matrix_torch(step_aa[k]) @ R_start[-1])
            R_start = torch.stack(R_start)  # (T, B, H, 3, 3)
            t_k = t_start[:, None] + frac * step_t[:, None]
            R_k = axis_angle_to_matrix_torch(frac * step_aa[:, None]) @ R_start[:, None]
        return rig.primitive_world_poses(q_k, R_k, t_k)

    # ------------------------------------------------------------------ rollout
    def final_particles(self, actions: torch.Tensor) -> torch.Tensor:
        """Final particles (B, N, 3) of actions (B, T, A) from the scene's initial state; differentiable."""
        if actions.ndim != 3 or actions.shape[0] != self.B or actions.shape[2] != self.action_dim:
            raise ValueError(f"actions must be shaped (B={self.B}, T, {self.action_dim}), got {tuple(actions.shape)}")
        if not torch.all(torch.isfinite(actions)):
            raise ValueError("non-finite action")
        if self.hands.n_primitives == 0:
            raise ValueError("a scene without hands has nothing to differentiate")
        R, t = self.primitive_poses(actions)
        return _Rollout.apply(R, t, self)

    def _forward(self, R: np.ndarray, t: np.ndarray):
        """Simulate env step after env step; returns the final particles and the start state of each step."""
        checkpoints, state = [], self.rest
        for k in range(len(R)):
            checkpoints.append(state)
            self.mpm.load(state)
            self.mpm.set_primitive_poses(R[k], t[k])
            self.mpm.forward()
            state = self.mpm.save()
        if not (np.all(np.isfinite(state["x"])) and np.all(np.isfinite(state["v"]))):
            raise FloatingPointError(f"differentiable simulation became non-finite in scene {self.scene.name!r}")
        return state["x"], checkpoints

    def _backward(self, grad_x: np.ndarray, R: np.ndarray, t: np.ndarray, checkpoints):
        gR, gt = np.zeros(R.shape, np.float32), np.zeros(t.shape, np.float32)
        grads = {"x": grad_x}
        for k in reversed(range(len(R))):
            if k < len(R) - 1:  # the last env step's history is still in the fields from the forward pass
                self.mpm.load(checkpoints[k])
                self.mpm.set_primitive_poses(R[k], t[k])
                self.mpm.forward()
            self.mpm.zero_grads()
            self.mpm.set_end_grads(grads)
            self.mpm.backward()
            grads = self.mpm.start_grads()
            gR[k], gt[k] = self.mpm.pose_grads()
        return gR, gt


class _Rollout(torch.autograd.Function):
    """Primitive poses -> final particles through the Taichi MPM (checkpointed per env step)."""

    @staticmethod
    def forward(ctx, R, t, sim: DifferentiableSimulator):
        Rn = R.detach().cpu().numpy().astype(np.float32)
        tn = t.detach().cpu().numpy().astype(np.float32)
        x, checkpoints = sim._forward(Rn, tn)
        ctx.sim, ctx.poses, ctx.checkpoints = sim, (Rn, tn), checkpoints
        ctx.dtype = R.dtype
        return torch.from_numpy(x).to(torch.float64)

    @staticmethod
    def backward(ctx, grad_x):
        Rn, tn = ctx.poses
        gR, gt = ctx.sim._backward(grad_x.detach().cpu().numpy().astype(np.float32), Rn, tn, ctx.checkpoints)
        ctx.checkpoints = None
        return torch.from_numpy(gR).to(ctx.dtype), torch.from_numpy(gt).to(ctx.dtype), None


def make_differentiable_simulator(task: str, profile: str = "quick", n_envs: int = 1, arch: str | None = None,
                                  base: str = "free"):
    """The differentiable simulator of a benchmark task (same scene and settings as make_simulator)."""
    from .tasks import build_scene, get_task

    spec = get_task(task, base)
    return DifferentiableSimulator(build_scene(spec, profile), n_envs, profile, arch)
