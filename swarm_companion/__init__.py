"""`swarm-companion`, the one command line: every subcommand, and the only place that
turns the layers' errors (geo, world, models, companion, sitl_harness) into exit status 2.

Layers, each importing only those before it: geo < world < models < companion <
sitl_harness < swarm_companion (checked by import-linter, see pyproject.toml).
"""
