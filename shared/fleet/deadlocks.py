"""Deadlocks at the release gate: robots that wait for each other for ever, planned again together.

Plans made together never deadlock at the gate (:mod:`chronofleet.shared.fleet.release_gate`): every robot
waits only for robots planned earlier on the same spot, and the earliest of them waits for
nobody.  Facts the plans did not know can close a cycle all the same:

* a robot announces on a node others are planned through (a *claim*, :mod:`chronofleet.shared.fleet.presence`),
  the robots behind it cannot be routed around it because they box each other in, and the
  claimer may not move while they are planned through it;
* robots that came back from a restart late, queued behind each other and behind a claimer.

Every robot of such a group stands still: the movers where they are released to (they have
driven it all and wait for the next entry), a claimer where it said it stands.  So the group is
planned again from there, against everything else the table holds, one robot after the other:
the claimers first (to a free spot off the others' ways), then the others in the order they
started waiting.  If one of them cannot be planned it goes first in the next try (priority to the
one that failed, as the paper's ordered retries do); if no order works nothing changes (they wait,
safely) and the group is tried again :data:`DEADLOCK_RETRY_STEPS` later.  Its phase of a tick is
:meth:`DeadlockBreaker.break_deadlocks`, after the claims and the re-timing have had their go.
"""

from __future__ import annotations

from dataclasses import replace

from chronofleet.shared.fleet.planning import RobotPlanner, TableSnapshot
from chronofleet.shared.fleet.records import ASIDE_PREFIX, DEADLOCK_RETRY_STEPS, DEADLOCK_STEPS, RobotRecord
from chronofleet.shared.fleet.release_gate import ReleaseGate
from chronofleet.shared.fleet.state import FleetState
from chronofleet.shared.fleet.tasks import TaskQueue
from chronofleet.shared.protocol import Message, RobotPlan
from chronofleet.shared.reservations import ReservationConflict, TimedPath


