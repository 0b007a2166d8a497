"""Ready-made cases: ``get(name)`` gives a validated :class:`~cfddem_jax.config.Config`.

Each case also has a summary (what ``cfddem run CASE --json`` prints), built from the final state
and the saved frames. :mod:`.registry` holds the registry; :mod:`.builtin` and
:mod:`.fluidized_bed` register the cases.
"""

from . import builtin, fluidized_bed  # noqa: F401  (importing them registers their cases)
from .builtin import hindered_settling_measurement, packed_solid_fraction
from .registry import (DEFAULT, SUMMARY_UNITS, Case, cases_of_namespace, common_summary, describe, get, names,
                       namespace, parameters, register, split_parameters, summarize, unit)

__all__ = ["DEFAULT", "Case", "cases_of_namespace", "common_summary", "describe", "get", "names", "namespace", "parameters",
           "register", "split_parameters", "summarize", "unit", "SUMMARY_UNITS",
           "hindered_settling_measurement", "packed_solid_fraction"]
