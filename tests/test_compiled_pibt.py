"""The compiled PIBT returns what the readable one returns, call for call (shared/planners/compiled_pibt.py).

The readable :class:`~chronofleet.shared.planners.pibt.PIBT` is the model: on random grids with
random robots, random configurations reached by PIBT itself, random constraints, with and without
the swap rule, with rings allowed or not (``gap`` 0 / 1) and with random suggested routes, both
generators get the same call from the same tie-breaking state and must return the same joint step
(or both none) and leave the tie-breaking stream in the same state.  lacam must then find the
same plan, with the same costs, whichever PIBT it runs.
"""

from __future__ import annotations

import random
import time

import pytest
from hypothesis import HealthCheck, assume, event, given, settings
from hypothesis import strategies as st

from chronofleet.shared.costs import CostModel
from chronofleet.shared.graph import grid_node_id
from chronofleet.shared.planners import Agent, Problem, lacam
from chronofleet.shared.planners.compiled_pibt import CompiledPIBT, fits
from chronofleet.shared.planners.joint_steps import JointSteps
from chronofleet.shared.planners.pibt import PIBT, RobotGuide, TieBreaker
from tests.test_baselines import _largest_component, grid
from tests.test_lacam import assert_plan_is_sound, random_routes

SETTINGS = settings(deadline=None, max_examples=60, suppress_health_check=[HealthCheck.too_slow])


