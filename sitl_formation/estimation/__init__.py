"""Estimation: the extended Kalman filters of a vehicle's own state and of its radar targets. Pure numerics;
it imports the plant and the state module, never guidance, control, the brain or any I/O.
"""
