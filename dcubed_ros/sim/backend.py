"""Choosing and starting Taichi's backend once per process: `cuda` when available, else `cpu`.

What differs on CUDA, in one place (the simulators ask here instead of testing the arch themselves):

* **Scatter** (`serial_scatter`): p2g adds every particle's momentum to 27 grid nodes. On the CPU each
  environment's particles run serially with plain adds (mpm.py shares the environments out between threads;
  the differentiable diff_mpm.py runs the whole loop serially), faster than threads contending on atomics;
  on CUDA every particle runs in parallel with float atomic adds, so the order of the sums, and the last bits of the grid, vary
  from run to run: CUDA results are not bit-reproducible (the CPU's are). Any other Taichi arch is refused.
* **Device memory** (`claim_device_memory`): on CUDA, Taichi 1.7.4 takes one buffer of device memory at
  `ti.init` (`device_memory_GB`, 1 GB unless told) and carves every field and its own lists out of it; running out is a device-side assert in the middle of a kernel
  ("Out of CUDA pre-allocated memory"). So the pool is sized here (`DCUBED_CUDA_MEMORY_GB`, default
  `CUDA_POOL_GB_DEFAULT`, at most 90% of the card) and every simulator claims its estimated need before it
  allocates: too little raises DeviceMemoryError naming B, the sizes and the setting, before any kernel runs.
* **Held memory**: a claim can say that part of it stays taken until the process ends (`held`; Taichi's
  pointer SNodes keep their block chunks so). The simulators' grids are dense now, so they hold none.
"""
from __future__ import annotations

import os

import taichi as ti

_ARCH: str | None = None
CUDA_POOL_GB_DEFAULT = 8.0  # fits the paper profile's B = 64 batch and a B = 16 differentiable one
_POOL_BYTES: int | None = None  # Taichi's CUDA pool of this process (None on the CPU: host memory grows)
_LIVE: dict[int, int] = {}  # claim id -> bytes given back when that simulator is destroyed
_HELD = 0  # bytes kept until the process ends (e.g. a pointer SNode's chunks)
_NEXT_CLAIM = 0
POOL_OVERHEAD_BYTES = 64 << 20  # Taichi's own share of the pool (runtime, random states, element lists)


class DeviceMemoryError(MemoryError):
    """A simulator would not fit in Taichi's CUDA memory pool; raised before anything is allocated."""


def init(arch: str | None = None) -> str:
    """Start Taichi on `arch` ('cpu', 'cuda' or None/'auto': cuda when available); return the arch in use.
    `DCUBED_ARCH` gives the arch when none is asked for, `DCUBED_CPU_THREADS` the CPU threads (default: all).
    `DCUBED_ARCH_OVERRIDE` replaces whatever arch is asked for (running the tests, written for the CPU, on a
    GPU: bench/gpu_check.py). `DCUBED_CUDA_MEMORY_GB` sizes Taichi's CUDA memory pool (see the module doc).

    Taichi can only be started once per process; asking again for another arch is an error rather than
    a silent reset that would invalidate every simulator already built.
    """
    global _ARCH, _POOL_BYTES
    arch = (os.environ.get("DCUBED_ARCH_OVERRIDE") or arch or os.environ.get("DCUBED_ARCH") or "auto").lower()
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
        pool = cuda_pool_bytes(cuda_total_memory())
        ti.init(arch=ti.cuda, device_memory_GB=pool / (1 << 30), **kwargs)
        used = "cuda" if ti.lang.impl.current_cfg().arch == ti.cuda else "cpu"
        if arch == "cuda" and used != "cuda":
            raise RuntimeError("--arch cuda was asked for but Taichi found no usable CUDA device")
        _POOL_BYTES = pool if used == "cuda" else None
    else:
        ti.init(arch=ti.cpu, **kwargs)
        used = "cpu"
    _ARCH = used
    return used


