"""The configuration of a flight: the scenario's schema, its TOML loading and validation, and the packaged
scenarios. It imports the foundations and the guidance and control defaults it checks against; never the brain,
a transport, a process or analysis.
"""
