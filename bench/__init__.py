"""Benchmarks. Each module has ``run(quick: bool) -> list[dict]``; ``python -m bench`` runs them all
and prints one JSON object per line. Speed targets live here, never in timed tests."""
