"""Who sent a message: an Ed25519 signature in its zenoh attachment, checked against pinned keys.

Every message a service publishes, or answers a query with, carries in the sample's attachment
``b"S"`` + 64 bytes + NAME (UTF-8): an Ed25519 signature (RFC 8032, from the ``cryptography``
package) over a domain tag, the key expression and the payload, and who made it. The payload
is unchanged, so a stock reader reads it as before. A receiver with the run's public keys
(``Verifier``) takes a message only when its signer's key verifies it and the signer is the one
party that may speak on that key (``speaker``):

    learner       acchservo/<run>/qtable, codebook, learner/status
    monitor       acchservo/<run>/monitor/status
    actor.<id>    acchservo/<run>/transitions/<id>, episodes/<id>

so one actor cannot speak for another nor for the learner, even through a router that lets
every message pass. A signature binds the key, so a message cannot be moved to another run or
actor; replays of a signed message on its own key are the version and sequence rules' (the
learner's per-actor sequence numbers, the replicas' versions, ordered incarnations).

Transition batches, the one stream that is heavy (32 actors send 640 a second, up to 1.7 MB
each), are authenticated instead with a MAC under a key that only that actor and the learner
hold: AES-256-GCM's GMAC, the tag of an empty message with the payload as associated data and a
fresh random 96-bit nonce (``b"G"`` + 12 bytes of nonce + 16 of tag + NAME). The learner,
their one receiver, checks one in 1-5 us (2 kB to 100 kB) where HMAC-SHA256 takes 6-70 and an
Ed25519 check over a hundred; another actor, without the key, cannot make one, and a batch
moved to another actor's key fails that actor's MAC. Everything else, read by many, is signed.

Key files (``services/secrets.py`` makes them per run): a private key is a JSON file
``{"name": ..., "ed25519": <32 bytes, hex>, "mac": <32 bytes, hex>}`` that only its owner may
read (mode 0600; a looser one is refused); the public keys of a run are ``trust.json``,
``{"keys": {name: hex}}``; the actors' MAC keys, for the learner, ``macs.json`` (0600).
"""

from __future__ import annotations

import json
import os
import stat
from pathlib import Path

from cryptography.exceptions import InvalidSignature, InvalidTag

from . import keys
from .messages import ProtocolError

DOMAIN = b"acchservo-signed-v1\0"
NAME_MAX = 80


def speaker(key: str) -> str | None:
    """The one signer that may publish on ``key``, or None for a key nobody may sign."""
    parts = str(key).split("/")
    if len(parts) < 3 or parts[0] != keys.ROOT:
        return None
    rest = parts[2:]
    if rest in (["qtable"], ["codebook"], ["learner", "status"]):
        return "learner"
    if rest == ["monitor", "status"]:
        return "monitor"
    if len(rest) == 2 and rest[0] in ("transitions", "episodes"):
        return f"actor.{rest[1]}"
    return None


def _signed(key: str, payload: bytes) -> bytes:
    return DOMAIN + str(key).encode() + b"\0" + bytes(payload)


def _gmac(secret: bytes):
    from cryptography.hazmat.primitives.ciphers.aead import AESGCM

    return AESGCM(secret)


def macs_transitions(key: str) -> bool:
    """Batches on ``key`` are authenticated with their actor's MAC (see the module docstring)."""
    return keys.parse_transitions(key) is not None


_RULES: dict[str, tuple[str | None, bool]] = {}


def _rule(key: str) -> tuple[str | None, bool]:
    """(``speaker(key)``, ``macs_transitions(key)``), remembered per key (a service meets a few)."""
    rule = _RULES.get(key)
    if rule is None:
        if len(_RULES) > 4096:
            _RULES.clear()
        rule = _RULES[key] = (speaker(key), macs_transitions(key))
    return rule


def check_private_file(path: Path) -> None:
    """ValueError (one sentence) unless ``path`` is a regular file only its owner can read."""
    try:
        mode = path.stat().st_mode
    except FileNotFoundError:
        raise ValueError(f"{path} does not exist") from None
    except OSError as exc:
        raise ValueError(f"{path} cannot be read: {exc.strerror}") from None
    if not stat.S_ISREG(mode):
        raise ValueError(f"{path} is not a file")
    if mode & 0o077:
        raise ValueError(f"{path} may be read by others (mode {stat.S_IMODE(mode):04o}); "
                         f"it holds a secret: chmod 600 {path}")


def _read_json(path: Path, what: str) -> dict:
    try:
        data = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise ValueError(f"{what} {path} does not exist") from None
    except OSError as exc:
        raise ValueError(f"{what} {path} cannot be read: {exc.strerror}") from None
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise ValueError(f"{what} {path} is not JSON") from None
    if not isinstance(data, dict):
        raise ValueError(f"{what} {path} is not a JSON object")
    return data


def _raw(value, what: str, path: Path) -> bytes:
    try:
        raw = bytes.fromhex(value) if isinstance(value, str) else None
    except ValueError:
        raw = None
    if raw is None or len(raw) != 32:
        raise ValueError(f"{what} in {path} is not a 32-byte Ed25519 key in hex")
    return raw


