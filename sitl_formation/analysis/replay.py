"""The computation-time ratio of Table I by replay: every solver call of two flights timed again, alternately.

A flight's own solver clocks time each solve once, as it is flown, among the
other processes of a shared machine: at a fraction of a millisecond a solve,
their ratio is mostly noise. Here every call of both flights (recorded in
process, :class:`~sitl_formation.sim.simulate.SolveCall`: the problem and what
the solver was given) is solved again in one process with the same solver, the
calls of the two flights taken alternately (comm call i, sensor call i, comm
call i + 1, ...), each ``repeats`` times in a row, and each call's best
(smallest) time kept: the best of several repetitions is the time the call
needs when nothing else interferes, and the alternation spreads any slow
spell of the machine over both flights alike. The ratio of the sums is the
time ratio; the iterations of the replayed calls (equal to the flights', the
solvers being deterministic: checked) give the iteration ratio beside it.

It imports the solver and the simulator's call record: never a transport, a process host or the command line.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from sitl_formation.analysis.report import ratio_stats

if TYPE_CHECKING:
    from sitl_formation.sim.simulate import SolveCall

DEFAULT_REPEATS = 3
"""How many times each call is timed (its best time kept)."""

REPLAY_METHOD_TEXT = (
    "Replayed computation time: every solver call of both flights solved again in one process with the same "
    "solver, alternately (comm call, sensor call, ...), each {repeats} times in a row, its best time kept; the "
    "ratio of the sums, per seed (geometric mean [95 % interval] over seeds)."
)


@dataclass(frozen=True)
class ReplayTimes:
    """The replay of one pair of flights: best-of-``repeats`` solver time (s) and iterations, summed."""

    comm_time_s: float
    sensor_time_s: float
    comm_iterations: int
    sensor_iterations: int
    calls: tuple[int, int]  # (comm, sensor)
    repeats: int

    @property
    def time_ratio(self) -> float:
        return self.sensor_time_s / self.comm_time_s

    @property
    def iterations_ratio(self) -> float:
        return self.sensor_iterations / self.comm_iterations


def _timed(call: SolveCall, timer: Callable[[], float]) -> tuple[float, int]:
    from sitl_formation.control.solver import solve  # numba: only when a replay is run

    inp = call.inputs
    t0 = timer()
    sol = solve(inp.problem, inp.x0, inp.y_ref, inp.warm, inp.others)
    return timer() - t0, sol.iterations


def replay_pair(
    comm: Sequence[SolveCall],
    sensor: Sequence[SolveCall],
    repeats: int = DEFAULT_REPEATS,
    timer: Callable[[], float] = time.perf_counter,
) -> ReplayTimes:
    """Replay every call of ``comm`` and ``sensor`` alternately, ``repeats`` times each (module docstring).

    ValueError if ``repeats`` < 1, if a flight made no call, or if a replayed call takes other iterations
    than it took in flight (then it was not the same call).
    """
    if repeats < 1:
        raise ValueError(f"replay: repeats must be at least 1, got {repeats}")
    if not comm or not sensor:
        raise ValueError("replay: each flight needs at least one solver call")
    best = {"comm": [float("inf")] * len(comm), "sensor": [float("inf")] * len(sensor)}
    iters = {"comm": 0, "sensor": 0}
    for i in range(max(len(comm), len(sensor))):
        for name, calls in (("comm", comm), ("sensor", sensor)):
            if i >= len(calls):
                continue
            for _ in range(repeats):
                dt, it = _timed(calls[i], timer)
                best[name][i] = min(best[name][i], dt)
            if it != calls[i].iterations:
                raise ValueError(
                    f"replay: {name} call {i} (sysid {calls[i].sysid}, tick {calls[i].tick}) took {it} iterations, "
                    f"{calls[i].iterations} in flight: not the same call"
                )
            iters[name] += it
    return ReplayTimes(
        comm_time_s=sum(best["comm"]),
        sensor_time_s=sum(best["sensor"]),
        comm_iterations=iters["comm"],
        sensor_iterations=iters["sensor"],
        calls=(len(comm), len(sensor)),
        repeats=repeats,
    )


def replay_table(per_solver: Mapping[str, Sequence[ReplayTimes]]) -> dict[str, Any]:
    """Table I's ``time_ratio_replay``: per solver, the time and iteration ratios over seeds (one
    :class:`ReplayTimes` a seed), with the totals behind them."""
    if not per_solver or any(not v for v in per_solver.values()):
        raise ValueError("replay_table: needs at least one replay per solver")
    repeats = next(iter(per_solver.values()))[0].repeats
    return {
        "method": REPLAY_METHOD_TEXT.format(repeats=repeats),
        "repeats": repeats,
        "solvers": {
            name: {
                "time_ratio": ratio_stats([r.time_ratio for r in reps]),
                "iterations_ratio": ratio_stats([r.iterations_ratio for r in reps]),
                "per_seed": [
                    {
                        "comm_time_s": r.comm_time_s,
                        "sensor_time_s": r.sensor_time_s,
                        "comm_iterations": r.comm_iterations,
                        "sensor_iterations": r.sensor_iterations,
                        "calls": list(r.calls),
                    }
                    for r in reps
                ],
            }
            for name, reps in per_solver.items()
        },
    }
