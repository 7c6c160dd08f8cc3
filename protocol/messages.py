"""Message schemas: pydantic models, msgpack on the wire.

Every message is a msgpack map with a ``schema`` version and a ``kind``. A numpy array travels
as a map ``{"dtype": "<f4", "shape": [...], "data": <bytes>}`` (little-endian, C order), so
any msgpack reader can decode it without this package:

    import msgpack, numpy as np
    msg = msgpack.unpackb(payload)
    q = np.frombuffer(msg["q"]["data"], dtype=msg["q"]["dtype"]).reshape(msg["q"]["shape"])

``decode`` raises one typed error, ``ProtocolError``, for anything malformed; its ``reason``
is a short word that services count rejections by.
"""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

import msgpack
import numpy as np
from pydantic import (BaseModel, BeforeValidator, ConfigDict, Field, PlainSerializer,
                      ValidationError, model_validator)

SCHEMA_VERSION = 1
N_ACTIONS = 5
MAX_MESSAGE_BYTES = 64 * 1024 * 1024
MAX_BATCH = 4096

_DTYPES = {"<f4", "<f8", "<i1", "<i2", "<i4", "<i8", "<u1", "|u1", "|i1", "|b1", "<u4", "<u8"}


class ProtocolError(ValueError):
    """A message that cannot be used; ``reason`` says why in one word."""

    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


def encode_array(array: np.ndarray) -> dict:
    array = np.ascontiguousarray(array)
    dtype = array.dtype.newbyteorder("<") if array.dtype.byteorder == ">" else array.dtype
    array = array.astype(dtype, copy=False)
    return {"dtype": dtype.str, "shape": list(array.shape), "data": array.tobytes()}


def decode_array(value: Any) -> np.ndarray:
    if isinstance(value, np.ndarray):
        return value
    if not isinstance(value, dict) or set(value) != {"dtype", "shape", "data"}:
        raise ValueError("an array must be a map with exactly dtype, shape and data")
    dtype, shape, data = value["dtype"], value["shape"], value["data"]
    if dtype not in _DTYPES:
        raise ValueError(f"array dtype {dtype!r} is not allowed")
    if not isinstance(shape, (list, tuple)) or not all(isinstance(n, int) and n >= 0 for n in shape):
        raise ValueError("array shape must be a list of non-negative integers")
    if not isinstance(data, (bytes, bytearray)):
        raise ValueError("array data must be bytes")
    expected = math.prod(shape) * np.dtype(dtype).itemsize   # Python ints: a huge shape cannot wrap
    if expected != len(data):
        raise ValueError(f"array data holds {len(data)} bytes, shape {list(shape)} of {dtype} needs {expected}")
    return np.frombuffer(data, dtype=dtype).reshape(shape)


Array = Annotated[np.ndarray, BeforeValidator(decode_array), PlainSerializer(encode_array)]


class Message(BaseModel):
    model_config = ConfigDict(arbitrary_types_allowed=True, populate_by_name=True, frozen=False,
                              extra="forbid", allow_inf_nan=False)
    schema_version: Literal[SCHEMA_VERSION] = Field(SCHEMA_VERSION, alias="schema")
    run_id: str


def _finite(name: str, array: np.ndarray) -> None:
    if array.dtype.kind == "f" and not np.isfinite(array).all():
        raise ValueError(f"{name} holds NaN or infinite values")


