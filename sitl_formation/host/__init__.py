"""What the vehicle and ground processes share: opening a bus, readiness lines, the common arguments, and the
Linux-specific tuning behind one switch. It imports configuration, messages and transports; never analysis or
the command line.
"""