class DeadlockBreaker:
    """Finds groups of robots that wait for each other at the gate and plans them again."""

    def __init__(self, state: FleetState, task_queue: TaskQueue, planner: RobotPlanner, gate: ReleaseGate):
        self.state = state
        self.task_queue = task_queue
        self.planner = planner
        self.gate = gate
        self._held_since: dict[str, int] = {}  # robot -> first step of its current wait at the gate
        self._retry_at: dict[str, int] = {}

    def break_deadlocks(self, step: int, epoch: float, step_seconds: float) -> list[Message]:
        """Plan again every group of robots that have waited for each other ``DEADLOCK_STEPS``."""
        waits = self._waits(step)
        for rid in [x for x in self._held_since if x not in waits]:
            del self._held_since[rid]
        for rid in waits:
            self._held_since.setdefault(rid, step)
        groups = []
        for rid in waits:
            if step - self._held_since[rid] >= DEADLOCK_STEPS and step >= self._retry_at.get(rid, 0):
                group = self._deadlocked_group(rid, waits, step)
                if group is not None:
                    groups.append(group)
        out: list[Message] = []
        handled: set[str] = set()
        for group in sorted(groups, key=lambda g: (-len(g), sorted(g))):  # the largest first: it holds the smaller
            if group & handled:
                continue
            handled |= group
            messages = self._replan_group(group, step, epoch, step_seconds)
            if messages is None:
                for rid in group:
                    self._retry_at[rid] = step + DEADLOCK_RETRY_STEPS
                continue
            for rid in group:
                self._held_since.pop(rid, None)
            out += messages
        return out

    def _waits(self, step: int) -> dict[str, set[str]]:
        """Every robot held at the gate now (it has driven all it was released for and its next
        entry is due) -> the robots it waits for."""
        waits: dict[str, set[str]] = {}
        for r in self.state.robots.values():
            if r.task is None or not r.plan or r.stranded or not r.available:
                continue
            nxt = r.released_index + 1
            if r.progress_index < r.released_index or nxt >= len(r.plan) or r.plan_start + nxt > step:
                continue  # still driving what it was released for, at its plan's end, or not due yet
            blockers = self.gate.waits_for(r, nxt)
            if blockers:
                waits[r.id] = blockers
        return waits

    def _deadlocked_group(self, robot: str, waits: dict[str, set[str]], step: int) -> set[str] | None:
        """The robots tied up with ``robot``, if none of them can move on; None if one it waits
        for, transitively, is moving (then it is only a queue) or lost (stranding deals with that).

        The group is everyone ``robot`` waits for and everyone who waits for any of them (all
        held, or idle claimers), and then every robot planned through a node where one of them
        stands while the group is planned: they are all planned again together.
        """
        waited_by: dict[str, set[str]] = {}
        for held, blockers in waits.items():
            for b in blockers:
                waited_by.setdefault(b, set()).add(held)
        group, todo = {robot}, [robot]
        while todo:
            x = todo.pop()
            for b in sorted(waits.get(x, set()) | waited_by.get(x, set())):
                if b in group:
                    continue
                if b not in waits:
                    other = self.state.robots.get(b)
                    if other is None or not (other.idle and other.available and self.state.claiming(b)):
                        return None
                group.add(b)
                todo.append(b)
        for _ in range(len(self.state.robots)):
            intruders = self._planned_where_group_stands(group, step) - group
            if not intruders:
                return group
            for rid in intruders:
                r = self.state.robots.get(rid)
                if r is None or r.task is None or not r.plan or not r.available or r.stranded:
                    return None  # a lost or idle robot in the way: nothing to plan now
            group |= intruders
        return group

    def _planned_where_group_stands(self, group: set[str], step: int) -> set[str]:
        """Robots with a reservation on a node where a member of ``group`` stands until the group
        has been planned (from the step it was released to until ``lead_steps`` from now)."""
        gap = self.state.table.gap
        found: set[str] = set()
        for rid in group:
            x = self.state.robots[rid]
            if x.task is None:
                continue  # a claimer is parked: nobody is planned onto it since it claimed
            index = self.planner.node_frontier(x)
            here, since = self.state.positions(x)[index], x.plan_start + index
            until = max(since, step + self.state.lead_steps)
            for t, other in self.state.table.node_steps.get(here, {}).items():
                if other != rid and since - gap <= t <= until + gap:
                    found.add(other)
            park = self.state.table.parked.get(here)
            if park is not None and park[1] != rid:
                found.add(park[1])
        return found

    def _replan_group(self, group: set[str], step: int, epoch: float, step_seconds: float) -> list[Message] | None:
        """Plan ``group`` again from where its robots stand: the messages, or None with nothing changed."""
        members = [self.state.robots[g] for g in sorted(group)]
        order = sorted(members, key=lambda x: (x.task is not None, self._held_since.get(x.id, step), x.id))
        saved_table: dict[str, TableSnapshot] = {x.id: self.state.table.snapshot(x.id) for x in members}
        saved_records = {x.id: replace(x) for x in members}
        saved_claims = dict(self.state.claims)
        for _ in range(len(order)):
            failed: list[RobotRecord] = []
            try:
                messages = self._plan_in_order(order, group, step, epoch, step_seconds, failed)
            except ReservationConflict as exc:
                self.state.last_failure = f"the group's waits could not be reserved: {exc}"
                messages = None
            if messages is not None:
                self.state.counters.deadlocks_broken += 1
                self.state.events.append(("deadlock-broken", {"robots": sorted(group), "step": step}))
                return messages
            self.planner.undo(saved_table)
            self.planner.undo_records(members, saved_records)
            self.state.claims.clear()
            self.state.claims.update(saved_claims)
            if not failed or failed[0] is order[0]:
                break  # the first one cannot be planned even on its own: another order will not help
            order = [failed[0]] + [x for x in order if x is not failed[0]]
        self.state.events.append(("deadlock", {"robots": sorted(group), "step": step,
                                               "detail": self.state.last_failure}))
        return None

    def _plan_in_order(self, order: list[RobotRecord], group: set[str], step: int, epoch: float,
                       step_seconds: float, failed: list[RobotRecord]) -> list[Message] | None:
        """One try of :meth:`_replan_group`; the first robot that cannot be planned goes in ``failed``."""
        table, depart = self.state.table, step + self.state.lead_steps
        movers = [x for x in order if x.task is not None]
        frontier = {x.id: self.planner.node_frontier(x) for x in movers}
        for n, (claimer, _) in list(self.state.claims.items()):
            if claimer in group:
                del self.state.claims[n]  # planned off its node now: the others' plans will know it
        for x in movers:  # first the rest of every plan goes ...
            table.truncate(x.id, x.plan_start + frontier[x.id])
        for x in movers:  # ... then each stands where it is released to until the group has been planned
            index = frontier[x.id]
            kept = table.path_of(x.id)
            assert kept is not None
            wait = max(0, depart - (x.plan_start + index))
            table.release(x.id)
            table.reserve(x.id, TimedPath(kept.first_step, kept.positions + [self.state.positions(x)[index]] * wait),
                          park=False)
        V = self.state.compiled.node_count
        standing = {self.state.positions(x)[frontier[x.id]] for x in movers} | {self.state.index(x.node) for x in order}
        ways = standing | {p if p < V else int(self.state.compiled.edge_target[p - V])
                           for x in movers for p in self.state.positions(x)[frontier[x.id]:]}
        out: list[Message] = []
        cut_short: list[RobotRecord] = []
        for x in order:
            if x.task is None:  # a claimer: to the nearest free spot off the others' ways, or at least not where they stand
                here = self.state.index(x.node)
                spot = self.planner.free_spot(here, step, avoid=ways)
                if spot is None:
                    spot = self.planner.free_spot(here, step, avoid=standing)
                plan = None if spot is None else self.planner.plan_idle_robot(
                    x, f"{ASIDE_PREFIX}{next(self.state.aside_ids)}", spot, step, epoch, step_seconds)
                if plan is None:
                    failed.append(x)
                    return None
                self.state.counters.aside_moves += 1
                out.append(plan)
                continue
            index = frontier[x.id]
            goal = None
            if table.parked_by_other(self.state.index(x.plan[-1]), x.id) is not None:
                goal = self.planner.free_spot(self.state.positions(x)[index], step, avoid=standing)
                if goal is None:
                    failed.append(x)
                    return None
                cut_short.append(x)
            table.truncate(x.id, x.plan_start + index)  # its own wait: continue_plan reserves it again
            names = self.planner.continue_plan(x, index, step, goal=goal)
            if names is None:
                failed.append(x)
                return None
            x.plan = names
            x.order_update += 1
            self.state.dirty_robots.add(x.id)
            self.state.counters.plans_sent += 1
            out.append(RobotPlan.from_path(x.id, x.task, x.order_update, x.plan_start, names, epoch, step_seconds,
                                           released_index=x.released_index))
        for x in cut_short:
            why = "its goal is taken by a robot parked there"
            out += self.task_queue.hand_back(x, failed=f"robot {x.id} cannot reach it: {why}",
                                             requeued=f"{why}; planned again")
        return out
