"""NMPTC of Section III of the paper: the optimal control problem and its solvers.

Problem (:class:`NMPTCProblem`): minimize the tracking cost of eq. (3) over the
input sequence ``u_0..u_{N-1}``, the states following the Euler design model of
eq. (2) (single shooting), subject to the input box of eq. (4) and to the
paper's speed "state saturation" ``v_min <= V_k <= v_max`` (k = 1..N) as a soft
quadratic penalty, and, given the predicted positions of other vehicles
(``others``), a soft separation penalty that keeps ``sep_min_m`` (d_min) from
them. Solvers (:func:`solve`):

* ``"newton"`` (default): projected Newton with the exact Hessian by a Riccati
  recursion; the box exactly.
* ``"costate"``: the paper's gradient method with costates and the KKT penalty
  of eq. (5)-(6) for the box.

``reference.solve_reference`` (scipy L-BFGS-B, pure numpy) is an independent
check for tests and benchmarks; it is not imported here.

Usage (``solve``, ``shift_inputs``, ``warmup`` from :mod:`.solver`, ``NMPTCProblem`` from :mod:`.problem`)::

    problem = NMPTCProblem(horizon=50, ts=0.1, solver="newton")
    warmup()                                # JIT compile (or load) every kernel of a tick at start-up
    sol = solve(problem, x0, y_ref, warm)   # x0 (4,), y_ref (N+1, 2), warm (N, 2) | None
    u_cmd = sol.u[0]; warm = shift_inputs(sol.u)
    sol = solve(problem, x0, y_ref, warm, others)  # others (N+1, M, 2) | None, NaN = no prediction
    sol.min_separation_m                    # closest predicted approach to another vehicle

Its modules import only each other and the foundations (state, names, errors): no estimation, guidance,
transport or I/O. This ``__init__`` imports nothing, so that :mod:`.defaults` loads without numba.
"""
