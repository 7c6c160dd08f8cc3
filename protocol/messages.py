"""Message schemas: pydantic models, msgpack on the wire.

Every message is a msgpack map with a ``schema`` version and a ``kind``. A numpy array travels
as a map ``{"dtype": "<f4", "shape": [...], "data": <bytes>}`` (little-endian, C order), so
any msgpack reader can decode it without this package:

    import msgpack, numpy as np
    msg = msgpack.unpackb(payload)
    q = np.frombuffer(msg["q"]["data"], dtype=msg["q"]["dtype"]).reshape(msg["q"]["shape"])

``decode`` raises one typed error, ``ProtocolError``, for anything malformed; its ``reason``
is one of ``REASONS``, a short word that services count rejections by. Every check raises its
reason by name (``reject``); pydantic's own field checks map to one through ``_PYDANTIC_REASONS``.
"""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

from .keys import CHUNK_PATTERN

import msgpack
import numpy as np
from pydantic import (BaseModel, BeforeValidator, ConfigDict, Field, PlainSerializer,
                      ValidationError, model_validator)
from pydantic_core import PydanticCustomError

SCHEMA_VERSION = 2
N_ACTIONS = 5
MAX_MESSAGE_BYTES = 4 * 1024 * 1024   # no message the system sends is larger; larger ones are refused
CHUNK_BYTES = 2 * 1024 * 1024         # what a chunked codebook or Q-table message carries at most
MAX_BATCH = 4096
MAX_NEW_ACCHS = 200                   # new ACCHs a transition batch may carry (200 x 8400 B = 1.7 MB)
MAX_STATES = 1_000_000                # the largest codebook the learner accepts
MAX_PARTS = 4096
MAX_INT = 2**62                       # counters and versions stay far inside int64 and msgpack
FLOAT32_MAX = float(np.finfo(np.float32).max)

_DTYPES = {"<f4", "<f8", "<i1", "<i2", "<i4", "<i8", "<u1", "|u1", "|i1", "|b1", "<u4", "<u8"}


# Why a message is refused: the words the rejection counters use.
REASONS = ("too_large", "msgpack", "not_a_map", "schema_version", "wrong_kind", "wrong_run", "type",
           "shape", "non_finite", "out_of_range", "invalid", "bins", "state_out_of_range",
           "palette_mismatch", "task_mismatch")

# pydantic's own error types -> reasons
_PYDANTIC_REASONS = {"finite_number": "non_finite", "missing": "type", "extra_forbidden": "type",
                     "literal_error": "type", "greater_than": "out_of_range",
                     "greater_than_equal": "out_of_range", "less_than": "out_of_range",
                     "less_than_equal": "out_of_range", "string_too_long": "out_of_range",
                     "string_too_short": "out_of_range", "too_long": "out_of_range",
                     "string_pattern_mismatch": "invalid"}


class ProtocolError(ValueError):
    """A message that cannot be used; ``reason`` (one of ``REASONS``) says why in one word."""

    def __init__(self, reason: str, detail: str):
        if reason not in REASONS:
            raise ValueError(f"unknown rejection reason {reason!r}")
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


def reject(reason: str, detail: str) -> PydanticCustomError:
    """The error a field check raises: its reason travels as the error's type."""
    if reason not in REASONS:
        raise ValueError(f"unknown rejection reason {reason!r}")
    return PydanticCustomError(reason, detail.replace("{", "(").replace("}", ")"))


def encode_array(array: np.ndarray) -> dict:
    array = np.ascontiguousarray(array)
    dtype = array.dtype.newbyteorder("<") if array.dtype.byteorder == ">" else array.dtype
    array = array.astype(dtype, copy=False)
    return {"dtype": dtype.str, "shape": list(array.shape), "data": array.tobytes()}


