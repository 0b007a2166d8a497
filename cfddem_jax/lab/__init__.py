"""The lab: validation against references, the report, and the benchmark problems.

Built on top of the simulator: these modules import the core (configuration, cases, the step),
and nothing in the core imports them (``lint-imports`` checks it, contracts in pyproject.toml).
``cfddem validate`` and ``cfddem bench`` are their commands.
"""
