"""How the door world's physics is integrated and solved: `PhysicsConfig` and the MJX substep.

`DoorConfig.physics` holds these knobs; `DoorEnv.step` runs `substeps` calls of `substep_fn`'s
function per control step. The timestep is derived, `DoorConfig.timestep` = control_dt /
substeps. `substep_fn` is `mjx.step` itself, or `mjx.step` with trace-time rewrites
(envs/step_rewrites.py) for launch-bound GPU batches: the same maths.
"""
from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax
from mujoco import mjx

from envs import step_rewrites

SOLVER_LOOPS: tuple[str, ...] = ("while", "fixed")
LINALG: tuple[str, ...] = ("auto", "library", "unrolled")


@dataclasses.dataclass(frozen=True)
class PhysicsConfig:
    """How the physics is integrated and solved (`DoorConfig.physics`); the timestep is derived:
    `DoorConfig.timestep` = control_dt / substeps."""

    substeps: int = 10  # implicitfast physics steps per control step
    # Constraint solver budget (mjOption iterations / ls_iterations; MuJoCo's defaults are
    # 100 / 50). MJX runs the line search as a fixed-length scan of ls_iterations trips (under
    # vmap every trip executes), so this budget is most of a physics step's GPU time at small
    # batch. Newton converges here in <= 2 iterations of <= 4 line-search steps: 4 / 6 give
    # qpos identical to 100 / 50 (and within 3e-4 of MuJoCo C at the defaults) on the demos
    # and blocked-door replays; 1 iteration is NOT enough (MJX's single-step path diverges on
    # a blocked door).
    solver_iterations: int = 4
    ls_iterations: int = 6
    # Unroll factor of the substep loop: the same arithmetic with fewer loop trips (each trip
    # is a device loop iteration, which costs launch latency at GPU batch 1), for a longer
    # compile. 1 = a rolled loop.
    substep_unroll: int = 1
    # Trace-time rewrites of mjx.step for launch-bound GPU batches (envs/step_rewrites.py).
    # solver_loop: "while" (MJX's lax.while_loop: stops at convergence but, on a GPU, waits on
    # the host for its predicate every trip) or "fixed" (exactly solver_iterations guarded
    # trips; same results). linalg: "library" (cuSOLVER/LAPACK Cholesky and triangular solves),
    # "unrolled" (the nv x nv factorisations written out so XLA fuses them; same maths, float32
    # rounding differences) or "auto": "unrolled" on a GPU, where it is faster at every batch,
    # "library" on the CPU, where LAPACK wins at batch 1 (BENCHMARKS.md has the figures).
    solver_loop: str = "while"
    linalg: str = "auto"

    def __post_init__(self):
        for name in ("substeps", "solver_iterations", "ls_iterations", "substep_unroll"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"PhysicsConfig.{name} must be an int >= 1, got {v!r}")
        if self.solver_loop not in SOLVER_LOOPS:
            raise ValueError(f"solver_loop must be one of {SOLVER_LOOPS}, got "
                             f"{self.solver_loop!r}")
        if self.linalg not in LINALG:
            raise ValueError(f"linalg must be one of {LINALG}, got {self.linalg!r}")


def resolve_linalg(linalg: str, backend: str | None = None) -> str:
    """PhysicsConfig.linalg with "auto" resolved for `backend` (default: JAX's default backend)."""
    if linalg not in LINALG:
        raise ValueError(f"linalg must be one of {LINALG}, got {linalg!r}")
    if linalg != "auto":
        return linalg
    return "library" if (backend or jax.default_backend()) == "cpu" else "unrolled"


def substep_fn(physics: PhysicsConfig, nv: int) -> Callable:
    """`mjx.step`, rewritten where `physics` asks for it (`nv`: the model's DoF count, the size
    of the factorisations written out for linalg "unrolled")."""
    linalg = resolve_linalg(physics.linalg)
    if physics.solver_loop == "while" and linalg == "library":
        return mjx.step
    return step_rewrites.rewrite(
        mjx.step,
        while_trips=physics.solver_iterations if physics.solver_loop == "fixed" else None,
        unroll_linalg=nv if linalg == "unrolled" else 0)
