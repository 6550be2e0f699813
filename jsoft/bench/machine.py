"""What the numbers were measured on: CPU, caches, cores, memory, versions, load, peak memory."""
from __future__ import annotations

import os
import platform
import resource
import sys
from pathlib import Path

import jax
import numpy as np


def load_average() -> float | None:
    """1-minute load average (runnable processes, averaged): above the core count, we share the CPU."""
    try:
        return float(os.getloadavg()[0])
    except (OSError, AttributeError):
        return None


def peak_rss_mb() -> float:
    """High-water mark of this process's resident memory (ru_maxrss is in kB on Linux, bytes on macOS)."""
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return rss / (1024.0 * 1024.0) if sys.platform == "darwin" else rss / 1024.0


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _cpu_flags() -> list[str]:
    """The vector extensions that matter for dense layers (AVX-512, AMX, half-precision)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    have = set(line.split(":", 1)[1].split())
                    keep = ("avx2", "fma", "avx512f", "avx512_bf16", "avx512_fp16", "amx_bf16", "amx_tile", "f16c")
                    return [k for k in keep if k in have]
    except OSError:
        pass
    return []


def _caches() -> dict:
    out = {}
    base = Path("/sys/devices/system/cpu/cpu0/cache")
    for idx in sorted(base.glob("index*")) if base.exists() else []:
        try:
            level = (idx / "level").read_text().strip()
            kind = (idx / "type").read_text().strip()
            size = (idx / "size").read_text().strip()
        except OSError:
            continue
        if kind != "Instruction":
            out[f"L{level}"] = size
    return out


def _mem_total_gb() -> float | None:
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemTotal"):
                    return round(int(line.split()[1]) / 1024**2, 1)
    except OSError:
        pass
    return None


def machine_info() -> dict:
    """What the numbers were measured on."""
    import jaxlib

    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        usable = os.cpu_count()
    thp = None
    try:
        thp = Path("/sys/kernel/mm/transparent_hugepage/enabled").read_text().strip()
    except OSError:
        pass
    return {
        "cpu": _cpu_model(), "cpu_flags": _cpu_flags(), "caches": _caches(),
        "cores": os.cpu_count(), "cores_usable": usable, "memory_gb": _mem_total_gb(),
        "python": platform.python_version(), "jax": jax.__version__, "jaxlib": jaxlib.__version__,
        "numpy": np.__version__, "backend": jax.default_backend(),
        "devices": [str(d) for d in jax.devices()], "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "transparent_hugepages": thp, "load_average_1min": load_average(),
    }


def memory_bandwidth_gb_per_s(mb: int = 128, repeats: int = 5) -> dict:
    """Measured main-memory bandwidth: the best and median of `repeats` copies of an `mb` MB float32 array
    (bytes read + written per second), far larger than the last-level cache so DRAM is what is timed."""
    import time

    src = np.ones(mb * 2**20 // 4, np.float32)
    dst = np.empty_like(src)
    times = []
    for _ in range(repeats + 1):
        t0 = time.perf_counter()
        np.copyto(dst, src)
        times.append(time.perf_counter() - t0)
    rates = 2 * src.nbytes / np.asarray(times[1:]) / 1e9
    return {"best": float(rates.max()), "median": float(np.median(rates)), "mb": mb}