def decode_array(value: Any) -> np.ndarray:
    if isinstance(value, np.ndarray):
        return value
    if not isinstance(value, dict) or set(value) != {"dtype", "shape", "data"}:
        raise reject("type", "an array must be a map with exactly dtype, shape and data")
    dtype, shape, data = value["dtype"], value["shape"], value["data"]
    if not isinstance(dtype, str) or dtype not in _DTYPES:
        raise reject("type", f"array dtype {str(dtype)[:40]!r} is not allowed")
    if not isinstance(shape, (list, tuple)) or len(shape) > 4 or \
            not all(type(n) is int and n >= 0 for n in shape):
        raise reject("type", "array shape must be a list of at most 4 non-negative integers")
    if not isinstance(data, (bytes, bytearray)):
        raise reject("type", "array data must be bytes")
    expected = math.prod(shape) * np.dtype(dtype).itemsize   # Python ints: a huge shape cannot wrap
    if expected != len(data):
        raise reject("shape", f"array data holds {len(data)} bytes, shape {list(shape)} of {dtype} needs {expected}")
    return np.frombuffer(data, dtype=dtype).reshape(shape)


Array = Annotated[np.ndarray, BeforeValidator(decode_array), PlainSerializer(encode_array)]


class Message(BaseModel):
    model_config = ConfigDict(arbitrary_types_allowed=True, populate_by_name=True, frozen=False,
                              extra="forbid", allow_inf_nan=False)
    schema_version: Literal[SCHEMA_VERSION] = Field(SCHEMA_VERSION, alias="schema")
    run_id: str


def _finite(name: str, array: np.ndarray) -> None:
    """Finite, and finite still once cast to float32 (tables and codebooks are kept so)."""
    if array.dtype.kind == "f" and array.size and not (np.isfinite(array).all()
                                                       and np.abs(array).max() <= FLOAT32_MAX):
        raise reject("non_finite", f"{name} holds NaN, infinite or beyond-float32 values")


class TransitionBatch(Message):
    """Consecutive transitions of one actor (struct of arrays, N rows).

    ``first_seq`` numbers the first row in the actor's own transition count (rows are
    first_seq, first_seq + 1, ...), so the learner applies each actor's rows in order and
    counts gaps and duplicates. States are codebook ids (>= 0) from the actor's replica, or
    ``-(k + 1)`` for row k of ``new_acchs``: an ACCH farther than the threshold from every
    stored one, for the learner to add (or to match to a state it added meanwhile).
    """
    kind: Literal["transitions"] = "transitions"
    actor_id: str = Field(pattern=CHUNK_PATTERN)
    incarnation: str = Field("", pattern=r"^[A-Za-z0-9_.-]{0,64}$")   # changes when an actor with this id restarts
    palette: str = Field("", max_length=64)    # digest of the palette the actor labels pixels with
    step_cost: float = Field(0.0, ge=0, le=1)  # the task's cost per step, already in ``reward``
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
            raise reject("shape", f"a batch holds 1..{MAX_BATCH} transitions, got shape {self.state.shape}")
        for name in ("episode_id", "step", "state", "action", "reward", "next_state", "terminated",
                     "truncated", "policy_version"):
            column = getattr(self, name)
            if column.shape != (n,):
                raise reject("shape", f"column {name} has shape {column.shape}, expected ({n},)")
        for name in ("episode_id", "step", "state", "action", "next_state", "policy_version"):
            if getattr(self, name).dtype.kind not in "iu":
                raise reject("type", f"column {name} must hold integers")
        if self.new_acchs.ndim != 2 or self.new_acchs.dtype.kind != "f":
            raise reject("type", "new_acchs must be a 2-D float array")
        if self.new_acchs.shape[0] > MAX_NEW_ACCHS:
            raise reject("too_large", f"a batch carries at most {MAX_NEW_ACCHS} new ACCHs")
        _finite("reward", self.reward)
        _finite("new_acchs", self.new_acchs)
        if ((self.action < 0) | (self.action >= N_ACTIONS)).any():
            raise reject("out_of_range", f"action out of range 0..{N_ACTIONS - 1}")
        m = self.new_acchs.shape[0]
        for name in ("state", "next_state"):
            ids = getattr(self, name)
            if (ids < -m).any():
                raise reject("out_of_range", f"{name} refers to new ACCH rows that the batch does not hold")
        if (self.step < 0).any() or (self.episode_id < 0).any() or (self.policy_version < 0).any():
            raise reject("out_of_range", "episode ids, steps and policy versions must be >= 0")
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
    received_bytes: int = Field(0, ge=0)   # Q-table and codebook bytes this actor received so far


