"""The release gate: how far along its plan each robot may drive now.

Plans are made with no following (``gap=1``), which is only safe if robots keep to their
steps.  Real robots are late, so a plan is not handed over whole: it is released step by step,
and a robot may drive on to a node or lane once every robot planned there earlier has driven
past it (Hönig et al.'s action dependencies, RA-L 2019; docs/planning.md).  A late robot then
holds up exactly the robots that would meet it, and nobody collides.  The gate is also what
keeps every robot out of a node that a robot claimed (said it stands on) until the robots
planned through it are routed off.  Its question is :meth:`ReleaseGate.may_enter`; its phase of
a tick is :meth:`ReleaseGate.extend_releases`, the last one.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator

from chronofleet.shared.fleet.records import RobotRecord
from chronofleet.shared.fleet.state import FleetState
from chronofleet.shared.protocol import Message, Release


class ReleaseGate:
    """Releases plans as far as the robots ahead allow."""

    def __init__(self, state: FleetState):
        self.state = state
        # robot -> the robots whose release last stopped at a step it had not driven past yet:
        # what its progress may unlock (:meth:`release_waiting_on`).  Derived, not saved: the
        # tick's full pass (:meth:`extend_releases`) finds everything anyway.
        self._waiting_on: dict[str, set[str]] = {}
        self.waited_on_changes = 0  # counts changes of the set of robots others wait for

    def waited_on(self) -> list[str]:
        """The robots whose progress may release another robot's plan (the daemon hears their
        reports first: its fast lane)."""
        return list(self._waiting_on)

    def may_enter(self, record: RobotRecord, index: int) -> bool:
        """True if ``record`` may drive on to ``plan[index]`` now.

        It may once every other robot planned to hold the node (or lane) it enters at an earlier
        step has driven past that step (Hönig et al.'s action dependencies, RA-L 2019).
        """
        return next(self._waits_for(record, index), None) is None

    def waits_for(self, record: RobotRecord, index: int) -> set[str]:
        """The robots ``record`` waits for before it may drive on to ``plan[index]`` (none: it may)."""
        return set(self._waits_for(record, index))

    def _waits_for(self, record: RobotRecord, index: int) -> Iterator[str]:
        """Yield each robot that keeps ``record`` from ``plan[index]``: one planned to hold the node
        or lane at an earlier step that has not driven past it yet, or one that claimed the node.
        (A generator: :meth:`may_enter` stops at the first.)"""
        positions = self.state.positions(record)
        prev, here = positions[index - 1], positions[index]
        if here == prev:
            return  # waiting or turning in place needs nothing new
        V = self.state.compiled.node_count
        step = record.plan_start + index
        bound = here if here < V else int(self.state.compiled.edge_target[here - V])
        claim = self.state.claims.get(bound)
        if claim is not None and claim[0] != record.id:
            yield claim[0]  # a robot said it stands there, after this plan was made: never drive into it
        needs: list[tuple[dict[int, str] | None, int]] = []
        if here < V:
            needs.append((self.state.table.node_steps.get(here), step))
        if prev < V:  # setting off along a lane: it is held from the departure step
            edge = here - V if here >= V else self.state.compiled.edge_index[(prev, here)]
            needs.append((self.state.table.lane_steps.get(int(self.state.compiled.edge_lane[edge])), step - 1))
        for holders, until in needs:
            for t, other in (holders or {}).items():
                if other != record.id and t < until and self.state.progress_step(other) <= t:
                    yield other

    def extend_releases(self, step: int, robots: Iterable[str] | None = None) -> list[Message]:
        """Release more of every plan (or of the plans of ``robots``) as far as its dependencies
        allow; one message per change.

        Nothing beyond ``step + lead_steps`` is released: plans made from now on only use steps
        after that, and a robot must also wait for them if they come first.  (Each robot's release
        depends only on the table and the others' progress, so a caller may go through the fleet
        in parts: the daemon does, to answer messages in between.)
        """
        if robots is None:
            return self._extend(self.state.robots.values(), step)
        records = self.state.robots
        return self._extend((records[r] for r in robots if r in records), step)

    def release_waiting_on(self, robots: set[str], step: int) -> list[Message]:
        """Release more of the plans that last waited for one of ``robots`` (which just reported
        progress), by the same rule as :meth:`extend_releases`.

        Why: a coordinator hears a progress report per robot per step, and a pass over every plan
        after each batch costs more, with thousands of robots, than the reports themselves.
        Progress only unlocks the robots that waited for the robot that moved; everything else
        that can release more (time going on, plans replaced, claims settled) is the tick's full
        pass.  A subset never releases more than the full pass would, so this is as safe.
        """
        waiting: set[str] = set()
        for robot in robots:
            if robot in self._waiting_on:
                waiting |= self._waiting_on.pop(robot)
                self.waited_on_changes += 1
        records = self.state.robots
        return self._extend((records[r] for r in sorted(waiting) if r in records), step)

    def _extend(self, records: Iterable[RobotRecord], step: int) -> list[Message]:
        out: list[Message] = []
        for record in records:
            if record.task is None or not record.plan or record.stranded:
                continue  # a stranded robot is released no further: the others were routed around it
            before = record.released_index
            index = self.release_limit(record, step)
            if index > before:
                record.released_index = index
                self.state.dirty_robots.add(record.id)
                out.append(Release(robot=record.id, order_id=record.task, order_update_id=record.order_update,
                                   released_index=index))
        return out

    def release_limit(self, record: RobotRecord, step: int) -> int:
        """The furthest index of ``record``'s plan it may be released to at ``step``."""
        index = max(record.released_index, 0)
        limit = min(len(record.plan) - 1, step + self.state.lead_steps - record.plan_start)
        while index < limit:
            blocker = next(self._waits_for(record, index + 1), None)
            if blocker is not None:
                waiters = self._waiting_on.get(blocker)
                if waiters is None:
                    waiters = self._waiting_on[blocker] = set()
                    self.waited_on_changes += 1
                waiters.add(record.id)
                break
            index += 1
        return index
