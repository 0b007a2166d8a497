"""The ``cfddem`` command: ``cases``, ``run``, ``sweep``, ``info``, ``plot``, ``reference``, ``validate``, ``bench``,
``dem-serve``.

Errors in what the user asked for print one line on stderr
(``cfddem: error: KEY = VALUE: allowed range``) and exit with status 2; a
run stopped by a runtime check exits with status 1 and keeps the frames it
wrote. Ctrl-C, SIGTERM and SIGHUP keep what was written too (status 130, 143, 129:
cfddem_jax.interrupts); standard output that cannot be written ends a command with status 141
(a reader that left: ``| head -1``) or 1 (a full disk), without a traceback (STDOUT_CLOSED).
"""

from __future__ import annotations

import argparse
import errno
import json
import math
import os
import sys
import time

from . import compilation_cache, interrupts


# One sweep is one batched ensemble held in memory and compiled once: beyond this many members,
# several sweeps (each its own cross product) are the way to run them.
MAX_SWEEP_MEMBERS = 1024


def _parser():
    p = argparse.ArgumentParser(prog="cfddem", description="Differentiable CFD-DEM in JAX.")
    sub = p.add_subparsers(dest="command")
    sub.add_parser("cases", help="list the built-in cases")
    run = sub.add_parser("run", help="run a case and write HDF5 output (with an XDMF sidecar)")
    run.add_argument("case", nargs="?", default=None,
                     help="built-in case (default: small-cloud) or a case file FILE.toml (cfddem show CASE)")
    run.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                     help="override a config value, e.g. --set fluid.mu=0.01 (repeatable)")
    run.add_argument("--out", default=None, help="output file (default: output.path, cfddem-out.h5; without "
                     "--out a name that is taken becomes the next free one, cfddem-out-2.h5 ...)")
    run.add_argument("--t-end", type=float, default=None, metavar="S", help="end time in seconds")
    run.add_argument("--restart", default=None, metavar="FILE.h5",
                     help="continue the run stored in FILE.h5 from its last frame (the file grows)")
    run.add_argument("--json", action="store_true", help="print the summary as JSON on the last stdout line")
    run.add_argument("--force", action="store_true", help="replace an existing output file")
    run.add_argument("--quiet", action="store_true", help="no progress bar")
    run.add_argument("--dem", default=None, metavar="own|liggghts[:IN_FILE]",
                     help="a partitioned run (coupling.scheme serial unless set to parallel) with this DEM: our own, "
                          "or LIGGGHTS with an input file written for the case or IN_FILE (its particles are the "
                          "run's)")
    run.add_argument("--dem-process", action="store_true", help="run the DEM in a child process over ZeroMQ")
    run.add_argument("--dem-connect", default=None, metavar="ADDRESS",
                     help="use the DEM served at ADDRESS (tcp://host:port) by cfddem dem-serve")
    run.add_argument("--dem-timeout", type=float, default=120.0, metavar="S",
                     help="seconds to wait for the DEM side's answer to each interval before stopping (default "
                          "120; the start and the first interval, which compile, wait at least 300)")
    serve = sub.add_parser("dem-serve", help="serve a DEM for a partitioned cfddem run on another process/machine")
    serve.add_argument("--bind", required=True, metavar="ADDRESS", help="e.g. tcp://*:5555 or ipc:///tmp/dem")
    serve.add_argument("--dem", default="own", metavar="own|liggghts[:IN_FILE]")
    serve.add_argument("--timeout", type=float, default=60.0, metavar="S",
                       help="stop when the fluid side sends nothing for S seconds (default 60)")
    serve.add_argument("--quiet", action="store_true", help="no 'listening' line")
    serve.add_argument("--log", default=None, metavar="FILE", help="LIGGGHTS' log file (default: a temporary one)")
    show = sub.add_parser("show", help="print a built-in case as a TOML case file (every key, units, ranges)")
    show.add_argument("case", help="built-in case (cfddem cases)")
    show.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                      help="override a config value first (repeatable)")
    sweep = sub.add_parser("sweep", help="run a case for every combination of values as one batched ensemble")
    sweep.add_argument("case", help="built-in case or FILE.toml")
    sweep.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=V1,V2,...",
                       help="values of a traced constant or of a case parameter to sweep (or one value for all "
                            "members); repeatable: the members are the cross product, at most "
                            f"{MAX_SWEEP_MEMBERS}")
    sweep.add_argument("--replicas", type=int, default=1, metavar="R",
                       help="R members per combination, with particles.seed = 0, 1, ..., R-1 (default 1)")
    sweep.add_argument("--out", default="cfddem-sweep", metavar="DIR",
                       help="folder for member-NNN.h5/.xdmf and summary.json (default: cfddem-sweep)")
    sweep.add_argument("--t-end", type=float, default=None, metavar="S", help="end time in seconds")
    sweep.add_argument("--json", action="store_true", help="print the summaries as JSON on the last stdout line")
    sweep.add_argument("--force", action="store_true", help="replace earlier results in DIR")
    sweep.add_argument("--quiet", action="store_true", help="no progress bar")
    info = sub.add_parser("info", help="describe an output file")
    info.add_argument("file")
    plot = sub.add_parser("plot", help="side view of the particles over the fluid (PNG), or a movie")
    plot.add_argument("file")
    plot.add_argument("--time", type=float, default=None, help="time of the frame (default: last)")
    plot.add_argument("--out", default=None, help="PNG path (default: FILE with .png)")
    plot.add_argument("--color", default="radius", help="particle colour: radius | speed")
    plot.add_argument("--background", default="eps", help="fluid field behind: eps | speed")
    plot.add_argument("--movie", default=None, metavar="OUT.gif|OUT.mp4", help="write every frame as a movie")
    plot.add_argument("--force", action="store_true", help="replace an existing picture or movie")
    sub.add_parser("reference", help="print the configuration reference (Markdown)")
    val = sub.add_parser("validate", help="run the validation cases and write a report with figures")
    val.add_argument("--quick", action="store_true", help="reduced sizes (a few minutes; what the tests run)")
    val.add_argument("--out", default="validation-report", help="output folder (default: validation-report)")
    val.add_argument("--only", default=None, metavar="CASE[,CASE]",
                     help="only these sections: " + ", ".join(("single-sphere", "sphere-column", "packed-bed",
                                                               "packed-bed-inlet", "hindered-settling", "cloud",
                                                               "fluidized-bed")))
    val.add_argument("--peer", default=None, metavar="FILE.json",
                     help="add the comparison with DPMFoam that benchmarks/goldschmidt_peer.py wrote (read, not run)")
    val.add_argument("--force", action="store_true", help="replace a report already in the folder")
    bench = sub.add_parser("bench", help="throughput benchmarks (compile time reported separately)")
    kinds = bench.add_subparsers(dest="bench")
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--json", action="store_true", help="print the figures as JSON on the last stdout line")
    common.add_argument("--repeats", type=int, default=3, help="timed repetitions after the warm-up (median)")
    common.add_argument("--precision", default="float32", choices=("float32", "float64"))
    b = kinds.add_parser("dem", parents=[common], help="the peers' DEM settling column: particle-steps/s")
    src = b.add_mutually_exclusive_group(required=True)
    src.add_argument("--data", help="the column as CSV (benchmarks/peers/settle_data.py N PREFIX writes it and "
                     "LIGGGHTS' data file)")
    src.add_argument("--particles", type=int, help="make the column of about N spheres in memory")
    b.add_argument("--steps", type=int, default=2000, help="DEM steps of the whole run, timed once with every "
                   "compilation (default 2000; --repeats does not apply)")
    b = kinds.add_parser("goldschmidt", parents=[common], help="the DPMFoam Goldschmidt column: wall s per "
                         "simulated s")
    b.add_argument("--t-end", type=float, default=0.001, help="simulated seconds per repetition (default 0.001)")
    b.add_argument("--positions", default=None, help="initial centres CSV x,y,z (default: the tutorial's lattice "
                   "of 24,750 sites, made in memory)")
    b = kinds.add_parser("fluid", parents=[common], help="the VANS step alone at 64^3: cell-steps/s")
    b.add_argument("--cells", type=int, default=64)
    b.add_argument("--steps", type=int, default=10)
    b = kinds.add_parser("grad", parents=[common], help="value+gradient over value of a coupled rollout")
    b.add_argument("--substeps", type=int, default=1000, help="DEM substeps of the rollout (default 1000)")
    b.add_argument("--particles", type=int, default=None, help="spheres of the cloud (default 150, the small-cloud "
                   "case's; more scale its radii to keep its solid fraction and its stiffness to keep its "
                   "contact time)")
    b.add_argument("--wrt", default="drag", choices=("drag", "all"),
                   help="differentiate with respect to the drag constants (default) or every constant")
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


