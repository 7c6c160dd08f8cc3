"""Message schemas: pydantic models, msgpack on the wire.

Every message is a msgpack map with a ``schema`` version and a ``kind``. A numpy array travels
as a map ``{"dtype": "<f4", "shape": [...], "data": <bytes>}`` (little-endian, C order), so
any msgpack reader can decode it without this package:

    import msgpack, numpy as np
    msg = msgpack.unpackb(payload)
    q = np.frombuffer(msg["q"]["data"], dtype=msg["q"]["dtype"]).reshape(msg["q"]["shape"])

The small statuses (``JSON_KINDS``) are JSON instead, for any client to read; ``encoding_of``
names each message's format and kind as its zenoh encoding (``application/msgpack;acchservo.
qtable.v2``). ``decode`` raises one typed error, ``ProtocolError``, for anything malformed; its ``reason``
is one of ``REASONS``, a short word that services count rejections by. Every check raises its
reason by name (``reject``); pydantic's own field checks map to one through ``_PYDANTIC_REASONS``.
"""

from __future__ import annotations

import json
import math
import secrets
import time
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
MAX_FINAL_VIEWS = 64                  # final views a transition batch may carry (64 x 30 KB = 1.9 MB)
MAX_STATES = 1_000_000                # the largest codebook the learner accepts
MAX_ELEVATION_DEG = 90                # the arm's commanded elevation lies in 0..90
MAX_ELEVATION_BANDS = 19              # a state that knows it: 0, 5, ..., 90
MAX_STATE_HARMONIC = 4                # the codebook's rotation read (of 10 angle bins; the 5th reads every bin alike)
MAX_PARTS = 4096
MAX_INT = 2**62                       # counters and versions stay far inside int64 and msgpack
MAX_ACTORS = 4096                     # actor ids a learner keeps apart (and lists in its status)
MAX_REWARD = 1000.0                   # |reward|: the task's are within 2
MAX_STEP = 1_000_000                  # steps in one episode
HISTOGRAM_TOLERANCE = 1e-3            # an ACCH row sums to 1 within this
MAX_SEQ_JUMP = 100_000_000            # sequence numbers ahead of the expected one (4 days at 300/s)

# bounded field types: every field of every message has a type, a range and a size
Count = Annotated[int, Field(ge=0, le=MAX_INT)]
Real = Annotated[float, Field(ge=-1e12, le=1e12)]
Stamp = Annotated[float, Field(ge=0, le=1e11)]                 # seconds since the epoch
Word = Annotated[str, Field(min_length=1, max_length=40, pattern=r"^[A-Za-z0-9_.-]+$")]
Name = Annotated[str, Field(pattern=r"^[A-Za-z0-9_.-]{1,64}$")]  # run, actor and learner ids
Incarnation = Annotated[str, Field(pattern=r"^[A-Za-z0-9_.-]{0,64}$")]   # a service's start ("": unnamed)
Reasons = Annotated[dict[Word, Count], Field(max_length=64)]
Figures = Annotated[dict[Word, Real], Field(max_length=32)]
FLOAT32_MAX = float(np.finfo(np.float32).max)

_DTYPES = {"<f4", "<f8", "<i1", "<i2", "<i4", "<i8", "<u1", "|u1", "|i1", "|b1", "<u4", "<u8"}


# Why a message is refused: the words the rejection counters use.
REASONS = ("too_large", "msgpack", "not_a_map", "schema_version", "wrong_kind", "wrong_run", "type",
           "shape", "non_finite", "out_of_range", "invalid", "not_a_histogram", "bins", "state_out_of_range",
           "palette_mismatch", "task_mismatch", "wrong_actor", "seq_jump", "too_many_actors", "not_the_learner",
           # who sent it (protocol/signing.py) and when (incarnations, versions, stamps)
           "unsigned", "unknown_signer", "wrong_signer", "bad_signature", "stale_incarnation", "replayed",
           "conflicting_version", "ahead", "future", "stale")

# pydantic's own error types -> reasons
_PYDANTIC_REASONS = {"finite_number": "non_finite", "missing": "type", "extra_forbidden": "type",
                     "literal_error": "type", "greater_than": "out_of_range",
                     "greater_than_equal": "out_of_range", "less_than": "out_of_range",
                     "less_than_equal": "out_of_range", "string_too_long": "out_of_range",
                     "string_too_short": "out_of_range", "too_long": "out_of_range",
                     "string_pattern_mismatch": "invalid"}


