"""The MPM program again, differentiable: one env step of B environments with its substep history kept,
so Taichi's autodiff can run it backwards.

The physics is mpm.py's, term for term (the shared pieces live in contact.py and material.py): what
differs is the bookkeeping autodiff needs.

  * Every particle quantity has a substep axis 0..S over one env step (S substeps), and each kernel
    reads substep s and writes s + 1, so no value is overwritten before its gradient is taken.
  * The grid is dense and not kept: the backward pass of substep s runs p2g and the grid update of that
    substep again (cheap) before differentiating them (DiffTaichi's recompute-the-grid scheme). Only the
    block of nodes the env step's particles touch is cleared and updated (one block per env step, checked
    against the particles' whole history after the step, and the step run again if they left it: `forward`).
  * Contact is one small kernel per primitive (autodiff of one kernel over all of them took minutes to
    compile unrolled, and crashed as a loop), run only over the nodes that primitive can reach during the
    env step, and only for primitives near the dough. Primitive pi writes the node's velocity to stage
    pi + 1 and reads it from the stage of the last earlier primitive whose block holds the node (`source`,
    an integer map per env step), so no kernel copies the nodes a primitive does not touch.
  * Longer horizons are checkpointed by the caller (differentiable.py): one env step is the window that is
    re-simulated during the backward pass, from a saved start state.
  * The SVD of the trial deformation is not differentiated by autodiff. `deform_grad` is written by hand
    from the derivative of isotropic matrix functions, in the pairwise form whose denominators are
    sigma_i + sigma_j and a divided difference (stable when singular values coincide, as at rest),
    instead of the textbook 1 / (sigma_i^2 - sigma_j^2).

State per particle at a substep boundary: x, v, C (APIC), F (after the return mapping) and its rotation R
and volume ratio J, which the next p2g turns into stress. `V_warm` (the SVD's warm start) makes the forward
pass repeat bit for bit when a window is re-simulated.
"""
import numpy as np
import taichi as ti

from . import backend
from .contact import MIN_NODE_MASS_FRACTION, bspline_weights, gather, primitive_contact, primitive_reach, walls
from .material import corotated_stress, lame_parameters, von_mises, von_mises_jacobian
from .svd3 import svd3

STATE = ("x", "v", "C", "F", "R", "J", "V_warm")  # what a checkpoint holds (see `save`)
PAIRS = ((0, 1), (0, 2), (1, 2))


def _kernel_bounds(lo, hi) -> tuple:
    """A block [lo, hi) as the kernels take it: i0, i1, j0, j1, k0, k1."""
    return tuple(int(v) for pair in zip(lo, hi) for v in pair)


