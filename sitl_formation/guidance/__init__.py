"""Guidance: the leader's reference path, the formation slots and the desired outputs over the horizon. Pure
numerics; it imports the plant and the state module, never estimation, control, the brain or any I/O.
"""
