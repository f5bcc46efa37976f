"""Generalized finite-state machines (the biped seed, biped-fsm-evolution.txt, section 3).

Pure code: numpy and the standard library only, no I/O.

An FSM is a list of states.  Each state holds a vector of continuous
variables (for the biped: K_p, phi_ref, K_d and tau_0 of each of its five
actuators, seed eq. 6) and an ordered list of transition conditions
``z_k <op> c -> target``, checked in priority order (first = highest, the
seed's "leftmost"); the first that holds moves the FSM, and if none holds it
stays (section 3.1).  What the condition variables z_k are (eqs. 8-9) is the
robot kind's business; the FSM only compares them.

Canonical JSON form (what the API shows and a robot receives)::

    {"states": [{"variables": [..floats..],
                 "transitions": [{"variable": "z6", "op": "<", "constant": 0.12, "target": 2}, ...]},
                ...]}

States are numbered from 1, as in the seed ("the target is arbitrarily set
to state 1"); the FSM starts in state 1.  Internally they are 0-based
indices into ``Fsm.states``.

The operators of section 3.2 are here too: crossover of one state with its
transitions, parametric mutation, and the five structural mutations of
Fig. 3.  Each takes an explicit ``numpy.random.Generator`` and returns new
FSMs; none changes its arguments, and each keeps the FSM valid (every
target names a state, no state has more transitions than the space allows).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, replace
from typing import Any, Sequence

import numpy as np

from evolution.genomes import GenomeError, GenomeSpace, finite_number

OPERATORS = ("<", ">")


@dataclass(frozen=True)
class Variable:
    """One state variable: its range, and how far an initial individual strays from the reference state."""

    name: str
    low: float
    high: float
    initial_spread: float = 0.0  # half-width of the uniform draw around the reference value (section 4.1: "random values centered on")

    @property
    def span(self) -> float:
        return self.high - self.low


@dataclass(frozen=True)
class ConditionVariable:
    """A variable transition conditions compare (eqs. 8-9), with the range of the constants they compare it with."""

    name: str
    low: float
    high: float


@dataclass(frozen=True)
class Transition:
    variable: int  # index into the space's condition variables
    op: str  # "<" or ">"
    constant: float
    target: int  # 0-based state index

    def holds(self, values: Sequence[float]) -> bool:
        value = values[self.variable]
        return value < self.constant if self.op == "<" else value > self.constant


@dataclass(frozen=True)
class State:
    variables: tuple[float, ...]
    transitions: tuple[Transition, ...] = ()


@dataclass(frozen=True)
class Fsm:
    states: tuple[State, ...]

    @property
    def transition_count(self) -> int:
        return sum(len(s.transitions) for s in self.states)


class FsmInterpreter:
    """Runs an FSM: starts in state 1, and at each step follows the first transition of the current state that holds."""

    def __init__(self, fsm: Fsm) -> None:
        self.fsm = fsm
        self.state = 0
        self.transitions_taken = 0

    @property
    def variables(self) -> tuple[float, ...]:
        return self.fsm.states[self.state].variables

    def step(self, condition_values: Sequence[float]) -> int:
        """Check the current state's conditions in priority order; move on the first that holds. Returns the state now active."""
        for transition in self.fsm.states[self.state].transitions:
            if transition.holds(condition_values):
                if transition.target != self.state:
                    self.transitions_taken += 1
                self.state = transition.target
                break
        return self.state


# ---- the genome space --------------------------------------------------------------------------


