"""The memory a computation may take: one budget for the process, checked before any work.

Every solver states the bytes of its working set for given sizes before it runs
(:meth:`qcore.pca.PCA.memory_bytes` and the sparse methods' ``memory_bytes``), and a fit, a job
or a request whose working set would exceed :func:`memory_budget` is refused up front with
:class:`MemoryBudgetError` (a ``ValueError``: a 422 naming the field in the service, exit 2 on
the command line) instead of growing until the machine swaps.

``QSHAPE_MEMORY_BUDGET`` sets the budget in bytes (suffixes K, M, G, T of 1024 accepted); the
default is half of the machine's physical memory.
"""

from __future__ import annotations

import os
import re

from .params import InvalidParameterError

__all__ = ["ENV_VAR", "DEFAULT_FRACTION", "MemoryBudgetError", "memory_budget", "check_memory", "human_bytes",
           "physical_memory"]

ENV_VAR = "QSHAPE_MEMORY_BUDGET"
#: the share of the machine's memory one computation may take by default
DEFAULT_FRACTION = 0.5

_SUFFIX = {"": 1, "K": 1024, "M": 1024**2, "G": 1024**3, "T": 1024**4}


class MemoryBudgetError(InvalidParameterError):
    """A computation's working set would exceed the memory budget; ``param`` and the start of the
    message name the field to change, the message the bytes it would need and the budget."""


def physical_memory() -> int:
    """Bytes of physical memory of this machine (0 where the system does not say)."""
    try:
        return int(os.sysconf("SC_PHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return 0


def memory_budget() -> int:
    """The bytes one computation may take: ``QSHAPE_MEMORY_BUDGET``, else half of physical memory."""
    raw = os.environ.get(ENV_VAR, "").strip()
    if raw:
        m = re.fullmatch(r"(\d+(?:\.\d+)?)\s*([KMGT]?)i?B?", raw, flags=re.IGNORECASE)
        if not m or float(m.group(1)) <= 0:
            raise ValueError(f"{ENV_VAR} must be a positive number of bytes (e.g. 8G), got {raw!r}")
        return int(float(m.group(1)) * _SUFFIX[m.group(2).upper()])
    total = physical_memory()
    return int(DEFAULT_FRACTION * total) if total else 1 << 62


def human_bytes(n: float) -> str:
    """``n`` bytes for a message: 1.5 GiB, 320 MiB, 12 KiB, 80 bytes."""
    for unit, size in (("TiB", 1024**4), ("GiB", 1024**3), ("MiB", 1024**2), ("KiB", 1024)):
        if n >= size:
            return f"{n / size:.3g} {unit}"
    return f"{int(n)} bytes"


def check_memory(needed: float, what: str, field: str, hint: str = "") -> None:
    """Raise :class:`MemoryBudgetError` when ``needed`` bytes (for ``what``) exceed the budget.

    ``field`` is the parameter or request field to change: the error's ``param`` and the start of its message.
    """
    budget = memory_budget()
    if needed > budget:
        raise MemoryBudgetError(field, f"{field} {what} would need {human_bytes(needed)} ({int(needed)} bytes), more than "
                                f"the memory budget of {human_bytes(budget)} ({ENV_VAR})" + (f"; {hint}" if hint else ""))
