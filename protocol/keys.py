"""Every Zenoh key expression of acch-servo, in one place (docs/system.md has the table).

All keys live under ``acchservo/<run_id>/``, so two runs on one router never meet.
"""

from __future__ import annotations

import re

ROOT = "acchservo"
ROLES = ("learner", "actor", "monitor")
CHUNK_PATTERN = r"^[A-Za-z0-9_.-]{1,64}$"
_CHUNK = re.compile(CHUNK_PATTERN)


def check_chunk(kind: str, value: str) -> str:
    """A run id or actor id is one key chunk: letters, digits, '_', '-', '.' (1..64)."""
    if not isinstance(value, str) or not _CHUNK.match(value):
        raise ValueError(f"{kind} {value!r} must be 1-64 characters of letters, digits, '_', '-' or '.'")
    return value


def run_prefix(run_id: str) -> str:
    return f"{ROOT}/{check_chunk('run id', run_id)}"


def transitions(run_id: str, actor_id: str) -> str:
    """actor -> learner: TransitionBatch."""
    return f"{run_prefix(run_id)}/transitions/{check_chunk('actor id', actor_id)}"


def all_transitions(run_id: str) -> str:
    return f"{run_prefix(run_id)}/transitions/*"


def episodes(run_id: str, actor_id: str) -> str:
    """actor -> monitor, train: EpisodeSummary at the end of every episode."""
    return f"{run_prefix(run_id)}/episodes/{check_chunk('actor id', actor_id)}"


def all_episodes(run_id: str) -> str:
    return f"{run_prefix(run_id)}/episodes/*"


def qtable(run_id: str) -> str:
    """learner -> all: QTableSnapshot broadcast; also a queryable answering the latest one."""
    return f"{run_prefix(run_id)}/qtable"


def codebook(run_id: str) -> str:
    """learner -> all: CodebookUpdate deltas; the queryable answers the full set."""
    return f"{run_prefix(run_id)}/codebook"


def learner_status(run_id: str) -> str:
    """learner -> monitor, train: LearnerStatus counters."""
    return f"{run_prefix(run_id)}/learner/status"


def monitor_status(run_id: str) -> str:
    """monitor -> anyone (train, watch): MonitorStatus."""
    return f"{run_prefix(run_id)}/monitor/status"


def alive(run_id: str, role: str, service_id: str) -> str:
    """Liveliness token of one service."""
    if role not in ROLES:
        raise ValueError(f"role must be one of {ROLES}, got {role!r}")
    return f"{run_prefix(run_id)}/alive/{role}/{check_chunk('service id', service_id)}"


def all_alive(run_id: str) -> str:
    return f"{run_prefix(run_id)}/alive/**"


def alive_role(run_id: str, role: str) -> str:
    """The liveliness tokens of every service of one role."""
    if role not in ROLES:
        raise ValueError(f"role must be one of {ROLES}, got {role!r}")
    return f"{run_prefix(run_id)}/alive/{role}/*"


def parse_transitions(key: str) -> str | None:
    """The actor id a transitions key names, or None if it is not one."""
    parts = str(key).split("/")
    if len(parts) == 4 and parts[0] == ROOT and parts[2] == "transitions" and _CHUNK.match(parts[3]):
        return parts[3]
    return None


def parse_episodes(key: str) -> str | None:
    """The actor id an episodes key names, or None if it is not one."""
    parts = str(key).split("/")
    if len(parts) == 4 and parts[0] == ROOT and parts[2] == "episodes" and _CHUNK.match(parts[3]):
        return parts[3]
    return None


def parse_alive(key: str) -> tuple[str, str] | None:
    """(role, id) of a liveliness key, or None if it is not one."""
    parts = str(key).split("/")
    if len(parts) == 5 and parts[0] == ROOT and parts[2] == "alive":
        return parts[3], parts[4]
    return None
