"""A small FSM space and score shared by the FSM and optimizer tests (no robot needed)."""

from __future__ import annotations

from evolution.fsm import ConditionVariable, FsmSpace, Variable


def toy_fsm_space(max_states: int = 8, max_transitions: int = 3) -> FsmSpace:
    """Two variables per state, two condition variables; one reference state pair for linear FSMs."""
    return FsmSpace(
        [Variable("a", -1.0, 1.0, initial_spread=0.2), Variable("b", 0.0, 10.0, initial_spread=1.0)],
        [ConditionVariable("x", -1.0, 1.0), ConditionVariable("y", 0.0, 2.0)],
        reference_states=[[0.0, 5.0], [0.5, 2.0]],
        linear_condition=("y", "<"),
        max_states=max_states,
        max_transitions=max_transitions,
    )


def fsm_score(genome) -> float:
    """Larger with more states whose 'a' is near 1: rewards both parameters and structure."""
    return float(sum(1.0 - abs(1.0 - s["variables"][0]) for s in genome["states"]))