def cmd_show(args) -> int:
    from . import cases
    from .casefile import to_toml
    from .config import ConfigError, with_updates

    try:
        params, updates = cases.split_parameters(args.case, _updates(argparse.Namespace(sets=args.sets, t_end=None,
                                                                                       out=None)))
        cfg = with_updates(cases.get(args.case, params), updates)
    except (ConfigError, _UsageError, KeyError) as err:
        return _fail(str(err).strip("'\""))
    built = args.case if cases.parameters(args.case) else None
    sys.stdout.write(to_toml(cfg, built, params, overrides={k for k, _ in updates}))
    return 0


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


def _prepare(args):
    """(cfg, state, params, writer, n_steps) for a new run or a restart; raises on bad input."""
    from . import cases
    from .config import ConfigError, particle_count, with_updates
    from .output import Writer, read_config, restore_state
    from .paths import check_result, sidecar_path
    from .simulation import init

    if args.restart is None:
        if args.case and args.case.endswith(".toml"):
            from .casefile import read_toml

            cfg = with_updates(read_toml(args.case), _updates(args))
        else:
            name = args.case or cases.DEFAULT
            params, updates = cases.split_parameters(name, _updates(args))
            cfg = with_updates(cases.get(name, params), updates)
        if particle_count(cfg) == 0 and cfg.particles.packing == "random":
            raise ConfigError("particles.count", 0, "must be >= 1 for cfddem run (its output holds particles); "
                              "a fluid-only run goes from a script: cfddem_jax.rollout")
        if not (args.out or args.force) and _taken(cfg.output.path):
            # Without --out a repeated command must not stop at its own earlier result: the next free name
            # (whose sidecar is free too: the sidecar is part of the output).
            taken = next(p for p in (cfg.output.path, sidecar_path(cfg.output.path)) if os.path.lexists(p))
            cfg = with_updates(cfg, {"output.path": _free_name(cfg.output.path)})
            if not args.quiet:
                print(f"cfddem: {taken} exists (kept); writing {cfg.output.path} (--out FILE names the output, "
                      f"--force replaces it)", file=sys.stderr)
        # Before anything is computed: a folder, a device, an .xdmf name, a file or sidecar that is
        # there without --force.
        check_result(cfg.output.path, force=args.force, option="--out" if args.out else "output.path")
        if (args.dem or args.dem_process or args.dem_connect) and cfg.coupling.scheme == "monolithic":
            cfg = with_updates(cfg, {"coupling.scheme": "serial"})
        coupled = _partitioned(args, cfg)
        writer = None
        try:
            state, params = (coupled.state, coupled.params) if coupled is not None else init(cfg)
            writer = Writer(cfg.output.path, cfg, state, force=args.force)
            writer.append(state)
        except BaseException:
            if writer is not None:
                writer.discard()  # a file without a frame would only block the next run
            if coupled is not None:
                coupled.close()
            raise
        return cfg, state, params, writer, cfg.n_steps, coupled
    if args.sets or args.out or args.case or args.force:
        raise _UsageError("--restart continues a file as it was written: only --t-end, --json and --quiet "
                          "may be given with it")
    cfg = read_config(args.restart)
    if args.dem or args.dem_process or args.dem_connect or cfg.coupling.scheme != "monolithic":
        raise _UsageError("--restart continues a monolithic run only: a partitioned run's DEM state lives in "
                          "the DEM")
    if args.t_end is not None:
        cfg = with_updates(cfg, {"time.t_end": args.t_end})
    cfg = with_updates(cfg, {"output.path": args.restart})
    state, params = restore_state(args.restart, cfg)
    remaining = int(round((cfg.time.t_end - float(state.time)) / cfg.time.dt))
    if remaining < 1:
        last = f"the file's last frame at t = {float(state.time):.6g} s"
        if args.t_end is not None:
            raise _UsageError(f"--t-end {args.t_end:g}: must be later than {last}")
        raise _UsageError(f"{args.restart} is complete ({last} is its time.t_end); pass a later --t-end to "
                          f"continue it")
    writer = Writer(args.restart, cfg, state, append=True)
    writer.update_config(cfg)
    return cfg, state, params, writer, remaining, None