def new_incarnation() -> str:
    """A service's incarnation: when it started (ns since the epoch, 16 hex digits) and 16 random
    bits, so that incarnations of one service order by start (``newer_incarnation``)."""
    return f"{time.time_ns():016x}{secrets.token_hex(2)}"


def newer_incarnation(candidate: str, than: str) -> bool:
    """Did ``candidate`` start after ``than``? Incarnations not made by ``new_incarnation`` (older
    versions, tests) cannot say, and count as newer."""
    if len(candidate) == len(than) == 20:
        try:
            return int(candidate[:16], 16) > int(than[:16], 16)
        except ValueError:
            pass
    return True


MAX_CLOCK_SKEW_S = 60.0   # a stamp or incarnation this far ahead of the receiver's clock is refused ("future")
MAX_STATUS_AGE_S = 60.0   # a status stamped this long before the receiver's clock is old news ("stale"; the
                          # same minute either way: hosts' clocks may differ, statuses come twice a second)


def incarnation_time(incarnation: str) -> float | None:
    """When an incarnation made by ``new_incarnation`` started (s since the epoch), else None."""
    if len(incarnation) == 20:
        try:
            return int(incarnation[:16], 16) / 1e9
        except ValueError:
            pass
    return None


def from_the_future(stamp: float | None, now: float | None = None) -> bool:
    """Is ``stamp`` (s since the epoch) more than ``MAX_CLOCK_SKEW_S`` past this machine's clock?
    Nothing real comes from there: a sender that claims it is locking the genuine one out."""
    return stamp is not None and stamp > (time.time() if now is None else now) + MAX_CLOCK_SKEW_S


def not_news(stamp: float, latest: float | None, now: float | None = None,
             max_age: float | None = MAX_STATUS_AGE_S) -> str | None:
    """Why a stamped status is not the news a reader should take (``future``, ``replayed``: not
    newer than the one it holds, ``stale``: older than ``max_age`` by this machine's clock, as a
    status replayed to a reader that just joined would be), or None: take it."""
    now = time.time() if now is None else now
    if from_the_future(stamp, now):
        return "future"
    if latest is not None and stamp <= latest:
        return "replayed"
    if max_age is not None and stamp < now - max_age:
        return "stale"
    return None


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
    run_id: Name


def _finite(name: str, array: np.ndarray) -> None:
    """Finite, and finite still once cast to float32 (tables and codebooks are kept so)."""
    if array.dtype.kind == "f" and array.size and not (np.isfinite(array).all()
                                                       and np.abs(array).max() <= FLOAT32_MAX):
        raise reject("non_finite", f"{name} holds NaN, infinite or beyond-float32 values")


def _histograms(name: str, rows: np.ndarray) -> None:
    """ACCH rows: non-negative, each summing to 1."""
    if rows.size and (float(rows.min()) < 0.0 or
                      float(np.abs(rows.sum(axis=1, dtype=np.float64) - 1.0).max()) > HISTOGRAM_TOLERANCE):
        raise reject("not_a_histogram", f"{name} rows must be non-negative and sum to 1")


def _within(name: str, array: np.ndarray, low: int, high: int) -> None:
    if array.size and (int(array.min()) < low or int(array.max()) > high):
        raise reject("out_of_range", f"{name} must lie in {low}..{high}")