class QTableSnapshot(Message):
    """The learner's Q-table at ``version``, or the change to it since ``base_version``.

    ``rows`` are the row ids this message carries and ``q`` their values (len(rows) x 5,
    float32: exactly the learner's table cast to float32). A full snapshot
    (``base_version`` -1) carries every row 0..n_states-1; a delta carries the rows that
    changed since ``base_version`` (always the previous version) and every row added since.
    Either may come in ``parts`` messages (``part`` 0..parts-1, rows split between them) so no
    message exceeds ``MAX_MESSAGE_BYTES``. ``version`` strictly increases within one
    ``learner_incarnation`` (a learner resumed from a checkpoint continues its versions under a
    new incarnation, and replicas adopt its table and codebook whole)."""
    kind: Literal["qtable"] = "qtable"
    learner_incarnation: str = Field("", max_length=64)
    version: int = Field(ge=0, le=MAX_INT)
    base_version: int = Field(-1, ge=-1, le=MAX_INT)
    n_states: int = Field(ge=0, le=MAX_STATES)
    part: int = Field(0, ge=0)
    parts: int = Field(1, ge=1, le=MAX_PARTS)
    rows: Array
    q: Array
    wall_time: float

    @property
    def full(self) -> bool:
        return self.base_version < 0

    @model_validator(mode="after")
    def _check(self) -> "QTableSnapshot":
        if self.rows.ndim != 1 or self.rows.dtype.kind not in "iu":
            raise reject("type", "rows must be a 1-D integer array")
        if self.q.shape != (self.rows.shape[0], N_ACTIONS) or self.q.dtype.kind != "f":
            raise reject("shape", f"q must be a float array of shape ({self.rows.shape[0]}, {N_ACTIONS}), "
                                  f"got {self.q.shape}")
        _finite("q", self.q)
        if self.rows.size and (int(self.rows.min()) < 0 or int(self.rows.max()) >= self.n_states):
            raise reject("out_of_range", f"rows must lie in 0..{self.n_states - 1}")
        if self.part >= self.parts:
            raise reject("out_of_range", "part must be below parts")
        if not self.full and self.base_version >= self.version:
            raise reject("out_of_range", "a delta's base_version must be below its version")
        return self


class CodebookUpdate(Message):
    """Stored ACCHs ``first_id``, ``first_id + 1``, ...: a delta, or one chunk of the full set.

    ``total`` is the codebook's size when the update was sent: a replica holding ``total``
    states has all of them. A broadcast delta or a query's answer comes in chunks of at most
    ``codebook_chunk_rows(n_bins)`` rows, so no message exceeds ``MAX_MESSAGE_BYTES``."""
    kind: Literal["codebook"] = "codebook"
    learner_incarnation: str = Field("", max_length=64)
    first_id: int = Field(ge=0, le=MAX_STATES)
    acchs: Array
    total: int = Field(ge=0, le=MAX_STATES)   # the codebook's size when this was sent
    metric: str = Field(min_length=1, max_length=40)   # the learner's codebook rule,
    threshold: float = Field(gt=0)                     # which replicas follow
    budget: int = Field(ge=1, le=MAX_STATES)

    @model_validator(mode="after")
    def _check(self) -> "CodebookUpdate":
        if self.acchs.ndim != 2 or self.acchs.dtype.kind != "f":
            raise reject("type", "acchs must be a 2-D float array")
        _finite("acchs", self.acchs)
        if self.first_id + self.acchs.shape[0] > self.total:
            raise reject("shape", "first_id + rows must not exceed total")
        if self.total > self.budget:
            raise reject("out_of_range", "total must not exceed budget")
        return self


