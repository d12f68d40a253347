"""Machine description printed by every benchmark."""

from __future__ import annotations

import os
import platform


def describe(extra: str = "") -> str:
    """One line: platform, CPU model, core counts, Python and library versions (+ ``extra``)."""
    cpu = platform.processor() or "unknown"
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    try:
        import numpy as np
        import torch

        libs = f"numpy {np.__version__}, torch {torch.__version__}"
    except Exception:  # pragma: no cover
        libs = ""
    affinity = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    line = f"{platform.platform()} | {cpu} | {os.cpu_count()} CPUs ({affinity} usable) | Python {platform.python_version()} | {libs}"
    return f"{line} | {extra}" if extra else line