class TransitionBatch(Message):
    """Consecutive transitions of one actor (struct of arrays, N rows).

    ``first_seq`` numbers the first row in the actor's own transition count (rows are
    first_seq, first_seq + 1, ...), so the learner applies each actor's rows in order and
    counts gaps and duplicates. States are codebook ids (>= 0) from the actor's replica, or
    ``-(k + 1)`` for row k of ``new_acchs``: an ACCH farther than the threshold from every
    stored one, for the learner to add (or to match to a state it added meanwhile).

    ``final_views``: for each terminated row, in order, the finer ACCH of its final image (the
    goal check's: 36 angle bins), from which ``--algo hindsight`` reads how far the arm ended
    from the goal roll; none (0 rows) or one per terminated row.

    ``elevation_deg`` and ``next_elevation_deg``: the arm's commanded elevation (whole deg) at each
    row's state and next state, what a learner whose states know the elevation files them under
    (services/acch/codebook.py); none (0 rows: the learner follows each episode's rises itself)
    or one per row.
    """
    kind: Literal["transitions"] = "transitions"
    actor_id: str = Field(pattern=CHUNK_PATTERN)
    incarnation: Incarnation = ""   # changes when an actor with this id restarts
    palette: str = Field("", pattern=r"^[0-9a-f]{0,64}$")   # digest of the palette the actor labels with
    step_cost: float = Field(0.0, ge=0, le=1)  # the task's cost per step, already in ``reward``
    # the object on the turntable (its digest; "" from an actor that does not say) and its grasp's
    # symmetry: the goal roll is known modulo it (services/world/objects.py)
    object_digest: str = Field("", pattern=r"^[0-9a-f]{0,64}$")
    object_name: str = Field("", max_length=64)
    symmetry_deg: float = Field(180.0, ge=5, le=180)
    # the angular harmonic the codebook reads rotations from on this object (1: the first; an
    # object whose top repeats a quarter turn on reads from the 2nd, services/acch/codebook.py)
    state_harmonic: int = Field(1, ge=1, le=MAX_STATE_HARMONIC)
    # the task: the paper's (the object at its place) or "precise" (the object anywhere near it,
    # another cell: services/env/precise.py)
    task: Literal["paper", "precise"] = "paper"
    first_seq: int = Field(ge=0, le=MAX_INT - MAX_BATCH)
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
    final_views: Array = Field(default_factory=lambda: np.zeros((0, 0), np.float32))
    elevation_deg: Array = Field(default_factory=lambda: np.zeros(0, np.int16))
    next_elevation_deg: Array = Field(default_factory=lambda: np.zeros(0, np.int16))
    # the first row the actor can still send again (its outbox's oldest): rows before it that
    # the learner never applied are lost, and it counts them as gaps
    oldest_kept: int = Field(0, ge=0, le=MAX_INT)

    @model_validator(mode="after")
    def _check(self) -> "TransitionBatch":
        n = self.state.shape[0] if self.state.ndim == 1 else -1
        if not 1 <= n <= MAX_BATCH:
            raise reject("shape", f"a batch holds 1..{MAX_BATCH} transitions, got shape {self.state.shape}")
        if self.oldest_kept > self.first_seq:
            raise reject("invalid", "oldest_kept must not be past first_seq (a batch is kept until applied)")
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
        if self.reward.dtype.kind != "f":    # not int64 (abs of its minimum stays negative) nor bool
            raise reject("type", "column reward must hold floats")
        _finite("reward", self.reward)
        if self.reward.size and float(np.abs(self.reward.astype(np.float64)).max()) > MAX_REWARD:
            raise reject("out_of_range", f"rewards must lie within +-{MAX_REWARD:g}")
        _finite("new_acchs", self.new_acchs)
        _histograms("new_acchs", self.new_acchs)
        views = self.final_views
        if views.ndim != 2 or views.dtype.kind != "f":
            raise reject("type", "final_views must be a 2-D float array")
        if views.shape[0] > MAX_FINAL_VIEWS:
            raise reject("too_large", f"a batch carries at most {MAX_FINAL_VIEWS} final views")
        if views.shape[0] not in (0, int(np.count_nonzero(self.terminated))):
            raise reject("shape", f"{views.shape[0]} final views for {int(np.count_nonzero(self.terminated))} "
                         "terminated rows (none, or one each)")
        _finite("final_views", views)
        _histograms("final_views", views)
        _within("action", self.action, 0, N_ACTIONS - 1)
        for name in ("elevation_deg", "next_elevation_deg"):
            column = getattr(self, name)
            if column.shape not in ((0,), (n,)) or column.shape != self.elevation_deg.shape:
                raise reject("shape", f"column {name} has shape {column.shape}, expected (0,) or ({n},), as elevation_deg")
            if column.dtype.kind not in "iu":
                raise reject("type", f"column {name} must hold integers")
            _within(name, column, 0, MAX_ELEVATION_DEG)
        m = self.new_acchs.shape[0]
        for name in ("state", "next_state"):
            _within(name, getattr(self, name), -m, MAX_STATES - 1)   # -(k + 1): row k of new_acchs
        _within("step", self.step, 0, MAX_STEP)
        _within("episode_id", self.episode_id, 0, MAX_INT)
        _within("policy_version", self.policy_version, 0, MAX_INT)
        for name in ("terminated", "truncated"):
            if getattr(self, name).dtype.kind not in "biu" or not np.isin(getattr(self, name), (0, 1)).all():
                raise reject("type", f"column {name} must hold booleans")
        return self

    def __len__(self) -> int:
        return int(self.state.shape[0])


