"""What this machine can do: matmul and convolution micro-benchmarks (the MFU denominator), timing and memory.

MFU here is achieved FLOP/s over the *measured* peak of the same process on the same device, not a datasheet
number: on a shared 2-core VM the datasheet says nothing about the cycles we actually get. The peak of a dtype
is the faster of a large square matmul and a ResNet-like 3x3 convolution, both in the layout the model uses; a
bf16 (autocast) step is measured against the faster of the bf16 and fp32 peaks (``autocast_peak``).
Training steps are reported as medians (with the minimum alongside); peaks as the fastest call.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import re
import statistics
import time
from collections.abc import Callable, Hashable
from pathlib import Path

import torch
import torch.nn.functional as F

from driveworld.train.numerics import native_bf16

DTYPES: dict[str, torch.dtype] = {"fp32": torch.float32, "bf16": torch.bfloat16}
PEAK_BUDGET_S = 3.0  # per micro-benchmark: ~0.3 s where the dtype is fast, a cap where it is emulated


def default_device() -> torch.device:
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def time_calls(fn: Callable[[], object], device: torch.device, repeats: int, warmup: int = 2,
               budget_s: float | None = None) -> list[float]:
    """Seconds of each of ``repeats`` calls of ``fn`` after ``warmup`` untimed calls (device-synchronised).

    ``budget_s`` stops early once that much time has passed (after at least one warm-up and one timed call): a
    slow path, such as bf16 matmuls emulated on a CPU without native bf16 (~1 GFLOP/s), then costs seconds, not
    a minute, and its fastest call is still a fair peak.
    """
    start_all = time.perf_counter()

    def spent() -> bool:
        return budget_s is not None and time.perf_counter() - start_all > budget_s

    for _ in range(warmup):
        fn()
        synchronize(device)
        if spent():
            break
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        synchronize(device)
        times.append(time.perf_counter() - start)
        if spent():
            break
    return times


def time_interleaved(fns: dict[Hashable, Callable[[], object]], device: torch.device, repeats: int,
                     warmup: int = 2) -> dict[Hashable, float]:
    """Median seconds per call of each function, timed round-robin: on a shared machine a burst of someone
    else's work then slows every candidate a little instead of one of them a lot."""
    for fn in fns.values():
        time_calls(fn, device, 0, warmup)
    times: dict[Hashable, list[float]] = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            times[name] += time_calls(fn, device, 1, warmup=0)
    return {name: median(t) for name, t in times.items()}


def median(values: list[float]) -> float:
    return statistics.median(values)


def matmul_flops_per_s(device: torch.device, dtype: torch.dtype, n: int, repeats: int = 10) -> float:
    a = torch.randn(n, n, device=device, dtype=dtype)
    b = torch.randn(n, n, device=device, dtype=dtype)
    return 2 * n**3 / min(time_calls(lambda: a @ b, device, repeats, budget_s=PEAK_BUDGET_S))


def conv_flops_per_s(device: torch.device, dtype: torch.dtype, batch: int, channels: int, size: int,
                     repeats: int = 10) -> float:
    """A 3x3, stride 1 convolution as in a ResNet stage, NCHW as the model feeds it."""
    x = torch.randn(batch, channels, size, size, device=device, dtype=dtype)
    w = torch.randn(channels, channels, 3, 3, device=device, dtype=dtype)
    flops = 2 * batch * channels * channels * 9 * size * size
    return flops / min(time_calls(lambda: F.conv2d(x, w, padding=1), device, repeats, budget_s=PEAK_BUDGET_S))


def measure_peaks(device: torch.device, dtypes: tuple[str, ...] = ("fp32", "bf16"),
                  quick: bool = False) -> dict[str, dict[str, float]]:
    """FLOP/s of the matmul and conv micro-benchmarks per dtype and their max, the ``peak``.

    Each uses its fastest call: a peak is what the machine can do, and other jobs only ever slow a call down, so
    the MFU it divides is conservative. ``quick`` uses small problems (tests, the debug preset): fast, but they
    under-estimate the peak.
    """
    if "bf16" in dtypes and "fp32" not in dtypes:
        dtypes = ("fp32", *dtypes)  # a bf16 autocast step also runs fp32 ops: see ``autocast_peak``
    if device.type == "cuda":
        n, conv = (2048, (16, 128, 32)) if quick else (8192, (64, 256, 56))
    else:
        n, conv = (1024, (4, 128, 32)) if quick else (2048, (8, 256, 56))
    peaks = {}
    with torch.no_grad():
        for name in dtypes:
            dtype = DTYPES[name]
            mm = matmul_flops_per_s(device, dtype, n)
            cv = conv_flops_per_s(device, dtype, *conv)
            peaks[name] = {"matmul": mm, "conv": cv, "peak": max(mm, cv)}
    return peaks


