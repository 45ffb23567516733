"""Batched 2-D MLS-MPM solver (Taichi) that generates the training trajectories.

Quadratic B-spline kernel, APIC transfer, the four materials of taichi_elements' ``mpm_solver.py``
(water, elastic, snow, Drucker-Prager sand), in the unit box with walls ``padding`` cells from each
side and gravity ``(0, cfg.gravity)``. The walls are frictionless slip walls by default; with
``wall_friction`` = mu > 0 they apply Coulomb friction to the tangential grid velocity, as
taichi_elements' colliders do. Units: metres, seconds, kilograms (unit box = 1 m).

Many trajectories run in one launch: the particles of all of them sit in one flat array with a
per-particle trajectory id, and each trajectory scatters only into its own grid slice
``grid[b]``. Taichi runs single-threaded and every kernel loop is serial, so the order of the
floating-point additions is fixed: the same inputs give bit-for-bit the same positions, and a
trajectory's result does not depend on the rest of the batch. The kernels take
``ti.types.ndarray`` arguments and runtime scalars only, so they compile once per process
whatever the batch size, particle count or configuration.

Taichi is initialised lazily (:func:`init_taichi`) on the first :func:`simulate` call; worker
processes should be started with the "spawn" method (or forked before that first call) and
parallelise over chunks of trajectories. This module never imports torch.
"""

import math
from dataclasses import dataclass

import numpy as np
import taichi as ti

__all__ = [
    "MATERIALS",
    "Disc",
    "MPMConfig",
    "UnstableSimulation",
    "init_taichi",
    "make_disc",
    "material_id",
    "sample_disc",
    "sand_alpha",
    "simulate",
]

# Material ids as in taichi_elements.
MATERIALS: dict[str, int] = {"water": 0, "elastic": 1, "snow": 2, "sand": 3}
_WATER, _ELASTIC, _SNOW, _SAND = 0, 1, 2, 3

# Constitutive constants (taichi_elements / mpm99).
_ELASTIC_HARDENING = 0.3
_SNOW_SIG_LO, _SNOW_SIG_HI = 1.0 - 2.5e-2, 1.0 + 4.5e-3
_SNOW_HARDENING = 10.0


@dataclass
class MPMConfig:
    """Solver and initial-condition settings. Lengths in box units (box = [0, 1]^2), times in s."""

    n_grid: int = 16
    padding: int = 1
    E: float = 1e6
    nu: float = 0.2
    density: float = 1000.0
    dt_factor: float = 2e-2
    frame_dt: float = 0.01
    gravity: float = -9.8
    particles_per_cell: float = 4.0
    r_min: float = 0.1
    wall_friction: float = 0.0

    def __post_init__(self) -> None:
        if not (self.wall_friction >= 0.0 and math.isfinite(self.wall_friction)):
            raise ValueError(
                f"solver.wall_friction={self.wall_friction!r}: the Coulomb coefficient of the "
                f"walls must be a finite number >= 0 (0 = frictionless walls)"
            )

    @property
    def dx(self) -> float:
        """Grid spacing, 1 / n_grid."""
        return 1.0 / self.n_grid

    @property
    def substeps(self) -> int:
        """Substeps per frame: round(frame_dt / (dt_factor * dx)), at least 1."""
        return max(1, round(self.frame_dt / (self.dt_factor * self.dx)))

    @property
    def dt(self) -> float:
        """Substep length frame_dt / substeps (s)."""
        return self.frame_dt / self.substeps

    @property
    def bounds(self) -> tuple[tuple[float, float], tuple[float, float]]:
        """Wall positions ((x_lo, x_hi), (y_lo, y_hi)): padding * dx from each side."""
        lo = self.padding * self.dx
        hi = 1.0 - self.padding * self.dx
        return ((lo, hi), (lo, hi))

    @property
    def lame(self) -> tuple[float, float]:
        """Lame parameters (mu0, lambda0) from E and nu."""
        mu0 = self.E / (2.0 * (1.0 + self.nu))
        lam0 = self.E * self.nu / ((1.0 + self.nu) * (1.0 - 2.0 * self.nu))
        return mu0, lam0


@dataclass
class Disc:
    """One trajectory's initial condition: a disc of particles, at rest unless ``velocity`` is set."""

    material: str  # one of MATERIALS
    friction_angle: float  # degrees, used by sand only
    centre: np.ndarray  # (2,)
    radius: float
    positions: np.ndarray  # (N, 2) float32 initial particle positions
    velocity: tuple[float, float] = (0.0, 0.0)  # initial velocity of every particle (m/s)