def _taken(path: str) -> bool:
    """Whether a run's file ``path`` or its sidecar is there (a link to nothing too)."""
    from .paths import sidecar_path

    return os.path.lexists(path) or os.path.lexists(sidecar_path(path))


def _free_name(path: str) -> str:
    """``RUN-2.h5``, ``RUN-3.h5``, ...: the first beside ``path`` that is not :func:`_taken`."""
    root, ext = os.path.splitext(path)
    k = 2
    while _taken(f"{root}-{k}{ext}"):
        k += 1
    return f"{root}-{k}{ext}"


def _partitioned(args, cfg):
    """The :class:`~cfddem_jax.partitioned.Coupled` run of a partitioned ``cfg``; None for a monolithic one."""
    if cfg.coupling.scheme == "monolithic":
        return None
    if args.dem_process and args.dem_connect:
        raise _UsageError("--dem-process starts a DEM, --dem-connect uses a running one: give one of them")
    if args.dem and args.dem_connect:
        raise _UsageError("--dem-connect uses the DEM that cfddem dem-serve --dem runs there: leave out --dem")
    if not args.dem_timeout > 0:
        raise _UsageError(f"--dem-timeout {args.dem_timeout}: must be > 0 seconds")
    from .partitioned import Coupled, link_for
    from .partitioned.transport import STARTUP

    if args.dem_connect and not args.quiet:
        print(f"cfddem: connecting to the DEM at {args.dem_connect} (cfddem dem-serve --bind ... there); the start "
              f"waits up to {max(args.dem_timeout, STARTUP):g} s", file=sys.stderr)
    log = None
    if (args.dem or "").startswith("liggghts") and not (args.dem_process or args.dem_connect):
        # LIGGGHTS ends this process on an error (no message of ours then): its log says why.
        log = os.path.abspath(cfg.output.path) + ".liggghts.log"
        if not args.quiet:
            print(f"cfddem: LIGGGHTS runs in this process and logs to {log} (--dem-process to keep its errors "
                  "apart)", file=sys.stderr)
    link = link_for(args.dem or "own", process=args.dem_process, connect=args.dem_connect, timeout=args.dem_timeout,
                    log=log)
    return Coupled(cfg, link)  # which closes the link if it cannot start


def _close_writer(writer, complete: bool) -> str:
    """Close ``writer``: '' when done, else the one line that says its file could not be put in
    place and where its frames are kept."""
    from .output import OutputError

    try:
        writer.close(complete=complete)
    except (OutputError, OSError) as err:
        return str(err)
    return ""


