"""What every bench result file records beside its figures: the machine and the date."""

from __future__ import annotations

import platform
import sys
import time


def stamp() -> dict[str, str]:
    """{"machine": ..., "date": ...} for a results JSON."""
    return {"machine": f"{platform.machine()} {platform.processor() or ''} python {sys.version.split()[0]}".replace(
                "  ", " "),
            "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}
