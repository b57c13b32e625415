"""Replicator: the peer-bus protocol of one drone, without any I/O ("sans-IO").

It decides what to send (``tick``, ``resync``, ``poll``) and what to do with what arrives
(``receive``); transport.py moves the bytes over MQTT, and the benchmark and the tests
drive many replicators in-process through the very same code.

Precise near, coarse far, deltas instead of maps (scheme "delta"):

* each tick where the drone's cell or target changed (else the heartbeat, every
  ``stale_timeout_s / 2.5``): its own cell and target (STATE, ~46 bytes); the entries it adds
  (finds, visits) go out as EVENTS at the next poll (every 50 ms in PeerBus), not only
  at the next tick;
* every ``digest_period_s`` if the drone's points changed since its last digest, and
  every ``digest_idle_s`` regardless: a DIGEST, one (found, visited, hash) triple per
  non-empty k x k block. It is the downsampled global map (``SharedMap.summary``), retained by the
  broker so a late joiner sees the coarse picture at once, and the anti-entropy check:
  a peer whose blocks differ answers with a REPAIR of just those blocks (full
  resolution), and with its own digest if the other one seems to hold entries it lacks;
* after a (re)connect: BIRTH, STATE and a DIGEST that asks everybody for theirs.

Plausible visits (docs/safety.md): a peer counts a visit only once the visitor reported
standing on its cell (SharedMap.offer_visit). Every drone therefore keeps a retained
TRACK frame on the broker, the cells it stood on when it marked its visits, republished
(before the EVENTS that carry the visit) whenever that set grows, after a reconnect, and
when a peer asks for digests (a late joiner); a visit frame that overtakes it is held
until it arrives.

Keeping the background traffic flat as the swarm grows and the broker slows down (a
storm of digests and repairs loads the broker, which delays the deltas, which makes maps
differ longer, which triggers more digests and repairs):

* a digest identical to the drone's own map, heard from anyone, counts as its own (it
  says everything the drone's would), so a converged swarm sends about one digest per
  round instead of one per drone; a request digest identical to ours is not answered;
* a periodic digest is compared only a moment after it arrived (``slot``), so that
  deltas still in flight have landed; blocks with entries younger than ``grace`` before
  its stamp are left to the next round (the sender cannot have had them yet);
* answers (repairs, digests) go out in turns: the peers heard lately are put in an order
  fixed per block (per requester for digests), and each waits for its turn (``slot``)
  plus a random delay below ``repair_jitter_s``; whoever hears a repair (or digest) that
  says what it would have said stays quiet, so one drone usually answers, not all;
* ``lag`` is how long the broker takes to hand a frame back to its own sender (every drone
  hears its own frames), a decaying maximum; ``grace = max(repair_grace_s, 2 lag)`` and
  ``slot = repair_jitter_s + 2 lag`` grow with it, so a slow broker gets fewer repairs,
  not more.

Scheme "naive" (the baseline of the benchmark): a SNAPSHOT of the whole map every tick.

Topics, QoS and retain per kind (``ROUTES``):

=========  ==============================  ===  ======  ===================================
kind       topic under swarm/<mission>/    QoS  retain  why
=========  ==============================  ===  ======  ===================================
STATE      drones/<id>/state               0    yes     superseded each tick; the retained
                                                        copy places peers for late joiners
EVENTS     drones/<id>/events              1    no      every delta must arrive; duplicates
                                                        are harmless (idempotent merge)
DIGEST     drones/<id>/digest              0    yes     periodic; retained = coarse map for
                                                        late joiners
REPAIR     drones/<id>/repair              1    no      answers must arrive
SNAPSHOT   drones/<id>/snapshot            0    no      naive scheme only
BIRTH      drones/<id>/presence            1    yes     presence: retained birth...
WILL       drones/<id>/presence            1    yes     ...replaced by the last will
STATUS     drones/<id>/status              0    yes     for the operator; latest is enough
TRACK      drones/<id>/track               1    yes     evidence for the drone's visits;
                                                        retained for late joiners
COMMAND    ops/command                     1    no      must arrive; never replayed on boot
=========  ==============================  ===  ======  ===================================
"""

from __future__ import annotations

import hashlib
import logging
import math
import random
from collections.abc import Callable
from dataclasses import dataclass, field