class TransitionBatch(Message):
    """Consecutive transitions of one actor (struct of arrays, N rows).

    ``first_seq`` numbers the first row in the actor's own transition count (rows are
    first_seq, first_seq + 1, ...), so the learner applies each actor's rows in order and
    counts gaps and duplicates. States are codebook ids (>= 0) from the actor's replica, or
    ``-(k + 1)`` for row k of ``new_acchs``: an ACCH farther than the threshold from every
    stored one, for the learner to add (or to match to a state it added meanwhile).
    """
    kind: Literal["transitions"] = "transitions"
    actor_id: str
    incarnation: str = ""      # changes when an actor with this id restarts
    first_seq: int = Field(ge=0)
    episode_id: Array
    step: Array
    state: Array
    action: Array
    reward: Array
    next_state: Array
    terminated: Array
    truncated: Array
    policy_version: Array
    new_acchs: Array

    @model_validator(mode="after")
    def _check(self) -> "TransitionBatch":
        n = self.state.shape[0] if self.state.ndim == 1 else -1
        if not 1 <= n <= MAX_BATCH:
            raise ValueError(f"a batch holds 1..{MAX_BATCH} transitions, got shape {self.state.shape}")
        for name in ("episode_id", "step", "state", "action", "reward", "next_state", "terminated",
                     "truncated", "policy_version"):
            column = getattr(self, name)
            if column.shape != (n,):
                raise ValueError(f"column {name} has shape {column.shape}, expected ({n},)")
        for name in ("episode_id", "step", "state", "action", "next_state", "policy_version"):
            if getattr(self, name).dtype.kind not in "iu":
                raise ValueError(f"column {name} must hold integers")
        if self.new_acchs.ndim != 2 or self.new_acchs.dtype.kind != "f":
            raise ValueError("new_acchs must be a 2-D float array")
        _finite("reward", self.reward)
        _finite("new_acchs", self.new_acchs)
        if ((self.action < 0) | (self.action >= N_ACTIONS)).any():
            raise ValueError(f"action out of range 0..{N_ACTIONS - 1}")
        m = self.new_acchs.shape[0]
        for name in ("state", "next_state"):
            ids = getattr(self, name)
            if (ids < -m).any():
                raise ValueError(f"{name} refers to new ACCH rows that the batch does not hold")
        if (self.step < 0).any() or (self.episode_id < 0).any() or (self.policy_version < 0).any():
            raise ValueError("episode ids, steps and policy versions must be >= 0")
        return self

    def __len__(self) -> int:
        return int(self.state.shape[0])


class EpisodeSummary(Message):
    kind: Literal["episode"] = "episode"
    actor_id: str
    episode_id: int = Field(ge=0)
    object_roll_deg: float
    final_roll_deg: float
    roll_error_deg: float = Field(ge=0, le=90)
    roll_error_360_deg: float = Field(ge=0, le=180)
    outcome: Literal["goal", "crash", "timeout"]
    steps: int = Field(ge=0)
    episode_return: float
    policy_version: int = Field(ge=0)
    epsilon: float = Field(ge=0, le=1)
    transitions_sent: int = Field(ge=0)   # this actor's total so far, this episode included
    env_steps_per_s: float = Field(ge=0)
    wall_time: float
    rejected: dict[str, int] = Field(default_factory=dict)   # the actor's dropped messages by reason


class QTableSnapshot(Message):
    """The learner's table. ``q`` has shape (n_states, 5); ``version`` strictly increases within
    one ``learner_incarnation`` (a learner resumed from a checkpoint continues its versions
    under a new incarnation, and replicas adopt its table and codebook)."""
    kind: Literal["qtable"] = "qtable"
    learner_incarnation: str = Field("", max_length=64)
    version: int = Field(ge=0)
    n_states: int = Field(ge=0)
    q: Array
    wall_time: float

    @model_validator(mode="after")
    def _check(self) -> "QTableSnapshot":
        if self.q.shape != (self.n_states, N_ACTIONS) or self.q.dtype.kind != "f":
            raise ValueError(f"q must be a float array of shape ({self.n_states}, {N_ACTIONS}), got {self.q.shape}")
        _finite("q", self.q)
        return self


class CodebookUpdate(Message):
    """Stored ACCHs ``first_id``, ``first_id + 1``, ...: a delta, or the full set from 0."""
    kind: Literal["codebook"] = "codebook"
    learner_incarnation: str = Field("", max_length=64)
    first_id: int = Field(ge=0)
    acchs: Array
    total: int = Field(ge=0)   # the codebook's size after this update
    metric: str = Field(min_length=1, max_length=40)   # the learner's codebook rule,
    threshold: float = Field(gt=0)                     # which replicas follow
    budget: int = Field(ge=1)

    @model_validator(mode="after")
    def _check(self) -> "CodebookUpdate":
        if self.acchs.ndim != 2 or self.acchs.dtype.kind != "f":
            raise ValueError("acchs must be a 2-D float array")
        _finite("acchs", self.acchs)
        if self.first_id + self.acchs.shape[0] != self.total:
            raise ValueError("first_id + rows must equal total")
        if self.total > self.budget:
            raise ValueError("total must not exceed budget")
        return self


