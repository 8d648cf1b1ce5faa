"""Batched 3D MLS-MPM for elastoplastic dough, with kinematic rigid primitives, in Taichi.

B independent environments share one Taichi program: every particle and grid field has a leading
environment axis, so one kernel launch advances all of them. The physics is PlasticineLab's and
DexDeform's:

  * quadratic B-spline MLS-MPM with APIC transfers, float32, unit-cube domain;
  * fixed-corotated elasticity, von Mises plasticity on the Hencky strain (no hardening);
  * gravity scaled by 30, slip walls `bound` cells thick, a sticky floor;
  * rigid primitives (capsules and boxes) that move kinematically and act on grid nodes: the node's
    velocity relative to the moving primitive loses its inward normal part and, by Coulomb friction,
    some of its tangential part, blended by a soft influence exp(-softness * sdf).

Primitive poses are given for every substep of an env step (S + 1 poses: start and end of each substep)
so the primitive's velocity at a node is exact for rigid motion: (T_{k+1} T_k^{-1} x - x) / dt.
"""

import numpy as np
import taichi as ti

from . import backend
from .contact import MIN_NODE_MASS_FRACTION, bspline_weights, gather, primitive_contact, primitive_reach, walls
from .material import corotated_stress, lame_parameters, von_mises
from .svd3 import svd3

# Taichi 1.7.4's CPU range-for hands its iterations to threads in blocks of up to 512, so a loop over B = 8
# environments would run on one thread: loops with one environment per iteration give each environment this
# many iterations, of which the first does the work (the others are empty).
ENV_STRIDE = 512


