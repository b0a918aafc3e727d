"""Lock-step simulation, the simulator's half, without rclpy: when has the graph settled?

In lock-step the simulator publishes something (the /clock of an instant, then each sensor
message of that instant in a fixed order) and waits until the graph has settled before it
publishes the next thing. Each node taking part says what it has done with a
robmovil_msgs/LockstepAck (parsed into `Ack`) whenever it is idle: its clock, its next timer,
and, per subscription and per publisher, how many messages it has taken and sent.

The graph has settled for instant t when every awaited node
  - whose next timer (as its latest acknowledgement says) is due by t has acknowledged clock t
    (it processed the /clock and every timer due by t), and
  - has taken, on each of its subscriptions, every message that the simulator and the nodes
    that acknowledged have published on that topic (/clock excepted: the stamp says it).
Acknowledgements are snapshots taken at different moments, yet this cannot settle too soon:
a message a node has not yet taken was either already counted by its publisher (then the
counts do not balance) or published after the publisher's own last acknowledgement, which
needs an input that publisher took after it, and following that chain back ends at a message
that was counted and not yet taken. Nodes act only on messages and on timers, and timers
only fire when the simulator moves the clock to them, so there is no other start to such a
chain. A node with no timer due by t therefore owes no answer to the clock alone (it does
nothing at t unless a message reaches it, and a message is counted): its participant does
not acknowledge a clock that changed nothing else, and most instants then need no answer
from a node that only reacts to sensors. Its latest next timer is a bound it can rely on:
a timer is only made or reset in a callback or a service call, after which the node
acknowledges its new next timer.

Counting per topic (not per connection) lets any number of publishers and subscribers share
a topic. Messages of publishers that do not take part are taken but never waited for.
A subscription that first appears once the run has started is counted from what had been
published by then (its `baseline`): it cannot have received what came before it matched.

Start: before the first instant every expected node must have acknowledged, every publisher
of a topic must be matched with every subscription to it among them (and the reverse), and
the latched messages already published (the map of posts, /tf_static) must have been taken.

Who takes part: the expected nodes are named (fully qualified), or the coordinator is told how
many participants to wait for (`participants`): then every node that acknowledges before the
first instant is expected, whatever its name or namespace (each acknowledgement carries the
node's fully qualified name), and the run starts once at least that many have. Nodes heard
from only after the start are not waited for, as an unnamed node is not.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Optional

CLOCK = '/clock'
ACK_TOPIC = '/lockstep/ack'
# rosgraph_msgs/Clock: the instant the simulator moves to next, sent just before its /clock.
INSTANT_TOPIC = '/lockstep/instant'
# Topics a node publishes or takes that are not part of the data flow being waited for.
NOT_COUNTED = frozenset({ACK_TOPIC, INSTANT_TOPIC, '/parameter_events', '/rosout'})


def node_key(name: str) -> str:
    """Fully qualified node name: 'ekf_localizer' and '/ekf_localizer' are one node."""
    name = name.strip()
    return name if name.startswith('/') else '/' + name


@dataclass(frozen=True)
class Ack:
    """One acknowledgement: see robmovil_msgs/msg/LockstepAck for the fields."""

    node: str                       # fully qualified
    stamp_ns: int                   # the node's clock [ns]
    next_timer_ns: int              # [ns] of sim time; -1: none
    subscriptions: tuple            # ((topic, received), ...), one per subscription
    publishers: tuple               # ((topic, published), ...), one per publisher
    matched_publishers: tuple = ()  # per subscription; () when not reported
    matched_subscriptions: tuple = ()   # per publisher; () when not reported

    @property
    def keys(self) -> tuple:
        """(topic, k) per subscription, k counting the node's earlier ones on that topic: the
        same subscription keeps its key when another of the node's is destroyed."""
        seen: dict = {}
        keys = []
        for topic, _ in self.subscriptions:
            k = seen.get(topic, 0)
            seen[topic] = k + 1
            keys.append((topic, k))
        return tuple(keys)

    @classmethod
    def from_msg(cls, msg) -> 'Ack':
        """From a LockstepAck (rclpy or rosbags). Raises ValueError on inconsistent lengths."""
        subs, received = list(msg.subscription_topics), list(msg.received)
        pubs, published = list(msg.publisher_topics), list(msg.published)
        if len(subs) != len(received) or len(pubs) != len(published):
            raise ValueError(f'{len(subs)} subscription topics for {len(received)} counts, '
                             f'{len(pubs)} publisher topics for {len(published)} counts')
        matched_pubs, matched_subs = tuple(msg.matched_publishers), \
            tuple(msg.matched_subscriptions)
        if matched_pubs and len(matched_pubs) != len(subs):
            raise ValueError('matched_publishers must have one entry per subscription')
        if matched_subs and len(matched_subs) != len(pubs):
            raise ValueError('matched_subscriptions must have one entry per publisher')
        if not msg.node:
            raise ValueError('node name is empty')
        stamp = msg.header.stamp
        return cls(node_key(msg.node), int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec),
                   int(msg.next_timer_ns), tuple(zip(subs, (int(n) for n in received))),
                   tuple(zip(pubs, (int(n) for n in published))), matched_pubs, matched_subs)


