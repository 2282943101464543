"""What every bench result file records beside its figures: the machine, the date and the package versions.

Why the versions: the same code and seed gave other nets on a fresh machine with newer packages (BENCHMARKS.md,
"Session 12": Flapper seed 0's clone 90.88 there, 117.50 before), so a figure is only comparable with figures
from the same machine and package set."""

from __future__ import annotations

import platform
import sys
import time
from importlib import metadata

PACKAGES = ("torch", "numpy", "opencv-python-headless", "stable-baselines3", "gymnasium", "pygame", "numba",
            "rerun-sdk")


def versions() -> dict[str, str]:
    """{package: installed version} of the packages the figures depend on ("-" where one is missing)."""
    out = {}
    for name in PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "-"
    return out


def stamp() -> dict[str, object]:
    """{"machine": ..., "date": ..., "packages": {...}} for a results JSON."""
    return {"machine": f"{platform.machine()} {platform.processor() or ''} python {sys.version.split()[0]}".replace(
                "  ", " "),
            "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
            "packages": versions()}
