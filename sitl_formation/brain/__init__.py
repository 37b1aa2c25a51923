"""The vehicle brain: one step per tick (sense, estimate, predict, guide, solve) and the warm-up of its kernels.
Pure: no I/O, no clock of its own. It imports the numerics, the configuration and the message types; never a
transport, the simulator, a process host, analysis or the command line.
"""
