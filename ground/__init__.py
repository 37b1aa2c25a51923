"""The ground process: clock master, tlog logger, supervisor, fault control, GCS bridge.

Not built yet: it comes with issue 3 ("Multi-process SITL") and issue 4 ("The
ground station"). Until then ``sitl-formation simulate`` writes the run folder.
"""
