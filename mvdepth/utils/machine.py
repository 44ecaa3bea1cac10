"""Where something ran: the processor, threads and library versions (benchmarks, training runs).

Two CPUs give slightly different floating-point results, and training amplifies them: the same
run on two machines diverges after a few hundred steps, so benchmark tables and training runs
say which machine they ran on.
"""

from __future__ import annotations

import os
import platform

import torch


def device_description(device: torch.device) -> str:
    """E.g. ``cpu (x86_64, 2 threads)`` or ``cuda (NVIDIA H100 80GB HBM3)``."""
    if device.type == "cuda":
        return f"cuda ({torch.cuda.get_device_name(device)})"
    chip = platform.processor() or platform.machine()
    return f"cpu ({chip}, {torch.get_num_threads()} threads)"


def cpu_name() -> str:
    """The processor's model name (``/proc/cpuinfo``), else what :mod:`platform` knows."""
    try:
        with open("/proc/cpuinfo") as f:
            return next(line.split(":", 1)[1].strip() for line in f if "model name" in line)
    except (OSError, StopIteration):
        return platform.processor() or platform.machine()


def machine_info(device: torch.device | str = "cpu") -> dict:
    """The device, CPU, core and thread counts, Python, torch and platform versions."""
    device = torch.device(device)
    info = {
        "device": device_description(device),
        "cpu": cpu_name(),
        "cpu_cores": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "platform": platform.platform(),
    }
    if device.type == "cuda":
        info["cuda"] = torch.version.cuda
        info["gpu"] = torch.cuda.get_device_name(device)
    return info