def cuda_total_memory() -> int | None:
    """Bytes of memory of CUDA device 0 from the driver (libcuda), or None without one."""
    import ctypes

    try:
        cuda = ctypes.CDLL("libcuda.so.1")
        dev, total = ctypes.c_int(), ctypes.c_size_t()
        if cuda.cuInit(0) or cuda.cuDeviceGet(ctypes.byref(dev), 0) or \
                cuda.cuDeviceTotalMem_v2(ctypes.byref(total), dev):
            return None
        return int(total.value)
    except (OSError, AttributeError):
        return None


def cuda_pool_bytes(total: int | None, setting: str | None = None) -> int:
    """Taichi's CUDA pool: `DCUBED_CUDA_MEMORY_GB` (or `setting`), default CUDA_POOL_GB_DEFAULT, at most 90% of
    a card of `total` bytes (Taichi itself asserts when asked for more than the card has)."""
    setting = setting if setting is not None else os.environ.get("DCUBED_CUDA_MEMORY_GB")
    try:
        gb = float(setting) if setting else CUDA_POOL_GB_DEFAULT
    except ValueError:
        raise ValueError(f"DCUBED_CUDA_MEMORY_GB must be a number of GB, got {setting!r}") from None
    if gb <= 0:
        raise ValueError(f"DCUBED_CUDA_MEMORY_GB must be > 0, got {setting!r}")
    pool = int(gb * (1 << 30))
    if total:
        if setting and pool > total:
            raise ValueError(f"DCUBED_CUDA_MEMORY_GB={setting} is more than the card's {total / (1 << 30):.1f} GB")
        pool = min(pool, int(0.9 * total))
    return pool


def serial_scatter() -> bool:
    """Whether p2g's scatter runs serially with plain adds (the CPU) or in parallel with float atomics (CUDA:
    not bit-reproducible). Other Taichi archs are refused: the simulators are written and tested for these two."""
    arch = ti.lang.impl.current_cfg().arch
    if arch in (ti.x64, ti.arm64):
        return True
    if arch == ti.cuda:
        return False
    raise RuntimeError(f"the MPM scatter is written for the CPU (serial, plain adds) and CUDA (parallel float "
                       f"atomics), not for Taichi arch {arch}")


def device_pool_bytes() -> int | None:
    """This process's Taichi CUDA pool in bytes; None on the CPU."""
    return _POOL_BYTES


def check_device_memory(what: str, need: int, pool: int | None, in_use: int) -> None:
    """Raise DeviceMemoryError unless `need` more bytes fit in a pool of `pool` bytes of which `in_use` are used
    (no pool, as on the CPU: nothing to check)."""
    if pool is None:
        return
    free = pool - in_use - POOL_OVERHEAD_BYTES
    if need > free:
        gb = 1 << 30
        raise DeviceMemoryError(
            f"{what} needs ~{need / gb:.2f} GB of Taichi's CUDA memory pool, which has {pool / gb:.2f} GB "
            f"({in_use / gb:.2f} GB already taken by this process's simulators, {POOL_OVERHEAD_BYTES >> 20} MB "
            f"kept for Taichi); set DCUBED_CUDA_MEMORY_GB to at least "
            f"{(need + in_use + POOL_OVERHEAD_BYTES) / gb * 1.1:.1f}, or simulate fewer environments at once")


def claim_device_memory(what: str, freed_on_destroy: int, held: int = 0) -> int:
    """Claim a simulator's device memory before it allocates: `freed_on_destroy` bytes (its dense fields) come
    back with `release_device_memory`, `held` bytes (a pointer SNode's chunks) stay taken until the process ends.
    Returns a claim id. On the CPU this is bookkeeping only."""
    global _HELD, _NEXT_CLAIM
    check_device_memory(what, freed_on_destroy + held, _POOL_BYTES, _HELD + sum(_LIVE.values()))
    _NEXT_CLAIM += 1
    _LIVE[_NEXT_CLAIM] = int(freed_on_destroy)
    _HELD += int(held)
    return _NEXT_CLAIM


def release_device_memory(claim: int | None) -> None:
    _LIVE.pop(claim, None)
