"""Which implementation of the particle filter's per-particle passes runs: the numpy reference or the compiled kernel.

The compiled kernel (``agents/core/kernel_rs/``, a Rust extension built by ``pip install`` when cargo is there,
imported as ``agents.core._kernel``) fuses the per-particle passes of :class:`~agents.core.particle_belief.ParticleBelief`:

- the prediction's Box-Muller transform and move (Eq. 11): one pass over the uniforms instead of eight numpy calls,
  with vectorised float32 ``log``, ``sin`` and ``cos`` (numpy's float32 ``log1p`` is a scalar loop);
- the moments pass (the weighted mean offset and mean unit vector of every cloud, the inputs of Eq. 6), rotated into
  the robot's frame in float64 and laid out for the control law in the same call;
- both in one call for a step without readings (``walk_moments``: a robot's usual step, whose cost at a batch of
  one is mostly the calls around the arithmetic).

The draws, the weighting and the resampling are the same numpy code on both paths: a run with the kernel uses the
same random numbers, and differs from the numpy path only by the rounding of the float32 passes (the kernel is the
more accurate of the two: within 4 ulp of the float64 transform, where numpy's ``cos(2 pi u)`` rounds its argument
first; the float64 rotation is the reference's, bit for bit where both use the same libm). A run's trajectories then part after some steps, as any
change of rounding makes them. On every x86-64 the kernel gives the same bits (AVX2 chosen at run time, no FMA
contraction, fixed summation order), so distributed and in-process runs still agree bit for bit when both use it.

``SWARM_KERNEL`` chooses, read when an estimator is made: ``auto`` (the default: the compiled kernel where it was
built, else numpy), ``numpy`` (the reference: the tables of docs/paper.md were made with it) or ``compiled`` (an error
if the extension was not built). Child processes (agents, agent hosts, an experiment's workers) inherit it, so one
setting covers a whole run. ``python bench/kernel.py`` runs Fig. 6b and 6c with both and prints the z-scores.
"""

from __future__ import annotations

import logging
import os
from types import ModuleType

ENV = "SWARM_KERNEL"
CHOICES = ("auto", "numpy", "compiled")
KERNELS = ("numpy", "compiled")  # what auto resolves to

log = logging.getLogger(__name__)
_said_fallback = False


class KernelUnavailable(RuntimeError):
    """SWARM_KERNEL=compiled where the extension was not built."""


_module: list[ModuleType | None] = []  # the import's outcome, once per process


def compiled_module() -> ModuleType | None:
    """The compiled kernel's module, or None where it was not built (no cargo when the package was installed)."""
    if not _module:
        try:
            from . import _kernel  # type: ignore[attr-defined]
        except ModuleNotFoundError:
            _kernel = None
        except ImportError as exc:  # built, but it does not load here (another glibc, a broken file): say why
            log.warning("the compiled particle filter kernel does not load (%s): the numpy reference runs", exc)
            _kernel = None
        _module.append(_kernel)
    return _module[0]


def selected(choice: str | None = None) -> ModuleType | None:
    """The kernel module to use (None: the numpy reference) for ``choice``, else ``$SWARM_KERNEL``, else auto.

    Raises ValueError for an unknown choice and :class:`KernelUnavailable` for ``compiled`` without the extension;
    auto without it is numpy (said once per process in the log)."""
    global _said_fallback
    name = (choice if choice is not None else os.environ.get(ENV, "")).strip().lower() or "auto"
    if name not in CHOICES:
        raise ValueError(f"{ENV} must be one of {', '.join(CHOICES)}, got {name!r}")
    if name == "numpy":
        return None
    module = compiled_module()
    if module is None and name == "auto":
        if not _said_fallback:
            _said_fallback = True
            log.info("the compiled particle filter kernel is not built here: the numpy reference runs (the same "
                     "statistics, slower; pip install with cargo on PATH builds it)")  # fmt: skip
        return None
    if module is None:
        raise KernelUnavailable(
            f"{ENV}=compiled, but the compiled kernel (agents.core._kernel) is not built: it is built by "
            "`pip install` of this package where cargo is on PATH (make .venv/.installed); or unset it for numpy"
        )
    return module


def active(choice: str | None = None) -> str:
    """``numpy`` or ``compiled``: what :func:`selected` picks for ``choice`` (or ``$SWARM_KERNEL``) here."""
    return "numpy" if selected(choice) is None else "compiled"


def describe() -> str:
    """One line for a benchmark's machine line: which kernels exist here and the instruction set the compiled one uses."""
    module = compiled_module()
    return "compiled kernel not built" if module is None else f"compiled kernel built ({module.isa()})"