class LearnerStatus(Message):
    kind: Literal["learner_status"] = "learner_status"
    algo: str = Field(max_length=40)
    version: int = Field(ge=0)
    n_states: int = Field(ge=0)
    transitions_applied: int = Field(ge=0)
    updates_per_s: float = Field(ge=0)
    applied_per_actor: dict[str, int]
    gaps: int = Field(ge=0)
    duplicates: int = Field(ge=0)
    rejected: dict[str, int]
    episodes_dropped: int = Field(0, ge=0)
    wall_time: float


class MonitorStatus(Message):
    kind: Literal["monitor_status"] = "monitor_status"
    episodes: int
    success_rate: float | None
    mean_roll_error_deg: float | None
    window: int
    n_states: int
    q_version: int
    max_abs_dq: float | None
    env_steps_per_s: float
    episodes_per_s: float
    actors_alive: list[str]
    per_actor: dict[str, dict[str, float]]
    policy_lag: dict[str, float]
    converged: bool
    transitions_applied: int
    wall_time: float
    rejected: dict[str, int] = Field(default_factory=dict)   # the monitor's dropped messages by reason


KINDS = {cls.model_fields["kind"].default: cls for cls in
         (TransitionBatch, EpisodeSummary, QTableSnapshot, CodebookUpdate, LearnerStatus, MonitorStatus)}


def decode_counted(payload: bytes, expected: type[Message], run_id: str, rejected) -> Message | None:
    """``decode``, or None after counting the rejection by reason in ``rejected`` (a Counter)."""
    try:
        return decode(payload, expected, run_id=run_id)
    except ProtocolError as exc:
        rejected[exc.reason] += 1
        return None


def encode(message: Message) -> bytes:
    return msgpack.packb(message.model_dump(by_alias=True), use_bin_type=True)


def decode(payload: bytes, expected: type[Message] | None = None, run_id: str | None = None) -> Message:
    """Bytes -> message; raises ProtocolError(reason) for anything that is not a valid one."""
    if len(payload) > MAX_MESSAGE_BYTES:
        raise ProtocolError("too_large", f"{len(payload)} bytes")
    try:
        raw = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception as exc:  # noqa: BLE001 - msgpack raises several types
        raise ProtocolError("msgpack", str(exc)[:200]) from None
    if not isinstance(raw, dict):
        raise ProtocolError("not_a_map", type(raw).__name__)
    if raw.get("schema") != SCHEMA_VERSION:
        raise ProtocolError("schema_version", f"schema {raw.get('schema')!r}, this build reads {SCHEMA_VERSION}")
    cls = KINDS.get(raw.get("kind"))
    if cls is None or (expected is not None and cls is not expected):
        raise ProtocolError("wrong_kind", f"kind {raw.get('kind')!r}")
    if run_id is not None and raw.get("run_id") != run_id:
        raise ProtocolError("wrong_run", f"run {raw.get('run_id')!r}")
    try:
        return cls.model_validate(raw)
    except ValidationError as exc:
        first = exc.errors()[0]
        detail = f"{'.'.join(map(str, first['loc']))}: {first['msg']}"
        raise ProtocolError(_reason(first), detail[:300]) from None


def _reason(error: dict) -> str:
    """One word for a failed field check: non_finite, out_of_range, shape, type or invalid."""
    msg = error["msg"]
    if "NaN or infinite" in msg or error["type"] == "finite_number":
        return "non_finite"
    if "out of range" in msg or "refers to" in msg or error["type"].startswith(("greater", "less")) \
            or "must be >= 0" in msg or "exceed" in msg:
        return "out_of_range"
    if "must be a map" in msg:
        return "type"
    if "shape" in msg or "holds 1.." in msg or "bytes, shape" in msg or "first_id + rows" in msg:
        return "shape"
    if error["type"] in ("missing", "extra_forbidden", "literal_error") or error["type"].endswith(("_type", "_parsing")) \
            or "must be" in msg or "must hold" in msg or "is not allowed" in msg:
        return "type"
    return "invalid"
