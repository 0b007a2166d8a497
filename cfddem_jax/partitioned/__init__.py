"""Partitioned coupling: our fluid beside a separate DEM, exchanging data once per fluid step.

The reference architecture of CFD-DEM coupling: a coordinator (:class:`Coupled`) holds each
solver at the coupling time until the other arrives and exchanges the fluid's velocity, voidage
and pressure force (to the particles) and the particles' positions and drag impulse (to the
fluid), in the ``serial`` or ``parallel`` scheme (``coupling.scheme``). The DEM side is ours
(:class:`OwnDem`, for exact comparison with the monolithic step) or LIGGGHTS
(:class:`~cfddem_jax.partitioned.liggghts.LiggghtsDem`), in this process or in another one over
ZeroMQ (:mod:`cfddem_jax.partitioned.transport`, message format in
:mod:`cfddem_jax.partitioned.messages`).
"""

from .coordinator import Coupled, dem_factory, link_for
from .dem_side import OwnDem
from .messages import PROTOCOL, PartitionError
from .transport import InProcess, ZmqLink, serve, spawn

__all__ = ["Coupled", "InProcess", "OwnDem", "PROTOCOL", "PartitionError", "ZmqLink", "dem_factory", "link_for",
           "serve", "spawn"]