class FsmSpace(GenomeSpace):
    """FSM genomes over a kind's state variables and condition variables.

    ``reference_states`` are the kind's "rough indication of the desired
    behavior" (section 1): the variable vectors a linear initial FSM starts
    from.  ``linear_condition`` is the (condition variable, operator) of the
    one transition each state of a linear FSM gets.
    """

    representation = "fsm"

    def __init__(
        self,
        variables: Sequence[Variable],
        conditions: Sequence[ConditionVariable],
        reference_states: Sequence[Sequence[float]] = (),
        linear_condition: tuple[str, str] | None = None,
        max_states: int = 32,
        max_transitions: int = 8,
    ) -> None:
        if not variables or not conditions:
            raise ValueError("an FSM space needs at least one state variable and one condition variable")
        if len({v.name for v in variables}) != len(variables) or len({c.name for c in conditions}) != len(conditions):
            raise ValueError("variable and condition names must be unique")
        for item in (*variables, *conditions):
            if not (math.isfinite(item.low) and math.isfinite(item.high) and item.low < item.high):
                raise ValueError(f"{item.name}: needs finite low < high")
        if not 1 <= max_states <= 1000 or not 1 <= max_transitions <= 100:
            raise ValueError("max_states must be in [1, 1000] and max_transitions in [1, 100]")
        self.variables = tuple(variables)
        self.conditions = tuple(conditions)
        self.max_states, self.max_transitions = max_states, max_transitions
        self._condition_index = {c.name: k for k, c in enumerate(self.conditions)}
        if linear_condition is not None and (linear_condition[0] not in self._condition_index or linear_condition[1] not in OPERATORS):
            raise ValueError(f"linear_condition {linear_condition!r} names no condition variable and operator of this space")
        self.linear_condition = linear_condition
        self.reference_states = tuple(self.check_variables(s, f"reference_states[{i}]") for i, s in enumerate(reference_states))
        if len(self.reference_states) > max_states:
            raise ValueError("more reference states than max_states")

    # -- checking --

    def check_variables(self, values: Any, field: str) -> tuple[float, ...]:
        if isinstance(values, (str, bytes, dict)) or not isinstance(values, Sequence):
            raise GenomeError(f"must be a list of {len(self.variables)} numbers", field)
        if len(values) != len(self.variables):
            raise GenomeError(f"must have {len(self.variables)} variables ({', '.join(v.name for v in self.variables)}), got {len(values)}", field)
        out = []
        for k, (x, spec) in enumerate(zip(values, self.variables)):
            out.append(_number(x, spec.low, spec.high, f"{field}[{k}]", spec.name))
        return tuple(out)

    def parse(self, value: Any, field: str = "genome") -> Fsm:
        """The Fsm of a JSON genome, or :class:`GenomeError` naming the first field that is wrong."""
        if not isinstance(value, dict):
            raise GenomeError('must be an object {"states": [...]}', field)
        extra = sorted(set(value) - {"states"})
        if extra:
            raise GenomeError(f"unknown field(s) {extra}; an FSM has only 'states'", field)
        raw_states = value.get("states")
        where = f"{field}.states"
        if not isinstance(raw_states, list):
            raise GenomeError("must be a list of states", where)
        if not raw_states:
            raise GenomeError("an FSM needs at least one state", where)
        if len(raw_states) > self.max_states:
            raise GenomeError(f"at most {self.max_states} states, got {len(raw_states)}", where)
        states = [self._parse_state(raw, len(raw_states), f"{where}[{i}]") for i, raw in enumerate(raw_states)]
        return Fsm(tuple(states))

    def _parse_state(self, raw: Any, state_count: int, field: str) -> State:
        if not isinstance(raw, dict):
            raise GenomeError('must be an object {"variables": [...], "transitions": [...]}', field)
        extra = sorted(set(raw) - {"variables", "transitions"})
        if extra:
            raise GenomeError(f"unknown field(s) {extra}", field)
        if "variables" not in raw:
            raise GenomeError("missing 'variables'", field)
        variables = self.check_variables(raw["variables"], f"{field}.variables")
        transitions = raw.get("transitions", [])
        if not isinstance(transitions, list):
            raise GenomeError("must be a list", f"{field}.transitions")
        if len(transitions) > self.max_transitions:
            raise GenomeError(f"at most {self.max_transitions} transitions per state, got {len(transitions)}", f"{field}.transitions")
        return State(variables, tuple(self._parse_transition(t, state_count, f"{field}.transitions[{j}]") for j, t in enumerate(transitions)))

    def _parse_transition(self, raw: Any, state_count: int, field: str) -> Transition:
        if not isinstance(raw, dict):
            raise GenomeError('must be an object {"variable", "op", "constant", "target"}', field)
        missing = sorted({"variable", "op", "constant", "target"} - set(raw))
        extra = sorted(set(raw) - {"variable", "op", "constant", "target"})
        if missing or extra:
            raise GenomeError(f"missing {missing} / unknown {extra} fields" if missing and extra else (f"missing {missing}" if missing else f"unknown field(s) {extra}"), field)
        name = raw["variable"]
        if not isinstance(name, str) or name not in self._condition_index:
            raise GenomeError(f"must be one of {[c.name for c in self.conditions]}, got {name!r}", f"{field}.variable")
        if raw["op"] not in OPERATORS:
            raise GenomeError(f"must be '<' or '>', got {raw['op']!r}", f"{field}.op")
        spec = self.conditions[self._condition_index[name]]
        constant = _number(raw["constant"], spec.low, spec.high, f"{field}.constant", name)
        target = raw["target"]
        if isinstance(target, bool) or not isinstance(target, int):
            raise GenomeError(f"must be a state number (an integer from 1), got {target!r}", f"{field}.target")
        if not 1 <= target <= state_count:
            raise GenomeError(f"state {target} does not exist (the FSM has states 1 to {state_count})", f"{field}.target")
        return Transition(self._condition_index[name], raw["op"], constant, target - 1)

    # -- GenomeSpace --

    def validate(self, value: Any, field: str = "genome") -> dict[str, Any]:
        return self.to_json(self.parse(value, field))

    def to_json(self, fsm: Fsm) -> dict[str, Any]:
        return {
            "states": [
                {
                    "variables": [float(x) for x in s.variables],
                    "transitions": [
                        {"variable": self.conditions[t.variable].name, "op": t.op, "constant": float(t.constant), "target": t.target + 1}
                        for t in s.transitions
                    ],
                }
                for s in fsm.states
            ]
        }

    def key(self, genome: dict[str, Any]) -> str:
        return json.dumps(genome, sort_keys=True, separators=(",", ":"))

    def from_key(self, text: str) -> dict[str, Any]:
        return json.loads(text)

    def describe(self) -> dict[str, Any]:
        return {
            "representation": self.representation,
            "variables": [{"name": v.name, "low": v.low, "high": v.high} for v in self.variables],
            "conditions": [{"name": c.name, "low": c.low, "high": c.high} for c in self.conditions],
            "max_states": self.max_states,
            "max_transitions": self.max_transitions,
            "reference_states": len(self.reference_states),
        }

    # -- drawing random parts --

    def random_transition(self, state_count: int, rng: np.random.Generator) -> Transition:
        k = int(rng.integers(len(self.conditions)))
        spec = self.conditions[k]
        return Transition(k, OPERATORS[int(rng.integers(2))], float(rng.uniform(spec.low, spec.high)), int(rng.integers(state_count)))

    def clip(self, k: int, value: float) -> float:
        spec = self.variables[k]
        return float(min(max(value, spec.low), spec.high))


