"""Who watches which robot: a detector's shard, and the per-robot lease among detectors.

Pure policy, no I/O: the Zenoh adapter (`detector.monitor`) feeds it liveliness events, the
other detectors' handover requests and answers, and the session's transport events; the
service asks it, sample by sample, whether to publish. The contract on the bus (docs/wire.md):

    <prefix>/robot/<id>/monitor/<detector_id>      a Zenoh liveliness token
    <prefix>/robot/<id>/lease/<detector_id>        a queryable: "hand this robot over to me"

Every detector that watches a robot, active or standby, holds that robot's token while it
computes the robot's index. The lowest alive detector id *should* be active (`elect`); who
*is* active is a range of the robot's `seq` that one detector publishes, `[first, until)`,
handed from one detector to the next on the sample sequence, never on the wall clock:

- planned handover (a lower id joins, or a detector comes back after a lost session): the
  newcomer asks every other watcher (one Zenoh query, `T` = its next seq + `margin`); the
  active one answers `until = max(T, its next seq)`, publishes up to `until - 1`, and only
  then replies (with what the bus was told: contact / collision). The newcomer publishes from
  `until`: each seq is published by exactly one detector. Meanwhile it holds its own outputs
  from `T` on, so that nothing is lost when the answer comes after it has passed `until`.
- takeover (the active one's token disappears: killed, stopped, or its link cut and its
  Zenoh lease expired at the router): the lowest remaining id publishes from its next seq at
  once if it is alone; with others alive it asks them first (one of them may be active).
- two at once: detectors that declare their tokens at the same moment may each go active
  alone before the other's token reaches them. An active detector that sees another token
  appear asks once like a newcomer if it is the lowest id (`recheck`): an active higher id
  hands over at the `until` it answers, so both publish only until then.
- lost session (`fence`): a detector whose transport to the router closes stops publishing
  at once and, once reconnected, asks like a newcomer: it never resumes on its own, so a
  detector cut off while active does not publish next to the one that took over.

A collision latched on the active detector stays latched after a takeover: a standby reads the
robot's alerts and mirrors what the bus was told (`Told`); at takeover `takeover_edges` says
which latch to carry and which edges the bus still lacks (an alert lost with the dead one).

Shards: `Shard` parses `--robots` (a key expression on the robot-id chunk, or a list) and
matches robot ids with Zenoh's own key-expression inclusion.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from functools import lru_cache

from .errors import ConfigError

LEVELS = ("contact", "collision")
#: a detector that asked for a robot must show its monitor token within this [s], or the
#: request is taken for a false one (a detector that died at once, or a peer that is none):
#: its claim is dropped as if its token had gone, and a range handed to it is taken back
PROOF_S = 2.0


def elect(alive: Iterable[str]) -> str | None:
    """The detector that should be active among the alive detector ids: the lowest."""
    return min(alive, default=None)


@dataclass(frozen=True)
class Answer:
    """One detector's answer to a handover request: `until` is None for a standby (no range,
    or the active one keeping its range because it is the lower id); else the first seq it no
    longer publishes, `to` whom it handed over, and what the bus was told up to `until - 1`."""

    detector: str
    active: bool
    until: int | None = None
    to: str | None = None
    contact: bool = False
    collision: bool = False


class Lease:
    """One robot's lease as detector `me` sees it. Seqs are the robot's sample numbers; the
    caller reports each sample processed (`seen`) and asks `publishes(seq)` / `holds(seq)`."""

    def __init__(self, robot_id: str, me: str, handover_s: float = 0.1):
        self.robot_id = robot_id
        self.me = me
        self.handover_s = float(handover_s)  # how far ahead of our next sample we ask
        self._origin: tuple[int, float] | None = None  # (seq, stamp): the sample period
        self._period = 1e-3
        self.alive: set[str] = set()
        self.gone: set[str] = set()  # ids whose token disappeared and has not come back
        self.holder: str | None = None  # elected from `alive` (who should be active)
        self.first: int | None = None  # our range [first, until): None = not active
        self.until: int | None = None
        self.to: str | None = None  # whom we hand over to at `until`
        self.next: int | None = None  # the next seq we will process (last seen + 1)
        self.asking: int | None = None  # T of our pending request
        self.abandoned = False  # a lower id asked meanwhile: our request is moot
        self.connected = True
        self.fresh = False  # reconnected, no answer or other token since: always ask
        self._retry: int | None = None  # T of a request left unanswered by someone alive
        self.last_heard: int | None = None  # the highest seq another detector published
        # a token appeared while we were active or asking: its detector may have gone
        # active alone (started at the same moment); `recheck` makes us, if the lowest id,
        # ask the others (again), as a newcomer would
        self.recheck = False
        self.claims: dict[str, float] = {}  # alive by their request alone: id → when [s]

    # token and session events ------------------------------------------------------------
    def update(self, detector_id: str, alive: bool) -> None:
        """A token of `detector_id` appeared (alive) or disappeared."""
        self.claims.pop(detector_id, None)
        if alive:
            self.gone.discard(detector_id)
            if detector_id != self.me:
                self.fresh = False  # the others' tokens reach us: our view is not empty
                if detector_id not in self.alive and (self.asking is not None or (
                        self.first is not None and self.until is None)):
                    self.recheck = True  # it may have gone active alone; not asked yet
            self.alive.add(detector_id)
        else:
            self.alive.discard(detector_id)
            if detector_id != self.me:
                self.gone.add(detector_id)
            if detector_id == self.to and self.until is not None \
                    and (self.next is None or self.next < self.until):
                self.until = self.to = None  # it died before it started: we keep our range
        self.holder = elect(self.alive)

    def declare(self) -> None:
        """`me` now holds a token for this robot. Alone (the liveliness history is in before
        a robot's model is resolved), we publish at once, from whatever sample comes next;
        else we ask if we are the lowest (`wants`)."""
        self.fresh = False  # what we know of the others is what the liveliness history said
        self.update(self.me, True)
        if self.alive == {self.me} and self.connected and self.first is None:
            self.first, self.until, self.to = -1, None, None

    def withdraw(self) -> None:
        self.first = self.until = self.to = self.asking = self._retry = None
        self.recheck = False
        self.update(self.me, False)

    def fence(self) -> None:
        """Our session to the router closed: stop at once, forget the others' tokens (the
        router re-sends those alive when we reconnect) and any request in flight."""
        self.connected = False
        self.first = self.until = self.to = self.asking = None
        self.next = self._retry = None  # where the stream is: known from the next sample
        self.abandoned = self.recheck = False
        self.alive &= {self.me}
        self.claims.clear()
        self.holder = elect(self.alive)

    def expire(self, now: float) -> list[str]:
        """Drop the claims of detectors that asked at least PROOF_S ago and whose token never
        came, as if their token had gone (a range handed to one of them is taken back by
        the takeover rules); returns their ids."""
        late = [d for d, t in self.claims.items() if now - t >= PROOF_S]
        for detector_id in late:
            self.update(detector_id, False)
        return late

    def reconnect(self) -> None:
        self.connected = True
        self.fresh = True

    # the sample path -----------------------------------------------------------------------
    def seen(self, seq: int, stamp: float) -> None:
        """A sample was processed (published, held or not)."""
        if self.next is not None and seq < self.next - 1:  # the robot restarted its seq
            self.last_heard = None
            if self.first is not None and self.until is None and seq < self.first:
                self.first = seq  # an open range stays open
        self.next = seq + 1
        origin = self._origin
        if origin is None or seq <= origin[0]:
            self._origin = (seq, stamp)
        elif stamp > origin[1]:
            self._period = (stamp - origin[1]) / (seq - origin[0])

    @property
    def margin(self) -> int:
        """`handover_s` in samples of this robot's stream (at least 1)."""
        return max(1, math.ceil(self.handover_s / self._period))

    def publishes(self, seq: int) -> bool:
        return (self.connected and self.first is not None and seq >= self.first
                and (self.until is None or seq < self.until))

    def after(self, seq: int) -> bool:
        """`seq` is past the range we handed over (another detector's, while we may still be
        publishing up to our `until`)."""
        return self.until is not None and seq >= self.until

    def holds(self, seq: int) -> bool:
        """Keep this sample's output until our request is answered (it may be ours)."""
        return self.asking is not None and not self.abandoned and seq >= self.asking

    @property
    def active(self) -> bool:
        """We have a range that is open or not over yet."""
        return self.first is not None and (self.until is None or self.next is None
                                           or self.next < self.until)

    # requests ------------------------------------------------------------------------------
    def wants(self) -> bool:
        """Called after events: True if we should ask the others for the robot now (then
        call `ask`). A takeover with nobody else alive starts here, at our next seq."""
        if (not self.connected or self.asking is not None or self.next is None
                or self.me not in self.alive or self.holder != self.me):
            return False
        if self.first is not None and self.until is None:
            # ours already; another token came since: is it active too?
            return self.recheck and self.alive != {self.me}
        if self.alive == {self.me} and not self.fresh:
            self.first, self.until, self.to = self._resume(), None, None
            return False
        return True

    def heard(self, seq: int) -> None:
        """Another detector published this seq (an alert, an index sample we read)."""
        if self.last_heard is None or seq > self.last_heard:
            self.last_heard = seq

    def _resume(self) -> int | None:
        """Where a takeover starts: our next sample, but never at or before a sample the
        one before us announced something for (we lag it: the bus has heard of those)."""
        if self.next is None or self.last_heard is None:
            return self.next
        return max(self.next, self.last_heard + 1)

    @property
    def retrying(self) -> bool:
        """Our last request was left unanswered by someone alive: we ask again from its T."""
        return self._retry is not None

    def ask(self) -> int:
        """Start a request; returns T, the seq from which we ask to publish (the same T
        again after a request that someone alive left unanswered: we still hold from it)."""
        retry, self._retry = self._retry, None
        self.recheck = False  # this request goes to every token known now
        self.asking = retry if retry is not None else (self.next or 0) + self.margin
        self.abandoned = False
        return self.asking

    def on_ask(self, joiner: str, seq: int, now: float = 0.0) -> Answer:
        """Another detector asks to publish from `seq` (at time `now` [s]). If we have a
        range and the joiner is the lower id, we hand over at `until` (the caller replies
        once it has published `until - 1`); a higher id is told we keep it."""
        if joiner in self.gone:
            # its token went after it asked (the request overtook the news), or it restarted
            # and its new token is not in yet: no handover to it now; a live one asks again
            return Answer(self.me, self.active)
        # its request says it is alive (its token may lag): taken for PROOF_S (`expire`)
        if joiner not in self.alive:
            self.claims[joiner] = now
        self.alive.add(joiner)
        self.holder = elect(self.alive)
        if self.asking is not None and joiner < self.me:
            self.abandoned = True
        if not self.active:  # no range, or one that is over
            self.first = self.until = self.to = None
            return Answer(self.me, False)
        if self.until is None:
            if joiner > self.me:
                return Answer(self.me, True)
            self.until = max(seq, self.first, self.next if self.next is not None else seq)
            self.to = joiner
        return Answer(self.me, True, self.until, self.to)

    def answered(self, answers: Iterable[Answer], silent: set[str]) -> Answer | None:
        """Our request is complete: the answers, and the alive detectors that did not answer
        (a timeout). Returns the answer we start after (its `until` is our `first`), or None.
        Asked again later (see `wants`) if someone alive was silent."""
        answers = list(answers)
        T, self.asking = self.asking, None
        for a in answers:
            self.alive.add(a.detector)
        self.holder = elect(self.alive)
        silent = silent & self.alive - {self.me}
        if self.abandoned or self.holder != self.me or not self.connected or T is None:
            self.abandoned = False
            return None
        if silent:
            self._retry = T  # `fresh` stays: ask again, from the same seq
            return None
        self.fresh = False
        if any(a.active and a.until is None for a in answers):
            return None  # a lower id keeps it (we learn its token soon)
        handed = [a for a in answers if a.until is not None]
        if not handed:  # nobody active: from our next seq (or on, if ours already)
            if self.first is None or self.until is not None:
                self.first, self.until, self.to = self._resume(), None, None
            return None
        best = max(handed, key=lambda a: a.until or 0)
        if best.to is not None and best.to < self.me:
            return None  # handed to a lower id than us
        self.first, self.until, self.to = best.until, None, None
        return best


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


def state_before(events: Iterable, contact: bool, collision: bool) -> tuple[bool, bool]:
    """(contact, collision) before a sample, from the state after it and its events (each
    with `level` and `edge`): a level's first edge in the sample tells what it was."""
    before = {"contact": contact, "collision": collision}
    seen = set()
    for ev in events:
        if ev.level in before and ev.level not in seen:
            seen.add(ev.level)
            before[ev.level] = ev.edge == "end"
    return before["contact"], before["collision"]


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