class Signer:
    """Signs as ``name`` with an Ed25519 private key."""

    def __init__(self, name: str, private: bytes, mac: bytes | None = None):
        from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

        self.name = name
        self._key = Ed25519PrivateKey.from_private_bytes(private)
        self.mac = mac          # an actor's: its batches' MAC key, shared with the learner only
        self._gmac = _gmac(mac) if mac is not None else None
        self._name = name.encode()

    @classmethod
    def generate(cls, name: str) -> "Signer":
        return cls(name, os.urandom(32), os.urandom(32) if name.startswith("actor.") else None)

    @classmethod
    def load(cls, path: Path) -> "Signer":
        """From a private key file (ValueError, one sentence, for a missing, loose or malformed one)."""
        path = Path(path)
        check_private_file(path)
        data = _read_json(path, "the key file")
        name = data.get("name")
        if not isinstance(name, str) or not 0 < len(name) <= NAME_MAX:
            raise ValueError(f"the key file {path} names no signer")
        mac = _raw(data["mac"], "the MAC key", path) if data.get("mac") is not None else None
        return cls(name, _raw(data.get("ed25519"), "the private key", path), mac)

    def save(self, path: Path) -> None:
        """Write the private key, readable by its owner only."""
        from cryptography.hazmat.primitives import serialization

        raw = self._key.private_bytes(serialization.Encoding.Raw, serialization.PrivateFormat.Raw,
                                      serialization.NoEncryption())
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as handle:
            os.fchmod(handle.fileno(), 0o600)
            json.dump({"name": self.name, "ed25519": raw.hex(), "mac": self.mac.hex() if self.mac else None}, handle)

    @property
    def public_hex(self) -> str:
        from cryptography.hazmat.primitives import serialization

        return self._key.public_key().public_bytes(serialization.Encoding.Raw,
                                                   serialization.PublicFormat.Raw).hex()

    def attachment(self, key: str, payload: bytes) -> bytes:
        """What goes into the sample's attachment for ``payload`` on ``key``."""
        if self._gmac is not None and _rule(key)[1]:
            nonce = os.urandom(12)
            return b"G" + nonce + self._gmac.encrypt(nonce, b"", bytes(payload)) + self._name
        return b"S" + self._key.sign(_signed(key, payload)) + self._name


class Verifier:
    """Checks signatures against a run's public keys (see the module docstring)."""

    def __init__(self, public: dict[str, bytes], macs: dict[str, bytes] | None = None):
        from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey

        self.names = sorted(public)
        self._keys = {name: Ed25519PublicKey.from_public_bytes(raw) for name, raw in public.items()}
        self._macs = {name: _gmac(secret) for name, secret in (macs or {}).items()}   # the learner's

    @staticmethod
    def load_macs(path: Path) -> dict[str, bytes]:
        """The actors' MAC keys (the learner's file, 0600)."""
        path = Path(path)
        check_private_file(path)
        table = _read_json(path, "the MAC key file").get("macs")
        if not isinstance(table, dict):
            raise ValueError(f"the MAC key file {path} has no \"macs\"")
        return {str(name): _raw(value, f"the MAC key of {name}", path) for name, value in table.items()}

    def public_hex(self, name: str) -> str | None:
        """``name``'s public key as trusted here, or None."""
        from cryptography.hazmat.primitives import serialization

        key = self._keys.get(name)
        return None if key is None else key.public_bytes(serialization.Encoding.Raw,
                                                         serialization.PublicFormat.Raw).hex()

    @classmethod
    def load(cls, path: Path, macs: Path | None = None) -> "Verifier":
        """From a trust file (and, for the learner, the actors' MAC key file)."""
        path = Path(path)
        table = _read_json(path, "the trust file").get("keys")
        if not isinstance(table, dict) or "learner" not in table:
            raise ValueError(f"the trust file {path} has no \"keys\" with the learner's public key")
        return cls({str(name): _raw(value, f"the public key of {name}", path) for name, value in table.items()},
                   cls.load_macs(macs) if macs is not None else None)

    @staticmethod
    def save(path: Path, signers: list[Signer]) -> None:
        Path(path).write_text(json.dumps({"keys": {s.name: s.public_hex for s in signers}}, indent=2) + "\n")

    def signer(self, key: str, payload: bytes, attachment: bytes | None) -> str:
        """The signer of ``payload`` on ``key``; ProtocolError (``unsigned``, ``unknown_signer``,
        ``wrong_signer``, ``bad_signature``) for a message this run's keys do not vouch for."""
        kind = attachment[:1] if attachment else b""
        head = {b"G": 29, b"S": 65}.get(kind)
        try:
            name = attachment[head:].decode() if head and len(attachment) > head else None
        except UnicodeDecodeError:
            name = None
        if name is None:
            raise ProtocolError("unsigned", f"a message on {key} carries no signature")
        public = self._keys.get(name)
        if public is None:
            raise ProtocolError("unknown_signer", f"{name[:NAME_MAX]!r} is not one of this run's signers")
        allowed, batches = _rule(key)
        if allowed != name:
            raise ProtocolError("wrong_signer", f"{name} may not speak on {key}")
        if kind == b"G":
            gmac = self._macs.get(name) if batches else None
            if gmac is None:
                raise ProtocolError("unsigned", f"a MAC on {key} that this receiver cannot check (only batches, "
                                    "for the learner)")
            try:
                gmac.decrypt(attachment[1:13], attachment[13:29], bytes(payload))
            except InvalidTag:
                raise ProtocolError("bad_signature", f"the MAC of {name} on {key} does not verify") from None
            return name
        signature = attachment[1:65]
        try:
            public.verify(signature, _signed(key, payload))
        except InvalidSignature:
            raise ProtocolError("bad_signature", f"the signature of {name} on {key} does not verify") from None
        return name