def autocast_peak(peaks: dict[str, dict[str, float]], dtype: str) -> float:
    """The peak FLOP/s a step run under ``dtype`` can reach: the MFU denominator.

    A bf16 step is an *autocast* step: norms, softmax, losses and whatever autocast keeps in fp32 run in fp32, so
    its ceiling is the faster of the two precisions' peaks. On a CPU without AVX512-BF16 / AMX, bf16 matmuls are
    emulated (a few GFLOP/s against ~100 fp32) and dividing by the bf16 peak alone gives an MFU far above 100 %.
    """
    if dtype == "bf16":
        return max(peaks["bf16"]["peak"], peaks["fp32"]["peak"])
    return peaks[dtype]["peak"]


class PeakMemory:
    """Peak memory of a code region, in GB.

    CUDA: ``torch.cuda.max_memory_allocated`` (tensors only). CPU: the process's resident-set high-water mark
    (VmHWM), reset by writing 5 to /proc/self/clear_refs (Linux >= 4.0); it includes the interpreter and the
    torch libraries (~0.5-1 GB), which is what a user's machine must hold too. Where /proc is missing
    (macOS), ``peak_gb`` falls back to ``ru_maxrss``, which cannot be reset: the process-lifetime peak.
    """

    def __init__(self, device: torch.device) -> None:
        self.device = device

    def reset(self) -> None:
        if self.device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(self.device)
            return
        # Hand freed heap back to the OS first (glibc keeps it resident otherwise), so a model measured earlier
        # in this process does not raise the baseline of the next one.
        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL("libc.so.6").malloc_trim(0)
        clear = Path("/proc/self/clear_refs")
        # A read-only /proc (some containers) leaves the high-water mark of the whole process.
        if clear.exists():
            with contextlib.suppress(OSError):
                clear.write_text("5")

    def peak_gb(self) -> float:
        if self.device.type == "cuda":
            return torch.cuda.max_memory_allocated(self.device) / 1e9
        peak = _proc_status_gb("VmHWM")
        if peak is not None:
            return peak
        import resource

        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e9  # bytes on macOS

    def current_gb(self) -> float:
        """What is held now (CUDA tensors, CPU resident set): subtract it to get a region's own peak."""
        if self.device.type == "cuda":
            return torch.cuda.memory_allocated(self.device) / 1e9
        return _proc_status_gb("VmRSS") or 0.0


def _proc_status_gb(field: str) -> float | None:
    status = Path("/proc/self/status")
    match = re.search(rf"{field}:\s+(\d+) kB", status.read_text()) if status.exists() else None
    return int(match.group(1)) * 1e3 / 1e9 if match else None


def cpu_model() -> str:
    """The CPU's model name from /proc/cpuinfo (``platform.processor()`` is empty on most Linux builds)."""
    cpuinfo = Path("/proc/cpuinfo")
    match = re.search(r"^model name\s*:\s*(.+)$", cpuinfo.read_text(), re.M) if cpuinfo.exists() else None
    return match.group(1).strip() if match else "unknown"


def load_avg_1m() -> float | None:
    """The 1-minute load average (None where the OS has none): above the thread count, other jobs shared the cores."""
    return round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg") else None


def machine() -> dict[str, object]:
    """What the numbers were measured on: device, threads, and the load average (other jobs skew timings)."""
    info: dict[str, object] = {"device": str(default_device()), "cpu": cpu_model(), "torch": torch.__version__,
                               "threads": torch.get_num_threads(), "cpus": os.cpu_count(),
                               "native_bf16": native_bf16(default_device())}
    if torch.cuda.is_available():
        info["gpu"] = torch.cuda.get_device_name()
    if (load := load_avg_1m()) is not None:
        info["load_avg_1m"] = load
    return info
