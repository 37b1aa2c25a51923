"""Links between vehicles and the radio (fault) model.

* :mod:`.radio`: the seeded radio model of the v2v plane, per directed link:
  up or killed, loss probability, latency; changed at run time by link faults.
* :mod:`.memory`: the in-memory bus that :mod:`sitl_formation.sim.simulate` and the
  tests use, with the same radio model the multi-process stack applies.

Every transport imports the standard library, its own network library and :mod:`sitl_formation.limits` only: never a message type, the brain or anything above them.
"""
