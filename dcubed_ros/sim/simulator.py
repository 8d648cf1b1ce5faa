"""The simulator optimisers talk to: B environments of dough and LEAP hands, stepped by actions.

    sim = Simulator(scene, n_envs=8, profile="quick")
    sim.reset()
    final = sim.rollout(actions)        # actions (B, T, action_dim) in [-1, 1] -> particles (B, N, 3)
    state = sim.get_state()             # branch: set_state(state) puts one saved state in every env
    sim.rollout(actions[:3])            # fewer than B rows: only environments 0..2 are stepped (and paid for)

Actions are clipped to [-1, 1] (as DexDeform does); NaN or infinite actions, or a wrong shape, are refused
before any kernel runs.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .. import config
from . import backend
from .hand_rig import HandPlacement, HandRig


@dataclass
class Scene:
    """Everything that defines one task's initial state (shared by all B environments)."""
    particles: np.ndarray  # (N, 3) float32 in the unit cube
    youngs_modulus: float = 4000.0
    poisson_ratio: float = 0.2
    yield_stress: float = 250.0
    gravity: tuple = (0.0, -10.0, 0.0)  # before the x30 scale
    hands: list[HandPlacement] = field(default_factory=list)
    hand_scale: float = 2.0
    hand_friction: float = 0.9
    fixed_base: bool = False
    name: str = "scene"


def substeps_and_dt(sim_cfg: dict, scene: Scene) -> tuple[int, float]:
    """Substeps per env step and their length. A profile that gives `substeps` (and `dt`) uses them; one that
    gives `courant` sizes the substep by the scene's material: explicit MPM is stable while the dough's
    elastic wave crosses less than a cell per substep, dt <= courant * dx / c with c = sqrt((lambda + 2 mu) /
    rho) (rho = 1), and the env step (`env_step_s`) is split into the fewest substeps that keep that bound.
    At courant 0.5 on the quick grid (1/48): E = 4000 (Folding, Wrap, Flip, Rope) takes 13 substeps, E = 40000
    (Bun, Dumpling) 41. The hand moves 4x slower than that wave (at most 0.12 cell per substep, docs/sim.md)."""
    if "substeps" in sim_cfg:
        return int(sim_cfg["substeps"]), float(sim_cfg["dt"])
    from .material import lame_parameters

    mu, lam = lame_parameters(scene.youngs_modulus, scene.poisson_ratio)
    wave_speed = float(np.sqrt(lam + 2.0 * mu))  # density 1
    max_dt = float(sim_cfg["courant"]) / int(sim_cfg["n_grid"]) / wave_speed
    env_step = float(sim_cfg["env_step_s"])
    substeps = int(np.ceil(env_step / max_dt - 1e-9))
    return substeps, env_step / substeps


def build_hands_and_mpm(mpm_cls, scene: Scene, n_envs: int, profile: str, sim_overrides: dict | None = None):
    """The hand rig and an MPM program of a scene from the profile's settings, with material and hand geometry
    set: what Simulator (mpm_cls = MPMBatch) and DifferentiableSimulator (DiffMPM) share."""
    settings = config.profile(profile)
    sim_cfg = config.deep_update(settings["sim"], sim_overrides or {})
    act = settings["action"]
    substeps, dt = substeps_and_dt(sim_cfg, scene)
    hands = HandRig(n_envs, scene.hands, scene.hand_scale, scene.fixed_base, substeps, act["joint_delta_rad"],
                    act["base_translation"], act["base_rotation_rad"])
    mpm = mpm_cls(n_envs, len(scene.particles), int(sim_cfg["n_grid"]), hands.n_primitives, substeps,
                  dt, scene.gravity, sim_cfg["gravity_scale"], sim_cfg["bound"],
                  sim_cfg["ground_friction"], sim_cfg["softness"], sim_cfg["particle_volume"],
                  sim_cfg["min_singular_value"], sim_cfg["contact_margin_cells"],
                  contact_blend_power=dt / float(sim_cfg.get("contact_dt", dt)))
    mpm.set_material(scene.youngs_modulus, scene.poisson_ratio, scene.yield_stress)
    mpm.set_primitive_geometry(hands.prim_kind, hands.prim_size, scene.hand_friction)
    return hands, mpm


