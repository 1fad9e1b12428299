"""The lease policy and the shard matching (pure; the Zenoh side is in test_scale.py)."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from detector.errors import ConfigError
from detector.lease import Lease, Shard, Told, elect, robot_patterns, takeover_edges

H = 0.1  # handover [s]


def test_elect_is_the_lowest_id_of_the_alive_tokens():
    assert elect([]) is None
    assert elect({"det-b", "det-a", "det-c"}) == "det-a"


def test_alone_a_detector_is_active_at_once():
    lease = Lease("arm0", "a", H)
    assert not lease.active(0.0)
    lease.declare(0.0)
    assert lease.active(0.0) and lease.holder == "a"


def test_takeover_is_immediate_when_the_active_token_disappears():
    b = Lease("arm0", "b", H)
    b.update("a", True, 0.0)
    b.declare(0.0)
    assert b.holder == "a" and not b.active(5.0)
    b.update("a", False, 7.0)
    assert b.holder == "b" and b.active(7.0)


def test_a_higher_id_joining_leaves_the_active_one_alone():
    a = Lease("arm0", "a", H)
    a.declare(0.0)
    a.update("b", True, 1.0)
    assert a.active(1.0)
    b = Lease("arm0", "b", H)
    b.update("a", True, 1.0)
    b.declare(1.0)
    assert not b.active(1.0)


def test_preemption_waits_the_handover_so_that_the_two_never_publish_together():
    a = Lease("arm0", "a", H)
    a.update("b", True, 0.0)  # b is active
    a.declare(10.0)
    assert a.holder == "a"
    assert not a.active(10.0) and not a.active(10.0 + 0.9 * H)
    assert a.active(10.0 + H)
    b = Lease("arm0", "b", H)
    b.declare(0.0)
    b.update("a", True, 10.001)  # b sees a's token: it stops at once
    assert not b.active(10.001)


def test_an_incumbent_that_dies_during_the_handover_is_taken_over_at_once():
    a = Lease("arm0", "a", H)
    a.update("b", True, 0.0)
    a.declare(10.0)
    a.update("b", False, 10.02)
    assert a.active(10.02)


def test_withdrawing_stops_publishing():
    a = Lease("arm0", "a", H)
    a.declare(0.0)
    a.withdraw(1.0)
    assert not a.active(1.0) and a.holder is None


def test_a_repeated_token_event_changes_nothing():
    a = Lease("arm0", "a", H)
    a.update("b", True, 0.0)
    a.declare(1.0)
    a.update("a", True, 1.05)  # our own token seen through the liveliness subscriber
    assert not a.active(1.0 + 0.9 * H) and a.active(1.0 + H)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.sampled_from("abcd"), st.booleans()), min_size=1, max_size=30))
def test_at_most_one_detector_publishes_and_one_does_once_the_handover_is_over(events):
    """Every detector sees each token event (its own declare / withdraw included); between
    events at most one is active, and after `handover_s` exactly one is if any is alive."""
    leases = {d: Lease("arm0", d, H) for d in "abcd"}
    alive: set[str] = set()
    for k, (who, up) in enumerate(events):
        now = 1.0 * k
        if up:
            alive.add(who)
        else:
            alive.discard(who)
        for d, lease in leases.items():
            if d == who:
                (lease.declare if up else lease.withdraw)(now)
            else:
                lease.update(who, up, now)
        for t in (now, now + 0.5 * H):
            assert sum(lease.active(t) for d, lease in leases.items() if d in alive) <= 1
        active = [d for d, lease in leases.items() if d in alive and lease.active(now + H)]
        assert active == ([min(alive)] if alive else [])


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