def _number(x: Any, low: float, high: float, field: str, name: str) -> float:
    x = finite_number(x, field)
    if not low <= x <= high:
        raise GenomeError(f"{x!r} is outside {name}'s range [{low:g}, {high:g}]", field)
    return x


# ---- initial FSMs (section 3.3) -----------------------------------------------------------------


def linear_fsm(space: FsmSpace, reference_states: Sequence[Sequence[float]], rng: np.random.Generator) -> Fsm:
    """State i -> i+1, the last -> 1, each from its reference state with the variables' initial spread (section 4.1)."""
    if not reference_states:
        raise ValueError("a linear FSM needs at least one reference state")
    n = len(reference_states)
    states = []
    for i, reference in enumerate(reference_states):
        variables = tuple(
            space.clip(k, x + (rng.uniform(-spec.initial_spread, spec.initial_spread) if spec.initial_spread else 0.0))
            for k, (x, spec) in enumerate(zip(reference, space.variables))
        )
        if space.linear_condition is None:
            transition = replace(space.random_transition(n, rng), target=(i + 1) % n)
        else:
            name, op = space.linear_condition
            k = [c.name for c in space.conditions].index(name)
            spec = space.conditions[k]
            transition = Transition(k, op, float(rng.uniform(spec.low, spec.high)), (i + 1) % n)
        states.append(State(variables, (transition,)))
    return Fsm(tuple(states))


def random_fsm(space: FsmSpace, rng: np.random.Generator, max_states: int = 4, max_transitions: int = 2) -> Fsm:
    """A general FSM (section 3.3): 1..max_states states, variables uniform in range, 1..max_transitions random transitions each."""
    n = int(rng.integers(1, min(max_states, space.max_states) + 1))
    states = []
    for _ in range(n):
        variables = tuple(float(rng.uniform(v.low, v.high)) for v in space.variables)
        count = int(rng.integers(1, min(max_transitions, space.max_transitions) + 1))
        states.append(State(variables, tuple(space.random_transition(n, rng) for _ in range(count))))
    return Fsm(tuple(states))