OWN = ''   # the simulator's own counters, keyed like a node


def _owes_clock(ack: Ack, clock_ns: int) -> bool:
    """The node has a timer due by clock_ns and has not acknowledged that clock yet."""
    return ack.stamp_ns < clock_ns and 0 <= ack.next_timer_ns <= clock_ns


class Coordinator:
    """Which acknowledgements the simulator still waits for; see the module doc.

    `own(subscriptions, publishers, matched_publishers, matched_subscriptions)` gives the
    simulator's own counters (always current); `receive(ack)` each acknowledgement; `start()`
    when the first instant goes out. `expected`: the nodes waited for, by fully qualified
    name; `participants` > 0: also every node that answers before the start, at least that
    many in all (see the module doc)."""

    def __init__(self, expected: Iterable[str] = (), participants: int = 0):
        if participants < 0:
            raise ValueError(f'participants must be 0 or more, got {participants}')
        self.expected = frozenset(node_key(n) for n in expected)
        self.participants = participants
        if not self.expected and not participants:
            raise ValueError('a lock-step run needs expected nodes or a participant count')
        self.awaited = set(self.expected)          # expected and not dropped
        self.acks: dict[str, Ack] = {}
        self.started = False
        self._own = Ack(OWN, 0, -1, (), ())
        self._baseline: dict[tuple, int] = {}      # (node, subscription key) -> messages
        self._keys: dict[str, tuple] = {}          # node -> its subscription keys
        self._topics: dict[str, tuple] = {}        # node -> its subscriptions' topics
        self._dropped_at: dict[str, int] = {}      # node -> the instant it was dropped at
        self._totals: dict[str, int] = {}          # topic -> messages published on it
        self._baseline_new(self._own)

    # --- inputs -------------------------------------------------------------------------------
    def own(self, subscriptions, publishers, matched_publishers=(), matched_subscriptions=()):
        self._count(self._own, -1)
        self._own = Ack(OWN, 0, -1, tuple(subscriptions), tuple(publishers),
                        tuple(matched_publishers), tuple(matched_subscriptions))
        self._count(self._own, 1)
        self._baseline_new(self._own)

    def receive(self, ack: Ack) -> None:
        """Keep the node's latest acknowledgement (DDS keeps one writer's samples in order)."""
        old = self.acks.get(ack.node)
        if old is not None:
            self._count(old, -1)
        elif self.participants and not self.started and ack.node not in self.expected:
            self.expected |= {ack.node}            # a participant announcing itself
            self.awaited.add(ack.node)
        self.acks[ack.node] = ack
        self._count(ack, 1)
        self._baseline_new(ack)

    def _count(self, ack: Ack, sign: int) -> None:
        totals = self._totals
        for topic, count in ack.publishers:
            totals[topic] = totals.get(topic, 0) + sign * count

    def _baseline_new(self, ack: Ack) -> None:
        topics = tuple(topic for topic, _ in ack.subscriptions)
        if self._topics.get(ack.node) == topics:
            return      # the usual case: the same subscriptions as last time
        self._topics[ack.node] = topics
        known = self._keys.get(ack.node)
        keys = ack.keys
        if self.started:
            old = set(known or ())
            for key, (topic, received) in zip(keys, ack.subscriptions):
                if key not in old:
                    self._count_from_now(ack.node, key, topic, received)
        self._keys[ack.node] = keys

    # --- queries ------------------------------------------------------------------------------
    def published_totals(self) -> dict:
        """topic -> messages published on it by the simulator and every node that answered
        (kept up to date as acknowledgements arrive)."""
        return self._totals

    def _subscribers(self):
        yield self._own
        for name in self.awaited:
            ack = self.acks.get(name)
            if ack is not None:
                yield ack

    def settled(self, clock_ns: int) -> bool:
        """True when the graph owes nothing for instant clock_ns (see the module doc)."""
        for name in self.awaited:
            ack = self.acks.get(name)
            if ack is None or _owes_clock(ack, clock_ns):
                return False
        totals = self.published_totals()
        baseline = self._baseline
        for ack in self._subscribers():
            for (topic, received), key in zip(ack.subscriptions, self._keys[ack.node]):
                if topic == CLOCK:
                    continue
                owed = totals.get(topic, 0) - received
                if owed > 0 and owed > baseline.get((ack.node, key), 0):
                    return False
        return True

    def owed(self, clock_ns: int) -> list[str]:
        """What is missing for instant clock_ns, one phrase per node (empty: settled)."""
        totals = self.published_totals()
        lines = []
        for name in sorted(self.awaited):
            ack = self.acks.get(name)
            if ack is None:
                lines.append(f'{name} has not answered')
                continue
            if _owes_clock(ack, clock_ns):
                lines.append(f'{name} is at {ack.stamp_ns * 1e-9:.3f} s of sim time, its '
                             f'timer due at {ack.next_timer_ns * 1e-9:.3f} s')
                continue
        lines += self._untaken(self._subscribers(), totals)
        return lines

    def _untaken(self, acks, totals: dict) -> list[str]:
        """One line per node of `acks` that has not taken everything published to it."""
        lines = []
        for ack in acks:
            missing = self._missing(ack, totals)
            if missing:
                who = 'the simulator' if ack.node == OWN else ack.node
                lines.append(f'{who} has not taken ' + ', '.join(
                    f'{count} on {topic}' for topic, count in missing))
        return lines

    def _missing(self, ack: Ack, totals: dict) -> list:
        missing = []
        for (topic, received), key in zip(ack.subscriptions, self._keys[ack.node]):
            if topic == CLOCK:
                continue
            owed = totals.get(topic, 0) - received - self._baseline.get((ack.node, key), 0)
            if owed > 0:
                missing.append((topic, owed))
        return missing

    def start(self) -> None:
        """The first instant goes out: from now on nobody joins by answering."""
        self.started = True

    def start_blockers(self) -> list[str]:
        """Why the first instant cannot start yet (empty: it can): nodes not heard from,
        publishers and subscriptions not matched yet, latched messages not taken yet."""
        lines = [f'{name} has not answered' for name in sorted(self.expected - set(self.acks))]
        if len(self.acks) < self.participants:
            heard = ', '.join(sorted(self.acks)) or 'none'
            lines.append(f'{len(self.acks)} of {self.participants} participants have answered '
                         f'({heard})')
        if lines:
            return lines
        members = [self._own] + [self.acks[n] for n in sorted(self.awaited)]
        readers: dict = {}
        writers: dict = {}
        for ack in members:
            for topic, _ in ack.subscriptions:
                readers[topic] = readers.get(topic, 0) + 1
            for topic, _ in ack.publishers:
                writers[topic] = writers.get(topic, 0) + 1
        for ack in members:
            who = 'the simulator' if ack.node == OWN else ack.node
            for (topic, _), matched in zip(ack.subscriptions, ack.matched_publishers):
                if matched < writers.get(topic, 0):
                    lines.append(f'{who}: its subscription to {topic} sees {matched} of '
                                 f'{writers[topic]} publishers')
            for (topic, _), matched in zip(ack.publishers, ack.matched_subscriptions):
                if matched < readers.get(topic, 0):
                    lines.append(f'{who}: its publisher on {topic} sees {matched} of '
                                 f'{readers[topic]} subscriptions')
        if not lines:
            lines = self._untaken(members, self.published_totals())
        return lines

    def next_timer_ns(self) -> Optional[int]:
        """Earliest next timer call among the awaited nodes [ns], None if none has one."""
        times = [self.acks[n].next_timer_ns for n in self.awaited
                 if n in self.acks and self.acks[n].next_timer_ns >= 0]
        return min(times) if times else None

    # --- after a timeout ----------------------------------------------------------------------
    def lagging(self, clock_ns: int) -> list[str]:
        """Awaited nodes that owe an acknowledgement of clock_ns (a timer due by then)."""
        return sorted(n for n in self.awaited
                      if n not in self.acks or _owes_clock(self.acks[n], clock_ns))

    def behind(self, clock_ns: int) -> list[str]:
        """Awaited nodes that owe an acknowledgement of clock_ns or messages."""
        totals = self.published_totals()
        return sorted(n for n in self.awaited
                      if n not in self.acks or _owes_clock(self.acks[n], clock_ns)
                      or self._missing(self.acks[n], totals))

    def drop(self, names: Iterable[str], clock_ns: int) -> None:
        """Stop waiting for these nodes (they did not answer in time at instant clock_ns)."""
        for name in names:
            self.awaited.discard(node_key(name))
            self._dropped_at[node_key(name)] = clock_ns

    def forgive(self) -> None:
        """Take what is owed now as lost (messages dropped by the middleware): from here on
        each subscription is counted from what has been published so far."""
        totals = self.published_totals()
        for ack in self._subscribers():
            for (topic, received), key in zip(ack.subscriptions, self._keys[ack.node]):
                owed = totals.get(topic, 0) - received
                if owed > 0:
                    self._baseline[(ack.node, key)] = owed

    def readmit(self) -> list[str]:
        """Dropped nodes that answer again (an acknowledgement of a later instant than the one
        they were dropped at) are waited for again; a node at full speed would otherwise never
        catch up with a simulator that no longer waits for it. A node back is counted from
        what has been published by then, as a subscription that first appears once the run has
        started: what it did not take while nobody waited for it (its queue overflowed, say)
        is lost, and owing it would stall every instant until the next timeout, for ever."""
        back = []
        for name in sorted(self.expected - self.awaited):
            ack = self.acks.get(name)
            if ack is not None and ack.stamp_ns > self._dropped_at.get(name, -1):
                self.awaited.add(name)
                back.append(name)
                for (topic, received), key in zip(ack.subscriptions, self._keys[name]):
                    self._count_from_now(name, key, topic, received)
        return back

    def _count_from_now(self, node: str, key: tuple, topic: str, received: int) -> None:
        """The subscription is owed only what is published from now on (module doc)."""
        self._baseline[(node, key)] = max(0, self._totals.get(topic, 0) - received)
