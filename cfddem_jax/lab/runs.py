"""One run of a configuration in memory, with its case's summary (no output file)."""

from __future__ import annotations

from .. import cases
from ..config import Config
from ..simulation import init, make_step
from ..step import rollout


def run_case(cfg: Config):
    """(final state, frames, summary) of one in-memory run of ``cfg``."""
    state, params = init(cfg)
    final, frames = rollout(make_step(cfg), state, params, n_steps=cfg.n_steps, save_every=cfg.save_every)
    return final, frames, cases.summarize(cfg, final, frames)
