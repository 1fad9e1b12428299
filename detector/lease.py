"""Who watches which robot: a detector's shard, and the per-robot lease among detectors.

Pure policy, no I/O: the Zenoh adapter (`detector.service`) feeds it liveliness events and
alerts, and asks it whether to publish. The contract on the bus (docs/wire.md):

    <prefix>/robot/<id>/monitor/<detector_id>      a Zenoh liveliness token

Every detector that watches a robot, active or standby, holds that robot's token while it
computes the robot's index. The active detector is a function of the alive tokens alone
(`elect`: the lowest detector id), so detectors and consumers (the dashboard's monitored-by)
agree without a coordinator and without talking to each other. Only the active detector
publishes the robot's `index`, `alert` and `status`; the others run the same observer on the
same stream (warm: no re-initialization transient when they take over).

Two ways to become active, with different timing (`Lease`):

- takeover: the active detector's token disappears (it stopped, was killed, or its link was
  cut; the router drops the tokens of a lost session). The next one is active at once.
- preemption: a detector with a lower id joins while another is active. The incumbent sees
  the new token and stops publishing; the newcomer waits `handover_s` (≫ the token's
  propagation time) before it publishes, so the two never publish at the same time. Its
  observer warms up meanwhile.

A collision latched on the active detector stays latched after a takeover: a standby reads the
robot's alerts and mirrors what the bus was told (`Told`); at takeover `takeover_edges` says
which latch to carry and which edges the bus still lacks (an alert lost with the dead one).

Shards: `Shard` parses `--robots` (a key expression on the robot-id chunk, or a list) and
matches robot ids with Zenoh's own key-expression inclusion.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from functools import lru_cache

from .errors import ConfigError

LEVELS = ("contact", "collision")


def elect(alive: Iterable[str]) -> str | None:
    """The active detector among the alive detector ids: the lowest (None if none)."""
    return min(alive, default=None)


class Lease:
    """One robot's lease as detector `me` sees it: the alive tokens, and whether `me` may
    publish now. Times are monotonic seconds supplied by the caller."""

    def __init__(self, robot_id: str, me: str, handover_s: float = 0.1):
        self.robot_id = robot_id
        self.me = me
        self.handover_s = float(handover_s)
        self.alive: set[str] = set()
        self.holder: str | None = None  # elected from `alive`
        self._active_from: float | None = None  # when `me` may publish (None: never)
        self._preempted: str | None = None  # the incumbent we wait for during a handover

    def update(self, detector_id: str, alive: bool, now: float) -> None:
        """A token of `detector_id` appeared (alive) or disappeared."""
        if alive:
            self.alive.add(detector_id)
        else:
            self.alive.discard(detector_id)
        old, new = self.holder, elect(self.alive)
        self.holder = new
        if new != self.me:
            self._active_from = self._preempted = None
        elif old != self.me:
            if old is not None and old in self.alive:  # preemption: let the incumbent stop
                self._active_from, self._preempted = now + self.handover_s, old
            else:  # takeover, or alone
                self._active_from, self._preempted = now, None
        elif self._preempted is not None and self._preempted not in self.alive:
            self._active_from = min(self._active_from or now, now)  # it died meanwhile
            self._preempted = None

    def declare(self, now: float) -> None:
        """`me` now holds a token for this robot."""
        self.update(self.me, True, now)

    def withdraw(self, now: float) -> None:
        self.update(self.me, False, now)

    def active(self, now: float) -> bool:
        """Whether `me` publishes this robot's index / alert / status at time `now`."""
        return self._active_from is not None and now >= self._active_from


@dataclass
class Told:
    """What the bus was last told about one robot, from its alerts (whoever published)."""

    contact: bool = False
    collision: bool = False

    def on_alert(self, level: str, edge: str) -> None:
        if level in LEVELS:
            setattr(self, level, edge == "start")

    def get(self, level: str) -> bool:
        return bool(getattr(self, level))


def takeover_edges(told: Told, contact: bool, collision: bool
                   ) -> tuple[bool, list[tuple[str, str]]]:
    """At takeover, given what the bus was told and the new active detector's own state:
    (carry the collision latch?, the (level, edge) alerts to publish now). A latched collision
    that was announced is kept even if this detector's own decision did not latch it; a state
    of ours that the bus never heard of (the dead detector's alert was lost) is announced."""
    carry = told.collision and not collision
    edges = []
    for level, mine in (("contact", contact), ("collision", collision or carry)):
        if mine != told.get(level):
            edges.append((level, "start" if mine else "end"))
    return carry, edges


def robot_patterns(text: str) -> tuple[str, ...]:
    """'cell1-*, arm7' → ('cell1-$*', 'arm7'): canonical Zenoh key expressions of one chunk.

    A `*` inside a chunk (a shell-style `cell1-*`) means Zenoh's sub-chunk wildcard `$*`;
    a chunk of its own `*` is any robot. `**` and `/` are refused: a robot id is one chunk.
    """
    import zenoh

    items = [t.strip() for t in (text or "").split(",") if t.strip()]
    if not items:
        raise ConfigError("robots: give a key expression on the robot id, e.g. '*' or 'cell1-*'")
    out = []
    for item in items:
        if "/" in item or "**" in item:
            raise ConfigError(f"robots: {item!r}: a robot id is one key chunk (no '/', no '**')")
        expr = item if item == "*" else _sub_chunk_wildcards(item)
        try:
            out.append(str(zenoh.KeyExpr.autocanonize(expr)))
        except Exception as exc:  # zenoh raises ZError for invalid key expressions
            raise ConfigError(f"robots: {item!r} is not a key expression: {exc}") from exc
    return tuple(dict.fromkeys(out))


def _sub_chunk_wildcards(item: str) -> str:
    parts = item.split("$*")
    return "$*".join(p.replace("*", "$*") for p in parts)


class Shard:
    """The robots a detector watches: ids included in one of its key expressions."""

    def __init__(self, robots: str | Iterable[str] = "*"):
        text = robots if isinstance(robots, str) else ",".join(robots)
        self.patterns = robot_patterns(text)
        self._match = lru_cache(maxsize=100_000)(self._matches)

    @property
    def everything(self) -> bool:
        return "*" in self.patterns

    def matches(self, robot_id: str) -> bool:
        return self._match(robot_id)

    def _matches(self, robot_id: str) -> bool:
        import zenoh

        try:
            key = zenoh.KeyExpr(robot_id)
        except Exception:  # not a key chunk: no robot of ours
            return False
        return any(zenoh.KeyExpr(p).includes(key) for p in self.patterns)

    def subscription(self) -> str:
        """The robot-id chunk to subscribe with: the pattern itself when there is one (the
        router then forwards only these robots' samples), else `*` filtered with `matches`."""
        return self.patterns[0] if len(self.patterns) == 1 else "*"

    def __repr__(self) -> str:
        return f"Shard({','.join(self.patterns)!r})"