class UnstableSimulation(RuntimeError):
    """A trajectory produced a NaN/inf position or left the unit box.

    ``index`` is the trajectory's position in the batch passed to :func:`simulate`, ``frame`` the
    first frame at which it was detected; ``indices`` lists every trajectory bad at that frame.
    """

    def __init__(self, index: int, frame: int, indices: list[int] | None = None) -> None:
        self.index = int(index)
        self.frame = int(frame)
        self.indices = [int(i) for i in (indices if indices is not None else [index])]
        others = ""
        if len(self.indices) > 1:
            others = f" (trajectories {self.indices} are all unstable at that frame)"
        super().__init__(
            f"unstable simulation: trajectory {self.index} has a NaN/inf position or left the "
            f"unit box at frame {self.frame}{others}"
        )


def material_id(name: str) -> int:
    """Material name -> solver id; ValueError listing the valid names otherwise."""
    try:
        return MATERIALS[name]
    except (KeyError, TypeError):
        raise ValueError(
            f"unknown material {name!r}; valid materials: {', '.join(MATERIALS)}"
        ) from None


def sand_alpha(friction_angle: float) -> float:
    """Drucker-Prager cone coefficient sqrt(2/3) * 2 sin(phi) / (3 - sin(phi)), phi in degrees."""
    s = math.sin(math.radians(friction_angle))
    return math.sqrt(2.0 / 3.0) * 2.0 * s / (3.0 - s)


# --------------------------------------------------------------------------------------------
# Initial conditions
# --------------------------------------------------------------------------------------------


def sample_disc(
    rng: np.random.Generator, cfg: MPMConfig, material: str, friction_angle: float = 45.0
) -> Disc:
    """Draw one disc: centre ~ U[0.1, 0.9]^2, r = min(0.1 + 0.5 U, distance to nearest wall).

    Redrawn (same rng) while r < cfg.r_min. Filled uniformly at random with
    round(particles_per_cell * pi r^2 / dx^2) particles. Positions (N, 2) float32.
    """
    material_id(material)
    (lo, hi), _ = cfg.bounds
    for _ in range(100_000):
        centre = rng.uniform(0.1, 0.9, size=2)
        wall_dist = float(min((centre - lo).min(), (hi - centre).min()))
        radius = min(0.1 + 0.5 * float(rng.random()), wall_dist)
        if radius >= cfg.r_min:
            break
    else:
        raise ValueError(f"no disc with radius >= r_min={cfg.r_min} fits inside {cfg.bounds}")
    return make_disc(rng, cfg, material, centre, radius, friction_angle)


def make_disc(
    rng: np.random.Generator,
    cfg: MPMConfig,
    material: str,
    centre: np.ndarray | tuple[float, float],
    radius: float,
    friction_angle: float = 45.0,
) -> Disc:
    """Disc of given centre (2,) and radius filled uniformly at random at the sampling density.

    round(particles_per_cell * pi r^2 / dx^2) particles; positions (N, 2) float32.
    """
    material_id(material)
    centre = np.asarray(centre, dtype=np.float64).reshape(2)
    n = int(round(cfg.particles_per_cell * math.pi * radius**2 / cfg.dx**2))
    u = rng.random((n, 2))
    rad = radius * np.sqrt(u[:, 0])
    ang = 2.0 * math.pi * u[:, 1]
    pos = centre[None, :] + np.stack([rad * np.cos(ang), rad * np.sin(ang)], axis=1)
    return Disc(
        material=material,
        friction_angle=float(friction_angle),
        centre=centre,
        radius=float(radius),
        positions=pos.astype(np.float32),
    )


# --------------------------------------------------------------------------------------------
# Taichi kernels
# --------------------------------------------------------------------------------------------

_TI_INITIALISED = False


def init_taichi(arch: str = "cpu") -> None:
    """ti.init once per process: single-threaded, fp32, strict IEEE maths (determinism)."""
    global _TI_INITIALISED
    if _TI_INITIALISED:
        return
    ti.init(
        arch=getattr(ti, arch),
        cpu_max_num_threads=1,
        default_fp=ti.f32,
        default_ip=ti.i32,
        fast_math=False,
        random_seed=0,
        log_level=ti.WARN,
    )
    _TI_INITIALISED = True