@st.composite
def grid_instances(draw) -> tuple[Problem, int, random.Random]:
    """2-40 robots on a random grid of 3-12 cells a side (up to a third of the cells blocked,
    up to one robot for every two free cells), unit lanes, instant turns."""
    seed = draw(st.integers(0, 2**32 - 1))
    rng = random.Random(seed)
    w, h = rng.randint(3, 12), rng.randint(3, 12)
    blocked = rng.choice([0.0, 0.15, 0.3])
    rows = ["".join("@" if rng.random() < blocked else "." for _ in range(w)) for _ in range(h)]
    cells = _largest_component(rows)
    if len(cells) < 4:
        rows, cells = ["...", "...", "..."], [(x, y) for x in range(3) for y in range(3)]
    g = grid(["".join("." if (x, y) in cells else "@" for x in range(w)) for y in range(h)], {}, name=f"g-{seed}")
    k = rng.randint(2, max(2, min(40, len(cells) // 2)))
    ids = [grid_node_id(x, y) for x, y in cells]
    starts, goals = rng.sample(ids, k), rng.sample(ids, k)
    cost = CostModel(wp=rng.choice([0.0, 0.8]))
    prob = Problem(g, [Agent(str(i), s, t) for i, (s, t) in enumerate(zip(starts, goals))], cost)
    return prob, rng.choice([0, 1]), rng


def twin_generators(prob: Problem, gap: int, seed: int, routes, swap: bool) -> tuple[PIBT, CompiledPIBT, JointSteps]:
    """A readable and a compiled PIBT over the same model, each with its own guides and an equal
    tie-breaking stream."""
    model = JointSteps(prob.space, rings=gap == 0)
    goals = [prob.goal_index(a) for a in prob.agents]
    routes = routes or [None] * len(goals)

    def guides() -> list[RobotGuide]:
        ties = TieBreaker(seed)
        return [RobotGuide(model, goal, model.steps_to_go(goal), ties, "steps", route)
                for goal, route in zip(goals, routes)]

    return PIBT(model, guides(), swap=swap), CompiledPIBT(model, guides(), swap=swap), model


@given(grid_instances(), st.integers(0, 2**16), st.booleans(), st.booleans())
@SETTINGS
def test_compiled_pibt_returns_the_readable_joint_step(instance, seed, swap, with_routes):
    prob, gap, rng = instance
    routes = random_routes(prob, rng) if with_routes else None
    readable, compiled, model = twin_generators(prob, gap, seed, routes, swap)
    assert fits(model, compiled.guides)
    space = prob.space
    codes = [model.situation(space.heading_state(prob.start_index(a), a.heading)) for a in prob.agents]
    n = len(codes)
    for _ in range(12):
        order = list(range(n))
        rng.shuffle(order)
        fixed = [(i, rng.choice(model.steps(codes[i]))) for i in rng.sample(range(n), rng.choice([0, 0, 1, 2]))]
        mine = readable.next_steps(codes, order, fixed)
        theirs = compiled.next_steps(codes, order, fixed)
        assert theirs == mine
        assert compiled.ties.state == readable.guides[0].ties.state
        event("constrained out" if mine is None else "a joint step")
        if mine is None:
            mine = readable.next_steps(codes, order)
            assert compiled.next_steps(codes, order) == mine
            assert mine is not None  # with no constraints everybody can at least stand
        assert model.valid(codes, mine) == ""
        codes = [s.situation for s in mine]
    # the work arrays are clean for the next call
    assert set(compiled.occupant_now.tolist()) == {-1} and set(compiled.occupant_next.tolist()) == {-1}
    assert set(compiled.lane_next.tolist()) == {-1}


@given(grid_instances(), st.booleans())
# whole searches, each run with the readable PIBT too (up to 2 s an instance): fewer examples than
# the joint-step parity above, which checks each call on 60
@settings(deadline=None, max_examples=12, suppress_health_check=[HealthCheck.too_slow])
def test_lacam_finds_the_same_plan_with_either_pibt(monkeypatch_env, instance, with_routes):
    prob, gap, rng = instance
    routes = random_routes(prob, rng) if with_routes else None
    compiled = lacam.plan(prob, time_limit=20, refine_time=0, gap=gap, routes=routes)
    with monkeypatch_env.context() as patch:
        patch.setenv("CHRONOFLEET_PIBT", "readable")
        readable = lacam.plan(prob, time_limit=20, refine_time=0, gap=gap, routes=routes)
    event(compiled.stats["outcome"])
    # a search cut by its time limit stops at a different configuration on a faster PIBT
    assume("timed out" not in (compiled.stats["outcome"], readable.stats["outcome"]))
    assert compiled.stats["outcome"] == readable.stats["outcome"]
    assert compiled.stats["configurations"] == readable.stats["configurations"]
    assert compiled.to_dict()["robots"] == readable.to_dict()["robots"]
    assert_plan_is_sound(prob, compiled, gap)


@pytest.fixture(scope="module")
def monkeypatch_env():
    """A MonkeyPatch usable across hypothesis examples (the function-scoped fixture is not)."""
    patch = pytest.MonkeyPatch()
    yield patch
    patch.undo()


def test_long_lanes_rotation_and_the_cost_order_keep_the_readable_pibt(monkeypatch):
    g = grid(["...", "..."], {(grid_node_id(0, 0), grid_node_id(1, 0)): 2.0}, name="long")
    agents = [Agent("a", grid_node_id(0, 0), grid_node_id(2, 1)), Agent("b", grid_node_id(2, 0), grid_node_id(0, 1))]
    plain = grid(["...", "..."], {}, name="plain")
    for prob, order, compiled in ((Problem(g, agents, CostModel()), "steps", False),
                                  (Problem(plain, agents, CostModel(rotation_steps=1)), "steps", False),
                                  (Problem(plain, agents, CostModel()), "cost", False),
                                  (Problem(plain, agents, CostModel()), "steps", True)):
        search = lacam.LaCAM(prob, order=order)
        assert search.compiled is compiled
        assert isinstance(search.pibt, CompiledPIBT) is compiled
        assert not lacam.plan(prob, time_limit=10, refine_time=0, order=order).unplanned
    monkeypatch.setenv("CHRONOFLEET_PIBT", "readable")
    assert not lacam.LaCAM(Problem(plain, agents, CostModel())).compiled


def test_the_tie_breaker_is_a_permutation_and_repeatable():
    a, b = TieBreaker(7), TieBreaker(7)
    for n in range(1, 9):
        items = list(range(n))
        a.shuffle(items)
        assert sorted(items) == list(range(n))
        other = list(range(n))
        b.shuffle(other)
        assert items == other
    assert {TieBreaker(s).below(2) for s in range(64)} == {0, 1}


@given(grid_instances())
@settings(deadline=None, max_examples=20, suppress_health_check=[HealthCheck.too_slow])
def test_the_compiled_transition_cost_is_the_readable_one(instance):
    """LaCAM*'s re-linking prices links with the compiled transition_cost: the same float as the
    readable sum over the robots' steps, for every link of a solution."""
    from chronofleet.shared.planners.lacam import LaCAM

    prob, gap, _ = instance
    search = LaCAM(prob, gap=gap)
    assume(search.compiled)
    search.run(time.perf_counter(), 10.0, 0.0)
    assume(search.goal is not None)
    chain = search.configurations()
    compiled = [search._transition_cost(a, b) for a, b in zip(chain, chain[1:])]
    search.compiled = False  # the readable branch reads the same arrays
    readable = [search._transition_cost(a, b) for a, b in zip(chain, chain[1:])]
    assert compiled == readable