@ti.data_oriented
class MPMBatch:
    """Particles, grid and primitives of B environments; advance them substep by substep."""

    # Per-particle fields that make up a restorable state. `affine` (the stress term for the next p2g, computed
    # at the end of the last g2p) is part of it so a restored state continues bit for bit.
    STATE = ("x", "v", "C", "F", "svd_V", "affine")

    def __init__(self, n_envs: int, n_particles: int, n_grid: int, n_primitives: int, substeps: int,
                 dt: float, gravity=(0.0, -10.0, 0.0), gravity_scale: float = 30.0, bound: int = 3,
                 ground_friction: float = 500.0, softness: float = 666.0, particle_volume: float = 6.1035e-5,
                 min_singular_value: float = 0.05, contact_margin_cells: float = 0.0,
                 contact_blend_power: float = 1.0):
        self.B, self.N, self.n_grid, self.P, self.S = n_envs, n_particles, n_grid, max(n_primitives, 1), substeps
        # On CUDA every field comes out of Taichi's fixed device pool: claim it first (backend.py), so a batch that
        # does not fit is a DeviceMemoryError here instead of an assert inside a kernel
        dense, held = self.device_bytes(n_envs, n_particles, n_grid, self.P, substeps)
        self._claim = backend.claim_device_memory(
            f"a simulator of B={n_envs} environments x {n_particles} particles on a {n_grid}^3 grid", dense, held)
        self.n_primitives = n_primitives
        self.dt, self.dx = float(dt), 1.0 / n_grid
        self.inv_dx = float(n_grid)
        self.bound = int(bound)
        self.ground_friction = float(ground_friction)
        self.softness = float(softness)
        self.p_vol = float(particle_volume)
        self.p_mass = float(particle_volume)  # density 1, as DexDeform
        self.min_node_mass = MIN_NODE_MASS_FRACTION * self.p_mass
        self.min_sigma = float(min_singular_value)
        # Grid contact acts on nodes, so dough between a node outside and a node inside a fast primitive lags
        # behind its surface; treating nodes within this margin as touching keeps particles outside.
        self.contact_margin = float(contact_margin_cells) * self.dx
        self.contact_blend_power = float(contact_blend_power)  # (dt / contact_dt): contact.primitive_contact
        # the CPU scatters each environment serially with plain adds (environments shared out between threads),
        # CUDA every particle in parallel with float atomics (not bit-reproducible)
        self.scatter_per_env = backend.serial_scatter()

        fb = ti.FieldsBuilder()
        B, N, G, P = self.B, self.N, n_grid, self.P
        self.x = ti.Vector.field(3, ti.f32)
        self.v = ti.Vector.field(3, ti.f32)
        self.C = ti.Matrix.field(3, 3, ti.f32)
        self.F = ti.Matrix.field(3, 3, ti.f32)
        self.affine = ti.Matrix.field(3, 3, ti.f32)  # stress + APIC term for the next p2g
        self.svd_V = ti.Matrix.field(3, 3, ti.f32)  # last substep's right singular vectors (warm start)
        fb.dense(ti.ij, (B, N)).place(self.x, self.v, self.C, self.F, self.affine, self.svd_V)
        # A dense grid per environment. Each substep clears, updates and reads only the nodes of a box around each
        # environment's particles (`box`, found before p2g), so the cost follows what the dough occupies, not the
        # whole domain, and every node access is plain indexing (a pointer grid's lookups were half of p2g).
        self.grid_v = ti.Vector.field(3, ti.f32)
        self.grid_m = ti.field(ti.f32)
        fb.dense(ti.ijkl, (B, G, G, G)).place(self.grid_v, self.grid_m)
        self.box_lo = ti.Vector.field(3, ti.i32)
        self.box_hi = ti.Vector.field(3, ti.i32)  # exclusive
        fb.dense(ti.i, B).place(self.box_lo, self.box_hi)
        self.box_size = ti.Vector.field(3, ti.i32)  # the largest box's nodes per axis
        # Environments 0 .. n_active - 1 are stepped, the others left as they are: one batch serves candidates
        # fewer than B (a predicted mean, the chosen plan, a smaller batch) at the cost of those alone, so a
        # planner needs one simulator (one kernel compile) instead of one per batch size.
        self.n_active = ti.field(ti.i32)
        fb.place(self.box_size, self.n_active)
        # material per environment: mu, lambda, yield stress
        self.mu = ti.field(ti.f32)
        self.lam = ti.field(ti.f32)
        self.yield_stress = ti.field(ti.f32)
        self.gravity = ti.Vector.field(3, ti.f32)
        fb.dense(ti.i, B).place(self.mu, self.lam, self.yield_stress, self.gravity)
        # primitives: geometry per primitive, friction per primitive, poses per substep boundary and env
        self.prim_kind = ti.field(ti.i32)
        self.prim_size = ti.Vector.field(3, ti.f32)
        self.prim_mu = ti.field(ti.f32)
        self.prim_reach = ti.field(ti.f32)  # squared radius of a sphere around the primitive's centre beyond
        fb.dense(ti.i, P).place(self.prim_kind, self.prim_size, self.prim_mu, self.prim_reach)  # which it acts on no node
        self.prim_R = ti.Matrix.field(3, 3, ti.f32)
        self.prim_t = ti.Vector.field(3, ti.f32)
        fb.dense(ti.ijk, (self.S + 1, B, P)).place(self.prim_R, self.prim_t)
        # their float32 copies on the host: set_primitive_poses writes the active environments' rows, the idle ones
        # are kept as they were
        self._pose_R = np.zeros((self.S + 1, B, P, 3, 3), np.float32)
        self._pose_t = np.zeros((self.S + 1, B, P, 3), np.float32)
        self._tree = fb.finalize()
        self.set_active(n_envs)
        self.set_gravity(np.asarray(gravity, dtype=np.float32) * gravity_scale)

    def destroy(self):
        """Free the Taichi memory of this batch (fields cannot be used afterwards)."""
        if self._tree is not None:
            self._tree.destroy()
            self._tree = None
            backend.release_device_memory(self._claim)

    @classmethod
    def device_bytes(cls, B: int, N: int, G: int, P: int, S: int) -> tuple[int, int]:
        """Estimated bytes of Taichi memory of a batch: (its fields, given back on destroy; bytes kept until the
        process ends, none: the grid is dense)."""
        f32 = 4
        dense = (B * N * (3 + 3 + 4 * 9) * f32  # x, v; C, F, affine, svd_V
                 + B * G ** 3 * 4 * f32  # grid_v, grid_m
                 + B * 12 * f32 + P * 6 * f32 + (S + 1) * B * P * 12 * f32)  # boxes, material, gravity, primitives
        return dense, 0

    # ------------------------------------------------------------------ set-up
    def set_active(self, n: int):
        """Step only environments 0 .. n - 1 from now on (1 <= n <= B)."""
        if not 1 <= int(n) <= self.B:
            raise ValueError(f"active environments must be 1..{self.B}, got {n}")
        self.n_active[None] = int(n)

    def set_gravity(self, g):
        g = np.broadcast_to(np.asarray(g, dtype=np.float32), (self.B, 3))
        self.gravity.from_numpy(np.ascontiguousarray(g))

    def set_material(self, youngs_modulus, poisson_ratio, yield_stress):
        mu, lam = lame_parameters(youngs_modulus, poisson_ratio)
        for field, value in ((self.mu, mu), (self.lam, lam), (self.yield_stress, yield_stress)):
            field.from_numpy(np.broadcast_to(np.asarray(value, np.float32), (self.B,)).copy())

    def set_primitive_geometry(self, kinds, sizes, friction):
        kinds = np.zeros(self.P, np.int32) if len(kinds) == 0 else np.asarray(kinds, np.int32)
        sizes = np.zeros((self.P, 3), np.float32) if len(sizes) == 0 else np.asarray(sizes, np.float32)
        self.prim_kind.from_numpy(kinds)
        self.prim_size.from_numpy(sizes)
        self.prim_reach.from_numpy(primitive_reach(kinds, sizes, self.contact_margin, self.softness))
        self.prim_mu.from_numpy(np.broadcast_to(np.asarray(friction, np.float32), (self.P,)).copy())

    def set_primitive_poses(self, R: np.ndarray, t: np.ndarray):
        """Poses for the S + 1 substep boundaries of the next env step: R (S+1, n, P, 3, 3), t (S+1, n, P, 3) for
        environments 0 .. n - 1 (n <= B; the other environments' poses are left as they were: a substep steps
        the active environments alone)."""
        if self.n_primitives == 0:
            return
        n = R.shape[1]
        self._pose_R[:, :n], self._pose_t[:, :n] = R, t
        self.prim_R.from_numpy(self._pose_R)
        self.prim_t.from_numpy(self._pose_t)

    # ------------------------------------------------------------------ state
    def set_particles(self, x: np.ndarray):
        """Reset every environment's particles to rest at positions x (B, N, 3) or (N, 3)."""
        x = np.broadcast_to(np.asarray(x, dtype=np.float32), (self.B, self.N, 3))
        self.x.from_numpy(np.ascontiguousarray(x))
        self.v.fill(0.0)
        self.C.fill(0.0)
        self._reset_F()

    @ti.kernel
    def _reset_F(self):
        for b, p in self.F:
            self.F[b, p] = ti.Matrix.identity(ti.f32, 3)
            self.svd_V[b, p] = ti.Matrix.identity(ti.f32, 3)
            self.affine[b, p] = ti.Matrix.zero(ti.f32, 3, 3)  # at rest: F = I, C = 0

    def get_state(self) -> dict:
        return {name: getattr(self, name).to_numpy() for name in self.STATE}

    def set_state(self, state: dict):
        for name in self.STATE:
            arr = np.ascontiguousarray(state[name], dtype=np.float32)
            getattr(self, name).from_numpy(arr)

    # ------------------------------------------------------------------ physics
    # A substep is five passes, each a loop in a @ti.func; `substep` runs all five in one kernel launch (Taichi's
    # Python launch costs ~0.3 ms here, as much as a pass), the kernels below run them one by one for tests.
    @ti.kernel
    def substep(self, s: ti.i32):
        self.find_boxes()
        self.zero_boxes()
        self.scatter_all()
        self.update_nodes(s)
        self.gather_all()

    @ti.kernel
    def clear_grid(self):
        """Find each environment's box of nodes and zero it: what p2g writes, grid_op and g2p read."""
        self.find_boxes()
        self.zero_boxes()

    @ti.kernel
    def p2g(self):
        self.scatter_all()

    @ti.kernel
    def grid_op(self, s: ti.i32):
        self.update_nodes(s)

    @ti.kernel
    def g2p(self):
        self.gather_all()

    @ti.func
    def find_boxes(self):
        """Each environment's box of grid nodes that its particles' B-spline stencils reach (3 nodes on from the
        base node along each axis), and the size of the largest box, which the grid passes loop over."""
        for I in range(self.n_active[None] * ENV_STRIDE):
            if I % ENV_STRIDE == 0:
                b = I // ENV_STRIDE
                lo = ti.Vector([self.n_grid, self.n_grid, self.n_grid])
                hi = ti.Vector([0, 0, 0])
                for p in range(self.N):
                    base = ti.cast(self.x[b, p] * self.inv_dx - 0.5, ti.i32)
                    lo = ti.min(lo, base)
                    hi = ti.max(hi, base)
                self.box_lo[b] = lo
                self.box_hi[b] = ti.min(hi + 3, self.n_grid)
        ti.loop_config(serialize=True)
        for b in range(self.n_active[None]):
            if b == 0:
                self.box_size[None] = ti.Vector([0, 0, 0])
            self.box_size[None] = ti.max(self.box_size[None], self.box_hi[b] - self.box_lo[b])

    @ti.func
    def box_node(self, I):
        """The node of loop index I in 0 .. B * (largest box) - 1: (environment, node, whether it is in its box)."""
        n = self.box_size[None]
        b, r = I // (n[0] * n[1] * n[2]), I % (n[0] * n[1] * n[2])
        node = self.box_lo[b] + ti.Vector([r // (n[1] * n[2]), r // n[2] % n[1], r % n[2]])
        return b, node, all(node < self.box_hi[b])

    @ti.func
    def zero_boxes(self):
        n = self.box_size[None]
        for I in range(self.n_active[None] * n[0] * n[1] * n[2]):
            b, node, inside = self.box_node(I)
            if inside:
                self.grid_v[b, node] = ti.Vector.zero(ti.f32, 3)
                self.grid_m[b, node] = 0.0

    @ti.func
    def update_deformation(self, b, p, C):
        """F <- (I + dt C) F, the von Mises return mapping on the Hencky strain, and the particle's APIC term
        for the next p2g (stress + mass * C). Runs at the end of g2p, so each particle is read once a substep."""
        F = (ti.Matrix.identity(ti.f32, 3) + self.dt * C) @ self.F[b, p]
        U, sig, V = svd3(F, self.svd_V[b, p])
        self.svd_V[b, p] = V
        mu, lam = self.mu[b], self.lam[b]
        sig_new, project = von_mises(sig, mu, self.yield_stress[b], self.min_sigma)
        if project:  # plastic flow (or a clamped singular value): rebuild F from the projected singular values
            F = U @ ti.Matrix([[sig_new[0], 0.0, 0.0], [0.0, sig_new[1], 0.0], [0.0, 0.0, sig_new[2]]]) @ V.transpose()
        self.F[b, p] = F
        J = sig_new[0] * sig_new[1] * sig_new[2]
        R = U @ V.transpose()
        stress = corotated_stress(F, R, J, mu, lam, -self.dt * self.p_vol * 4.0 * self.inv_dx * self.inv_dx)
        self.affine[b, p] = stress + self.p_mass * C

    @ti.func
    def scatter(self, b, p, plain: ti.template()):
        """Add particle p's momentum and mass to its 27 grid nodes (plain adds, or float atomics)."""
        base, fx, w = bspline_weights(self.x[b, p], self.inv_dx)
        # momentum at node (base + offset) is mv + affine @ (offset - fx) dx; split off the part that does not
        # depend on the (compile-time) offset so each of the 27 nodes costs a few adds
        affine = self.affine[b, p] * self.dx
        mv0 = self.p_mass * self.v[b, p] - affine @ fx
        for i, j, k in ti.static(ti.ndrange(3, 3, 3)):
            weight = w[i, 0] * w[j, 1] * w[k, 2]
            mom = mv0 + affine[:, 0] * i + affine[:, 1] * j + affine[:, 2] * k
            node = base + ti.Vector([i, j, k])
            if ti.static(plain):  # a load and a store: Taichi emits `+=` on a field as an atomic
                self.grid_v[b, node] = self.grid_v[b, node] + weight * mom
                self.grid_m[b, node] = self.grid_m[b, node] + weight * self.p_mass
            else:
                self.grid_v[b, node] += weight * mom
                self.grid_m[b, node] += weight * self.p_mass

    @ti.func
    def scatter_all(self):
        """Scatter particle momentum and mass to the grid.

        On the CPU each environment's particles scatter serially with plain adds and the environments are
        shared out between the threads (no two threads write one environment's grid): bit-reproducible, and
        several times faster than threads contending on float atomics. On CUDA every particle runs in parallel
        with float atomic adds, whose order varies: not bit-reproducible.
        """
        if ti.static(self.scatter_per_env):
            for I in range(self.n_active[None] * ENV_STRIDE):
                if I % ENV_STRIDE == 0:
                    for p in range(self.N):
                        self.scatter(I // ENV_STRIDE, p, True)
        else:
            for I in range(self.n_active[None] * self.N):
                self.scatter(I // self.N, I % self.N, False)

    @ti.func
    def update_nodes(self, s):
        """Momentum -> velocity, gravity, primitive contact (substep s), walls and floor, in every box."""
        n = self.box_size[None]
        for I in range(self.n_active[None] * n[0] * n[1] * n[2]):
            b, node, inside = self.box_node(I)
            if inside:
                m = self.grid_m[b, node]
                v = ti.Vector.zero(ti.f32, 3)  # a node (nearly) without mass holds no velocity
                if m > self.min_node_mass:
                    v = self.grid_v[b, node] / m + self.dt * self.gravity[b]
                    xg = node * self.dx
                    for pi in range(self.n_primitives):
                        t0 = self.prim_t[s, b, pi]
                        if (xg - t0).norm_sqr() > self.prim_reach[pi]:
                            continue  # cheap bounding-sphere test: most nodes are far from most primitives
                        v = primitive_contact(v, xg, self.prim_R[s, b, pi], t0, self.prim_R[s + 1, b, pi],
                                              self.prim_t[s + 1, b, pi], self.prim_kind[pi], self.prim_size[pi],
                                              self.prim_mu[pi], self.softness, self.contact_margin, self.dt,
                                              self.contact_blend_power)
                    v = walls(v, node, self.bound, self.n_grid, self.ground_friction >= 99.0)
                self.grid_v[b, node] = v

    @ti.func
    def gather_all(self):
        """Grid to particles: velocity, APIC C, position, deformation and the next p2g's affine term."""
        lo = self.bound * self.dx
        hi = 1.0 - self.bound * self.dx
        for I in range(self.n_active[None] * self.N):
            b, p = I // self.N, I % self.N
            base, fx, w = bspline_weights(self.x[b, p], self.inv_dx)
            new_v, new_C = gather(self.grid_v, b, base, fx, w, self.inv_dx)
            self.v[b, p] = new_v
            self.C[b, p] = new_C
            self.x[b, p] = ti.math.clamp(self.x[b, p] + self.dt * new_v, lo, hi)
            self.update_deformation(b, p, new_C)

    def advance(self):
        """One env step: S substeps through the primitive poses set for it."""
        for s in range(self.S):
            self.substep(s)