def cmd_run(args) -> int:
    from . import cases
    from .config import ConfigError
    from .output import OutputError
    from .partitioned import PartitionError

    wall0 = time.perf_counter()
    try:
        cfg, state, params, writer, n_steps, coupled = _prepare(args)
    except (ConfigError, OutputError, _UsageError, PartitionError) as err:
        return _fail(str(err))
    except OSError as err:
        where = getattr(err, "filename", None)
        return _fail(f"cannot write the output: {err.strerror or err}" + (f" ({where})" if where else ""))

    import jax
    from tqdm import tqdm

    from .simulation import make_step
    from .step import SimulationError, advance_chunk, check, frame_of

    if coupled is None:
        step = make_step(cfg)

        def advance(state, n):
            return advance_chunk(step, state, params, n)
    else:
        def advance(state, n):
            return coupled.advance(n)
    frames = [frame_of(state)]
    bar = tqdm(total=n_steps, unit="step", file=sys.stderr, disable=args.quiet,
               desc=f"{cfg.name}", dynamic_ncols=True)
    try:
        for n in _chunks(n_steps, cfg.save_every):
            interrupts.check()  # a Ctrl-C that a callback swallowed stops the run here
            state = advance(state, n)
            check(state, cfg)  # before writing: a frame that failed a check is not kept
            writer.append(state)
            frames.append(frame_of(state))
            bar.update(n)
            bar.set_postfix_str(f"t={float(state.time):.3f} s", refresh=False)
    except (SimulationError, PartitionError) as err:
        bar.close()
        kept = _close_writer(writer, complete=False) or f"{writer.frames} frames kept in {writer.written_path}"
        print(f"cfddem: stopped: {err}; {kept}", file=sys.stderr)
        return 1
    except KeyboardInterrupt as err:
        bar.close()
        kept = _close_writer(writer, complete=False) or f"{writer.frames} frames kept in {writer.written_path}"
        print(f"cfddem: {interrupts.describe(err)}; {kept}", file=sys.stderr)
        return interrupts.status(err)
    except OSError as err:
        bar.close()
        failed_on = writer.written_path
        _close_writer(writer, complete=False)
        return _fail(f"writing {failed_on} failed: {err.strerror or err}; {writer.frames} frames kept in "
                     f"{writer.written_path}", 1)
    finally:
        if coupled is not None:
            coupled.close()  # after the message: a DEM that hangs is not waited for
    bar.close()
    unplaced = _close_writer(writer, complete=True)
    if unplaced:  # the run's file could not be put in place: it is kept beside it
        return _fail(unplaced, 1)
    wall = time.perf_counter() - wall0

    stacked = jax.tree_util.tree_map(lambda *xs: jax.numpy.stack(xs), *frames)
    summary = cases.summarize(cfg, state, stacked)
    summary["wall_time_s"] = wall
    if coupled is not None:
        tm = coupled.timing
        summary.update(scheme=coupled.scheme, dem=coupled.remote.get("name"), fluid_s=tm.fluid, dem_wait_s=tm.wait,
                       exchange_s=tm.exchange)
    summary["output"] = writer.written_path
    summary["frames"] = writer.frames
    if writer.displaced:
        print(f"cfddem: warning: another run wrote {cfg.output.path} while this one ran; left it as it is, this "
              f"run's frames are in {writer.written_path}", file=sys.stderr)
    if summary["eps_floor_hits"]:
        print(f"cfddem: warning: voidage clamped at coupling.eps_floor = {cfg.coupling.eps_floor} in "
              f"{summary['eps_floor_hits']} cell-steps", file=sys.stderr)
    print(f"wrote {writer.frames} frames ({float(state.time):.4g} s simulated, {wall:.1f} s wall) "
          f"to {writer.written_path} (ParaView: {writer.sidecar})")
    if args.json:
        print(json.dumps(_jsonable(summary)))
    else:
        for key, value in summary.items():
            u = cases.unit(key) if key in cases.SUMMARY_UNITS else ""
            print(f"  {key}: {value}{' ' + u if u else ''}")
    return 0


def _split_values(text: str):
    """``"0.01,0.02"`` -> ["0.01", "0.02"]; commas inside parentheses belong to a tuple value."""
    out, depth, current = [], 0, ""
    for ch in text:
        depth += ch in "([" and 1 or (-1 if ch in ")]" else 0)
        if ch == "," and depth == 0:
            out.append(current.strip())
            current = ""
        else:
            current += ch
    out.append(current.strip())
    return [v for v in out if v]


def _sweep_members(args):
    """(fixed updates, [{key: value} per member]) from --set KEY=V1,V2 and --replicas."""
    import itertools

    fixed, swept = [], []
    for item in args.sets:
        if "=" not in item:
            raise _UsageError(f"--set {item!r}: expected KEY=V1,V2,..., e.g. --set fluid.mu=0.01,0.02")
        key, text = (part.strip() for part in item.split("=", 1))
        values = _split_values(text)
        if not values:
            raise _UsageError(f"--set {item!r}: no values")
        if len(values) == 1:
            fixed.append((key, values[0]))
        else:
            swept.append((key, values))
    if args.replicas < 1:
        raise _UsageError(f"--replicas {args.replicas}: must be >= 1")
    members = [dict(zip([k for k, _ in swept], combo)) for combo in itertools.product(*[v for _, v in swept])]
    if args.replicas > 1:
        members = [{**m, "particles.seed": str(r)} for m in members for r in range(args.replicas)]
    if len(members) > MAX_SWEEP_MEMBERS:
        counts = " x ".join(str(len(v)) for _, v in swept) + (f" x {args.replicas} replicas" if args.replicas > 1 else "")
        raise _UsageError(f"--set: {len(members)} members ({counts}): more than {MAX_SWEEP_MEMBERS} in one sweep; "
                          f"split it into several sweeps")
    if args.t_end is not None:
        fixed.append(("time.t_end", args.t_end))
    return fixed, members


def _sweep_configs(case: str, fixed, members):
    """Each member's validated configuration: a built-in case with its own parameters (``NAMESPACE.KEY``,
    which may be swept too: each member builds the case anew) or a case file, then the fixed and the
    member's configuration keys."""
    from . import cases
    from .config import with_updates

    if case.endswith(".toml"):
        from .casefile import read_toml

        base = with_updates(read_toml(case), fixed)
        return [with_updates(base, m) for m in members]
    case_fixed, fixed = cases.split_parameters(case, fixed)
    configs = []
    for m in members:
        case_member, rest = cases.split_parameters(case, list(m.items()))
        configs.append(with_updates(cases.get(case, {**case_fixed, **case_member}), fixed + rest))
    return configs


def _check_sweep_folder(folder: str, force: bool):
    from .output import OutputError

    if os.path.exists(folder) and not os.path.isdir(folder):
        raise OutputError(f"--out {folder} is a file, not a folder")
    earlier = [f for f in os.listdir(folder) if f.endswith((".h5", ".xdmf", ".json"))] if os.path.isdir(folder) else []
    if earlier and not force:
        raise OutputError(f"--out {folder} already holds results ({earlier[0]}, ...); pass --force to replace "
                          f"them or --out to write elsewhere")
    parent = os.path.dirname(os.path.abspath(folder))
    if not os.path.isdir(parent):
        raise OutputError(f"--out {folder}: the folder {parent} does not exist")
    os.makedirs(folder, exist_ok=True)
    if not os.access(folder, os.W_OK):
        raise OutputError(f"--out {folder}: the folder cannot be written")


