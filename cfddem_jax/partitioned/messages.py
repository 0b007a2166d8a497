"""The messages a partitioned run exchanges, and their wire format.

Four kinds, all SI (m, s, kg, N):

* ``hello`` (fluid -> DEM, first): ``protocol`` (:data:`PROTOCOL`), ``units`` (``"SI"``), the
  configuration as JSON (``config``) and the DEM's coupling interval ``dt`` (s). The DEM answers
  with its own ``hello``: its ``protocol`` and ``units``, ``count`` (particles), ``dt_dem`` (s),
  ``time`` (s) and a ``name``. A different protocol or units on either side is refused
  (:func:`check_hello`) before anything is computed.
* ``advance`` (fluid -> DEM): ``to_time`` (s) and the :class:`cfddem_jax.step.Forcing` arrays
  ``u`` (N, 3) m/s, ``eps`` (N,), ``force`` (N, 3) N, ``beta`` (N,) kg/s, ``kick`` (N, 3) N s.
* ``particles`` (DEM -> fluid, the answer to ``advance`` and to ``state``): ``time`` (s, the
  DEM's own clock) and ``position`` (N, 3) m, ``velocity`` (N, 3) m/s, ``radius`` (N,) m, ``mass``
  (N,) kg, ``impulse`` (N, 3) N s (the drag impulse received over the last interval; zero before
  the first), ordered by particle id.
* ``error`` (either way): ``message``, the cause in one line; ``close`` (fluid -> DEM): stop.

On the wire (:func:`encode`, :func:`decode`) a message is a ZeroMQ multipart message: a UTF-8
JSON header ``{"kind", "fields": {...}, "arrays": [[name, dtype, shape], ...]}`` followed by one
frame per array, its bytes in C order.
"""

from __future__ import annotations

import json
from typing import Dict, List, Tuple

import numpy as np

PROTOCOL = 1
UNITS = "SI"
FORCING = ("u", "eps", "force", "beta", "kick")
PARTICLES = ("position", "velocity", "radius", "mass", "impulse")


class PartitionError(RuntimeError):
    """A partitioned run stopped: a side died, stopped answering, or refused the other."""


def hello(**fields) -> Tuple[str, Dict, Dict]:
    """A ``hello`` message; ``fields`` may claim other ``units`` (a DEM whose input is not SI)."""
    return "hello", {"protocol": PROTOCOL, "units": UNITS, **fields}, {}


def check_hello(fields: Dict, side: str) -> None:
    """Refuse a ``hello`` of another protocol or units (``side`` names who sent it)."""
    if fields.get("protocol") != PROTOCOL:
        raise PartitionError(f"the {side} speaks protocol {fields.get('protocol')!r}, this side {PROTOCOL}: "
                             "run both sides from the same cfddem-jax version")
    if fields.get("units") != UNITS:
        raise PartitionError(f"the {side} uses units {fields.get('units')!r}, this side {UNITS!r}")


def encode(kind: str, fields: Dict, arrays: Dict[str, np.ndarray]) -> List[bytes]:
    arrays = {k: np.ascontiguousarray(v) for k, v in arrays.items()}
    head = dict(kind=kind, fields=fields, arrays=[[k, v.dtype.str, list(v.shape)] for k, v in arrays.items()])
    return [json.dumps(head).encode()] + [v.tobytes() for v in arrays.values()]


def decode(frames: List[bytes]) -> Tuple[str, Dict, Dict[str, np.ndarray]]:
    try:
        head = json.loads(frames[0].decode())
        specs = head["arrays"]
        if len(specs) != len(frames) - 1:
            raise ValueError(f"{len(specs)} arrays announced, {len(frames) - 1} sent")
        arrays = {name: np.frombuffer(buf, dtype=np.dtype(dt)).reshape(shape)
                  for (name, dt, shape), buf in zip(specs, frames[1:])}
        return head["kind"], head.get("fields", {}), arrays
    except (ValueError, KeyError, TypeError, IndexError, UnicodeDecodeError) as err:
        raise PartitionError(f"a malformed message arrived ({err})") from None
