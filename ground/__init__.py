"""The ground process: clock master, tlog logger, supervisor, fault control, GCS bridge.

``python -m ground`` (started by ``sitl-formation run``) keeps the sim clock, logs every frame to the
tlog, supervises the vehicles, applies link faults and bridges the fleet to ground stations over UDP.
It imports :mod:`sitl_formation` and never the vehicle process (:mod:`vehicles`).
"""
