"""Decisions of the controllers of one process, batched: one forward per event-loop turn.

Every controller decides inside its own telemetry callback (``bridge.agent``). With many drones
in one process those callbacks come in bursts: a simulator (or a swarm on one clock) sends every
drone's sample of an instant together, and the event loop hands over all datagrams that are
waiting in one turn. Deciding drone after drone, the last of N waits for N - 1 forwards before
its own, and N forwards of a batch of one cost N times the framework's overhead.

A :class:`DecisionBatch` collects the policy decisions asked for during one turn of the loop
(each with the inputs of its own drone only: its telemetry and what its link delivered) and
makes them in one batched forward (``consdecaf.policy.step_many``) at the end of the turn
(``loop.call_soon`` runs ahead of the next turn's I/O callbacks), or at once when the batch has
been open ``max_wait_s`` (a long turn must not hold the first decisions for the last). Each controller then sends its setpoint and publishes as it would
have. Row b of the batch is built from drone b's inputs alone, so a decision is the one its
drone would have made by itself; what changes is only that a drone deciding in the same turn as
a neighbour uses that neighbour's packet of the previous period, as in training
(``FormationEnv``), instead of the one it may have sent a moment earlier.

Policies are batched with their twins (``Policy.twin``: one network); a controller whose policy
has no twin in the turn decides alone, the same way.
"""

from __future__ import annotations

import asyncio
import time

from consdecaf.policy import step_many


class DecisionBatch:
    """The policy decisions of one process's controllers, one batched forward per loop turn."""

    def __init__(self, max_wait_s: float = 0.002):
        #: a batch open this long (wall s) is made at once, not at the end of the turn: a busy turn
        #: (many drones' datagrams to read) must not hold the first decisions for the last
        self.max_wait_s = float(max_wait_s)
        self._pending: dict = {}   # agent -> inputs, in the order they were asked for
        self._opened = 0.0         # perf_counter() of the first pending decision's submit
        self._scheduled = False
        self.batches = 0           #: forwards made
        self.decisions = 0         #: decisions made in them
        self.largest = 0           #: most decisions in one forward

    def submit(self, agent, inputs: dict) -> None:
        """Decide for ``agent`` with ``inputs`` (``Agent._policy_inputs``) at the end of this turn
        of the loop, or now if the batch has been open ``max_wait_s``;
        ``agent._finish(inputs, acceleration, message)`` gets the result."""
        now = time.perf_counter()
        if not self._pending:
            self._opened = now
        self._pending[agent] = inputs   # (a second sample of one drone before the forward: the newest)
        if not self._scheduled:
            self._scheduled = True
            asyncio.get_running_loop().call_soon(self._end_of_turn)
        if now - self._opened >= self.max_wait_s:
            self.flush()

    def _end_of_turn(self) -> None:
        self._scheduled = False
        self.flush()

    def flush(self) -> None:
        """Make every pending decision now: one ``step_many`` per network."""
        pending, self._pending = self._pending, {}
        groups: dict[tuple, list] = {}
        for agent, inputs in pending.items():
            key = (id(agent.policy.model), id(agent.policy.guard), tuple(inputs["destination"]))
            groups.setdefault(key, []).append((agent, inputs))
        for group in groups.values():
            try:
                results = step_many([a.policy for a, _ in group], *[[x[key] for _, x in group] for key in
                                    ("own_position", "own_velocity", "neighbour_positions", "neighbour_velocities",
                                     "neighbour_messages")],
                                    group[0][1]["destination"], [x["agent_index"] for _, x in group])
            except Exception as exc:  # a failed forward fails the decisions in it, not the loop
                for agent, inputs in group:
                    agent._error(inputs["tel"], exc)
                continue
            self.batches += 1
            self.decisions += len(group)
            self.largest = max(self.largest, len(group))
            for (agent, inputs), (accel, message) in zip(group, results):
                try:
                    agent._finish(inputs, accel, message)
                except Exception as exc:  # one drone's failure must not stop the others' setpoints
                    agent._error(inputs["tel"], exc)