from companion.bus.clock import to_s
from companion.bus.codec import (
    MAX_TRACK,
    Body,
    Digest,
    Empty,
    Kind,
    Records,
    Snapshot,
    State,
    Status,
    Track,
    cells_of,
)
from companion.bus.config import BusConfig
from companion.bus.security import OPERATOR, Rejected, Sealer, Verifier
from companion.bus.shared_map import AgentState, SharedMap, block_of
from geo.limits import digest_blocks, grid_problem

log = logging.getLogger("companion.bus")

ROUTES: dict[Kind, tuple[str, int, bool]] = {
    Kind.STATE: ("state", 0, True),
    Kind.EVENTS: ("events", 1, False),
    Kind.DIGEST: ("digest", 0, True),
    Kind.REPAIR: ("repair", 1, False),
    Kind.SNAPSHOT: ("snapshot", 0, False),
    Kind.BIRTH: ("presence", 1, True),
    Kind.WILL: ("presence", 1, True),
    Kind.STATUS: ("status", 0, True),
    Kind.TRACK: ("track", 1, True),
}
LEAF_KINDS: dict[str, tuple[Kind, ...]] = {}
for _k, (_leaf, _, _) in ROUTES.items():
    LEAF_KINDS.setdefault(_leaf, ())
    LEAF_KINDS[_leaf] += (_k,)
PEER_LEAVES = ("state", "events", "digest", "repair", "presence", "track")
MAX_RECORDS = 1500  # per frame: ~30 kB, well under max_payload
LAG_HALF_LIFE_S = 10.0  # the lag estimate halves every 10 s without a slower echo
LAG_CAP_S = 30.0
COMMAND_REFUSALS = ("stale_command", "replayed", "clock_skew")  # of authentic operator commands


@dataclass
class Outgoing:
    """One MQTT publish the transport should make."""

    topic: str
    payload: bytes
    qos: int
    retain: bool
    kind: Kind
    records: Records | None = None  # outbox entries to put back if the publish fails


@dataclass
class Inbound:
    """A frame that passed every check."""

    kind: Kind
    sender: str
    body: Body
    stamp: float
    changed: bool = False


@dataclass
class _Pending:
    repair: dict[int, float] = field(default_factory=dict)  # block -> due time
    digest_due: float | None = None
    compare: dict[str, tuple[float, Digest, float]] = field(
        default_factory=dict
    )  # sender -> (due, digest, stamp)


def drone_topic(prefix: str, drone: str, leaf: str) -> str:
    """swarm/<mission>/drones/<id>/<leaf>."""
    return f"{prefix}/drones/{drone}/{leaf}"


def command_topic(prefix: str) -> str:
    """swarm/<mission>/ops/command."""
    return f"{prefix}/ops/command"


def parse_topic(prefix: str, topic: str) -> tuple[str | None, str] | None:
    """(drone id or None for ops, leaf) of a topic under `prefix`, or None."""
    if not topic.startswith(prefix + "/"):
        return None
    parts = topic[len(prefix) + 1 :].split("/")
    if len(parts) == 3 and parts[0] == "drones":
        return parts[1], parts[2]
    if parts == ["ops", "command"]:
        return OPERATOR, "command"
    return None