# ---- crossover and mutation (section 3.2) ----------------------------------------------------------


def crossover(a: Fsm, b: Fsm, rng: np.random.Generator) -> tuple[Fsm, Fsm]:
    """Swap one state, with its transitions, between two FSMs; a target beyond the receiver's states is repaired to state 1 (section 3.2.1)."""
    i, j = int(rng.integers(len(a.states))), int(rng.integers(len(b.states)))
    child_a = list(a.states)
    child_b = list(b.states)
    child_a[i], child_b[j] = b.states[j], a.states[i]
    return _repair_targets(child_a), _repair_targets(child_b)


def _repair_targets(states: list[State]) -> Fsm:
    n = len(states)
    return Fsm(tuple(replace(s, transitions=tuple(t if t.target < n else replace(t, target=0) for t in s.transitions)) for s in states))


def mutate_parameters(fsm: Fsm, space: FsmSpace, rate: float, creep: float, rng: np.random.Generator) -> Fsm:
    """Each value of the FSM, with probability ``rate``, changes by a small random amount (section 3.2.2).

    Variables and constants creep by a normal step of ``creep`` times their
    range, clipped to the range; a condition's variable, operator or target
    is drawn anew (the seed: "subsequent mutations can change the transition
    target to any of the available states").
    """
    n = len(fsm.states)
    states = []
    for state in fsm.states:
        variables = tuple(
            space.clip(k, x + rng.normal(0.0, creep * space.variables[k].span)) if rng.random() < rate else x for k, x in enumerate(state.variables)
        )
        transitions = []
        for t in state.transitions:
            variable, op, constant, target = t.variable, t.op, t.constant, t.target
            if rng.random() < rate:
                variable = int(rng.integers(len(space.conditions)))
                spec = space.conditions[variable]
                constant = min(max(constant, spec.low), spec.high)
            if rng.random() < rate:
                op = ">" if op == "<" else "<"
            if rng.random() < rate:
                spec = space.conditions[variable]
                constant = float(min(max(constant + rng.normal(0.0, creep * (spec.high - spec.low)), spec.low), spec.high))
            if rng.random() < rate:
                target = int(rng.integers(n))
            transitions.append(Transition(variable, op, float(constant), target))
        states.append(State(variables, tuple(transitions)))
    return Fsm(tuple(states))


def insert_state(fsm: Fsm, space: FsmSpace, rng: np.random.Generator) -> Fsm:
    """Fig. 3 I: after state k, a state whose variables are the average of k's and the next one's, with one transition.

    k's transitions to the next state now lead to the new state, which leads
    on to the next one: the new state sits between its neighbours in the
    sequence.  Its one condition is k's first (or a random one).
    """
    n = len(fsm.states)
    if n >= space.max_states:
        return fsm
    k = int(rng.integers(n))
    after = (k + 1) % n
    new_index = k + 1
    shift = lambda target: target + 1 if target >= new_index else target  # noqa: E731
    states = []
    for index, s in enumerate(fsm.states):
        transitions = tuple(replace(t, target=shift(t.target)) for t in s.transitions)
        if index == k:
            transitions = tuple(replace(t, target=new_index) if t.target == shift(after) else t for t in transitions)
        states.append(replace(s, transitions=transitions))
    variables = tuple((x + y) / 2.0 for x, y in zip(fsm.states[k].variables, fsm.states[after].variables))
    template = fsm.states[k].transitions[0] if fsm.states[k].transitions else space.random_transition(n, rng)
    states.insert(new_index, State(variables, (replace(template, target=shift(after)),)))
    return Fsm(tuple(states))


def delete_state(fsm: Fsm, space: FsmSpace, rng: np.random.Generator) -> Fsm:
    """Fig. 3 II: remove a state.  Transitions to it now lead to the state that followed it; later targets shift down."""
    n = len(fsm.states)
    if n <= 1:
        return fsm
    k = int(rng.integers(n))
    successor = k % (n - 1)  # the old k+1, renumbered (the first state when k was the last)

    def renumber(target: int) -> int:
        if target == k:
            return successor
        return target - 1 if target > k else target

    return Fsm(
        tuple(replace(s, transitions=tuple(replace(t, target=renumber(t.target)) for t in s.transitions)) for index, s in enumerate(fsm.states) if index != k)
    )


