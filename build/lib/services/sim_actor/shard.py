"""Which object rolls an actor takes: actor k of N takes the rolls r of 0..359 with r mod N == k.

Fixed (``--actor-index k --actors N``), or auto (``--actor-index auto``, compose replicas): the
run's live actors (their liveliness tokens), sorted by id; this actor is number k of the N
found. Every replica reads the same list, so together they cover every roll; read again before
every episode (one liveliness query, about a millisecond), the shares follow replicas being
added or stopped.
"""

from __future__ import annotations

from protocol import keys


def object_rolls(index: int, count: int) -> list[int]:
    """Actor k of N takes the object rolls r of 0..359 with r mod N == k."""
    return [r for r in range(360) if r % count == index]


class Shard:
    def __init__(self, actor_id: str, actor_index: int | None, n_actors: int):
        self.actor_id = actor_id
        self.auto = actor_index is None
        # auto starts at "0 of 0", so the first refresh reports the share it finds
        self.index, self.count = (0, 0) if self.auto else (actor_index, n_actors)

    def refresh(self, session, run_id: str) -> bool:
        """Re-read the live actors (auto only); True when this actor's share changed."""
        if not self.auto:
            return False
        ids = {self.actor_id}
        for reply in session.liveliness().get(keys.alive_role(run_id, "actor"), timeout=1.0):
            parsed = keys.parse_alive(reply.ok.key_expr) if reply.ok is not None else None
            if parsed is not None:
                ids.add(parsed[1])
        ordered = sorted(ids)
        share = (ordered.index(self.actor_id), len(ordered))
        changed = share != (self.index, self.count)
        self.index, self.count = share
        return changed

    def rolls(self) -> list[int]:
        return object_rolls(self.index, self.count)
