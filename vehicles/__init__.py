"""The UAV process: one vehicle's plant, sensors, brain, links and clock.

Not built yet: the multi-process stack is issue 3 ("Multi-process SITL"). Until
then every vehicle flies in one process with ``sitl-formation simulate``.
"""