def without_state(fsm: Fsm, k: int) -> Fsm:
    """State k (0-based) removed with every transition into it; later targets shift down.

    Unlike Fig. 3 II's mutation, nothing is led on elsewhere: a state that
    would have jumped to k stays where it is.  That is the counterfactual of
    an ablation, "the same controller without this state".
    """
    if not 0 <= k < len(fsm.states) or len(fsm.states) <= 1:
        raise ValueError(f"state {k + 1} cannot be removed from an FSM of {len(fsm.states)} state(s)")
    return Fsm(
        tuple(
            replace(s, transitions=tuple(replace(t, target=t.target - 1 if t.target > k else t.target) for t in s.transitions if t.target != k))
            for index, s in enumerate(fsm.states)
            if index != k
        )
    )


def reachable_states(fsm: Fsm) -> list[int]:
    """The 0-based states some chain of transitions leads to from state 1, in order; the rest can never be entered."""
    seen, frontier = {0}, [0]
    while frontier:
        for t in fsm.states[frontier.pop()].transitions:
            if t.target not in seen:
                seen.add(t.target)
                frontier.append(t.target)
    return sorted(seen)


def add_prioritized_state(fsm: Fsm, space: FsmSpace, rng: np.random.Generator, creep: float) -> Fsm:
    """Fig. 3 III: a new state, a slight mutation of state k (its transitions copied), reached from k by a new top-priority transition."""
    n = len(fsm.states)
    k = int(rng.integers(n))
    if n >= space.max_states or len(fsm.states[k].transitions) >= space.max_transitions:
        return fsm
    source = fsm.states[k]
    variables = tuple(space.clip(i, x + rng.normal(0.0, creep * space.variables[i].span)) for i, x in enumerate(source.variables))
    new_state = State(variables, source.transitions)
    jump = replace(space.random_transition(n + 1, rng), target=n)
    states = list(fsm.states)
    states[k] = replace(source, transitions=(jump, *source.transitions))
    states.append(new_state)
    return Fsm(tuple(states))


def add_transition(fsm: Fsm, space: FsmSpace, rng: np.random.Generator) -> Fsm:
    """Fig. 3 IV: a random transition condition, with the lowest priority, on state k."""
    n = len(fsm.states)
    k = int(rng.integers(n))
    if len(fsm.states[k].transitions) >= space.max_transitions:
        return fsm
    states = list(fsm.states)
    states[k] = replace(states[k], transitions=(*states[k].transitions, space.random_transition(n, rng)))
    return Fsm(tuple(states))


def delete_transition(fsm: Fsm, space: FsmSpace, rng: np.random.Generator) -> Fsm:
    """Fig. 3 V: state k loses its lowest-priority transition condition (if it has one)."""
    k = int(rng.integers(len(fsm.states)))
    if not fsm.states[k].transitions:
        return fsm
    states = list(fsm.states)
    states[k] = replace(states[k], transitions=states[k].transitions[:-1])
    return Fsm(tuple(states))


STRUCTURAL_MUTATIONS = ("insert-state", "delete-state", "add-prioritized-state", "add-transition", "delete-transition")


def mutate_structure(fsm: Fsm, space: FsmSpace, rate: float, creep: float, rng: np.random.Generator) -> tuple[Fsm, list[str]]:
    """Each of the five structural mutations of Fig. 3, with probability ``rate``; returns the FSM and the names of those applied."""
    applied = []
    for name in STRUCTURAL_MUTATIONS:
        if rng.random() >= rate:
            continue
        if name == "insert-state":
            changed = insert_state(fsm, space, rng)
        elif name == "delete-state":
            changed = delete_state(fsm, space, rng)
        elif name == "add-prioritized-state":
            changed = add_prioritized_state(fsm, space, rng, creep)
        elif name == "add-transition":
            changed = add_transition(fsm, space, rng)
        else:
            changed = delete_transition(fsm, space, rng)
        if changed != fsm:
            applied.append(name)
        fsm = changed
    return fsm, applied
