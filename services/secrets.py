"""A run's secrets: who may connect to its router, who may say what, and the keys that prove it.

``make(folder, run_id, actor_ids)`` writes, in a folder only its owner may enter (0700):

* ``<name>.key``, one Ed25519 private key per party (``learner``, ``monitor``, ``actor.<id>``
  for each actor; an actor's also holds the MAC key of its batches), ``trust.json``, every
  party's public key, and ``macs.json``, the actors' MAC keys for the learner
  (``protocol/signing.py``);
* ``<name>.cred``, a random password per zenoh user (the parties, ``viewer`` for read-only
  clients such as ``acch-servo sub``, ``get``, ``watch`` and train's own session, and
  ``router``), and ``users.txt``, the router's dictionary of them;
* ``access-control.json5``, the router's rules, deny by default: each login may send exactly
  what its part needs and nothing else (a put, token, queryable or query on any other key, a
  wildcard included, is dropped at the router). The learner publishes the Q-table, the codebook
  and its status, answers queries on the first two and holds a learner token; the monitor
  publishes its status and holds its token; actor ``<id>`` publishes on ``transitions/<id>``
  and ``episodes/<id>`` and holds ``alive/actor/<id>``; each subscribes to and asks for what it
  reads; the viewer only subscribes and asks (``watch``, ``sub``, ``get``). Every login
  receives only the run's own messages.

Every file but ``trust.json`` and the rules is mode 0600, and is refused when looser. A service
given ``--secrets FOLDER`` logs in as itself, signs as itself and takes only messages its
signer may send (``Identity``).
"""

from __future__ import annotations

import json
import os
import secrets as random
from dataclasses import dataclass
from pathlib import Path

from protocol import keys
from protocol.signing import Signer, Verifier, check_private_file

TRUST = "trust.json"
MACS = "macs.json"          # the actors' batch MAC keys: the learner's alone
USERS = "users.txt"
ACCESS_CONTROL = "access-control.json5"
VIEWER, ROUTER = "viewer", "router"


def actor_name(actor_id: str) -> str:
    return f"actor.{actor_id}"


def _write_private(path: Path, text: str) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as handle:
        os.fchmod(handle.fileno(), 0o600)
        handle.write(text)


# what a session may send into the router, by message kind (zenoh's access-control names)
PUBLISH = ["put", "delete"]
RECEIVE = ["put", "delete", "reply", "query", "liveliness_token", "liveliness_query", "declare_subscriber",
           "declare_queryable", "declare_liveliness_subscriber"]


def _allow(rule_id: str, messages: list[str], key_exprs: list[str], flows=("ingress",)) -> dict:
    return {"id": rule_id, "permission": "allow", "flows": list(flows), "messages": messages,
            "key_exprs": key_exprs}


def _login_rules(run_id: str, actor_ids: list[str]) -> dict[str, list[dict]]:
    """Each login's allowed messages into the router, on exactly its own keys (see the module
    docstring): what it publishes, the tokens and queryables it declares, what it subscribes
    to and asks for. Nothing else: no other key, no wildcard it does not use, nothing of
    another run."""
    run = keys.run_prefix(run_id)
    learner_keys = [keys.qtable(run_id), keys.codebook(run_id)]
    rules = {
        "learner": [
            _allow("learner_publishes", PUBLISH, [*learner_keys, keys.learner_status(run_id)]),
            _allow("learner_answers", ["declare_queryable", "reply"], learner_keys),
            _allow("learner_token", ["liveliness_token"], [f"{run}/alive/learner/*"]),
            _allow("learner_reads", ["declare_subscriber"], [keys.all_transitions(run_id)]),
            _allow("learner_sees_actors", ["declare_liveliness_subscriber", "liveliness_query"],
                   [keys.alive_role(run_id, "actor")])],
        "monitor": [
            _allow("monitor_publishes", PUBLISH, [keys.monitor_status(run_id)]),
            _allow("monitor_token", ["liveliness_token"], [keys.alive(run_id, "monitor", "0")]),
            _allow("monitor_reads", ["declare_subscriber"],
                   [keys.all_episodes(run_id), keys.qtable(run_id), keys.learner_status(run_id)]),
            _allow("monitor_asks", ["query"], [keys.qtable(run_id)]),
            _allow("monitor_sees_everyone", ["declare_liveliness_subscriber", "liveliness_query"],
                   [keys.all_alive(run_id)])],
        VIEWER: [
            _allow("viewer_reads", ["declare_subscriber", "query"], [f"{run}/**"]),
            _allow("viewer_sees_everyone", ["declare_liveliness_subscriber", "liveliness_query"],
                   [keys.all_alive(run_id)])],
    }
    for k, actor in enumerate(actor_ids):
        rules[actor_name(actor)] = [
            _allow(f"actor_{k}_publishes", PUBLISH, [keys.transitions(run_id, actor), keys.episodes(run_id, actor)]),
            _allow(f"actor_{k}_token", ["liveliness_token"], [keys.alive(run_id, "actor", actor)]),
            _allow(f"actor_{k}_reads", ["declare_subscriber"], [*learner_keys, keys.learner_status(run_id)]),
            _allow(f"actor_{k}_asks", ["query"], learner_keys),
            _allow(f"actor_{k}_sees", ["declare_liveliness_subscriber", "liveliness_query"],
                   [keys.alive_role(run_id, "learner"), keys.alive_role(run_id, "actor")])]
    return rules


