"""The lease policy and the shard matching (pure; the Zenoh side is in test_scale.py)."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from detector.errors import ConfigError
from detector.lease import (
    Answer,
    Lease,
    Shard,
    Told,
    elect,
    robot_patterns,
    state_before,
    takeover_edges,
)

H = 0.01  # handover [s]: 10 samples at 1 kHz


def _fed(lease: Lease, upto: int) -> Lease:
    """`lease` after the samples 0..upto-1 of a 1 kHz stream."""
    for seq in range(upto):
        lease.seen(seq, 1e-3 * seq)
    return lease


def test_elect_is_the_lowest_id_of_the_alive_tokens():
    assert elect([]) is None
    assert elect({"det-b", "det-a", "det-c"}) == "det-a"


def test_alone_a_detector_publishes_at_once_and_through_a_robot_restart():
    lease = Lease("arm0", "a", H)
    lease.declare()
    assert lease.publishes(0) and lease.publishes(7) and not lease.wants()
    _fed(lease, 100)
    assert lease.publishes(0)  # the robot restarted: seq 0 again


def test_a_request_nobody_active_answers_starts_at_our_next_sample():
    lease = _fed(Lease("arm0", "a", H), 5)
    lease.update("b", True)
    lease.declare()
    assert not lease.publishes(5) and lease.wants()
    assert lease.ask() == 5 + 10  # its next seq + the handover in samples
    assert lease.holds(15) and not lease.holds(14)
    assert lease.answered([Answer("b", False)], set()) is None
    assert lease.first == 5 and lease.publishes(5) and lease.active


def test_takeover_is_immediate_when_the_active_token_disappears_and_we_are_alone():
    b = _fed(Lease("arm0", "b", H), 100)
    b.update("a", True)
    b.declare()
    assert not b.wants()  # a should be active
    b.update("a", False)
    assert not b.wants() and b.publishes(100)  # from its next sample, no request


def test_a_lagging_standby_takes_over_after_the_last_sample_it_heard_of():
    b = _fed(Lease("arm0", "b", H), 100)
    b.update("a", True)
    b.declare()
    b.heard(130)  # an alert of a at seq 130: b is 30 samples behind a
    b.update("a", False)
    assert not b.wants() and b.first == 131 and not b.publishes(120)


def test_with_others_alive_a_takeover_asks_first():
    b = _fed(Lease("arm0", "b", H), 100)
    for d in "ac":
        b.update(d, True)
    b.declare()
    b.update("a", False)
    assert b.wants()


def test_two_detectors_that_went_active_at_once_settle_on_the_lowest_id():
    """Both declared before the other's token reached them: both publish; once the tokens
    are in, the lower id asks, the higher id hands over, and each seq has one publisher."""
    a, b = _fed(Lease("arm0", "a", H), 50), _fed(Lease("arm0", "b", H), 50)
    a.declare()
    b.declare()
    assert a.publishes(50) and b.publishes(50)  # the race: two publishers for now
    b.update("a", True)
    a.update("b", True)
    assert not b.wants()  # the higher id waits to be asked
    assert a.wants()
    T = a.ask()
    assert a.publishes(50)  # still publishing while it asks (nothing held, no gap)
    answer = b.on_ask("a", T)
    assert (answer.until, answer.to) == (T, "a")
    assert a.answered([answer], set()) is not None
    assert not a.wants()  # asked once
    for seq in range(50, 120):
        assert a.publishes(seq) + b.publishes(seq) == 1, seq
    assert [s for s in range(50, 120) if b.publishes(s)] == list(range(50, T))


def test_a_detector_active_alone_keeps_publishing_when_a_standby_appears():
    a = _fed(Lease("arm0", "a", H), 50)
    a.declare()
    a.update("b", True)  # b joins later, as a standby
    assert a.wants()
    a.ask()
    assert a.answered([Answer("b", False)], set()) is None
    assert a.first == -1 and all(a.publishes(s) for s in range(50, 80)) and not a.wants()
    b = _fed(Lease("arm0", "c", H), 50)  # a higher id alone again after a kill: no request
    b.declare()
    b.update("d", True)
    b.update("d", False)
    assert not b.wants() and b.publishes(50)


def test_planned_handover_one_publisher_per_seq():
    """b is active; a (lower id) joins, asks from T; b hands over at T, a starts at T."""
    b = _fed(Lease("arm0", "b", H), 50)
    b.declare()
    a = _fed(Lease("arm0", "a", H), 50)
    a.update("b", True)
    a.declare()
    assert a.wants()
    T = a.ask()
    answer = b.on_ask("a", T)
    assert (answer.until, answer.to) == (T, "a")
    assert [s for s in range(50, 80) if b.publishes(s)] == list(range(50, T))
    best = a.answered([Answer("b", True, answer.until, "a", True, False)], set())
    assert best is not None and best.contact
    assert [s for s in range(50, 80) if a.publishes(s)] == list(range(T, 80))


def test_a_lagging_joiner_starts_after_what_the_incumbent_published_already():
    b = _fed(Lease("arm0", "b", H), 500)  # b is 400 samples ahead
    b.declare()
    a = _fed(Lease("arm0", "a", H), 100)
    a.update("b", True)
    a.declare()
    T = a.ask()
    answer = b.on_ask("a", T)
    assert answer.until == 500  # b's next seq, not a's T
    a.answered([answer], set())
    assert a.first == 500 and not a.publishes(499)


def test_the_active_lower_id_keeps_it_when_a_higher_id_asks():
    a = _fed(Lease("arm0", "a", H), 10)
    a.declare()
    answer = a.on_ask("b", 30)
    assert answer.active and answer.until is None and a.publishes(40)
    b = _fed(Lease("arm0", "b", H), 10)
    b.declare()  # alone as far as it knows; then back from a lost session, it asks
    b.fence()
    b.reconnect()
    b.seen(10, 0.01)
    assert b.wants()
    b.ask()
    assert b.answered([answer], set()) is None and b.first is None
    assert b.holder == "a"  # the answer proved a alive


def test_an_incumbent_whose_joiner_dies_before_it_starts_keeps_its_range():
    b = _fed(Lease("arm0", "b", H), 10)
    b.declare()
    b.update("a", True)
    b.on_ask("a", 30)
    b.update("a", False)  # a died before seq 30
    assert b.until is None and b.publishes(31)


def test_a_request_read_after_its_senders_token_went_hands_nothing_over():
    """A dead joiner's request read after its token's deletion (a receiver reads token
    events first) is not answered with a range: the incumbent keeps publishing; once the
    same id is back (restarted, token in), its request is handed over as usual."""
    b = _fed(Lease("arm0", "b", H), 10)
    b.declare()
    b.update("a", True)
    b.update("a", False)
    answer = b.on_ask("a", 30)
    assert answer.until is None and b.until is None and b.publishes(40)
    assert b.alive == {"b"} and b.holder == "b"
    b.update("a", True)
    assert b.on_ask("a", 30).until == 30 and not b.publishes(30)


def test_a_request_without_a_token_is_taken_back_after_the_proof_time():
    """A handover request is only a claim until its sender's monitor token comes: one whose
    token never comes (a peer that is no detector, one that died at once) made the active
    detector a standby for good. After PROOF_S it is dropped as if its token had gone: the
    range handed to it is taken back (before or after `until`); a joiner whose token comes
    in time is handed over as usual."""
    from detector.lease import PROOF_S

    b = _fed(Lease("arm0", "b", H), 10)
    b.declare()
    answer = b.on_ask("0", 30, now=100.0)  # before seq 30: b still publishes up to 29
    assert answer.until == 30 and b.claims == {"0": 100.0} and b.holder == "0"
    assert b.expire(100.0 + PROOF_S / 2) == [] and not b.publishes(30)
    assert b.expire(100.0 + PROOF_S) == ["0"]
    assert b.until is None and b.publishes(30) and b.holder == "b" and "0" in b.gone
    assert b.on_ask("0", 40, now=103.0).until is None  # its next request: nothing

    c = _fed(Lease("arm0", "c", H), 10)
    c.declare()
    assert c.on_ask("0", 20, now=0.0).until == 20
    for seq in range(10, 40):  # past until: c is a standby of "0", which never publishes
        c.seen(seq, 1e-3 * seq)
    assert not c.active and not c.wants()
    assert c.expire(PROOF_S) == ["0"] and c.holder == "c"
    assert c.wants() is False and c.publishes(40)  # alone: it takes the robot back at once

    d = _fed(Lease("arm0", "d", H), 10)
    d.declare()
    d.on_ask("a", 30, now=0.0)
    d.update("a", True)  # its token follows its request
    assert d.claims == {} and d.expire(10 * PROOF_S) == [] and d.to == "a"


def test_a_silent_watcher_is_asked_again():
    a = _fed(Lease("arm0", "a", H), 10)
    a.update("b", True)
    a.declare()
    T = a.ask()
    assert a.answered([], {"b"}) is None and a.first is None
    assert a.wants() and a.ask() == T  # from the same seq: what we hold is still ours


def test_a_fenced_detector_stops_at_once_and_asks_when_back():
    a = _fed(Lease("arm0", "a", H), 10)
    a.declare()
    a.update("b", True)
    a.fence()
    assert not a.publishes(10) and not a.wants() and a.alive == {"a"}
    a.reconnect()
    assert not a.wants()  # not before a sample tells where the stream is now
    a.seen(500, 0.5)
    assert a.wants() and a.ask() == 501 + 10  # even alone: the others' tokens come later


def test_withdrawing_stops_publishing():
    a = _fed(Lease("arm0", "a", H), 10)
    a.declare()
    a.withdraw()
    assert not a.publishes(10) and a.holder is None


def test_the_margin_follows_the_stream_rate():
    lease = Lease("arm0", "a", 0.1)
    for seq in range(20):
        lease.seen(seq, 0.004 * seq)  # 250 Hz
    assert lease.margin == 25


class _Bus:
    """Detectors exchanging token events, requests and answers as messages delivered in any
    order, except what Zenoh orders: one detector's token events reach a receiver in the
    order they happened, and its request never before the token events it sent earlier (one
    path through the router); a request may still be read after its sender's token is gone
    (a receiver reads its token events before its requests). The stream's samples reach
    each detector at its own pace."""

    def __init__(self, ids: str):
        self.leases = {d: Lease("arm0", d, H) for d in ids}
        self.up: set[str] = set()
        self.pos = dict.fromkeys(ids, 0)
        self.msgs: list[tuple] = []
        self.published: list[tuple[int, str]] = []
        self.held: dict[str, list[int]] = {d: [] for d in ids}
        self.asks: dict[str, tuple[set[str], list[Answer]]] = {}
        self.due: dict[str, list[str]] = {d: [] for d in ids}
        self.gen = dict.fromkeys(ids, 0)  # incarnation: a restarted detector is a new one

    def name(self, d: str) -> str:
        return f"{d}{self.gen[d]}"

    def alive(self) -> set[str]:
        return {self.name(d) for d in self.up}

    def start(self, d: str, blind: bool = False) -> None:
        """`blind`: the others' tokens reach it only later, as messages (started at the same
        moment as they were)."""
        if d in self.up:
            return
        self.up.add(d)
        self.gen[d] += 1
        self.leases[d] = lease = Lease("arm0", d, H)
        self.pos[d] = max(self.pos.values())
        for e in self.up - {d}:
            if blind:
                self.msgs.append(("token", d, e, True))
            else:
                lease.update(e, True)
            self.msgs.append(("token", e, d, True))
        lease.declare()
        self.held[d], self.due[d] = [], []
        self.asks.pop(d, None)

    def kill(self, d: str) -> None:
        if d not in self.up:
            return
        self.up.discard(d)
        self.msgs = [m for m in self.msgs if m[1] != d]  # nothing reaches a dead one
        for e in self.up:
            self.msgs.append(("token", e, d, False))
            if e in self.asks:
                self.asks[e][0].discard(d)  # its queryable is gone: no answer from it

    def tick(self, d: str) -> None:
        if d not in self.up:
            return
        lease, seq = self.leases[d], self.pos[d]
        if lease.publishes(seq):
            self.published.append((seq, self.name(d)))
        elif lease.holds(seq):
            self.held[d].append(seq)
        lease.seen(seq, 1e-3 * seq)
        self.pos[d] += 1
        self.react(d)

    def react(self, d: str) -> None:
        lease = self.leases[d]
        for asker in list(self.due[d]):
            if lease.until is None or lease.first is None or lease.next is None \
                    or lease.next >= lease.until:
                self.due[d].remove(asker)
                self.msgs.append(("answer", asker, Answer(d, lease.first is not None,
                                                          lease.until, lease.to)))
        if d in self.asks and not self.asks[d][0]:
            _, answers = self.asks.pop(d)
            lease.answered(answers, set())
            held, self.held[d] = self.held[d], []
            if lease.first is not None:
                self.published += [(s, self.name(d)) for s in held if s >= lease.first]
        if d not in self.asks and lease.wants():
            seq = lease.ask()
            others = set(self.up) - {d}
            self.asks[d] = (others, [])
            self.msgs += [("ask", e, d, seq) for e in others]

    def deliver(self, k: int) -> None:
        if not self.msgs:
            return
        k %= len(self.msgs)
        kind, to, about = self.msgs[k][:3]
        if kind in ("token", "ask"):  # not before the sender's earlier token events
            k = next((i for i, m in enumerate(self.msgs[:k])
                      if m[:3] == ("token", to, about)), k)
        msg = self.msgs.pop(k)
        kind, to = msg[0], msg[1]
        if to not in self.up:
            return
        lease = self.leases[to]
        if kind == "token":
            lease.update(msg[2], msg[3])
        elif kind == "ask":
            lease.on_ask(msg[2], msg[3])
            self.due[to].append(msg[2])
        elif kind == "answer" and to in self.asks:
            pending, answers = self.asks[to]
            pending.discard(msg[2].detector)
            answers.append(msg[2])
        self.react(to)


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(st.sampled_from(["tick", "tick", "tick", "deliver", "deliver",
                                           "start", "start_blind", "kill"]),
                          st.sampled_from("abc"), st.integers(0, 50)),
                min_size=1, max_size=120))
def test_no_seq_is_published_twice_and_someone_publishes_once_the_messages_are_in(steps):
    """Joins (planned handovers) and kills in any order, messages delivered in any order,
    each detector at its own position in the stream: no seq is published by two detectors
    alive (a killed one's last samples may be published again by the one that takes over,
    from its own next sample: it cannot know how far the dead one got), none at all without
    kills; once every message is delivered the lowest alive detector publishes what comes
    next. Detectors started blind (the others' tokens reach them later: two started at the
    same moment) may both publish until the tokens are in; after that, one again."""
    bus = _Bus("abc")
    bus.start("b")
    killed = raced = False
    for action, d, k in steps:
        if action == "tick":
            bus.tick(d)
        elif action == "deliver":
            bus.deliver(k)
        elif action in ("start", "start_blind"):
            raced |= action == "start_blind" and d not in bus.up and bool(bus.up)
            bus.start(d, blind=action == "start_blind")
        else:
            killed |= d in bus.up
            bus.kill(d)
        by_alive = [s for s, who in bus.published if who in bus.alive()]
        assert raced or len(by_alive) == len(set(by_alive)), sorted(bus.published)
    for rounds in (50, 30):  # let the protocol settle; then one publisher per seq
        settled = len(bus.published)
        for _ in range(rounds):
            while bus.msgs:
                bus.deliver(0)
            for d in sorted(bus.up):
                bus.tick(d)
    after = [s for s, _ in bus.published[settled:]]
    assert len(after) == len(set(after)), bus.published[settled:]
    if not raced:
        seqs = [s for s, who in bus.published if who in bus.alive() or not killed]
        assert len(seqs) == len(set(seqs))
    if bus.up:
        head = min(bus.pos[d] for d in bus.up)
        for d in sorted(bus.up):
            bus.tick(d)
        assert [who[0] for s, who in bus.published if s == head] == [min(bus.up)]


def test_told_follows_the_alerts():
    told = Told()
    told.on_alert("collision", "start")
    told.on_alert("contact", "start")
    assert told.collision and told.contact
    told.on_alert("contact", "end")
    told.on_alert("audit", "start")  # not a level: ignored
    assert told.collision and not told.contact


@pytest.mark.parametrize(("told", "mine", "carry", "edges"), [
    (Told(), (False, False), False, []),
    (Told(collision=True), (False, False), True, []),  # the latch announced is carried
    (Told(contact=True, collision=True), (True, True), False, []),
    (Told(), (True, True), False, [("contact", "start"), ("collision", "start")]),  # lost
    (Told(contact=True), (False, False), False, [("contact", "end")]),
])
def test_takeover_edges(told, mine, carry, edges):
    assert takeover_edges(told, *mine) == (carry, edges)


def test_robot_patterns_use_zenoh_key_expressions():
    assert robot_patterns("*") == ("*",)
    assert robot_patterns(" cell1-*, arm7 ,arm7") == ("cell1-$*", "arm7")
    assert robot_patterns("cell$*") == ("cell$*",)
    for bad in ("", " , ", "a/b", "**", "cell1-**", "a?b#"):
        with pytest.raises(ConfigError):
            robot_patterns(bad)


def test_shard_matches_with_zenoh_inclusion():
    shard = Shard("cell1-*")
    assert shard.matches("cell1-arm0") and shard.matches("cell1-")
    assert not shard.matches("cell2-arm0") and not shard.matches("xcell1-arm0")
    assert shard.subscription() == "cell1-$*"
    two = Shard(["cell1-*", "arm7"])
    assert two.matches("arm7") and two.matches("cell1-x") and not two.matches("arm70")
    assert two.subscription() == "*" and not two.everything
    assert Shard("*").matches("anything") and Shard("*").everything
    assert not Shard("*").matches("not/one/chunk")


def test_shards_split_a_fleet_without_overlap_or_gap():
    fleet = [f"cell{c}-arm{i}" for c in (1, 2, 3) for i in range(7)]
    shards = [Shard("cell1-*"), Shard("cell2-*,cell3-arm$*")]
    owners = [[s for s in shards if s.matches(r)] for r in fleet]
    assert all(len(o) == 1 for o in owners)


def test_state_before_a_sample_from_its_edges():
    class E:
        def __init__(self, level, edge):
            self.level, self.edge = level, edge

    assert state_before([], True, False) == (True, False)
    assert state_before([E("contact", "start")], True, False) == (False, False)
    assert state_before([E("collision", "end"), E("collision", "start")], False, True) \
        == (False, True)