_V2 = ti.types.ndarray(dtype=ti.math.vec2, ndim=1)
_M2 = ti.types.ndarray(dtype=ti.math.mat2, ndim=1)
_F1 = ti.types.ndarray(dtype=ti.f32, ndim=1)
_I1 = ti.types.ndarray(dtype=ti.i32, ndim=1)
_GV = ti.types.ndarray(dtype=ti.math.vec2, ndim=3)
_GM = ti.types.ndarray(dtype=ti.f32, ndim=3)
_REC = ti.types.ndarray(dtype=ti.math.vec2, ndim=2)


@ti.func
def _base_index(xp, inv_dx, hi):  # (vec2, f32, i32) -> ivec2
    """Lower-left node of the 3x3 stencil, clamped to [0, hi]; NaN -> 0 (memory safety)."""
    base = ti.math.ivec2(0, 0)
    for d in ti.static(range(2)):
        g = xp[d] * inv_dx - 0.5
        b = 0
        if g >= 0.0:  # false for NaN and negatives
            b = ti.cast(ti.floor(ti.min(g, ti.cast(hi, ti.f32))), ti.i32)
        base[d] = b
    return base


@ti.func
def _sand_projection(sig, jp, alpha, mu0, la0):  # (mat2, f32 x4) -> (mat2, f32)
    """Drucker-Prager return mapping on the log singular values (Klar et al. 2016).

    ``jp`` is the accumulated volume correction (log-volume gained by expansion). Returns the
    projected singular-value matrix and the new ``jp``.
    """
    eps = ti.math.vec2(0.0, 0.0)
    out = ti.math.mat2([[1.0, 0.0], [0.0, 1.0]])
    for i in ti.static(range(2)):
        eps[i] = ti.log(ti.max(ti.abs(sig[i, i]), 1e-4))
    tr = eps[0] + eps[1] + jp
    eps_hat = eps - tr / 2.0
    eps_hat_norm = eps_hat.norm() + 1e-20
    new_jp = 0.0
    if tr >= 0.0:
        # expansion: project to the cone tip (stress free), remember the volume gained
        new_jp = tr
    else:
        delta_gamma = eps_hat_norm + (2.0 * la0 + 2.0 * mu0) / (2.0 * mu0) * tr * alpha
        for i in ti.static(range(2)):
            out[i, i] = ti.exp(eps[i] - ti.max(0.0, delta_gamma) / eps_hat_norm * eps_hat[i])
    return out, new_jp


@ti.func
def _coulomb(tangential, normal, mu):  # (f32, f32, f32) -> f32
    """Tangential wall velocity after Coulomb friction: |v_t| reduced by mu |v_n|, down to zero.

    Called only where the normal component ``normal`` points into the wall (contact), as
    taichi_elements' colliders do; mu = 0 returns ``tangential`` unchanged (frictionless walls).
    """
    out = tangential
    if mu > 0.0:
        speed = ti.max(ti.abs(tangential) - mu * ti.abs(normal), 0.0)
        out = speed if tangential > 0.0 else -speed
    return out