def access_control(run_id: str, actor_ids: list[str]) -> dict:
    """The router's access-control block for a run with these actors: deny by default; each
    login may send only what ``_login_rules`` allows it, and receive only the run's own
    messages (which it could only have asked for within those rules)."""
    run = keys.run_prefix(run_id)
    per_login = _login_rules(run_id, actor_ids)
    rules = [_allow("receive_the_run", RECEIVE, [f"{run}/**"], flows=("egress",))]
    subjects = [{"id": "everyone", "usernames": list(per_login)}]
    policies = [{"rules": ["receive_the_run"], "subjects": ["everyone"]}]
    for login, allowed in per_login.items():
        rules += allowed
        subjects.append({"id": f"login_{len(subjects)}", "usernames": [login]})
        policies.append({"rules": [rule["id"] for rule in allowed], "subjects": [subjects[-1]["id"]]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def make(folder: Path, run_id: str, actor_ids: list[str]) -> Path:
    """Write a run's secrets into ``folder`` (created 0700); returns it."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    os.chmod(folder, 0o700)
    parties = ["learner", "monitor", *[actor_name(a) for a in actor_ids]]
    signers = [Signer.generate(name) for name in parties]
    for signer in signers:
        signer.save(folder / f"{signer.name}.key")
    _write_private(folder / MACS, json.dumps({"macs": {s.name: s.mac.hex() for s in signers if s.mac}}) + "\n")
    users = []
    for user in [*parties, VIEWER, ROUTER]:
        password = random.token_hex(16)
        _write_private(folder / f"{user}.cred", json.dumps({"user": user, "password": password}) + "\n")
        if user != ROUTER:
            users.append(f"{user}:{password}")
    _write_private(folder / USERS, "\n".join(users) + "\n")
    (folder / ACCESS_CONTROL).write_text(json.dumps(access_control(run_id, actor_ids), indent=2) + "\n")
    Verifier.save(folder / TRUST, signers)      # last: a folder with trust.json holds them all
    return folder


def credentials(folder: Path, user: str) -> dict:
    """The zenoh ``transport/auth/usrpwd`` block of ``user`` (ValueError, one sentence)."""
    path = Path(folder) / f"{user}.cred"
    check_private_file(path)
    try:
        data = json.loads(path.read_text())
        if not (isinstance(data, dict) and isinstance(data.get("user"), str) and isinstance(data.get("password"), str)):
            raise ValueError
    except (OSError, ValueError):
        raise ValueError(f"{path} is not a credentials file ({{\"user\": ..., \"password\": ...}})") from None
    return {"user": data["user"], "password": data["password"]}


def router_auth(folder: Path) -> dict[str, str]:
    """The router's config additions (zenoh config paths -> JSON5): its login, the users it
    admits, its access control."""
    folder = Path(folder)
    users = folder / USERS
    check_private_file(users)
    rules = folder / ACCESS_CONTROL
    if not rules.is_file():
        raise ValueError(f"{rules} does not exist")
    usrpwd = {**credentials(folder, ROUTER), "dictionary_file": str(users.resolve())}
    return {"transport/auth/usrpwd": json.dumps(usrpwd), "access_control": rules.read_text()}


def claim_actor(folder: Path):
    """(actor id, lock) of the first actor of ``folder``'s secrets that no running process holds
    (an exclusive ``flock`` on ``actor.<id>.lock`` beside its key, released when the process
    ends): how compose's replicas, started alike, each find a key of their own. ValueError
    when every actor's key is taken."""
    import fcntl

    folder = Path(folder)
    ids = sorted((p.name[len("actor."):-len(".key")] for p in folder.glob("actor.*.key")),
                 key=lambda a: (not a.isdigit(), int(a) if a.isdigit() else 0, a))
    for actor in ids:
        handle = open(folder / f"{actor_name(actor)}.lock", "a")
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            handle.close()
            continue
        return actor, handle
    raise ValueError(f"every actor key in {folder} is in use ({len(ids)}): make the run's secrets for more "
                     "actors (acch-servo secrets --actors N)")


@dataclass
class Identity:
    """What ``--secrets`` gives a service: its signer (None for read-only clients), the run's
    verifier, and its zenoh login."""
    signer: Signer | None
    verifier: Verifier | None
    usrpwd: dict | None
    signs: bool = False          # a service that would sign (an open one is warned about)

    @classmethod
    def load(cls, folder: Path | None, name: str, signs: bool) -> "Identity":
        """``name``'s identity from ``folder`` (ValueError, one sentence, naming the file);
        an open one (nothing signed or checked) when ``folder`` is None."""
        if folder is None:
            return cls(None, None, None, signs)
        folder = Path(folder)
        if not folder.is_dir():
            raise ValueError(f"the secrets folder {folder} does not exist")
        user = name if signs else VIEWER
        signer = None
        if signs:
            path = folder / f"{name}.key"
            if not path.exists():
                raise ValueError(f"{folder} holds no key for {name} ({path.name}): the secrets were made for "
                                 "other parties")
            signer = Signer.load(path)
            if signer.name != name:
                raise ValueError(f"{path} is the key of {signer.name}, not of {name}")
        # the learner, the one receiver of the actors' batches, checks their MACs too
        verifier = Verifier.load(folder / TRUST, folder / MACS if name == "learner" else None)
        if signer is not None and verifier.public_hex(name) != signer.public_hex:
            raise ValueError(f"{path} does not match {folder / TRUST}: the two are of different runs' secrets")
        return cls(signer, verifier, credentials(folder, user), signs)

    @property
    def open(self) -> bool:
        return self.verifier is None


# -- acch-servo secrets -----------------------------------------------------------------
def add_arguments(parser) -> None:
    parser.add_argument("--out", type=Path, required=True, metavar="FOLDER",
                        help="where to write them (made mode 0700; a folder that holds a run's secrets is refused)")
    parser.add_argument("--run-id", default="default", help="the run they are for (its keys' prefix)")
    parser.add_argument("--actors", type=int, default=None, metavar="N",
                        help="actors 0..N-1 (the ids --actor-index K gives them)")
    parser.add_argument("--actor-id", action="append", default=[], metavar="ID",
                        help="an actor id besides, repeatable")
    parser.add_argument("--if-missing", action="store_true",
                        help="leave a folder that holds a run's secrets as it is (services started together, "
                             "as compose's, each run this first: one makes them)")


def actor_ids(actors: int | None, extra: list[str]) -> list[str]:
    """The actor ids ``--actors N`` and ``--actor-id`` name, in order, once each (ValueError)."""
    if actors is not None and not 1 <= actors <= 4096:
        raise ValueError(f"--actors must be in 1..4096, got {actors}")
    found = [str(k) for k in range(actors or 0)]
    for actor in extra:
        keys.check_chunk("actor id", actor)
        if actor not in found:
            found.append(actor)
    if not found:
        raise ValueError("name the actors: --actors N and/or --actor-id ID")
    return found


def run(args) -> int:
    from services.errors import UsageError

    try:
        keys.check_chunk("run id", args.run_id)
        ids = actor_ids(args.actors, args.actor_id)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    import fcntl

    try:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        with open(args.out.parent / f".{args.out.name}.lock", "a") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)       # one maker at a time; the others find them made
            if (args.out / TRUST).exists():
                if args.if_missing:
                    print(f"secrets: {args.out} holds the run's secrets already; kept", flush=True)
                    return 0
                raise UsageError(f"{args.out} already holds a run's secrets; give another --out (nothing was changed)")
            make(args.out, args.run_id, ids)
    except OSError as exc:
        raise UsageError(f"--out {args.out} cannot be written: {exc.strerror}") from None
    print(f"secrets: run {args.run_id}, keys for the learner, the monitor and {len(ids)} actors "
          f"({', '.join(ids[:4])}{', ...' if len(ids) > 4 else ''}), logins for them, a viewer and the router, "
          f"in {args.out} (mode 0700); give every service --secrets {args.out}", flush=True)
    return 0
