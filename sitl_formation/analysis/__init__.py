"""Analysis of flights: metrics and summary.json, the paper's Table I, figures, experiments (a flight and its
twin, seeds), and a flight rebuilt from its logs. It imports the record, configuration and messages; never a
transport, a process host or the command line.
"""
