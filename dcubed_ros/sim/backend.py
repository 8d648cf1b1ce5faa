"""Choosing and starting Taichi's backend once per process: `cuda` when available, else `cpu`."""
from __future__ import annotations

import os

import taichi as ti

_ARCH: str | None = None


def init(arch: str | None = None) -> str:
    """Start Taichi on `arch` ('cpu', 'cuda' or None/'auto': cuda when available); return the arch in use.
    `DCUBED_ARCH` gives the arch when none is asked for, `DCUBED_CPU_THREADS` the CPU threads (default: all).

    Taichi can only be started once per process; asking again for another arch is an error rather than
    a silent reset that would invalidate every simulator already built.
    """
    global _ARCH
    arch = (arch or os.environ.get("DCUBED_ARCH") or "auto").lower()
    if arch not in ("auto", "cpu", "cuda"):
        raise ValueError(f"--arch must be cpu, cuda or auto, got {arch!r}")
    if _ARCH is not None:
        if arch not in ("auto", _ARCH):
            raise RuntimeError(f"Taichi already runs on {_ARCH}; cannot switch to {arch} in the same process")
        return _ARCH
    kwargs = dict(default_fp=ti.f32, default_ip=ti.i32, log_level=ti.ERROR, offline_cache=True, random_seed=0)
    if os.environ.get("DCUBED_CPU_THREADS"):  # e.g. 1 per process when several processes share the cores
        kwargs["cpu_max_num_threads"] = int(os.environ["DCUBED_CPU_THREADS"])
    if arch in ("auto", "cuda"):
        ti.init(arch=ti.cuda, **kwargs)
        used = "cuda" if ti.lang.impl.current_cfg().arch == ti.cuda else "cpu"
        if arch == "cuda" and used != "cuda":
            raise RuntimeError("--arch cuda was asked for but Taichi found no usable CUDA device")
    else:
        ti.init(arch=ti.cpu, **kwargs)
        used = "cpu"
    _ARCH = used
    return used