class Replicator:
    """The protocol state machine of drone `me` over its SharedMap."""

    def __init__(
        self,
        cfg: BusConfig,
        me: str,
        smap: SharedMap,
        rng: random.Random | None = None,
        store: object | None = None,
    ) -> None:
        if me == OPERATOR:
            raise ValueError("'operator' is reserved for the operator")
        self.cfg, self.me = cfg, me
        self.prefix = cfg.prefix
        self.k = cfg.summary_k
        self._smap: SharedMap | None = None
        self._want_request = False
        self._track_sent = 0  # own_visits_version last published (-1: publish again)
        self.smap = smap
        keys = cfg.keys()
        self.sealer = Sealer(me, keys, self.prefix, smap.clock)
        self.verifier = Verifier(
            keys,
            self.prefix,
            smap.clock,
            cfg.max_payload,
            window_s=cfg.replay_window_s,
            max_command_age_s=cfg.max_command_age_s,
            store=store,
        )
        self.counters = self.verifier.counters
        self._rng = rng or random.Random(me)
        self._pending = _Pending()
        self._last_digest = -math.inf
        self._last_state = -math.inf
        self._digest_version = -1
        self._now = 0.0
        self.lag = 0.0  # broker lag seen on own frames, s (decaying maximum)
        self.offline = False  # said goodbye: no state heartbeat until the next tick
        self._peers: dict[
            str, float
        ] = {}  # drone -> when last heard (any frame), until its goodbye
        self._lag_at = -math.inf
        self._refusal_logged = -math.inf
        self.peer_summaries: dict[str, Digest] = {}
        self.on_merge: Callable[[Inbound], None] | None = None

    @property
    def smap(self) -> SharedMap:
        """The map this replicator shares."""
        return self._smap

    @smap.setter
    def smap(self, new: SharedMap) -> None:
        """Switch to another map (e.g. the mission's grid arrived).

        The new map takes over the replicator's clock (so stamps keep increasing and the
        replay windows stay valid), pending repairs are dropped, and the next poll asks
        every peer for its digest, to recover whatever the old map could not hold.
        """
        problem = grid_problem(new.rows, new.cols, self.k)  # the rule mission files are checked by
        if problem is not None:
            raise ValueError(problem)
        n_blocks = digest_blocks(new.rows, new.cols, self.k)
        old = self._smap
        if new.owner is None:
            new.owner = self.me
        if old is not None and new is not old:
            clock = old.clock
            clock.last_us = max(clock.last_us, new.clock.last_us)
            new.clock = clock
            self._pending = _Pending()
            self._digest_version = -1
            self._want_request = True
            self._track_sent = (
                -1
            )  # replace the old mission's retained track (maybe by an empty one)
        self._smap, self.n_blocks = new, n_blocks

    # ---- outgoing -----------------------------------------------------------------------
    def _out(
        self, kind: Kind, body: Body, records: Records | None = None, stamp_us: int | None = None
    ) -> Outgoing:
        leaf, qos, retain = ROUTES[kind]
        return Outgoing(
            drone_topic(self.prefix, self.me, leaf),
            self.sealer.seal(kind, body, stamp_us),
            qos,
            retain,
            kind,
            records,
        )

    def subscriptions(self) -> list[tuple[str, int]]:
        """(topic filter, QoS) to subscribe to."""
        leaves = PEER_LEAVES + (("snapshot",) if self.cfg.scheme == "naive" else ())
        return [(drone_topic(self.prefix, "+", leaf), ROUTES_QOS[leaf]) for leaf in leaves] + [
            (command_topic(self.prefix), 1)
        ]

    def state(self) -> Outgoing:
        """Own STATE, stamped now (the stamp also becomes the map entry's LWW stamp)."""
        own = self.smap.agents.get(self.me)
        if own is None:
            raise RuntimeError("no own state yet: call set_agent for this drone first")
        stamp = self.smap.clock.now_us()
        self.smap.merge_agent(self.me, AgentState(own.cell, own.target, to_s(stamp)))
        self._last_state = self._now
        return self._out(Kind.STATE, State(own.cell, own.target), stamp_us=stamp)

    def events(self) -> list[Outgoing]:
        """Deltas: the outbox, in chunks (after the own TRACK when it grew). Empty when
        there is nothing new."""
        out = self._track_due()
        found, visited = self.smap.take_outbox()
        return out + self._records(Kind.EVENTS, Records(found, visited))

    def track(self) -> Outgoing:
        """Own TRACK: the cells this drone stood on when it marked its visits (retained)."""
        self._track_sent = self.smap.own_visits_version
        cells = list(self.smap.own_visits)[-MAX_TRACK:]
        return self._out(Kind.TRACK, Track(tuple(cells)))

    def _track_due(self) -> list[Outgoing]:
        """[TRACK] when the own visit cells changed since it was last published."""
        return [self.track()] if self._track_sent != self.smap.own_visits_version else []

    def _records(self, kind: Kind, rec: Records) -> list[Outgoing]:
        out = []
        items = [("f", x) for x in rec.found] + [("v", x) for x in rec.visited]
        for i in range(0, len(items), MAX_RECORDS):
            chunk = items[i : i + MAX_RECORDS]
            r = Records([x for t, x in chunk if t == "f"], [x for t, x in chunk if t == "v"])
            out.append(self._out(kind, r, r if kind == Kind.EVENTS else None))
        return out

    def digest(self, request: bool = False, now: float | None = None) -> Outgoing:
        """Own DIGEST (request=True: peers, please send yours)."""
        if now is not None:
            self._last_digest = now
        self._digest_version = self.smap.points_version
        self._pending.digest_due = None
        return self._out(Kind.DIGEST, Digest(self.k, self.smap.block_digest(self.k), request))

    def snapshot(self) -> Outgoing:
        """The whole map in one frame (naive scheme)."""
        own = self.smap.agents.get(self.me)
        if own is not None:
            self.smap.merge_agent(self.me, AgentState(own.cell, own.target, self.smap.clock.now()))
        self.smap.take_outbox()
        return self._out(
            Kind.SNAPSHOT,
            Snapshot(
                sorted(self.smap.agents.items()),
                Records(sorted(self.smap.found.items()), sorted(self.smap.visited.items())),
            ),
        )

    def birth(self) -> Outgoing:
        """Retained 'online' presence."""
        return self._out(Kind.BIRTH, Empty())

    def will(self) -> Outgoing:
        """The last will ('offline'), as registered with the broker."""
        return self._out(Kind.WILL, Empty())

    def unsent(self) -> list[Outgoing]:
        """Frames for the local entries not sent yet (send them before a goodbye: after it
        the service stops ticking, and a drone's last visit must not stay behind)."""
        if self.cfg.scheme == "naive":
            return self._track_due() + ([self.snapshot()] if self.smap.pending() else [])
        return self.events()

    def goodbye(self) -> Outgoing:
        """'Offline' now: peers release our targets, and the state heartbeat stops (it
        would bring us back to life at the peers, claiming our last target) until the next
        `tick` says we are back."""
        self.offline = True
        return self.will()

    def status(self, status: Status) -> Outgoing:
        """A status report for the operator."""
        return self._out(Kind.STATUS, status)

    def tick(self, now: float, state: bool = True) -> list[Outgoing]:
        """What to send this planner tick (``state=False``: the own cell and target did
        not change, so no STATE unless the drone is back from a goodbye; the heartbeat
        in `poll` still goes out when due. The naive scheme sends its snapshot anyway)."""
        back = [self.birth()] if self.offline else []
        self.offline = False
        if self.cfg.scheme == "naive":
            return back + self._track_due() + [self.snapshot()]
        self._now = now
        out = back
        if self.me in self.smap.agents and (state or back):
            out.append(self.state())
        return out + self.events() + self.poll(now)

    def resync(self, now: float) -> list[Outgoing]:
        """After a (re)connect: presence, own state, unsent deltas, and a digest request."""
        self._now = now
        if self.offline:  # keep the retained presence 'offline'
            out = [self.will()]
        else:
            out = [self.birth()]
        if self.smap.own_visits:  # the broker may have lost the retained track (a restart)
            self._track_sent = -1
            if self.cfg.scheme == "naive":
                out += self._track_due()
        if self.me in self.smap.agents and not self.offline:
            out.append(self.state() if self.cfg.scheme == "delta" else self.snapshot())
        out += self.events()
        out.append(self.digest(request=True, now=now))
        return out

    def poll(self, now: float) -> list[Outgoing]:
        """Due background traffic: new local entries (EVENTS; the transport polls every
        50 ms, so a visit need not wait for the next tick), repairs and digest answers
        whose turn has come, the periodic digest, and a state heartbeat when the planner
        is idle."""
        self._now = now
        out: list[Outgoing] = []
        for sender, (due, theirs, stamp) in list(self._pending.compare.items()):
            if due <= now:
                del self._pending.compare[sender]
                self._compare(theirs, sender, now, stamp)
        if self._want_request:
            self._want_request = False
            out.append(self.digest(request=True, now=now))
        if self.cfg.scheme == "naive":
            return out + self._track_due()
        out += self.events()  # new local entries go out at once, not at the next tick
        if (
            self.me in self.smap.agents
            and not self.offline
            and now - self._last_state >= self.cfg.stale_timeout_s / 2.5
        ):
            out.append(self.state())
        since = now - self._last_digest
        if (
            self._pending.digest_due is None
            and since >= self.cfg.digest_period_s
            and (
                self.smap.points_version != self._digest_version or since >= self.cfg.digest_idle_s
            )
        ):
            # in turns too: the timers of a converged swarm run in step (each restarts when
            # it hears the round's digest), and the first digest of the round quiets the rest
            self._pending.digest_due = now + self._turn(b"periodic", self.me, now)
        due = {b for b, t in self._pending.repair.items() if t <= now}
        if due:
            for b in due:
                del self._pending.repair[b]
            found, visited = self.smap.block_entries(self.k, due)
            out += self._records(Kind.REPAIR, Records(found, visited))
        if self._pending.digest_due is not None and self._pending.digest_due <= now:
            out.append(self.digest(now=now))
        return out

    def failed(self, out: Outgoing) -> None:
        """A publish did not go through: keep its deltas for the next try."""
        if out.records is not None:
            self.smap.return_outbox(out.records.found, out.records.visited)
        if out.kind == Kind.TRACK:
            self._track_sent = -1

    # ---- incoming -----------------------------------------------------------------------
    def receive(
        self, topic: str, payload: bytes, retained: bool = False, now: float = 0.0
    ) -> Inbound | None:
        """Verify, range-check and merge one MQTT message. None when dropped or our own."""
        where = parse_topic(self.prefix, topic)
        if where is None or where[1] not in LEAF_KINDS and where[1] != "command":
            self.counters.received += 1
            self.counters.reject("wrong_topic")
            return None
        sender, leaf = where
        if sender == self.me:
            self.counters.own += 1
            if not retained:
                self._echo(payload, now)
            elif leaf == "track":
                self._own_track(payload)
            return None
        kinds = (Kind.COMMAND,) if leaf == "command" else LEAF_KINDS[leaf]
        if sender == OPERATOR and leaf != "command":
            kinds = ()
        try:
            head, body = self.verifier.open(payload, sender, kinds, retained)
        except Rejected as exc:
            if (
                leaf == "command"
                and exc.reason in COMMAND_REFUSALS
                and now - self._refusal_logged >= 5.0
            ):
                self._refusal_logged = now  # authentic but refused: say so (at most every 5 s)
                log.warning(
                    "operator command refused",
                    extra={
                        "drone": self.me,
                        "reason": exc.reason,
                        "counters": self.counters.as_dict(),
                    },
                )
            return None
        if not all(self.smap.in_grid(c) for c in cells_of(body)) or (
            isinstance(body, Digest)
            and (body.k != self.k or any(b >= self.n_blocks for b in body.blocks))
        ):
            self.counters.reject("out_of_range")
            return None
        self.verifier.accept()
        if sender != OPERATOR:
            self._peers[sender] = now
        inbound = Inbound(head.kind, head.sender, body, to_s(head.stamp_us))
        inbound.changed = self._apply(inbound, now)
        if inbound.changed and self.on_merge is not None:
            self.on_merge(inbound)
        return inbound

    def _own_track(self, payload: bytes) -> None:
        """Our own retained TRACK, from before a restart: its cells are ours again (so the
        next TRACK we publish still holds them, and visits relayed back to us count)."""
        try:
            _, body = self.verifier.open(payload, self.me, (Kind.TRACK,), True)
        except Rejected:
            return
        if not isinstance(body, Track) or not all(self.smap.in_grid(c) for c in body.cells):
            return
        sm = self.smap
        new = [c for c in body.cells if c not in sm.own_visits]
        for c in new:
            sm.own_visits[c] = None
        if new:
            sm.own_visits_version += 1
        sm.record_track(self.me, list(body.cells))

    def _visits(self, visited: list) -> bool:
        changed = False
        for c, v in visited:
            verdict = self.smap.offer_visit(c, v)
            if verdict == "held":
                self.counters.reject("implausible_visit")
            changed |= verdict == "merged"
        return changed

    def _apply(self, m: Inbound, now: float) -> bool:
        sm = self.smap
        match m.body:
            case State(cell, target):
                changed = sm.record_track(
                    m.sender, [cell]
                )  # its own report: evidence for its visits
                return (
                    sm.merge_agent(m.sender, AgentState(cell, target, m.stamp), heard=now)
                    or changed
                )
            case Track(cells):
                return sm.record_track(m.sender, list(cells))
            case Records(found, visited):
                changed = False
                for c, p in found:
                    changed |= sm.merge_point(c, p)
                changed |= self._visits(visited)
                if m.kind == Kind.REPAIR:
                    self._suppress(m.body)
                return changed
            case Snapshot(agents, records):
                changed = False
                for d, s in agents:
                    if d == m.sender:
                        changed |= sm.record_track(d, [s.cell])
                    if d != self.me:
                        changed |= sm.merge_agent(d, s, heard=now if d == m.sender else None)
                return self._apply(Inbound(Kind.EVENTS, m.sender, records, m.stamp), now) or changed
            case Digest():
                self.peer_summaries[m.sender] = m.body
                if m.body.request and sm.own_visits:
                    self._track_sent = -1  # a late joiner (or a broker without retained frames)
                if m.body.blocks == sm.block_digest(self.k):
                    # they hold exactly what we hold: nothing to repair either way, and
                    # their digest said everything ours would have
                    self._pending.compare.pop(m.sender, None)
                    self._quiet_digest(now)
                elif m.body.request:
                    self._compare(m.body, m.sender, now, m.stamp)
                else:  # compare once the deltas in flight alongside it have landed
                    self._pending.compare[m.sender] = (now + self.slot, m.body, m.stamp)
                return False
            case Empty():
                if m.kind == Kind.WILL:
                    sm.mark_offline(m.sender)
                    self._peers.pop(m.sender, None)
                return False
        return False

    def _compare(self, theirs: Digest, sender: str, now: float, stamp: float) -> None:
        """Schedule repairs of the blocks where we hold more, and our digest if they seem
        to hold entries we lack."""
        mine = self.smap.block_digest(self.k)
        if theirs.blocks == mine:
            return
        want = False
        # Entries we made shortly before their digest may not have reached them yet:
        # leave such blocks to the next round instead of repairing what is on its way.
        recent = set() if theirs.request else self._recent_blocks(stamp - self.grace)
        for b in mine.keys() | theirs.blocks.keys():
            m, t = mine.get(b), theirs.blocks.get(b)
            if m == t:
                continue
            if m is None:
                want = True
                continue
            if t is not None and t[0] >= m[0] and t[1] >= m[1] and t[0] + t[1] > m[0] + m[1]:
                want = True  # they look like a superset: let them repair us
                continue
            want = want or t is not None
            if b in recent:
                continue
            self._pending.repair.setdefault(b, now + self._turn(b"r%d" % b, sender, now))
        if want and self._pending.digest_due is None:
            self._pending.digest_due = now + self._turn(b"d" + sender.encode(), sender, now)

    # ---- timing -------------------------------------------------------------------------
    @property
    def grace(self) -> float:
        """Entries younger than this before a digest's stamp may not have reached its sender."""
        return max(self.cfg.repair_grace_s, 2 * self.lag)

    @property
    def slot(self) -> float:
        """One turn of the answer order; also how long a periodic digest waits to be compared."""
        return self.cfg.repair_jitter_s + 2 * self.lag

    def _turn(self, key: bytes, exclude: str, now: float) -> float:
        """Delay of our answer: our place in an order of the peers fixed by `key` (the
        same at every drone), times `slot`, plus a random part below the jitter. Peers are
        the drones heard from in the last ``digest_idle_s`` that have not said goodbye."""

        def rank_key(d: str) -> bytes:
            return hashlib.blake2b(key + b"/" + d.encode(), digest_size=8).digest()

        mine = rank_key(self.me)
        rank = sum(
            1
            for d, heard in self._peers.items()
            if d != exclude and now - heard <= self.cfg.digest_idle_s and rank_key(d) < mine
        )
        return rank * self.slot + self._rng.uniform(0, self.cfg.repair_jitter_s)

    def _echo(self, payload: bytes, now: float) -> None:
        """One of our own frames came back from the broker: update `lag`."""
        stamp = self.sealer.own_stamp(payload)
        if stamp is None:
            return
        sample = min(LAG_CAP_S, max(0.0, now - to_s(stamp)))
        decayed = self.lag * 0.5 ** (max(0.0, now - self._lag_at) / LAG_HALF_LIFE_S)
        self.lag, self._lag_at = max(sample, decayed), now

    def _quiet_digest(self, now: float) -> None:
        """Somebody else just published the digest we would publish: count it as ours."""
        self._digest_version = self.smap.points_version
        self._last_digest = now
        self._pending.digest_due = None

    def _recent_blocks(self, since: float) -> set[int]:
        """Blocks holding an entry stamped after `since`."""
        k, cols = self.k, self.smap.cols
        return {block_of(c, k, cols) for c, p in self.smap.found.items() if p.stamp > since} | {
            block_of(c, k, cols) for c, v in self.smap.visited.items() if v.stamp > since
        }

    def _suppress(self, rec: Records) -> None:
        """Drop pending repairs that another peer's repair has already covered."""
        if not self._pending.repair:
            return
        carried = set(rec.found) | set(rec.visited)
        for b in list(self._pending.repair):
            found, visited = self.smap.block_entries(self.k, {b})
            if all(x in carried for x in found) and all(x in carried for x in visited):
                del self._pending.repair[b]

    def summary(self) -> dict[str, Digest]:
        """Latest digest heard from each peer (their coarse k x k view)."""
        return dict(self.peer_summaries)


ROUTES_QOS = {leaf: max(q for k, (lf, q, _) in ROUTES.items() if lf == leaf) for leaf in LEAF_KINDS}