def cmd_sweep(args) -> int:
    from . import cases
    from .config import ConfigError, particle_count
    from .output import OutputError

    wall0 = time.perf_counter()
    try:
        fixed, members = _sweep_members(args)
        configs = _sweep_configs(args.case, fixed, members)
        base = configs[0]
        if particle_count(base) == 0 and base.particles.packing == "random":
            raise ConfigError("particles.count", 0, "must be >= 1 for cfddem sweep (its output holds particles)")
        _check_sweep_folder(args.out, args.force)
    except (ConfigError, OutputError, _UsageError, KeyError, OSError) as err:
        return _fail(str(err).strip("'\""))

    import jax
    import numpy as np
    from tqdm import tqdm

    from .output import Writer
    from .simulation import ensemble_of, make_step
    from .step import SimulationError, advance_chunk, check, frame_of, member_mesh

    try:
        state, params = ensemble_of(configs)
    except ConfigError as err:
        swept = sorted({k for m in members for k in m} - {k for k, _ in cases.split_parameters(
            args.case, [(k, v) for m in members for k, v in m.items()])[1]}) if not args.case.endswith(".toml") else []
        hint = (f" (the case parameter {', '.join(swept)} changes it: values that change a shape run as separate "
                f"sweeps or runs)" if swept else "")
        return _fail(str(err) + hint)
    step = make_step(base)
    n_members = len(members)
    devices = int(member_mesh(n_members).devices.size)
    paths = [os.path.join(args.out, f"member-{m:03d}.h5") for m in range(n_members)]

    def member(tree, m):
        return jax.tree_util.tree_map(lambda x: np.asarray(x)[m], jax.device_get(tree))

    writers = []
    try:
        for m, (p, c) in enumerate(zip(paths, configs)):
            writers.append(Writer(p, c, member(state, m), force=args.force))
            writers[-1].append(member(state, m))
    except (OSError, OutputError) as err:
        for w in writers:  # nothing is computed yet: no member's file is left to block the next sweep
            w.discard()
        return _fail(f"cannot write the members' files in {args.out}: {getattr(err, 'strerror', None) or err}")
    frames = [frame_of(state)]
    bar = tqdm(total=base.n_steps, unit="step", file=sys.stderr, disable=args.quiet, dynamic_ncols=True,
               desc=f"{base.name} x{n_members} on {devices} device{'s' if devices > 1 else ''} (compiling)")
    chunk_s = []
    kept = host = jax.device_get(state)  # the state of the last frame written
    interrupted = None
    try:
        for n in _chunks(base.n_steps, base.save_every):
            interrupts.check()  # a Ctrl-C that a callback swallowed stops the sweep here
            t0 = time.perf_counter()
            state = advance_chunk(step, state, params, n)
            host = jax.device_get(state)
            chunk_s.append(time.perf_counter() - t0)
            check(state, base)  # before writing: a frame that failed a check is not kept
            frames.append(frame_of(state))
            for m, w in enumerate(writers):
                w.append(member(host, m))
            kept = host
            bar.set_description(f"{base.name} x{n_members} on {devices} device{'s' if devices > 1 else ''}")
            bar.update(n)
    except (SimulationError, OSError) as err:
        bar.close()
        for w in writers:
            try:
                w.close(complete=False)
            except OSError:
                pass
        if isinstance(err, OSError):
            return _fail(f"writing the members' files in {args.out} failed: {err.strerror or err}; "
                         f"{writers[0].frames} frames of each member kept there", 1)
        print(f"cfddem: stopped: {err}; {writers[0].frames} frames of each member kept in {args.out}",
              file=sys.stderr)
        return 1
    except KeyboardInterrupt as err:
        interrupted = err  # the members' summaries so far are still written below
    bar.close()
    for w in writers:
        w.close(complete=interrupted is None)
    wall = time.perf_counter() - wall0
    if min(w.frames for w in writers) == len(frames):  # interrupted after the last frame was written
        kept = host
    frames = frames[:min(w.frames for w in writers)]  # or before: the summaries are of what every file holds
    stacked = jax.tree_util.tree_map(lambda *xs: np.stack([np.asarray(x) for x in xs], axis=1), *frames)
    host = kept
    out = []
    for m, (cfg, path) in enumerate(zip(configs, paths)):
        summary = cases.summarize(cfg, member(host, m), member(stacked, m))
        summary["output"] = writers[m].written_path
        if writers[m].displaced:
            print(f"cfddem: warning: another run wrote {path} while this one ran; left it as it is, this "
                  f"member's frames are in {writers[m].written_path}", file=sys.stderr)
        out.append({"set": {k: _number(v) for k, v in members[m].items()}, "summary": _jsonable(summary)})
    later = sorted(chunk_s[1:])
    compile_s = chunk_s[0] - (later[len(later) // 2] * _chunks(base.n_steps, base.save_every)[0] / base.save_every
                              if later else 0.0) if chunk_s else float("nan")
    result = {"members": out, "devices": devices, "compile_s": max(compile_s, 0.0), "wall_s": wall,
              "complete": interrupted is None}
    if interrupted is not None:
        result["stopped"] = interrupts.describe(interrupted)
        result["time"] = float(np.max(np.asarray(kept.time)))
    from .paths import write_text

    try:
        write_text(os.path.join(args.out, "summary.json"), json.dumps(_jsonable(result), indent=1))
    except OSError as err:
        print(f"cfddem: error: cannot write {args.out}/summary.json ({err.strerror or err}); the summaries follow "
              f"on stdout", file=sys.stderr)
        print(json.dumps(_jsonable(result)))
        return 1
    if interrupted is not None:
        print(f"cfddem: {interrupts.describe(interrupted)}; {writers[0].frames} frames of each member kept in "
              f"{args.out}, their summaries so far in {args.out}/summary.json", file=sys.stderr)
        return interrupts.status(interrupted)
    print(f"ran {n_members} members of {base.name} on {devices} device(s) in {wall:.1f} s wall; results in "
          f"{args.out}/ (member-NNN.h5, summary.json)")
    if args.json:
        print(json.dumps(result))
    else:
        for item in out:
            print(f"  {item['set']}: " + ", ".join(f"{k}={v:.6g}" for k, v in item["summary"].items()
                                                   if isinstance(v, float)))
    return 0


def _number(text):
    for kind in (int, float):
        try:
            return kind(text)
        except (TypeError, ValueError):
            continue
    return text


def _jsonable(obj):
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def cmd_info(args) -> int:
    from .output import OutputError, read

    try:
        data = read(args.file)
    except OutputError as err:
        return _fail(str(err))
    attrs = data["attrs"]
    cfg = json.loads(attrs["config"])  # valid JSON, an object: read() checks it
    t = data["time"]
    lines = [f"file: {args.file}"]
    lines.append(f"case: {attrs.get('case')}  written by cfddem {attrs.get('cfddem_version')} "
                 f"(format {attrs.get('format_version')}, {attrs.get('created')})")
    lines.append(f"particles: {len(data['radius'])}  radius {data['radius'].min():.4g}..{data['radius'].max():.4g} m"
                 if len(data["radius"]) else "particles: 0")
    try:  # all lines first: a configuration that lacks a key gives one line, not half a description
        dom = cfg["domain"]
        column = (f", a cylinder of diameter {dom['diameter']} m" if dom.get("shape", "box") == "cylinder" else "")
        lines.append(f"domain: {tuple(dom['size'])} m on {tuple(dom['cells'])} cells{column}, faces "
                     + " ".join(f"{k}={dom[k]}" for k in ("x_lo", "x_hi", "y_lo", "y_hi", "z_lo", "z_hi")))
        lines.append(f"fluid: rho {cfg['fluid']['rho']} kg/m^3, mu {cfg['fluid']['mu']} Pa s;  drag: "
                     f"{cfg['drag']['law']} ({cfg['drag']['slip']});  coupling: two_way={cfg['coupling']['two_way']}, "
                     f"substeps={cfg['coupling']['substeps']}, drag {cfg['coupling'].get('drag', 'explicit')}, "
                     f"model {cfg['coupling'].get('formulation', 'A')}, "
                     f"scheme {cfg['coupling'].get('scheme', 'monolithic')}")
        lines.append(f"frames: {len(t)}  time: {t[0]:.4g} .. {t[-1]:.4g} s  (dt {cfg['time']['dt']} s)"
                     if len(t) else "frames: 0")
    except (KeyError, TypeError, AttributeError) as err:
        missing = (f"lacks the key {err.args[0]!r}" if isinstance(err, KeyError) and err.args
                   else f"is malformed ({err})")
        return _fail(f"{args.file}: its config attribute {missing}; it is not a configuration this cfddem reads")
    print("\n".join(lines))
    return 0


def cmd_plot(args) -> int:
    import subprocess

    from . import plot
    from .output import OutputError
    from .paths import check_output, identity

    def target(path, option):
        """``path`` checked (never the input file, even with --force), and its identity now: the
        picture replaces only the file found here (another job's written meanwhile is kept)."""
        try:
            same = os.path.samefile(path, args.file)
        except (OSError, ValueError):  # one of them missing (the input's own errors come from reading it)
            same = False
        if same:
            raise OutputError(f"{option} {path}: is the input file {args.file}; name another file for the "
                              f"{'movie' if option == '--movie' else 'picture'}")
        out = check_output(path, force=args.force, option=option)
        return out, identity(out)

    out, option = None, "--movie" if args.movie is not None else "--out"
    try:
        if args.movie is not None:
            out, found = target(args.movie, option)
            written = plot.movie(args.file, out, color=args.color, background=args.background, found=found)
        else:
            plot.check_time(args.file, args.time)  # the inputs first, then where the picture goes
            out, found = target(args.out if args.out is not None else os.path.splitext(args.file)[0] + ".png",
                                option)
            written = plot.side_view(args.file, time=args.time, color=args.color, background=args.background,
                                     out=out, found=found)
    except (OutputError, ValueError) as err:
        return _fail(str(err))
    except (OSError, subprocess.CalledProcessError) as err:  # a full disk, ffmpeg failing: no file is left
        why = err.strerror if isinstance(err, OSError) and err.strerror else str(err).splitlines()[0]
        return _fail(f"{option} {out}: cannot write it ({why}); nothing written", 1)
    except KeyboardInterrupt as err:  # Ctrl-C, SIGTERM, SIGHUP: the partial picture or movie is removed
        print(f"cfddem: {interrupts.describe(err)}; nothing written" + (f" to {out}" if out else ""),
              file=sys.stderr)
        return interrupts.status(err)
    if written != out:
        print(f"cfddem: warning: another job wrote {out} while this one drew; left it as it is, this "
              f"{'movie' if args.movie is not None else 'picture'} is in {written}", file=sys.stderr)
    print(f"wrote {written}")
    return 0


def cmd_reference(args) -> int:
    from .casefile import reference_markdown

    sys.stdout.write(reference_markdown())
    return 0


def cmd_validate(args) -> int:
    import shutil
    import tempfile

    from .lab import report, validation
    from .paths import OutputError, check_folder

    only = None
    if args.only is not None:  # an empty --only names no section; it is not "all of them"
        only = [x.strip() for x in args.only.split(",") if x.strip()]
        if not only:
            return _fail(f"--only {args.only!r}: name at least one section; known: {', '.join(validation.SECTIONS)}")
        unknown = [x for x in only if x not in validation.SECTIONS]
        if unknown:
            return _fail(f"--only {','.join(unknown)}: unknown section; known: {', '.join(validation.SECTIONS)}")
    try:  # where the report goes, before any simulation: a file, a read-only folder, a full disk
        check_folder(args.out, option="--out")
    except OutputError as err:
        return _fail(str(err))
    if os.path.exists(os.path.join(args.out, "report.md")) and not args.force:
        return _fail(f"--out {args.out}: a report is already there; use --force to replace it")
    peer_section = None
    if args.peer:
        from .lab.peer import PeerFileError, read

        try:
            peer_section = read(args.peer)
        except PeerFileError as e:
            return _fail(f"--peer {e}")
    command = "cfddem validate" + (" --quick" if args.quick else "") + (f" --only {args.only}" if args.only else "") \
        + (f" --peer {args.peer}" if args.peer else "") + f" --out {args.out}"
    t0 = time.time()
    sections = validation.run_all(quick=args.quick, only=only)
    if peer_section is not None:
        sections.append(peer_section)
    wall = time.time() - t0
    made = not os.path.exists(args.out)
    try:
        path = report.write(sections, args.out, command, wall, args.quick)
    except OSError as err:  # after the simulations: the disk filled meanwhile, the folder went away...
        why = err.strerror or str(err)
        if made:  # the folder this command made, left empty by the failed report
            try:
                os.rmdir(args.out)
            except OSError:
                pass
        kept = None
        try:
            kept = tempfile.mkdtemp(prefix="cfddem-validate-")
            report.write(sections, kept, command, wall, args.quick)
        except OSError:
            if kept:
                shutil.rmtree(kept, ignore_errors=True)
            kept = None
        return _fail(f"--out {args.out}: cannot write the report there ({why}); nothing written there"
                     + (f"; the report is in {kept}" if kept else ", nor in the temporary folder"), 1)
    failed = [s.key for s in sections if not s.passed]
    print(f"{path}: " + ("all sections pass" if not failed else "FAIL in " + ", ".join(failed)))
    return 0 if not failed else 1


def cmd_bench(args) -> int:
    from .config import ConfigError
    from .lab import bench

    if args.bench is None:
        return _fail("bench: name one of dem, goldschmidt, fluid, grad (cfddem bench --help)")
    if args.repeats < 1:
        return _fail(f"--repeats {args.repeats}: must be >= 1")
    try:
        if args.bench == "dem":
            if args.steps < 1:
                return _fail(f"--steps {args.steps}: must be >= 1")
            if args.particles is not None and args.particles < 2:
                return _fail(f"--particles {args.particles}: must be >= 2")
            if args.data is not None and not os.path.exists(args.data):
                return _fail(f"--data {args.data}: no such file (give --particles N to make the column in memory, "
                             f"or write one with the source tree's benchmarks/peers/settle_data.py N PREFIX)")
            column = args.data if args.data is not None else args.particles
            r = bench.dem(column, steps=args.steps, precision=args.precision)
            line = (f"DEM column: {r['particles']} spheres, the whole run of {r['steps']} steps: "
                    f"{r['particle_steps_per_s']:.3g} particle-steps/s over {r['wall_s']:.1f} s, "
                    f"{r['total_s']:.1f} s with the first compilation ({r['compile_s']:.1f} s); per "
                    f"{r['window_steps']} steps: " + ", ".join(f"{x:.3g}" for x in r["window_rates"]))
        elif args.bench == "goldschmidt":
            path = args.positions
            if path is not None and not os.path.exists(path):
                return _fail(f"--positions {path}: no such file (leave it out for the tutorial's lattice)")
            if not args.t_end > 0:
                return _fail(f"--t-end {args.t_end:g}: must be positive")
            r = bench.goldschmidt(path, t_end=args.t_end, repeats=args.repeats, precision=args.precision)
            line = (f"Goldschmidt: {r['particles']} spheres, {r['fluid_steps']} fluid steps: "
                    f"{r['wall_per_sim_second']:.4g} wall-s per simulated s, "
                    f"{r['particle_fluid_steps_per_s']:.3g} particle-fluid-steps/s (compile {r['compile_s']:.1f} s)")
        elif args.bench == "fluid":
            r = bench.fluid(cells=args.cells, steps=args.steps, repeats=args.repeats, precision=args.precision)
            line = f"fluid {args.cells}^3: {r['cell_steps_per_s']:.3g} cell-steps/s (compile {r['compile_s']:.1f} s)"
        else:
            if args.particles is not None and not args.particles >= 1:
                return _fail(f"--particles {args.particles}: must be at least 1")
            if not args.substeps >= 1:
                return _fail(f"--substeps {args.substeps}: must be at least 1")
            r = bench.grad(substeps=args.substeps, particles=args.particles, repeats=args.repeats,
                           precision=args.precision, wrt=args.wrt)
            line = (f"gradient: {r['substeps']} substeps, {r['particles']} spheres: value {r['value_s']:.3f} s, "
                    f"value+grad {r['value_and_grad_s']:.3f} s, ratio {r['ratio']:.2f}")
    except (ConfigError, ValueError) as exc:
        return _fail(str(exc))
    print(line)
    if args.json:
        print(json.dumps(r))
    return 0


def cmd_dem_serve(args) -> int:
    from .partitioned import PartitionError, dem_factory, serve

    if not args.timeout > 0:
        return _fail(f"--timeout {args.timeout}: must be > 0 seconds")
    try:
        return serve(dem_factory(args.dem, log=args.log), args.bind, timeout=args.timeout, quiet=args.quiet)
    except KeyboardInterrupt as err:
        print(f"cfddem dem-serve: {interrupts.describe(err)}", file=sys.stderr)
        return interrupts.status(err)
    except PartitionError as err:
        return _fail(str(err), 1)
    except Exception as err:  # a bind that fails (address in use, bad address) and the like
        return _fail(f"dem-serve at {args.bind}: {err}", 1)


# The commands that simulate keep their compiled programs between runs (compilation_cache);
# bench does not, so that its compile times are a first run's.
CACHED_COMMANDS = ("run", "sweep", "validate", "dem-serve")


# Standard output that cannot be written ends a command without a traceback (main, and
# cfddem-calibrate's). A reader that left early (`cfddem cases | head -1`: EPIPE) ends it quietly
# with status 141, 128 + SIGPIPE, as SIGPIPE ends a C program (Python ignores SIGPIPE and gets
# BrokenPipeError instead); any other failure (a full disk: `cfddem reference > /full/ref.md`)
# says so in one line on stderr, status 1. The commands write stdout last, so the files they wrote
# are complete. What is still buffered then goes to os.devnull, so that Python's own flush at exit
# does not fail a second time (docs.python.org/3/library/signal.html#note-on-sigpipe).
STDOUT_CLOSED = 141


class StdoutError(Exception):
    """Standard output could not be written: ``error`` is the OSError; ``note`` is added to the
    message (what was done all the same). Not an OSError, so that no handler takes it for a failing
    output file."""

    def __init__(self, error: OSError):
        super().__init__(error)
        self.error = error
        self.note = ""


class _CheckedStdout:
    """``sys.stdout``, whose failures raise :class:`StdoutError` (``None``: stdout was closed when
    Python started, ``cfddem cases >&-``)."""

    def __init__(self, stream):
        self.stream = stream

    def __getattr__(self, name):
        return getattr(self.stream, name)

    def _do(self, name, *args):
        if self.stream is None:
            if name == "flush":
                return None
            raise StdoutError(OSError(errno.EBADF, os.strerror(errno.EBADF)))
        try:
            return getattr(self.stream, name)(*args)
        except OSError as err:
            raise StdoutError(err) from err

    def write(self, text):
        return self._do("write", text)

    def writelines(self, lines):
        return self._do("writelines", lines)

    def flush(self):
        return self._do("flush")


def _settle(stream) -> None:
    """Flush ``stream``; where that fails, point its file descriptor at os.devnull, for what is
    still buffered (a stream without a descriptor, a test's, is left as it is)."""
    try:
        stream.flush()
        return
    except (OSError, ValueError, AttributeError):
        pass
    try:
        fd = stream.fileno()
    except (OSError, ValueError, AttributeError):
        return
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, fd)
    finally:
        os.close(devnull)


