"""The command line and what it drives: the launcher of a multi-process run, the `sitl-formation` CLI, the
`link` client, the live monitor and the kernel precompile. The top of the package: it may import anything
below it; nothing in the package imports it.
"""
