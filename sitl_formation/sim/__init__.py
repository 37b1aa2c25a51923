"""The simulated world around the brains: each vehicle's true plant and sensors, the in-process simulator,
the clocks and the record of a flight. It imports the brain, the configuration and the in-memory bus; never a
real transport, a process host, analysis or the command line.
"""
