"""The UAV process: one vehicle's plant, sensors, brain, links and clock.

``python -m vehicles`` (one per UAV, started by ``sitl-formation run``) wires one
:class:`~sitl_formation.brain.vehicle.VehicleBrain` to its plant, sensors, buses and the
ground's clock. It imports :mod:`sitl_formation` and never the ground process
(:mod:`ground`) nor the analysis modules (metrics, reports, figures).
"""