@ti.data_oriented
class DiffMPM:
    def __init__(self, n_envs: int, n_particles: int, n_grid: int, n_primitives: int, substeps: int, dt: float,
                 gravity=(0.0, -10.0, 0.0), gravity_scale: float = 30.0, bound: int = 3,
                 ground_friction: float = 500.0, softness: float = 666.0, particle_volume: float = 6.1035e-5,
                 min_singular_value: float = 0.05, contact_margin_cells: float = 0.0,
                 contact_blend_power: float = 1.0):
        self.B, self.N, self.n_grid, self.S = n_envs, n_particles, n_grid, substeps
        self.n_primitives, self.P = n_primitives, max(n_primitives, 1)
        # claimed from Taichi's CUDA pool before anything is allocated (backend.py): a clear error, not a kernel assert
        self._claim = backend.claim_device_memory(
            f"a differentiable simulator of B={n_envs} environments x {n_particles} particles on a {n_grid}^3 grid "
            f"({substeps} substeps kept)", self.device_bytes(n_envs, n_particles, n_grid, self.P, substeps))
        self.dt, self.dx, self.inv_dx = float(dt), 1.0 / n_grid, float(n_grid)
        self.bound, self.sticky_floor = int(bound), float(ground_friction) >= 99.0
        self.softness, self.min_sigma = float(softness), float(min_singular_value)
        self.p_vol = self.p_mass = float(particle_volume)  # density 1
        self.min_node_mass = MIN_NODE_MASS_FRACTION * self.p_mass
        self.stress_scale = -self.dt * self.p_vol * 4.0 * self.inv_dx * self.inv_dx
        self.contact_margin = float(contact_margin_cells) * self.dx
        self.contact_blend_power = float(contact_blend_power)  # (dt / contact_dt): contact.primitive_contact
        self.serial_scatter = backend.serial_scatter()  # CPU: plain adds; CUDA: float atomics (not reproducible)
        self.x_lo, self.x_hi = self.bound * self.dx, 1.0 - self.bound * self.dx  # particles stay inside the walls

        fb = ti.FieldsBuilder()
        B, N, S, G, P = self.B, self.N, self.S, n_grid, self.P
        vec, mat = (lambda: ti.Vector.field(3, ti.f32, needs_grad=True)), (lambda: ti.Matrix.field(3, 3, ti.f32, needs_grad=True))
        self.x, self.v, self.C, self.F, self.R = vec(), vec(), mat(), mat(), mat()
        self.J = ti.field(ti.f32, needs_grad=True)
        fb.dense(ti.ijk, (S + 1, B, N)).place(self.x, self.v, self.C, self.F, self.R, self.J)
        self.F_trial = mat()  # (I + dt C) F before the return mapping
        self.U = ti.Matrix.field(3, 3, ti.f32)
        self.sig = ti.Vector.field(3, ti.f32)
        self.V = ti.Matrix.field(3, 3, ti.f32)
        fb.dense(ti.ijk, (S, B, N)).place(self.F_trial, self.U, self.sig, self.V)
        self.V_warm = ti.Matrix.field(3, 3, ti.f32)
        fb.dense(ti.ij, (B, N)).place(self.V_warm)
        self.grid_v_in, self.grid_v_out = vec(), vec()  # momentum after p2g; velocity after the grid update
        self.grid_m = ti.field(ti.f32, needs_grad=True)
        fb.dense(ti.ijkl, (B, G, G, G)).place(self.grid_v_in, self.grid_v_out, self.grid_m)
        # velocity after each primitive's contact: one small kernel per primitive keeps autodiff's code small
        # (one kernel looping over all primitives took minutes to compile unrolled, and crashed as a loop)
        self.grid_v_stage = vec()
        fb.dense(ti.axes(0, 1, 2, 3, 4), (P + 1, B, G, G, G)).place(self.grid_v_stage)
        self.box = ti.Vector.field(3, ti.i32)  # nodes the particles of an env step touch: [lo, hi)
        fb.dense(ti.i, 2).place(self.box)
        self.prim_box = ti.Vector.field(3, ti.i32)  # nodes primitive pi can reach this env step: [lo, hi)
        fb.dense(ti.ij, (P, 2)).place(self.prim_box)
        self.source = ti.field(ti.i32)  # source[pi, node]: the stage primitive pi (pi = P: the walls) reads
        fb.dense(ti.ijkl, (P + 1, G, G, G)).place(self.source)
        self.env_box = None  # the active box of the env step in the fields (see `forward`)
        self.prim_boxes = []  # (pi, box) of the primitives that can touch the dough this env step
        self.box_pad = 2  # cells by which the box of the env step's start positions is grown
        self.reruns = 0  # env steps run again because a particle left the block (see `forward`)
        self.mu, self.lam, self.yield_stress = ti.field(ti.f32), ti.field(ti.f32), ti.field(ti.f32)
        self.gravity = ti.Vector.field(3, ti.f32)
        fb.dense(ti.i, B).place(self.mu, self.lam, self.yield_stress, self.gravity)
        self.prim_kind, self.prim_mu, self.prim_reach = ti.field(ti.i32), ti.field(ti.f32), ti.field(ti.f32)
        self.prim_size = ti.Vector.field(3, ti.f32)
        fb.dense(ti.i, P).place(self.prim_kind, self.prim_size, self.prim_mu, self.prim_reach)
        self.prim_R, self.prim_t = mat(), vec()
        fb.dense(ti.ijk, (S + 1, B, P)).place(self.prim_R, self.prim_t)
        fb.lazy_grad()
        self._tree = fb.finalize()
        self.gravity.from_numpy(np.broadcast_to(np.asarray(gravity, np.float32) * gravity_scale, (B, 3)).copy())

    def destroy(self):
        if self._tree is not None:
            self._tree.destroy()
            self._tree = None
            backend.release_device_memory(self._claim)

    @staticmethod
    def device_bytes(B: int, N: int, G: int, P: int, S: int) -> int:
        """Estimated bytes of the fields (all dense; a field with gradients counts twice)."""
        G3 = G ** 3
        floats = ((S + 1) * B * N * 2 * (3 + 3 + 27 + 1)  # x, v, C, F, R, J and their gradients
                  + S * B * N * (2 * 9 + 21) + B * N * 9  # F_trial (+ grad), U, sig, V; V_warm
                  + B * G3 * 2 * 7 + (P + 1) * B * G3 * 2 * 3 + (P + 1) * G3  # grids, contact stages, source
                  + (S + 1) * B * P * 2 * 12 + B * 6 + P * 6)  # primitive poses (+ grad), material, primitives
        return 4 * floats

    # ------------------------------------------------------------------ set-up
    def set_material(self, youngs_modulus, poisson_ratio, yield_stress):
        mu, lam = lame_parameters(youngs_modulus, poisson_ratio)
        for field, value in ((self.mu, mu), (self.lam, lam), (self.yield_stress, yield_stress)):
            field.from_numpy(np.broadcast_to(np.asarray(value, np.float32), (self.B,)).copy())

    def set_primitive_geometry(self, kinds, sizes, friction):
        if self.n_primitives == 0:
            return
        kinds, sizes = np.asarray(kinds, np.int32), np.asarray(sizes, np.float32)
        self.prim_kind.from_numpy(kinds)
        self.prim_size.from_numpy(sizes)
        self.prim_reach_host = primitive_reach(kinds, sizes, self.contact_margin, self.softness)
        self.prim_reach.from_numpy(self.prim_reach_host)
        self.prim_mu.from_numpy(np.broadcast_to(np.asarray(friction, np.float32), (self.P,)).copy())

    def set_primitive_poses(self, R: np.ndarray, t: np.ndarray):
        """Poses at the S + 1 substep boundaries of the env step: R (S+1, B, P, 3, 3), t (S+1, B, P, 3)."""
        if self.n_primitives:
            self.prim_R.from_numpy(np.ascontiguousarray(R, np.float32))
            self.prim_t.from_numpy(np.ascontiguousarray(t, np.float32))
            # a node is within reach of a primitive at substep s when |x_node - t_s|^2 <= reach: the nodes
            # within reach at some substep of this env step, per primitive, as [lo, hi) in grid indices
            r = np.sqrt(self.prim_reach_host)[:, None]
            t = np.asarray(t, np.float64)[:-1].reshape(-1, self.n_primitives, 3)
            self.prim_reach_box = (np.floor((t.min(0) - r) * self.inv_dx).astype(int),
                                   np.floor((t.max(0) + r) * self.inv_dx).astype(int) + 1)

    # ------------------------------------------------------------------ state at substep 0 / S
    def rest_state(self, x: np.ndarray) -> dict:
        """The state of dough at rest at positions x (N, 3), for every environment."""
        B, N = self.B, self.N
        eye = np.broadcast_to(np.eye(3, dtype=np.float32), (B, N, 3, 3))
        return {"x": np.broadcast_to(np.asarray(x, np.float32), (B, N, 3)).copy(),
                "v": np.zeros((B, N, 3), np.float32), "C": np.zeros((B, N, 3, 3), np.float32),
                "F": eye.copy(), "R": eye.copy(), "J": np.ones((B, N), np.float32), "V_warm": eye.copy()}

    def load(self, state: dict):
        """Put a saved state (arrays shaped (B, N, ...)) at substep 0."""
        self._load(*(np.ascontiguousarray(state[k], np.float32) for k in STATE))

    @ti.kernel
    def _load(self, x: ti.types.ndarray(), v: ti.types.ndarray(), C: ti.types.ndarray(), F: ti.types.ndarray(),
              R: ti.types.ndarray(), J: ti.types.ndarray(), Vw: ti.types.ndarray()):
        for b, p in ti.ndrange(self.B, self.N):
            for i in ti.static(range(3)):
                self.x[0, b, p][i] = x[b, p, i]
                self.v[0, b, p][i] = v[b, p, i]
                for j in ti.static(range(3)):
                    self.C[0, b, p][i, j] = C[b, p, i, j]
                    self.F[0, b, p][i, j] = F[b, p, i, j]
                    self.R[0, b, p][i, j] = R[b, p, i, j]
                    self.V_warm[b, p][i, j] = Vw[b, p, i, j]
            self.J[0, b, p] = J[b, p]

    def save(self) -> dict:
        """The state at substep S (the end of the env step), as numpy arrays shaped (B, N, ...)."""
        B, N = self.B, self.N
        out = {"x": np.empty((B, N, 3), np.float32), "v": np.empty((B, N, 3), np.float32),
               "C": np.empty((B, N, 3, 3), np.float32), "F": np.empty((B, N, 3, 3), np.float32),
               "R": np.empty((B, N, 3, 3), np.float32), "J": np.empty((B, N), np.float32),
               "V_warm": np.empty((B, N, 3, 3), np.float32)}
        self._save(*(out[k] for k in STATE))
        return out

    @ti.kernel
    def _save(self, x: ti.types.ndarray(), v: ti.types.ndarray(), C: ti.types.ndarray(), F: ti.types.ndarray(),
              R: ti.types.ndarray(), J: ti.types.ndarray(), Vw: ti.types.ndarray()):
        S = self.S
        for b, p in ti.ndrange(self.B, self.N):
            for i in ti.static(range(3)):
                x[b, p, i] = self.x[S, b, p][i]
                v[b, p, i] = self.v[S, b, p][i]
                for j in ti.static(range(3)):
                    C[b, p, i, j] = self.C[S, b, p][i, j]
                    F[b, p, i, j] = self.F[S, b, p][i, j]
                    R[b, p, i, j] = self.R[S, b, p][i, j]
                    Vw[b, p, i, j] = self.V[S - 1, b, p][i, j]
            J[b, p] = self.J[S, b, p]

    # ------------------------------------------------------------------ gradients at substep 0 / S
    GRAD_SHAPES = {"x": (3,), "v": (3,), "C": (3, 3), "F": (3, 3), "R": (3, 3), "J": ()}  # per particle
    GRAD_STATE = tuple(GRAD_SHAPES)

    @ti.kernel
    def zero_grads(self):
        """Every gradient of the env step's history to zero, in one pass (nine `fill`s took ~3x as long)."""
        for s, b, p in ti.ndrange(self.S + 1, self.B, self.N):
            self.x.grad[s, b, p] = ti.Vector.zero(ti.f32, 3)
            self.v.grad[s, b, p] = ti.Vector.zero(ti.f32, 3)
            self.C.grad[s, b, p] = ti.Matrix.zero(ti.f32, 3, 3)
            self.F.grad[s, b, p] = ti.Matrix.zero(ti.f32, 3, 3)
            self.R.grad[s, b, p] = ti.Matrix.zero(ti.f32, 3, 3)
            self.J.grad[s, b, p] = 0.0
            if s < self.S:
                self.F_trial.grad[s, b, p] = ti.Matrix.zero(ti.f32, 3, 3)
        for s, b, pi in ti.ndrange(self.S + 1, self.B, self.P):
            self.prim_R.grad[s, b, pi] = ti.Matrix.zero(ti.f32, 3, 3)
            self.prim_t.grad[s, b, pi] = ti.Vector.zero(ti.f32, 3)

    def set_end_grads(self, grads: dict):
        """d loss / d (state at substep S); missing entries are zero."""
        B, N = self.B, self.N
        arrays = [np.ascontiguousarray(grads[k], np.float32) if k in grads else np.zeros((B, N) + shape, np.float32)
                  for k, shape in self.GRAD_SHAPES.items()]
        self._set_end_grads(*arrays)

    @ti.kernel
    def _set_end_grads(self, x: ti.types.ndarray(), v: ti.types.ndarray(), C: ti.types.ndarray(),
                       F: ti.types.ndarray(), R: ti.types.ndarray(), J: ti.types.ndarray()):
        S = self.S
        for b, p in ti.ndrange(self.B, self.N):
            for i in ti.static(range(3)):
                self.x.grad[S, b, p][i] = x[b, p, i]
                self.v.grad[S, b, p][i] = v[b, p, i]
                for j in ti.static(range(3)):
                    self.C.grad[S, b, p][i, j] = C[b, p, i, j]
                    self.F.grad[S, b, p][i, j] = F[b, p, i, j]
                    self.R.grad[S, b, p][i, j] = R[b, p, i, j]
            self.J.grad[S, b, p] = J[b, p]

    def start_grads(self) -> dict:
        """d loss / d (state at substep 0), after `backward` (only substep 0 is copied out: the whole history
        through to_numpy cost ~10% of the backward pass)."""
        out = {k: np.empty((self.B, self.N) + shape, np.float32) for k, shape in self.GRAD_SHAPES.items()}
        self._start_grads(*(out[k] for k in self.GRAD_STATE))
        return out

    @ti.kernel
    def _start_grads(self, x: ti.types.ndarray(), v: ti.types.ndarray(), C: ti.types.ndarray(),
                     F: ti.types.ndarray(), R: ti.types.ndarray(), J: ti.types.ndarray()):
        for b, p in ti.ndrange(self.B, self.N):
            for i in ti.static(range(3)):
                x[b, p, i] = self.x.grad[0, b, p][i]
                v[b, p, i] = self.v.grad[0, b, p][i]
                for j in ti.static(range(3)):
                    C[b, p, i, j] = self.C.grad[0, b, p][i, j]
                    F[b, p, i, j] = self.F.grad[0, b, p][i, j]
                    R[b, p, i, j] = self.R.grad[0, b, p][i, j]
            J[b, p] = self.J.grad[0, b, p]

    def pose_grads(self):
        """d loss / d primitive poses of this env step: (S+1, B, P, 3, 3) and (S+1, B, P, 3)."""
        return self.prim_R.grad.to_numpy(), self.prim_t.grad.to_numpy()

    # ------------------------------------------------------------------ the blocks of nodes an env step uses
    def particle_box(self, substeps: int) -> np.ndarray:
        """[lo, hi) of the nodes the particles of substeps 0..substeps-1 scatter to (union over envs)."""
        self._reset_box()
        self._grow_box(substeps)
        return self.box.to_numpy()

    @ti.kernel
    def _reset_box(self):
        self.box[0] = ti.Vector([self.n_grid, self.n_grid, self.n_grid])
        self.box[1] = ti.Vector([0, 0, 0])

    @ti.kernel
    def _grow_box(self, substeps: ti.i32):
        for s, b, p in ti.ndrange(substeps, self.B, self.N):
            base = ti.cast(self.x[s, b, p] * self.inv_dx - 0.5, ti.i32)
            for d in ti.static(range(3)):
                ti.atomic_min(self.box[0][d], base[d])
                ti.atomic_max(self.box[1][d], base[d] + 3)

    def plan(self, box: np.ndarray):
        """Take `box` ((2, 3): [lo, hi)) as the env step's active block: clip it to the grid and each
        primitive's reach to it, keep the primitives that still reach a node, and map every node to the stage
        each contact reads. Returns the clipped block (lo, hi)."""
        lo, hi = np.maximum(box[0], 0), np.minimum(box[1], self.n_grid)
        self.env_box = _kernel_bounds(lo, hi)
        self.prim_boxes = []
        if self.n_primitives:
            boxes = np.zeros((self.P, 2, 3), np.int32)  # empty for the primitives out of reach
            for pi in range(self.n_primitives):
                p_lo = np.maximum(self.prim_reach_box[0][pi], lo)
                p_hi = np.minimum(self.prim_reach_box[1][pi], hi)
                if np.all(p_hi > p_lo):
                    boxes[pi] = p_lo, p_hi
                    self.prim_boxes.append((pi, _kernel_bounds(p_lo, p_hi)))
            self.prim_box.from_numpy(boxes)
        self._map_sources(*self.env_box)
        return lo, hi

    @ti.kernel
    def _map_sources(self, i0: ti.i32, i1: ti.i32, j0: ti.i32, j1: ti.i32, k0: ti.i32, k1: ti.i32):
        for i, j, k in ti.ndrange((i0, i1), (j0, j1), (k0, k1)):
            stage = 0  # grid_start's output
            for pi in range(self.n_primitives):
                self.source[pi, i, j, k] = stage
                if self.in_prim_box(pi, i, j, k):
                    stage = pi + 1
            self.source[self.n_primitives, i, j, k] = stage

    @ti.func
    def in_prim_box(self, pi, i, j, k):
        lo, hi = self.prim_box[pi, 0], self.prim_box[pi, 1]
        return lo[0] <= i < hi[0] and lo[1] <= j < hi[1] and lo[2] <= k < hi[2]

    # ------------------------------------------------------------------ physics
    @ti.kernel
    def clear_grid(self, i0: ti.i32, i1: ti.i32, j0: ti.i32, j1: ti.i32, k0: ti.i32, k1: ti.i32):
        for b, i, j, k in ti.ndrange(self.B, (i0, i1), (j0, j1), (k0, k1)):
            self.grid_v_in[b, i, j, k] = ti.Vector.zero(ti.f32, 3)
            self.grid_m[b, i, j, k] = 0.0

    @ti.kernel
    def clear_grid_grads(self, i0: ti.i32, i1: ti.i32, j0: ti.i32, j1: ti.i32, k0: ti.i32, k1: ti.i32):
        for b, i, j, k in ti.ndrange(self.B, (i0, i1), (j0, j1), (k0, k1)):
            self.grid_v_in.grad[b, i, j, k] = ti.Vector.zero(ti.f32, 3)
            self.grid_v_out.grad[b, i, j, k] = ti.Vector.zero(ti.f32, 3)
            self.grid_m.grad[b, i, j, k] = 0.0
            self.grid_v_stage.grad[0, b, i, j, k] = ti.Vector.zero(ti.f32, 3)
            for pi in range(self.n_primitives):  # the stages each primitive writes (see _map_sources)
                if self.in_prim_box(pi, i, j, k):
                    self.grid_v_stage.grad[pi + 1, b, i, j, k] = ti.Vector.zero(ti.f32, 3)

    @ti.kernel
    def p2g(self, s: ti.i32):
        ti.loop_config(serialize=self.serial_scatter)  # on the CPU, as mpm.py: plain adds beat contended atomics
        for b, p in ti.ndrange(self.B, self.N):
            base, fx, w = bspline_weights(self.x[s, b, p], self.inv_dx)
            stress = corotated_stress(self.F[s, b, p], self.R[s, b, p], self.J[s, b, p], self.mu[b], self.lam[b],
                                      self.stress_scale)
            affine = (stress + self.p_mass * self.C[s, b, p]) * self.dx
            mv0 = self.p_mass * self.v[s, b, p] - affine @ fx
            for i, j, k in ti.static(ti.ndrange(3, 3, 3)):
                weight = w[i, 0] * w[j, 1] * w[k, 2]
                mom = mv0 + affine[:, 0] * i + affine[:, 1] * j + affine[:, 2] * k
                self.grid_v_in[b, base[0] + i, base[1] + j, base[2] + k] += weight * mom
                self.grid_m[b, base[0] + i, base[1] + j, base[2] + k] += weight * self.p_mass

    def grid_op(self, s: int):
        """Momentum -> velocity, gravity, each primitive's contact in turn (substep s), walls and floor: the
        kernels whose gradients `grid_op_grad` runs. The passes themselves use grid_update, its one-kernel
        equal (test_sim_gradients checks the two agree stage by stage)."""
        self.grid_start(*self.env_box)
        for pi, box in self.prim_boxes:
            self.grid_contact(s, pi, *box)
        self.grid_walls(*self.env_box)

    def grid_op_grad(self, s: int):
        self.grid_walls.grad(*self.env_box)
        for pi, box in reversed(self.prim_boxes):
            self.grid_contact.grad(s, pi, *box)
        self.grid_start.grad(*self.env_box)

    # one node's grid step, shared by the staged kernels (differentiated) and grid_update (run)
    @ti.func
    def _node_start(self, b, i, j, k):
        """Momentum -> velocity plus gravity; a node (nearly) without mass holds none."""
        m = self.grid_m[b, i, j, k]
        v = ti.Vector.zero(ti.f32, 3)
        if m > self.min_node_mass:
            v = self.grid_v_in[b, i, j, k] / m + self.dt * self.gravity[b]
        return v

    @ti.func
    def _node_contact(self, s, b, pi, i, j, k, v, heavy):
        """v after primitive pi's contact at substep s, for a node with mass within its reach."""
        xg = ti.Vector([i, j, k]) * self.dx
        out = v
        if heavy and (xg - self.prim_t[s, b, pi]).norm_sqr() <= self.prim_reach[pi]:
            out = primitive_contact(v, xg, self.prim_R[s, b, pi], self.prim_t[s, b, pi], self.prim_R[s + 1, b, pi],
                                    self.prim_t[s + 1, b, pi], self.prim_kind[pi], self.prim_size[pi],
                                    self.prim_mu[pi], self.softness, self.contact_margin, self.dt,
                                    self.contact_blend_power)
        return out

    @ti.kernel
    def grid_update(self, s: ti.i32, i0: ti.i32, i1: ti.i32, j0: ti.i32, j1: ti.i32, k0: ti.i32, k1: ti.i32):
        """grid_op in one kernel launch instead of one per primitive (~3x faster): grid_start, each
        grid_contact in turn and grid_walls per node, writing every stage grid_op writes (its gradient
        kernels read them). Forward and backward passes both run this one kernel, so the backward pass
        differentiates exactly the grid the forward pass moved the particles with."""
        for b, i, j, k in ti.ndrange(self.B, (i0, i1), (j0, j1), (k0, k1)):
            heavy = self.grid_m[b, i, j, k] > self.min_node_mass
            v = self._node_start(b, i, j, k)
            self.grid_v_stage[0, b, i, j, k] = v
            for pi in range(self.n_primitives):
                if self.in_prim_box(pi, i, j, k):
                    v = self._node_contact(s, b, pi, i, j, k, v, heavy)
                    self.grid_v_stage[pi + 1, b, i, j, k] = v
            self.grid_v_out[b, i, j, k] = walls(v, ti.Vector([i, j, k]), self.bound, self.n_grid, self.sticky_floor)

    @ti.kernel
    def grid_start(self, i0: ti.i32, i1: ti.i32, j0: ti.i32, j1: ti.i32, k0: ti.i32, k1: ti.i32):
        for b, i, j, k in ti.ndrange(self.B, (i0, i1), (j0, j1), (k0, k1)):
            self.grid_v_stage[0, b, i, j, k] = self._node_start(b, i, j, k)

    @ti.kernel
    def grid_contact(self, s: ti.i32, pi: ti.i32, i0: ti.i32, i1: ti.i32, j0: ti.i32, j1: ti.i32, k0: ti.i32,
                     k1: ti.i32):
        for b, i, j, k in ti.ndrange(self.B, (i0, i1), (j0, j1), (k0, k1)):
            v = self.grid_v_stage[self.source[pi, i, j, k], b, i, j, k]
            heavy = self.grid_m[b, i, j, k] > self.min_node_mass
            self.grid_v_stage[pi + 1, b, i, j, k] = self._node_contact(s, b, pi, i, j, k, v, heavy)

    @ti.kernel
    def grid_walls(self, i0: ti.i32, i1: ti.i32, j0: ti.i32, j1: ti.i32, k0: ti.i32, k1: ti.i32):
        for b, i, j, k in ti.ndrange(self.B, (i0, i1), (j0, j1), (k0, k1)):
            v = self.grid_v_stage[self.source[self.n_primitives, i, j, k], b, i, j, k]
            self.grid_v_out[b, i, j, k] = walls(v, ti.Vector([i, j, k]), self.bound, self.n_grid, self.sticky_floor)

    @ti.func
    def _g2p(self, s, b, p):
        base, fx, w = bspline_weights(self.x[s, b, p], self.inv_dx)
        new_v, new_C = gather(self.grid_v_out, b, base, fx, w, self.inv_dx)
        self.v[s + 1, b, p] = new_v
        self.C[s + 1, b, p] = new_C
        self.x[s + 1, b, p] = ti.math.clamp(self.x[s, b, p] + self.dt * new_v, self.x_lo, self.x_hi)
        self.F_trial[s, b, p] = (ti.Matrix.identity(ti.f32, 3) + self.dt * new_C) @ self.F[s, b, p]

    @ti.kernel
    def g2p(self, s: ti.i32):
        for b, p in ti.ndrange(self.B, self.N):
            self._g2p(s, b, p)

    @ti.kernel
    def _g2p_scatter_grads(self, s: ti.i32):
        """g2p again, for its gradient only: the adjoint of the gather scatters to the grid, which on the CPU
        is faster serially (plain adds) than as contended atomics, as p2g is."""
        ti.loop_config(serialize=self.serial_scatter)
        for b, p in ti.ndrange(self.B, self.N):
            self._g2p(s, b, p)

    def g2p_grad(self, s: int):
        self._g2p_scatter_grads.grad(s)

    @ti.kernel
    def deform(self, s: ti.i32):
        """Return mapping of the trial deformation: F, R, J at substep s + 1 (forward only, see deform_grad)."""
        for b, p in ti.ndrange(self.B, self.N):
            V0 = self.V_warm[b, p]
            if s > 0:
                V0 = self.V[s - 1, b, p]
            F = self.F_trial[s, b, p]
            U, sig, V = svd3(F, V0)
            self.U[s, b, p] = U
            self.sig[s, b, p] = sig
            self.V[s, b, p] = V
            sig_new, project = von_mises(sig, self.mu[b], self.yield_stress[b], self.min_sigma)
            if project:
                F = U @ ti.Matrix([[sig_new[0], 0.0, 0.0], [0.0, sig_new[1], 0.0], [0.0, 0.0, sig_new[2]]]) @ V.transpose()
            self.F[s + 1, b, p] = F
            self.R[s + 1, b, p] = U @ V.transpose()
            self.J[s + 1, b, p] = sig_new[0] * sig_new[1] * sig_new[2]

    @ti.kernel
    def deform_grad(self, s: ti.i32):
        """d loss / d F_trial[s] from the gradients of F, R and J at s + 1.

        With P = U^T dF V, an isotropic function M = U diag(g(sigma)) V^T changes by U^T dM V whose diagonal
        is (dg/dsigma) diag(P) and whose (i, j), (j, i) entries are alpha * sym + / - beta * skew of
        (P_ij, P_ji), alpha = (g_i - g_j) / (sigma_i - sigma_j), beta = (g_i + g_j) / (sigma_i + sigma_j).
        R = U V^T is the case g = 1; J = prod(g) depends on the diagonal only. The map is self-adjoint
        pairwise, so the same coefficients carry gradients back.
        """
        for b, p in ti.ndrange(self.B, self.N):
            U, sig, V = self.U[s, b, p], self.sig[s, b, p], self.V[s, b, p]
            mu, ys = self.mu[b], self.yield_stress[b]
            sig_new, project = von_mises(sig, mu, ys, self.min_sigma)
            jac = ti.Matrix.identity(ti.f32, 3)
            if project:
                jac = von_mises_jacobian(sig, sig_new, mu, ys, self.min_sigma)
            J = sig_new[0] * sig_new[1] * sig_new[2]
            gF_new = self.F.grad[s + 1, b, p]
            G = U.transpose() @ gF_new @ V
            H = U.transpose() @ self.R.grad[s + 1, b, p] @ V
            gJ = self.J.grad[s + 1, b, p]
            gP = ti.Matrix.zero(ti.f32, 3, 3)
            for k in ti.static(range(3)):
                d = 0.0
                for i in ti.static(range(3)):  # d J / d sigma_k = J * sum_i jac[i, k] / sig_new[i]
                    d += gJ * J * jac[i, k] / sig_new[i]
                    if project:
                        d += G[i, i] * jac[i, k]
                gP[k, k] = d
            for i, j in ti.static(PAIRS):
                skew_r = (H[i, j] - H[j, i]) / (sig[i] + sig[j])  # beta_R / 2 * (H_ij - H_ji), beta_R = 2 / (s_i + s_j)
                gij, gji = skew_r, -skew_r
                if project:
                    ds = sig[i] - sig[j]
                    alpha = jac[i, i] - jac[i, j]  # the divided difference's limit when sigma_i ~ sigma_j
                    if ti.abs(ds) > 1e-6:
                        alpha = (sig_new[i] - sig_new[j]) / ds
                    beta = (sig_new[i] + sig_new[j]) / (sig[i] + sig[j])
                    sym, skew = 0.5 * (G[i, j] + G[j, i]), 0.5 * (G[i, j] - G[j, i])
                    gij += alpha * sym + beta * skew
                    gji += alpha * sym - beta * skew
                gP[i, j] = gij
                gP[j, i] = gji
            g = U @ gP @ V.transpose()
            if not project:  # F is the trial deformation itself
                g += gF_new
            self.F_trial.grad[s, b, p] += g

    # ------------------------------------------------------------------ one env step
    def forward(self):
        """Substeps 0..S-1 from the state at substep 0 (through the poses set for this env step).

        The active block is the start positions' box grown by `box_pad` cells. Should a particle leave it
        during the env step (it would scatter to nodes nobody cleared), the step runs again over the box
        of the whole history, grown again, until every substep's particles are inside."""
        box = self.particle_box(1)
        box = np.stack([box[0] - self.box_pad, box[1] + self.box_pad])
        while True:
            lo, hi = self.plan(box)
            for s in range(self.S):
                self.clear_grid(*self.env_box)
                self.p2g(s)
                self.grid_update(s, *self.env_box)
                self.g2p(s)
                self.deform(s)
            used = self.particle_box(self.S)
            if np.all(used[0] >= lo) and np.all(used[1] <= hi):
                return
            grow = max(self.box_pad, 1)
            box = np.stack([np.minimum(box[0], used[0]) - grow, np.maximum(box[1], used[1]) + grow])
            self.reruns += 1

    def backward(self):
        """Gradients at substep 0 and of the poses from those at substep S (set_end_grads); `forward` must
        have run from the same start state (its history is what is differentiated)."""
        for s in reversed(range(self.S)):
            self.clear_grid(*self.env_box)  # the grid of substep s again, then its gradient
            self.clear_grid_grads(*self.env_box)
            self.p2g(s)
            self.grid_update(s, *self.env_box)
            self.deform_grad(s)
            self.g2p_grad(s)
            self.grid_op_grad(s)
            self.p2g.grad(s)
