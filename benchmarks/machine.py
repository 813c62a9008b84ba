"""The machine a benchmark ran on, printed with its figures (shared by the scripts in benchmarks/)."""

from __future__ import annotations

import datetime
import os
import platform
import time

import torch


def cpu_name() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            return next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        return platform.processor() or platform.machine()


def machine_info(device: torch.device | str | None = None) -> str:
    """One line: date, OS, CPU, cores, torch version and threads, load average, and the GPU if one is used."""
    device = torch.device(device) if device is not None else torch.device("cpu")
    info = (
        f"{datetime.date.today().isoformat()} | {platform.platform()} | {cpu_name()} | {os.cpu_count()} logical CPUs | "
        f"python {platform.python_version()} | torch {torch.__version__} ({torch.get_num_threads()} threads) | "
        f"load average {os.getloadavg()[0]:.1f}"
    )
    if device.type == "cuda":
        info += f" | GPU {torch.cuda.get_device_name(device)}"
    return info


def sync(device: torch.device) -> None:
    """Wait for the device's queued work: CUDA kernels run asynchronously, so time them to completion."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def wall_and_cpu_times(fn, device: torch.device, warmup: int = 1, iters: int = 3) -> tuple[list[float], list[float]]:
    """Sorted wall-clock seconds and sorted CPU seconds of this process (all its threads) of ``iters`` calls of
    ``fn()`` after ``warmup`` calls, synchronised on ``device``. On cores shared with other jobs the CPU time
    moves much less than the wall clock, and with one torch thread it bounds the uncontended wall time."""
    for _ in range(warmup):
        fn()
    sync(device)
    wall, cpu = [], []
    for _ in range(iters):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        sync(device)
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return sorted(wall), sorted(cpu)


def wall_times(fn, device: torch.device, warmup: int = 1, iters: int = 3) -> list[float]:
    """Sorted wall-clock seconds of ``iters`` calls of ``fn()`` after ``warmup`` calls, synchronised on ``device``."""
    return wall_and_cpu_times(fn, device, warmup, iters)[0]


def default_device() -> torch.device:
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")
