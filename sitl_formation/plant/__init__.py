"""The simulated airframe: the paper's point-mass model (eq. 1-2) and the sensors, own and radar. Pure numerics;
it imports only the state module and numba, never estimation, control, the brain or any I/O.
"""
