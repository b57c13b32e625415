"""SharedMap: the merge is a join (any order, any duplication -> same map), plus the
planner-facing views and staleness."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.bus import AgentState, PointInfo, SharedMap, VisitInfo

R, C = 6, 7
cells = st.tuples(st.integers(0, R - 1), st.integers(0, C - 1))
ids = st.sampled_from(["a", "b", "c"])
stamps = st.integers(1, 50).map(lambda us: us / 1e6)
ops = st.one_of(
    st.tuples(st.just("agent"), ids, st.builds(AgentState, cells, st.none() | cells, stamps)),
    st.tuples(
        st.just("point"),
        cells,
        st.builds(PointInfo, st.integers(0, 4).map(lambda q: q / 4), ids, stamps),
    ),
    st.tuples(st.just("visit"), cells, st.builds(VisitInfo, ids, stamps)),
)


def apply(ops_list) -> SharedMap:
    m = SharedMap(R, C)
    for kind, key, val in ops_list:
        {"agent": m.merge_agent, "point": m.merge_point, "visit": m.merge_visit}[kind](key, val)
    return m


@settings(max_examples=200, deadline=None)
@given(st.lists(ops, max_size=25), st.randoms(use_true_random=False), st.integers(0, 3))
def test_merge_is_order_and_duplicate_insensitive(messages, rnd, dup):
    reference = apply(messages).content()
    shuffled = (
        messages + [messages[i % len(messages)] for i in range(dup * len(messages) // 2)]
        if messages
        else []
    )
    rnd.shuffle(shuffled)
    assert apply(shuffled).content() == reference


@settings(max_examples=100, deadline=None)
@given(st.lists(ops, max_size=15), st.lists(ops, max_size=15))
def test_state_merge_is_a_join(a_ops, b_ops):
    a, b = apply(a_ops), apply(b_ops)
    ab = apply(a_ops)
    ab.merge_map(b)
    ba = apply(b_ops)
    ba.merge_map(a)
    assert ab.content() == ba.content()  # commutative
    again = apply(a_ops)
    again.merge_map(b)
    again.merge_map(b)
    assert again.content() == ab.content()  # idempotent
    assert set(ab.visited) == set(a.visited) | set(b.visited)  # grow-only
    assert set(ab.found) == set(a.found) | set(b.found)


def test_lww_and_tie_break():
    m = SharedMap(R, C)
    m.set_agent("a", (1, 1), (2, 2), stamp=10.0)
    assert not m.set_agent("a", (0, 0), None, stamp=9.0)  # older loses
    assert m.agents["a"].cell == (1, 1)
    # equal stamps: decided by (cell, target), the same way in every replica
    m2 = SharedMap(R, C)
    m2.set_agent("a", (0, 0), None, stamp=10.0)
    m2.set_agent("a", (1, 1), (2, 2), stamp=10.0)
    m.set_agent("a", (0, 0), None, stamp=10.0)
    assert m.agents["a"] == m2.agents["a"] == AgentState((1, 1), (2, 2), 10.0)


def test_points_never_unvisited_and_confidence_max():
    m = SharedMap(R, C)
    m.add_point((2, 3), 0.4, "a", stamp=1.0)
    m.add_point((2, 3), 0.9, "b", stamp=2.0)
    assert m.found[(2, 3)].finder == "b" and m.found[(2, 3)].confidence == pytest.approx(
        0.9, abs=1e-4
    )
    assert m.unvisited() == {(2, 3)}
    m.mark_visited((2, 3), "c", stamp=5.0)
    m.mark_visited((2, 3), "a", stamp=3.0)  # an earlier visit is kept
    assert m.visited[(2, 3)] == VisitInfo("a", 3.0)
    assert m.unvisited() == set()
    assert not m.merge_point((2, 3), PointInfo(1.0, "z", 9.0)) or m.unvisited() == set()


def test_out_of_grid_is_refused():
    m = SharedMap(R, C)
    with pytest.raises(ValueError):
        m.add_point((R, 0), 0.5, "a")
    with pytest.raises(ValueError):
        m.set_agent("a", (0, -1))


def test_stale_peer_releases_target_and_comes_back():
    m = SharedMap(R, C, owner="me")
    m.set_agent("me", (0, 0), (5, 5), stamp=100.0)
    m.set_agent("p", (1, 1), (3, 3), stamp=100.0, heard=100.0)
    m.set_agent("q", (2, 2), (4, 4), stamp=100.0, heard=104.0)
    assert m.claimed_targets() == {"me": (5, 5), "p": (3, 3), "q": (4, 4)}
    assert m.stale(now=106.0, timeout=5.0) == {"p"}  # never the owner
    assert m.claimed_targets(exclude="me") == {"q": (4, 4)}
    assert set(m.agent_cells()) == {"me", "q"}
    assert set(m.agent_cells(include_stale=True)) == {"me", "p", "q"}
    m.set_agent("p", (1, 2), (3, 3), stamp=107.0, heard=107.0)  # heard again
    assert "p" not in m.stale(now=107.5, timeout=5.0)
    m.mark_offline("q")
    assert "q" not in m.claimed_targets()


def test_outbox_holds_only_local_news():
    m = SharedMap(R, C)
    m.add_point((1, 1), 0.5, "a")
    m.merge_point((2, 2), PointInfo(0.5, "b", 1.0))  # remote: not re-sent
    m.mark_visited((1, 1), "a")
    found, visited = m.take_outbox()
    assert [c for c, _ in found] == [(1, 1)] and [c for c, _ in visited] == [(1, 1)]
    assert m.pending() == 0
    m.return_outbox(found, visited)
    assert m.pending() == 2


def test_world_arrays_feed_the_observation_builder():
    from world.observation import ObservationSpec

    m = SharedMap(8, 8, owner="b")
    m.set_agent("a", (0, 0), stamp=1.0)
    m.set_agent("b", (4, 4), stamp=1.0)
    m.add_point((4, 6), 0.9, "a", stamp=1.0)
    m.add_point((1, 1), 0.9, "a", stamp=1.0)
    m.mark_visited((1, 1), "a", stamp=2.0)
    agents, me, points, visited = m.world_arrays("b")
    assert agents.tolist() == [[0, 0], [4, 4]] and me == 1
    assert points.tolist() == [[1, 1], [4, 6]] and visited.tolist() == [True, False]
    spec = ObservationSpec(local_size=5)
    local, _ = spec.build(8, 8, agents[None], points[None], visited[None], me)
    # the unvisited point two columns east of the observer, in the local window's centre row
    assert local[0, 1, 2, 4] == 1.0 and local[0, 1].sum() == 1.0


def test_summary_is_the_downsampled_unvisited_map():
    m = SharedMap(10, 10)
    for cell in [(0, 0), (1, 1), (9, 9), (5, 4)]:
        m.add_point(cell, 0.9, "a")
    m.mark_visited((1, 1), "a")
    s = m.summary(4)
    assert s.shape == (3, 3)
    assert s[0, 0] == 1 and s[2, 2] == 1 and s[1, 1] == 1 and s.sum() == 3
    np.testing.assert_array_equal(m.unvisited_cells(), [[0, 0], [5, 4], [9, 9]])


def test_block_digest_detects_any_difference():
    a, b = SharedMap(8, 8), SharedMap(8, 8)
    for m in (a, b):
        m.add_point((1, 1), 0.5, "x", stamp=1.0)
    assert a.block_digest(4) == b.block_digest(4)
    b.add_point((1, 1), 0.6, "x", stamp=1.0)  # only the confidence differs
    assert a.block_digest(4)[0][:2] == b.block_digest(4)[0][:2]
    assert a.block_digest(4)[0][2] != b.block_digest(4)[0][2]


# ---- plausible visits: remote visits count once the visitor's track holds the cell ----
remote_ops = st.one_of(
    st.tuples(st.just("track"), ids, cells),
    st.tuples(st.just("offer"), cells, st.builds(VisitInfo, ids, stamps)),
    st.tuples(
        st.just("visit"), cells, st.builds(VisitInfo, ids, stamps)
    ),  # trusted (local/full-state)
)


def apply_remote(ops_list) -> SharedMap:
    m = SharedMap(R, C, owner="me")
    for kind, key, val in ops_list:
        if kind == "track":
            m.record_track(key, [val])
        elif kind == "offer":
            m.offer_visit(key, val)
        else:
            m.merge_visit(key, val)
    return m


@settings(max_examples=200, deadline=None)
@given(st.lists(remote_ops, max_size=30), st.randoms(use_true_random=False), st.integers(0, 3))
def test_plausibility_keeps_the_merge_order_and_duplicate_insensitive(messages, rnd, dup):
    """A visit that overtakes the report of its visitor is held, then counted: whatever the
    order, the same visits count and the same claims stay held."""
    ref = apply_remote(messages)
    shuffled = (
        messages + [messages[i % len(messages)] for i in range(dup * len(messages) // 2)]
        if messages
        else []
    )
    rnd.shuffle(shuffled)
    got = apply_remote(shuffled)
    assert got.content() == ref.content()
    assert got.held_visits() == ref.held_visits()
    for cell, v in ref.held_visits():  # held: not reported, and could still win the merge
        assert not ref.plausible(cell, v.by)
        assert cell not in ref.visited or v.key() < ref.visited[cell].key()


@settings(max_examples=100, deadline=None)
@given(st.lists(remote_ops, max_size=15), st.lists(remote_ops, max_size=15))
def test_full_state_join_with_tracks_commutes(a_ops, b_ops):
    ab, ba = apply_remote(a_ops), apply_remote(b_ops)
    ab.merge_map(apply_remote(b_ops))
    ba.merge_map(apply_remote(a_ops))
    assert ab.content() == ba.content() and ab.held_visits() == ba.held_visits()
