"""A job's states, the one place they are named (the records, the API's models, the client).

A job is ``queued`` until a worker claims it, ``running`` while one holds its lease, and ends
``succeeded``, ``failed`` or ``cancelled``; only the active states may still change.
"""

from __future__ import annotations

from typing import Literal

__all__ = ["JOB_STATES", "ACTIVE_STATES", "TERMINAL_STATES", "State"]

JOB_STATES = ("queued", "running", "succeeded", "failed", "cancelled")
ACTIVE_STATES = frozenset(JOB_STATES[:2])
TERMINAL_STATES = frozenset(JOB_STATES[2:])
#: the states as a type, for pydantic models and query parameters
State = Literal[JOB_STATES]  # type: ignore[valid-type]