class EpisodeSummary(Message):
    kind: Literal["episode"] = "episode"
    actor_id: Name
    episode_id: Count
    object_roll_deg: float = Field(ge=0, le=360)
    final_roll_deg: float = Field(ge=0, le=360)
    roll_error_deg: float = Field(ge=0, le=90)
    roll_error_360_deg: float = Field(ge=0, le=180)
    outcome: Literal["goal", "crash", "timeout"]
    steps: int = Field(ge=0, le=MAX_STEP)
    episode_return: float = Field(ge=-MAX_REWARD * MAX_STEP, le=MAX_REWARD * MAX_STEP)
    policy_version: Count
    epsilon: float = Field(ge=0, le=1)
    transitions_sent: Count   # this actor's total so far, this episode included
    env_steps_per_s: float = Field(ge=0, le=1e7)
    wall_time: Stamp
    rejected: Reasons = Field(default_factory=dict)   # the actor's dropped messages by reason
    dropped: Reasons = Field(default_factory=dict)    # broadcasts its full inbox dropped unread, by kind
    shard_index: int = Field(0, ge=0, le=MAX_ACTORS)  # the share of the rolls this episode's roll came from:
    shard_count: int = Field(1, ge=0, le=MAX_ACTORS)  # rolls r with r mod count == index
    received_bytes: Count = 0   # Q-table and codebook bytes this actor received so far
    outbox_bytes: Count = 0     # what it keeps until a learner checkpoint holds it (services/sim_actor/outbox.py)
    resent: Count = 0           # transitions it sent again (a learner restarted, or messages were lost)
    outbox_waits: Count = 0     # times it paused because its outbox was full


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
    learner_incarnation: str = Field("", pattern=r"^[A-Za-z0-9_.-]{0,64}$")
    version: int = Field(ge=0, le=MAX_INT)
    base_version: int = Field(-1, ge=-1, le=MAX_INT)
    n_states: int = Field(ge=0, le=MAX_STATES)
    part: int = Field(0, ge=0)
    parts: int = Field(1, ge=1, le=MAX_PARTS)
    rows: Array
    q: Array
    wall_time: Stamp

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
    learner_incarnation: str = Field("", pattern=r"^[A-Za-z0-9_.-]{0,64}$")
    first_id: int = Field(ge=0, le=MAX_STATES)
    acchs: Array
    total: int = Field(ge=0, le=MAX_STATES)   # the codebook's size when this was sent
    metric: Word                                       # the learner's codebook rule,
    threshold: float = Field(gt=0, le=100)             # which replicas follow
    budget: int = Field(ge=1, le=MAX_STATES)
    harmonic: int = Field(1, ge=1, le=MAX_STATE_HARMONIC)
    # 1: a state is a stored ACCH; more: a stored ACCH at one of that many commanded elevations
    # (services/acch/codebook.py), so Q-table row = id * elevations + the elevation's band
    elevations: int = Field(1, ge=1, le=MAX_ELEVATION_BANDS)

    @model_validator(mode="after")
    def _check(self) -> "CodebookUpdate":
        if self.acchs.ndim != 2 or self.acchs.dtype.kind != "f":
            raise reject("type", "acchs must be a 2-D float array")
        _finite("acchs", self.acchs)
        _histograms("acchs", self.acchs)
        if self.first_id + self.acchs.shape[0] > self.total:
            raise reject("shape", "first_id + rows must not exceed total")
        if self.total > self.budget:
            raise reject("out_of_range", "total must not exceed budget")
        return self


class LearnerCounters(BaseModel):
    """What the learner counts: kept by ``TabularLearner``, written into its checkpoints, read
    back on resume and published in every ``LearnerStatus``. A counter added here is in all three."""
    model_config = ConfigDict(extra="forbid")
    transitions_applied: Count = 0
    applied_per_actor: Annotated[dict[Name, Count], Field(max_length=MAX_ACTORS)] = Field(default_factory=dict)
    gaps: Count = 0
    duplicates: Count = 0
    episodes_dropped: Count = 0
    rejected: Reasons = Field(default_factory=dict)   # refused messages by reason
    apply_seconds: float = Field(0.0, ge=0, le=1e12)   # time spent applying batches (ingest = applied / this)
    verify_seconds: float = Field(0.0, ge=0, le=1e12)  # and checking their signatures (--secrets)