class Simulator:
    def __init__(self, scene: Scene, n_envs: int = 1, profile: str = "quick", arch: str | None = None,
                 sim_overrides: dict | None = None):
        from .mpm import MPMBatch  # Taichi kernels are defined on import; start the backend first

        self.arch = backend.init(arch)
        self.profile, self.scene, self.B = profile, scene, int(n_envs)
        particles = np.asarray(scene.particles, dtype=np.float32)
        if particles.ndim != 2 or particles.shape[1] != 3 or len(particles) == 0:
            raise ValueError(f"scene particles must be (N, 3) with N > 0, got {particles.shape}")
        self.N = len(particles)
        self.hands, self.mpm = build_hands_and_mpm(MPMBatch, scene, self.B, profile, sim_overrides)
        self._active = self.B  # environments the MPM steps (MPMBatch.set_active)
        self.substeps, self.dt, self.n_grid = self.mpm.S, self.mpm.dt, self.mpm.n_grid
        self.steps_taken = 0
        self.reset()

    @property
    def action_dim(self) -> int:
        return self.hands.action_dim

    def close(self):
        self.mpm.destroy()

    # ------------------------------------------------------------------ state
    def reset(self):
        self.mpm.set_particles(self.scene.particles)
        self.hands.reset()
        self.steps_taken = 0

    def get_state(self) -> dict:
        """Particles and hands of all B environments (numpy copies)."""
        s = self.mpm.get_state()
        s.update({"hand_" + k: v for k, v in self.hands.get_state().items()})
        return s

    def set_state(self, state: dict):
        """Restore a saved state; a state saved with one environment (leading axis 1) fills all B."""
        parts = {}
        for k in self.mpm.STATE:
            a = np.asarray(state[k])
            parts[k] = np.broadcast_to(a, (self.B,) + a.shape[1:])
        self.mpm.set_state(parts)
        self.hands.set_state({k: state["hand_" + k] for k in ("q", "base_R", "base_t")})

    @staticmethod
    def select(state: dict, env: int) -> dict:
        """One environment of a saved state, kept with a leading axis of 1 (to broadcast with set_state)."""
        return {k: v[env:env + 1].copy() for k, v in state.items()}

    def particles(self) -> np.ndarray:
        return self.mpm.x.to_numpy()

    # ------------------------------------------------------------------ stepping
    def check_actions(self, actions, n_steps: int | None = None) -> np.ndarray:
        """Validate and clip actions shaped (n, T, A) (or (n, A) for one step), n <= B environments; errors say
        what is wrong."""
        a = np.asarray(actions, dtype=np.float64)
        if a.ndim == 2 and n_steps is None:
            a = a[:, None, :]
        if a.ndim != 3 or not 1 <= a.shape[0] <= self.B or a.shape[2] != self.action_dim:
            raise ValueError(f"actions must be shaped (n <= B={self.B}, T, {self.action_dim}) for "
                             f"{len(self.scene.hands)} hand(s){' with a fixed base' if self.scene.fixed_base else ''}, "
                             f"got {a.shape}")
        if not np.all(np.isfinite(a)):
            env, step, dim = np.argwhere(~np.isfinite(a))[0]
            raise ValueError(f"non-finite action (env {env}, step {step}, dim {dim}): {a[env, step, dim]}")
        return np.clip(a, -1.0, 1.0)

    def step(self, actions):
        """One env step of environments 0 .. n - 1 with actions (n, A), n <= B."""
        a = self.check_actions(actions)
        self._activate(len(a))
        self._step(a[:, 0])

    def _activate(self, n: int):
        """Step environments 0 .. n - 1 only (the MPM's cost and the hand rig's follow n)."""
        if n != self._active:
            self.mpm.set_active(n)
            self._active = n

    def _step(self, a: np.ndarray):
        """One env step of the active environments with their actions (n, A)."""
        if self.hands.n_primitives:
            R, t = self.hands.step(a)
            self.mpm.set_primitive_poses(R, t)
        self.mpm.advance()
        self.steps_taken += 1

    def rollout(self, actions, record_every: int = 0, callback=None):
        """Run actions (n, T, A), n <= B, in environments 0 .. n - 1 from the current state (the others are
        not stepped and cost nothing).

        Returns the final particles (n, N, 3); with record_every=k also a list of particle arrays after every
        k-th step (and the last). `callback(step, sim)` runs after each step (progress bars, rendering).
        """
        a = self.check_actions(actions, n_steps=np.shape(actions)[1] if np.ndim(actions) == 3 else None)
        n = len(a)
        self._activate(n)
        frames = []
        for i in range(a.shape[1]):
            self._step(a[:, i])
            if callback is not None:
                callback(i, self)
            if record_every and ((i + 1) % record_every == 0 or i + 1 == a.shape[1]):
                frames.append(self.particles()[:n])
        final = self.particles()[:n]
        # (g2p clamps positions into the domain, which would hide a NaN there; velocities show it)
        if not (np.all(np.isfinite(final)) and np.all(np.isfinite(self.mpm.v.to_numpy()[:n]))):
            raise FloatingPointError(f"simulation became non-finite in scene {self.scene.name!r}")
        return (final, frames) if record_every else final

    def primitive_poses(self):
        """Current hand primitive poses (B, H*P, 3, 3) and (B, H*P, 3): for rendering and tests."""
        return self.hands.current_poses()

    def render(self, env: int = 0, views=("front", "top"), size=(400, 400), title: str | None = None):
        """An image (BGR uint8) of environment `env`: dough and hand from fixed cameras."""
        from .render import render_views

        prim = None
        if self.hands.n_primitives:
            R, t = self.primitive_poses()
            prim = (R[env], t[env], self.hands.prim_kind, self.hands.prim_size)
        return render_views(self.particles()[env], prim, views, size, title)
