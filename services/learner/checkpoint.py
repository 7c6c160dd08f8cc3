"""Learner checkpoints: one file, written atomically (temporary file, fsync, rename), with a
SHA-256 of its body so a cut or damaged file is refused rather than half-read. The one before
stays beside it as ``checkpoint.prev.msgpack`` (a hard link moved into place before the new
file is renamed over the old), so a damaged file never leaves a run without a good one.

File: msgpack map ``{"format": 1, "sha256": hex, "body": bytes}``; the body is a msgpack map
with the learner's ``state_dict`` (codebook, Q-table, visit counts, the model's counts; the
settings, counters, palette digest and step cost), its version and config.

``load_trained`` is how anything else (the evaluation, notebooks) reads a checkpoint: the
codebook of states and the Q-table, ready to act on.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path

import msgpack
import numpy as np

from protocol.messages import N_ACTIONS, decode_array, encode_array
from services.acch import ELEVATION_BANDS, Codebook
from services.acch.codebook import elevations_filed
from services.failpoints import failpoint

CHECKPOINT_FORMAT = 1
CHECKPOINT_NAME = "checkpoint.msgpack"


class CheckpointError(ValueError):
    """A checkpoint that cannot be resumed from."""


def save(path: Path, arrays: dict[str, np.ndarray], meta: dict) -> Path:
    body = msgpack.packb({"meta": meta, "arrays": {k: encode_array(v) for k, v in arrays.items()}},
                         use_bin_type=True)
    blob = msgpack.packb({"format": CHECKPOINT_FORMAT, "sha256": hashlib.sha256(body).hexdigest(),
                          "body": body}, use_bin_type=True)
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as handle:
        handle.write(blob[:len(blob) // 2])
        failpoint("checkpoint")          # a test's kill -9 lands here: half a file, not yet in place
        handle.write(blob[len(blob) // 2:])
        handle.flush()
        os.fsync(handle.fileno())
    if path.is_file():
        link = path.with_name(f".{path.name}.{os.getpid()}.prev")
        try:
            os.link(path, link)
            os.replace(link, previous_path(path))
        except OSError:   # a file system without hard links: keep a copy instead
            previous_path(path).write_bytes(path.read_bytes())
    os.replace(tmp, path)
    return path


def previous_path(path: Path) -> Path:
    """Where the checkpoint before ``path`` is kept."""
    path = Path(path)
    return path.with_name(path.name.replace(".msgpack", "") + ".prev.msgpack")


def load(path: Path) -> tuple[dict[str, np.ndarray], dict]:
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    try:
        outer = msgpack.unpackb(path.read_bytes(), raw=False)
        body = outer["body"]
        if outer.get("format") != CHECKPOINT_FORMAT:
            raise CheckpointError(f"checkpoint {path} has format {outer.get('format')!r}, "
                                  f"this version reads {CHECKPOINT_FORMAT}")
        if hashlib.sha256(body).hexdigest() != outer["sha256"]:
            raise CheckpointError(f"checkpoint {path} is damaged (checksum mismatch)")
        inner = msgpack.unpackb(body, raw=False)
        arrays = {k: np.array(decode_array(v)) for k, v in inner["arrays"].items()}
        return arrays, inner["meta"]
    except CheckpointError:
        raise
    except Exception as exc:  # noqa: BLE001 - a cut file fails in many ways
        raise CheckpointError(f"checkpoint {path} is cut short or not a checkpoint ({type(exc).__name__})") from None


@dataclass
class Trained:
    """What a checkpoint holds for acting: the codebook of states, the Q-table, the record, and
    which rows training learned (``learned``: a boolean per row, an action taken there or a
    hindsight label; None: not recorded, every row counts as learned)."""
    codebook: Codebook
    q: np.ndarray
    meta: dict
    learned: np.ndarray | None = None

    @property
    def settings(self) -> dict:
        return self.meta.get("settings", {})

    @property
    def palette(self) -> str | None:
        """The digest of the palette the actors labelled with (None: not recorded)."""
        palette = self.meta.get("palette")
        return palette if isinstance(palette, str) and palette else None

    @property
    def object(self) -> dict | None:
        """The object its transitions were of: digest, name, symmetry_deg, state_harmonic (None: not recorded,
        which only a checkpoint from before objects could be chosen is: the milk pack)."""
        found = self.meta.get("object")
        return found if isinstance(found, dict) and found.get("digest") else None

    @property
    def task(self) -> str:
        """The task it was trained on: "paper" (the object at its place; every checkpoint from
        before the task was chosen) or "precise" (the object anywhere near it)."""
        found = self.meta.get("object")
        task = found.get("task") if isinstance(found, dict) else None
        return task if task in ("paper", "precise") else "paper"


def load_trained(path: Path) -> Trained:
    """A checkpoint's codebook and Q-table; CheckpointError (one sentence) when it cannot be used."""
    arrays, meta = load(path)
    try:
        acchs, q = arrays["codebook"], arrays["q"]
        settings = meta.get("settings", {})
        if acchs.ndim != 2 or q.ndim != 2 or q.shape[1] != N_ACTIONS:
            raise ValueError(f"codebook {acchs.shape} and Q {q.shape} do not fit together")
        elevations = elevations_filed(acchs.shape[0], q.shape[0], ELEVATION_BANDS if settings.get("state_elevations") else 1)
        if len(acchs) == 0:
            raise CheckpointError(f"checkpoint {path} has no states yet; train longer")
        recorded = meta.get("object") if isinstance(meta.get("object"), dict) else {}
        codebook = Codebook(acchs.shape[1], settings.get("state_metric", "cross_l1"),
                            settings.get("state_threshold", 0.12), acchs,
                            budget=max(len(acchs), settings.get("state_budget", 1)),
                            harmonic=int(recorded.get("state_harmonic", 1)), elevations=elevations)
    except CheckpointError:
        raise
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"checkpoint {path} does not hold a codebook and Q-table ({exc})") from None
    return Trained(codebook, np.asarray(q), meta, learned_rows(q.shape[0], arrays.get("visits"), arrays.get("label_n")))


def learned_rows(n_rows: int, visits: np.ndarray | None, label_n: np.ndarray | None) -> np.ndarray | None:
    """The rows of a Q-table of ``n_rows`` rows that training learned: an action was taken there
    (``visits``, a count per row and action) or hindsight labelled it (``label_n``, a count per
    row); rows past what they record were not. None when neither is recorded."""
    if visits is None and label_n is None:
        return None
    learned = np.zeros(n_rows, bool)
    if visits is not None:
        taught = np.asarray(visits)[:n_rows].sum(axis=1) > 0
        learned[:len(taught)] |= taught
    if label_n is not None:
        taught = np.asarray(label_n)[:n_rows] > 0
        learned[:len(taught)] |= taught
    return learned