class LearnerStatus(Message, LearnerCounters):
    kind: Literal["learner_status"] = "learner_status"
    algo: Word
    version: Count
    n_states: int = Field(ge=0, le=MAX_STATES)
    updates_per_s: float = Field(ge=0, le=1e12)
    # for each transition applied lately: the learner's version when it applied it minus the
    # version the actor acted with (Sample Factory's policy lag): p50, p99, max, mean, n
    policy_lag: Figures = Field(default_factory=dict)
    error: str | None = Field(None, max_length=400)   # the learner's last words, when it must stop
    wall_time: Stamp
    # what actors need to lose nothing: per actor (id -> incarnation, next sequence number), what
    # it has applied and what its latest checkpoint holds, and that checkpoint's states (ids
    # below it stay the same states in every learner resumed from it)
    learner_incarnation: Incarnation = ""
    expected_seq: Annotated[dict[Name, tuple[Incarnation, Count]], Field(max_length=MAX_ACTORS)] = \
        Field(default_factory=dict)
    checkpointed_seq: Annotated[dict[Name, tuple[Incarnation, Count]], Field(max_length=MAX_ACTORS)] = \
        Field(default_factory=dict)
    checkpoint_states: int = Field(0, ge=0, le=MAX_STATES)


class MonitorStatus(Message):
    kind: Literal["monitor_status"] = "monitor_status"
    episodes: Count
    success_rate: float | None = Field(ge=0, le=1)
    mean_roll_error_deg: float | None = Field(ge=0, le=90)
    window: Count
    n_states: int = Field(ge=0, le=MAX_STATES)
    q_version: Count
    max_abs_dq: float | None = Field(ge=0, le=1e12)
    env_steps_per_s: float = Field(ge=0, le=1e12)
    episodes_per_s: float = Field(ge=0, le=1e12)
    actors_alive: Annotated[list[Name], Field(max_length=MAX_ACTORS)]
    per_actor: Annotated[dict[Name, Figures], Field(max_length=MAX_ACTORS)]
    policy_lag: Figures
    converged: bool
    transitions_applied: Count
    wall_time: Stamp
    rejected: Reasons = Field(default_factory=dict)   # the monitor's dropped messages by reason
    errors: Annotated[dict[Name, str], Field(max_length=16)] = Field(default_factory=dict)   # services that stopped on an error


def codebook_chunk_rows(n_bins: int) -> int:
    """ACCH rows per codebook message: ``CHUNK_BYTES`` of float32 rows (249 at 2100 bins)."""
    return max(1, CHUNK_BYTES // (4 * max(1, int(n_bins))))


def q_chunk_rows() -> int:
    """Q-table rows per message: ``CHUNK_BYTES`` of row ids and float32 values."""
    return CHUNK_BYTES // (8 + 4 * N_ACTIONS)


KINDS = {cls.model_fields["kind"].default: cls for cls in
         (TransitionBatch, EpisodeSummary, QTableSnapshot, CodebookUpdate, LearnerStatus, MonitorStatus)}


def count(rejected: dict, reason: str) -> None:
    """One more refused message in a counter of reasons (every service's ``rejected``)."""
    rejected[reason] = rejected.get(reason, 0) + 1


def decode_counted(payload: bytes, expected: type[Message], run_id: str, rejected) -> Message | None:
    """``decode``, or None after counting the rejection by reason in ``rejected`` (a dict)."""
    try:
        return decode(payload, expected, run_id=run_id)
    except ProtocolError as exc:
        count(rejected, exc.reason)
        return None


# The small status messages travel as JSON, so any zenoh client (z_sub.py) can read them; the
# rest as msgpack. Every put names its format and kind as a zenoh encoding (``encoding_of``).
JSON_KINDS = frozenset({"episode", "learner_status", "monitor_status"})


def encoding_of(kind: str) -> str:
    """The zenoh encoding a message of ``kind`` is sent with: MIME type, then the kind as schema."""
    return f"{'application/json' if kind in JSON_KINDS else 'application/msgpack'};acchservo.{kind}.v{SCHEMA_VERSION}"


def encode(message: Message) -> bytes:
    """Message -> bytes; refuses (ValueError) to make a payload larger than ``MAX_MESSAGE_BYTES``."""
    if message.kind in JSON_KINDS:
        payload = message.model_dump_json(by_alias=True).encode()
    else:
        payload = msgpack.packb(message.model_dump(by_alias=True), use_bin_type=True)
    if len(payload) > MAX_MESSAGE_BYTES:
        raise ValueError(f"a {message.kind} message of {len(payload)} bytes exceeds {MAX_MESSAGE_BYTES}")
    return payload


def decode(payload: bytes, expected: type[Message] | None = None, run_id: str | None = None) -> Message:
    """Bytes -> message; raises ProtocolError(reason) for anything that is not a valid one."""
    if len(payload) > MAX_MESSAGE_BYTES:
        raise ProtocolError("too_large", f"{len(payload)} bytes")
    try:
        if payload[:1] == b"{":      # a JSON status (a msgpack map never starts with "{")
            raw = json.loads(payload)
        else:
            raw = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception as exc:  # noqa: BLE001 - msgpack and json raise several types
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