def checked_stdout(prog: str, body) -> int:
    """``body()``'s exit status, with standard output that cannot be written handled as above
    STDOUT_CLOSED says; ``prog`` names the command in the message."""
    stdout = sys.stdout
    sys.stdout = _CheckedStdout(stdout)
    try:
        try:
            code = body()
        except SystemExit:  # argparse's, after --help
            sys.stdout.flush()
            raise
        sys.stdout.flush()  # what is still buffered goes now, while a failure can be told
        return code
    except (StdoutError, BrokenPipeError) as err:  # BrokenPipeError: past the check (stdout.buffer, stderr)
        sys.stdout = stdout
        return stdout_failed(prog, *((err.error, err.note) if isinstance(err, StdoutError) else (err,)))
    finally:
        sys.stdout = stdout


def stdout_failed(prog: str, error: OSError, note: str = "") -> int:
    """The exit status once writing standard output failed with ``error``, which is said on stderr
    (``note`` added) unless the reader left; what is still buffered will go to os.devnull."""
    if not isinstance(error, BrokenPipeError):
        try:
            print(f"{prog}: error: cannot write to standard output: {error.strerror or error}{note}",
                  file=sys.stderr)
        except OSError:
            pass
    for stream in (sys.stdout, sys.stderr):
        _settle(stream)
    return STDOUT_CLOSED if isinstance(error, BrokenPipeError) else 1


def main(argv=None) -> int:
    """The ``cfddem`` command's exit status (standard output that cannot be written: see STDOUT_CLOSED)."""
    return checked_stdout("cfddem", lambda: _command(argv))


def _command(argv) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    handler = {"cases": cmd_cases, "show": cmd_show, "run": cmd_run, "sweep": cmd_sweep, "info": cmd_info, "plot": cmd_plot,
               "reference": cmd_reference, "validate": cmd_validate, "bench": cmd_bench,
               "dem-serve": cmd_dem_serve}[args.command]
    try:
        with interrupts.as_interrupt():
            if args.command in CACHED_COMMANDS:
                compilation_cache.enable()
            code = handler(args)
            sys.stdout.flush()  # a failure shows here, while the command is known
            return code
    except StdoutError as err:
        if args.command == "run":  # which writes stdout once its output file is complete
            err.note = "; the run finished and its .h5 file is complete"
        raise
    except KeyboardInterrupt as err:  # while starting up (imports, compiling) or anywhere not handled nearer
        print(f"cfddem: {interrupts.describe(err)}", file=sys.stderr)
        return interrupts.status(err)


if __name__ == "__main__":
    sys.exit(main())