class LearnerCounters(BaseModel):
    """What the learner counts: kept by ``TabularLearner``, written into its checkpoints, read
    back on resume and published in every ``LearnerStatus``. A counter added here is in all three."""
    model_config = ConfigDict(extra="forbid")
    transitions_applied: int = Field(0, ge=0)
    applied_per_actor: dict[str, int] = Field(default_factory=dict)
    gaps: int = Field(0, ge=0)
    duplicates: int = Field(0, ge=0)
    episodes_dropped: int = Field(0, ge=0)
    rejected: dict[str, int] = Field(default_factory=dict)   # refused messages by reason
    apply_seconds: float = Field(0.0, ge=0)   # time spent applying batches (ingest = applied / this)


class LearnerStatus(Message, LearnerCounters):
    kind: Literal["learner_status"] = "learner_status"
    algo: str = Field(max_length=40)
    version: int = Field(ge=0)
    n_states: int = Field(ge=0)
    updates_per_s: float = Field(ge=0)
    # for each transition applied lately: the learner's version when it applied it minus the
    # version the actor acted with (Sample Factory's policy lag): p50, p99, max, mean, n
    policy_lag: dict[str, float] = Field(default_factory=dict)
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


def codebook_chunk_rows(n_bins: int) -> int:
    """ACCH rows per codebook message: ``CHUNK_BYTES`` of float32 rows (249 at 2100 bins)."""
    return max(1, CHUNK_BYTES // (4 * max(1, int(n_bins))))


def q_chunk_rows() -> int:
    """Q-table rows per message: ``CHUNK_BYTES`` of row ids and float32 values."""
    return CHUNK_BYTES // (8 + 4 * N_ACTIONS)


KINDS = {cls.model_fields["kind"].default: cls for cls in
         (TransitionBatch, EpisodeSummary, QTableSnapshot, CodebookUpdate, LearnerStatus, MonitorStatus)}


def decode_counted(payload: bytes, expected: type[Message], run_id: str, rejected) -> Message | None:
    """``decode``, or None after counting the rejection by reason in ``rejected`` (a dict)."""
    try:
        return decode(payload, expected, run_id=run_id)
    except ProtocolError as exc:
        rejected[exc.reason] = rejected.get(exc.reason, 0) + 1
        return None


def encode(message: Message) -> bytes:
    """Message -> bytes; refuses (ValueError) to make a payload larger than ``MAX_MESSAGE_BYTES``."""
    payload = msgpack.packb(message.model_dump(by_alias=True), use_bin_type=True)
    if len(payload) > MAX_MESSAGE_BYTES:
        raise ValueError(f"a {message.kind} message of {len(payload)} bytes exceeds {MAX_MESSAGE_BYTES}")
    return payload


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
    kind = raw.get("kind")
    cls = KINDS.get(kind) if isinstance(kind, str) else None
    if cls is None or (expected is not None and cls is not expected):
        raise ProtocolError("wrong_kind", f"kind {str(kind)[:40]!r}")
    if run_id is not None and raw.get("run_id") != run_id:
        raise ProtocolError("wrong_run", f"run {str(raw.get('run_id'))[:80]!r}")
    try:
        return cls.model_validate(raw)
    except ValidationError as exc:
        first = exc.errors()[0]
        detail = f"{'.'.join(map(str, first['loc']))}: {first['msg']}"
        raise ProtocolError(_reason(first), detail[:300]) from None
    except (TypeError, OverflowError, ValueError) as exc:   # a check that met a type it did not expect
        raise ProtocolError("type", f"{type(exc).__name__}: {str(exc)[:200]}") from None


def _reason(error: dict) -> str:
    """The reason of a failed field check: raised by name, or pydantic's own error type mapped."""
    kind = error["type"]
    if kind in REASONS:
        return kind
    if kind in _PYDANTIC_REASONS:
        return _PYDANTIC_REASONS[kind]
    return "type" if kind.endswith(("_type", "_parsing")) else "invalid"