@ti.kernel
def _advance_frame(
    x: _V2,
    v: _V2,
    C: _M2,
    F: _M2,
    Jp: _F1,
    mat: _I1,
    alpha: _F1,
    traj: _I1,
    grid_v: _GV,
    grid_m: _GM,
    rec: _REC,
    frame: ti.i32,
    substeps: ti.i32,
    dt: ti.f32,
    dx: ti.f32,
    p_vol: ti.f32,
    p_mass: ti.f32,
    mu0: ti.f32,
    la0: ti.f32,
    gravity: ti.f32,
    padding: ti.i32,
    wall_mu: ti.f32,
):
    """Advance every trajectory by one frame (``substeps`` MLS-MPM steps), record into rec[frame].

    x, v: (P,) vec2; C, F: (P,) mat2; Jp, alpha: (P,); mat, traj: (P,) i32;
    grid_v: (B, G, G) vec2 and grid_m: (B, G, G) with G = n_grid + 1; rec: (T, P) vec2.
    """
    n_p = x.shape[0]
    n_b = grid_m.shape[0]
    n_node = grid_m.shape[1]
    n_grid = n_node - 1
    inv_dx = 1.0 / dx
    ident = ti.math.mat2([[1.0, 0.0], [0.0, 1.0]])
    ti.loop_config(serialize=True)
    for _s in range(substeps):
        # ---- clear grid
        for b, i, j in ti.ndrange(n_b, n_node, n_node):
            grid_m[b, i, j] = 0.0
            grid_v[b, i, j] = ti.math.vec2(0.0, 0.0)
        # ---- P2G: update F, plasticity, stress, scatter momentum and mass
        for p in range(n_p):
            b = traj[p]
            xp = x[p]
            base = _base_index(xp, inv_dx, n_grid - 2)
            fx = xp * inv_dx - ti.cast(base, ti.f32)
            w = [0.5 * (1.5 - fx) ** 2, 0.75 - (fx - 1.0) ** 2, 0.5 * (fx - 0.5) ** 2]
            m = mat[p]
            Fp = (ident + dt * C[p]) @ F[p]
            h = 1.0
            if m == _SNOW:
                h = ti.exp(_SNOW_HARDENING * (1.0 - Jp[p]))
            elif m == _ELASTIC:
                h = _ELASTIC_HARDENING
            mu = mu0 * h
            la = la0 * h
            if m == _WATER:
                mu = 0.0
            U, sig, V = ti.svd(Fp)
            stress = ti.math.mat2([[0.0, 0.0], [0.0, 0.0]])
            if m != _SAND:
                J = 1.0
                for d in ti.static(range(2)):
                    new_sig = sig[d, d]
                    if m == _SNOW:
                        new_sig = ti.min(ti.max(sig[d, d], _SNOW_SIG_LO), _SNOW_SIG_HI)
                        Jp[p] *= sig[d, d] / new_sig
                    sig[d, d] = new_sig
                    J *= new_sig
                if m == _WATER:
                    Fp = ident * ti.sqrt(J)
                elif m == _SNOW:
                    Fp = U @ sig @ V.transpose()
                stress = 2.0 * mu * (Fp - U @ V.transpose()) @ Fp.transpose() + ident * (
                    la * J * (J - 1.0)
                )
            else:
                sig_p, new_jp = _sand_projection(sig, Jp[p], alpha[p], mu0, la0)
                Jp[p] = new_jp
                Fp = U @ sig_p @ V.transpose()
                log_sum = ti.log(sig_p[0, 0]) + ti.log(sig_p[1, 1])
                centre = ti.math.mat2([[0.0, 0.0], [0.0, 0.0]])
                for d in ti.static(range(2)):
                    centre[d, d] = (2.0 * mu0 * ti.log(sig_p[d, d]) + la0 * log_sum) / sig_p[d, d]
                stress = U @ centre @ V.transpose() @ Fp.transpose()
            F[p] = Fp
            affine = (-dt * p_vol * 4.0 * inv_dx * inv_dx) * stress + p_mass * C[p]
            mv = p_mass * v[p]
            for oi, oj in ti.static(ti.ndrange(3, 3)):
                dpos = (ti.math.vec2(oi, oj) - fx) * dx
                weight = w[oi][0] * w[oj][1]
                gi = base[0] + oi
                gj = base[1] + oj
                grid_v[b, gi, gj] += weight * (mv + affine @ dpos)
                grid_m[b, gi, gj] += weight * p_mass
        # ---- grid update: momentum -> velocity, gravity, walls
        for b, i, j in ti.ndrange(n_b, n_node, n_node):
            gm = grid_m[b, i, j]
            if gm > 0.0:
                gv = grid_v[b, i, j] / gm
                gv[1] += dt * gravity
                if i <= padding and gv[0] < 0.0:
                    gv[1] = _coulomb(gv[1], gv[0], wall_mu)
                    gv[0] = 0.0
                if i >= n_grid - padding and gv[0] > 0.0:
                    gv[1] = _coulomb(gv[1], gv[0], wall_mu)
                    gv[0] = 0.0
                if j <= padding and gv[1] < 0.0:
                    gv[0] = _coulomb(gv[0], gv[1], wall_mu)
                    gv[1] = 0.0
                if j >= n_grid - padding and gv[1] > 0.0:
                    gv[0] = _coulomb(gv[0], gv[1], wall_mu)
                    gv[1] = 0.0
                grid_v[b, i, j] = gv
        # ---- G2P: gather velocity and affine matrix, advect
        for p in range(n_p):
            b = traj[p]
            xp = x[p]
            base = _base_index(xp, inv_dx, n_grid - 2)
            fx = xp * inv_dx - ti.cast(base, ti.f32)
            w = [0.5 * (1.5 - fx) ** 2, 0.75 - (fx - 1.0) ** 2, 0.5 * (fx - 0.5) ** 2]
            new_v = ti.math.vec2(0.0, 0.0)
            new_C = ti.math.mat2([[0.0, 0.0], [0.0, 0.0]])
            for oi, oj in ti.static(ti.ndrange(3, 3)):
                dpos = ti.math.vec2(oi, oj) - fx
                weight = w[oi][0] * w[oj][1]
                g_v = grid_v[b, base[0] + oi, base[1] + oj]
                new_v += weight * g_v
                new_C += (4.0 * inv_dx * weight) * g_v.outer_product(dpos)
            v[p] = new_v
            C[p] = new_C
            x[p] = xp + dt * new_v
    for p in range(n_p):
        rec[frame, p] = x[p]


