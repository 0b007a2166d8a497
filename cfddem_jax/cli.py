"""The ``cfddem`` command: ``cases``, ``run``, ``info``.

Errors in what the user asked for print one line on stderr
(``cfddem: error: KEY = VALUE: allowed range``) and exit with status 2; a
run stopped by a runtime check exits with status 1 and keeps the frames it
wrote.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time


def _parser():
    p = argparse.ArgumentParser(prog="cfddem", description="Differentiable CFD-DEM in JAX.")
    sub = p.add_subparsers(dest="command")
    sub.add_parser("cases", help="list the built-in cases")
    run = sub.add_parser("run", help="run a case and write HDF5 output")
    run.add_argument("case", nargs="?", default=None, help="built-in case (default: cloud)")
    run.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                     help="override a config value, e.g. --set fluid.mu=0.01 (repeatable)")
    run.add_argument("--out", default=None, help="output file (default: cfddem-out.h5)")
    run.add_argument("--t-end", type=float, default=None, help="end time in seconds")
    run.add_argument("--json", action="store_true", help="print the summary as JSON on the last stdout line")
    run.add_argument("--force", action="store_true", help="replace an existing output file")
    run.add_argument("--quiet", action="store_true", help="no progress bar")
    info = sub.add_parser("info", help="describe an output file")
    info.add_argument("file")
    return p


class _UsageError(Exception):
    """A malformed argument (reported like a configuration error)."""


def _fail(message: str, code: int = 2):
    print(f"cfddem: error: {message}", file=sys.stderr)
    return code


def _updates(args):
    updates = []
    for item in args.sets:
        if "=" not in item:
            raise _UsageError(f"--set {item!r}: expected KEY=VALUE, e.g. --set fluid.mu=0.01")
        key, value = item.split("=", 1)
        updates.append((key.strip(), value.strip()))
    if args.t_end is not None:
        updates.append(("time.t_end", args.t_end))
    if args.out is not None:
        updates.append(("output.path", args.out))
    return updates


def cmd_cases(args) -> int:
    from . import cases

    width = max(len(n) for n in cases.names())
    for name in cases.names():
        mark = " (default)" if name == cases.DEFAULT else ""
        print(f"{name:<{width}}  {cases.describe(name)}{mark}")
    return 0


def _chunks(n_steps: int, save_every: int):
    full, rest = divmod(n_steps, save_every)
    return [save_every] * full + ([rest] if rest else [])


def cmd_run(args) -> int:
    from . import cases
    from .config import ConfigError, with_updates
    from .io import OutputError, Writer

    try:
        cfg = with_updates(cases.get(args.case or cases.DEFAULT), _updates(args))
    except (ConfigError, _UsageError) as err:
        return _fail(str(err))
    if os.path.exists(cfg.output.path) and not args.force:
        return _fail(f"output file {cfg.output.path} already exists; pass --force to replace it "
                     f"or --out to write elsewhere")

    import jax
    from tqdm import tqdm

    from .step import SimulationError, advance_chunk, check, frame_of, init, make_step

    wall0 = time.perf_counter()
    try:
        state, params = init(cfg)
    except ConfigError as err:
        return _fail(str(err))
    step = make_step(cfg)
    n_steps = cfg.n_steps
    try:
        writer = Writer(cfg.output.path, cfg, state, force=args.force)
    except OutputError as err:
        return _fail(str(err))
    frames = [frame_of(state)]
    writer.append(state)
    bar = tqdm(total=n_steps, unit="step", file=sys.stderr, disable=args.quiet,
               desc=f"{cfg.name}", dynamic_ncols=True)
    complete = False
    try:
        for n in _chunks(n_steps, cfg.save_every):
            state = advance_chunk(step, state, params, n)
            writer.append(state)
            check(state, cfg)
            frames.append(frame_of(state))
            bar.update(n)
            bar.set_postfix_str(f"t={float(state.time):.3f} s", refresh=False)
        complete = True
    except SimulationError as err:
        bar.close()
        writer.close(complete=False)
        print(f"cfddem: stopped: {err}; {writer.frames} frames kept in {writer.written_path}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        bar.close()
        writer.close(complete=False)
        print(f"cfddem: interrupted; {writer.frames} frames kept in {writer.written_path}", file=sys.stderr)
        return 130
    finally:
        bar.close()
    writer.close(complete=complete)
    wall = time.perf_counter() - wall0

    stacked = jax.tree_util.tree_map(lambda *xs: jax.numpy.stack(xs), *frames)
    summary = cases.summarize(cfg, state, stacked)
    summary["wall_time_s"] = wall
    summary["output"] = cfg.output.path
    summary["frames"] = writer.frames
    if summary["eps_floor_hits"]:
        print(f"cfddem: warning: voidage clamped at coupling.eps_floor = {cfg.coupling.eps_floor} in "
              f"{summary['eps_floor_hits']} cell-steps", file=sys.stderr)
    print(f"wrote {writer.frames} frames ({float(state.time):.4g} s simulated, {wall:.1f} s wall) "
          f"to {cfg.output.path}")
    if args.json:
        print(json.dumps(_jsonable(summary)))
    else:
        for key, value in summary.items():
            print(f"  {key}: {value}")
    return 0


def _jsonable(obj):
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def cmd_info(args) -> int:
    from .io import OutputError, read

    try:
        data = read(args.file)
    except OutputError as err:
        return _fail(str(err))
    attrs = data["attrs"]
    cfg = json.loads(attrs["config"])
    t = data["time"]
    print(f"file: {args.file}")
    print(f"case: {attrs.get('case')}  cfddem {attrs.get('cfddem_version')}  format {attrs.get('format_version')}")
    print(f"particles: {len(data['radius'])}  cells: {tuple(cfg['domain']['cells'])}")
    if len(t):
        print(f"frames: {len(t)}  time: {t[0]:.4g} .. {t[-1]:.4g} s")
    else:
        print("frames: 0")
    return 0


def main(argv=None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    handler = {"cases": cmd_cases, "run": cmd_run, "info": cmd_info}[args.command]
    return handler(args)


if __name__ == "__main__":
    sys.exit(main())