# --------------------------------------------------------------------------------------------
# Driver
# --------------------------------------------------------------------------------------------


def simulate(discs: list[Disc], n_frames: int, cfg: MPMConfig) -> list[np.ndarray]:
    """Simulate all discs in one batch for n_frames frames (frame 0 = initial positions).

    Returns one (n_frames, N_k, 2) float32 position array per disc. Raises UnstableSimulation
    (batch index and frame) as soon as a frame has a NaN/inf position or one outside [0, 1].
    """
    if n_frames < 1:
        raise ValueError(f"n_frames must be >= 1, got {n_frames}")
    if not discs:
        return []
    mats = [material_id(d.material) for d in discs]
    init_taichi()

    counts = np.array([len(d.positions) for d in discs], dtype=np.int64)
    offsets = np.concatenate([[0], np.cumsum(counts)])
    n_p = int(offsets[-1])
    n_b = len(discs)
    pos = [np.asarray(d.positions, dtype=np.float32).reshape(-1, 2) for d in discs]

    x = np.ascontiguousarray(np.concatenate(pos, axis=0), dtype=np.float32)
    v = np.repeat(np.array([d.velocity for d in discs], np.float32).reshape(n_b, 2), counts, axis=0)
    C = np.zeros((n_p, 2, 2), np.float32)
    F = np.zeros((n_p, 2, 2), np.float32)
    F[:, 0, 0] = 1.0
    F[:, 1, 1] = 1.0
    mat = np.repeat(np.array(mats, np.int32), counts)
    traj = np.repeat(np.arange(n_b, dtype=np.int32), counts)
    # Jp: volume correction (log) for sand, plastic volume ratio for the others
    Jp = np.where(mat == _SAND, 0.0, 1.0).astype(np.float32)
    alpha = np.repeat(np.array([sand_alpha(d.friction_angle) for d in discs], np.float32), counts)
    n_node = cfg.n_grid + 1
    grid_v = np.zeros((n_b, n_node, n_node, 2), np.float32)
    grid_m = np.zeros((n_b, n_node, n_node), np.float32)
    rec = np.empty((n_frames, n_p, 2), np.float32)
    rec[0] = x

    mu0, la0 = cfg.lame
    dx = cfg.dx
    p_vol = dx * dx
    scalars = (
        cfg.substeps,
        cfg.dt,
        dx,
        p_vol,
        p_vol * cfg.density,
        mu0,
        la0,
        cfg.gravity,
        cfg.padding,
        cfg.wall_friction,
    )
    _check_frame(rec[0], traj, 0)
    if n_p > 0:
        for t in range(1, n_frames):
            _advance_frame(x, v, C, F, Jp, mat, alpha, traj, grid_v, grid_m, rec, t, *scalars)
            _check_frame(rec[t], traj, t)
    return [rec[:, offsets[k] : offsets[k + 1]].copy() for k in range(n_b)]


def _check_frame(pos: np.ndarray, traj: np.ndarray, frame: int) -> None:
    """Raise UnstableSimulation if any (P, 2) position is non-finite or outside [0, 1]."""
    ok = (pos >= 0.0) & (pos <= 1.0)  # False for NaN
    if ok.all():
        return
    bad = np.unique(traj[~ok.all(axis=1)])
    raise UnstableSimulation(int(bad[0]), frame, bad.tolist())
