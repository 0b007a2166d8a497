"""Side-by-side benchmarks against the peers, measured in one session; writes docs/performance.md.

Runs ``cfddem bench dem`` (N = 20,000 column, the whole settle of ``--dem-steps``, compilation
included) and ``cfddem bench goldschmidt`` alternating with LIGGGHTS (``peers/liggghts/run_settle.sh``)
and DPMFoam (``peers/openfoam/run_goldschmidt.sh``)
where those are installed: A B A B ..., ``--rounds`` times, each in its own process, so both
see the same machine. The DEM column runs at equal resources, once per count in ``--cores``: ours
under ``taskset`` on that many cores, LIGGGHTS with as many MPI ranks under the same ``taskset``;
the figure compared is each process's whole wall time (start-up, compilation, the run). The
Goldschmidt column likewise, DPMFoam with as many MPI ranks (its mesh decomposed along y), wall
time per simulated second of the loop. Then ``bench fluid``, ``bench grad``, and the DEM cost per particle-step
from 5,000 to 160,000 spheres (a PNG). Medians and ratios go to the Markdown report with the
machine (CPU, cores, jax version), between the current figures (``performance_current.md``, its
table generated from the benchmarks' JSON records by ``current_table.py``, run again at the end)
and the notes (``performance_notes.md``, written by hand); the raw figures to a JSON file beside it.

    python benchmarks/compare.py [--peers benchmarks/peers] [--rounds 3] [--cores 1,2] [--out docs/performance.md]
        [--scaling 5000,10000,20000,40000,80000,160000] [--from-json docs/performance.json]
    python benchmarks/compare.py --only dem [--cores 1,2] [--rounds 3]   # the equal-cores DEM table alone
    python benchmarks/compare.py --only goldschmidt [--cores 1,2] [--rounds 3]   # Goldschmidt beside DPMFoam alone
"""

import argparse
import datetime
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time

import current_table  # a sibling script
from current_table import by_cores, median

from cfddem_jax.paths import write_text

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)


def run(cmd, cwd=None, env=None):
    t0 = time.perf_counter()
    p = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True)
    if p.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({p.returncode}):\n{p.stdout[-2000:]}\n{p.stderr[-2000:]}")
    return p.stdout, time.perf_counter() - t0


def pinned(cores):
    """The command prefix that keeps a process (and its threads and children) on ``cores`` cores."""
    return ["taskset", "-c", f"0-{cores - 1}"] if cores else []


def ours(kind, *args, cores=None):
    out, wall = run([*pinned(cores), sys.executable, "-m", "cfddem_jax.cli", "bench", kind, "--json", *args], cwd=ROOT)
    return dict(json.loads(out.strip().splitlines()[-1]), process_wall_s=wall)


def liggghts(peers, n, steps, cores=1):
    out, _ = run([*pinned(cores), "bash", os.path.join(peers, "liggghts", "run_settle.sh"), str(n), str(steps),
                  str(cores)])
    m = re.search(r"(\d+) spheres, (\d+) steps, (\d+) ranks, ([0-9.]+) s, ([0-9.e+]+) particle-steps/s", out)
    windows = re.search(r"windows of (\d+) steps: (.*)", out)
    process = re.search(r"process wall ([0-9.]+) s", out)
    return dict(particles=int(m.group(1)), steps=int(m.group(2)), ranks=int(m.group(3)), cores=cores,
                wall_s=float(m.group(4)), process_wall_s=float(process.group(1)),
                particle_steps_per_s=float(m.group(5)), window_steps=int(windows.group(1)),
                window_rates=[float(x) for x in windows.group(2).split()])


def machine_of(rows):
    """What the figures were measured on, from our first DEM row (``cfddem bench``'s machine facts)."""
    return {k: rows["ours_dem"][0].get(k) for k in ("cpu", "machine_cores", "jax", "device", "xla_flags",
                                                    "native_kernels")}


def goldschmidt_table(ours_rows, peer_rows):
    """Markdown rows: per core count, wall s per simulated s of each code (medians) and their ratio."""
    lines = ["| cores (ours) / MPI ranks (DPMFoam) | cfddem-jax, wall s per simulated s | DPMFoam | ours / DPMFoam |",
             "| --- | --- | --- | --- |"]
    for cores, mine, theirs in by_cores(ours_rows, peer_rows):
        a, b = median(mine, "wall_per_sim_second"), median(theirs, "wall_per_sim_second")
        lines.append(f"| {cores} | {a:.4g} | {b:.4g} | {a / b:.3f} |")
    return lines


def equal_cores_table(ours_rows, peer_rows):
    """Markdown rows: per core count, the whole runs' wall times (medians) and LIGGGHTS' time over ours."""
    lines = ["| cores (ours) / MPI ranks (LIGGGHTS) | whole run, cfddem-jax | whole run, LIGGGHTS 3.8 | speed, ours / "
             "LIGGGHTS | loop rates, particle-steps/s (ours, LIGGGHTS) | goal |", "| --- | --- | --- | --- | --- | --- |"]
    for cores, mine, theirs in by_cores(ours_rows, peer_rows):
        a, b = median(mine, "process_wall_s"), median(theirs, "process_wall_s")
        each = ", ".join(f"{q['process_wall_s'] / p['process_wall_s']:.2f}" for p, q in zip(mine, theirs))
        lines.append(f"| {cores} | {a:.1f} s | {b:.1f} s | **{b / a:.2f}** (rounds: {each}) | "
                     f"{median(mine, 'particle_steps_per_s'):.3g}, {median(theirs, 'particle_steps_per_s'):.3g} "
                     f"| >= 1.5 |")
    return lines


def dpmfoam(peers, t_end, cores=1):
    """DPMFoam's Goldschmidt tutorial on ``cores`` MPI ranks (decomposed along y), under ``taskset``."""
    out, _ = run([*pinned(cores), "bash", os.path.join(peers, "openfoam", "run_goldschmidt.sh"), str(t_end), "0",
                  str(cores)])
    m = re.search(r"([0-9.]+) s wall, ([0-9.]+) wall-s per simulated s, ([0-9.e+]+) particle-fluid-steps/s", out)
    return dict(wall_s=float(m.group(1)), wall_per_sim_second=float(m.group(2)),
                particle_fluid_steps_per_s=float(m.group(3)), ranks=cores, cores=cores)


def window_ratios(ours_rows, peer_rows):
    """Per round, ours / the peer's rate in each window (the windows both runs have)."""
    return [[a / b for a, b in zip(o["window_rates"], p["window_rates"])] for o, p in zip(ours_rows, peer_rows)]


def settle_csv(peers, n, folder):
    prefix = os.path.join(folder, f"settle{n}")
    if not os.path.exists(prefix + ".csv"):
        run([sys.executable, os.path.join(peers, "settle_data.py"), str(n), prefix])
    return prefix + ".csv"


def scaling_plot(points, path):
    from matplotlib.figure import Figure

    from cfddem_jax.plot import save_png

    fig = Figure(figsize=(6, 3.8))
    ax = fig.subplots()
    n = [p["particles"] for p in points]
    cost = [1e9 / p["particle_steps_per_s"] for p in points]
    ax.semilogx(n, cost, "o-", label="cfddem-jax (float32, CPU)")
    ax.set_ylim(0, 1.2 * max(cost))  # from zero: a flat line is O(N)
    ax.set(xlabel="particles", ylabel="ns per particle-step", title="DEM cost per particle-step (settling column)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    save_png(fig, path)


def parse(argv=None):
    """The command line, with the peers' folder checked unless the report is only re-written."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--peers", default=os.environ.get("CFDDEM_PEERS") or os.path.join(HERE, "peers"),
                    help="the peers' scripts (default: $CFDDEM_PEERS, else benchmarks/peers beside this script)")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--cores", default="1,2", help="the core counts of the DEM and Goldschmidt comparisons, ours "
                    "pinned and LIGGGHTS or DPMFoam as many ranks (default 1,2)")
    ap.add_argument("--only", choices=["dem", "goldschmidt"], default=None,
                    help="dem: only the DEM column at equal cores; goldschmidt: only the Goldschmidt column against "
                    "DPMFoam at equal cores; prints its table, writes --json (no report)")
    ap.add_argument("--json", default=None, help="where --only writes its figures (default "
                    "benchmarks/dem_equal_cores.json or benchmarks/goldschmidt_equal_cores.json)")
    ap.add_argument("--dem-n", type=int, default=20000)
    ap.add_argument("--dem-steps", type=int, default=20000,
                    help="DEM steps of each whole run (default 20000: the full settle, packing included)")
    ap.add_argument("--t-end", type=float, default=0.0004, help="simulated s per Goldschmidt timing")
    ap.add_argument("--scaling", default="5000,10000,20000,40000,80000,160000")
    ap.add_argument("--scaling-steps", type=int, default=200)
    ap.add_argument("--out", default=os.path.join(ROOT, "docs", "performance.md"))
    ap.add_argument("--from-json", default=None, help="re-write the report from a saved JSON (no runs)")
    args = ap.parse_args(argv)
    if args.only and not args.json:
        args.json = os.path.join(HERE, f"{args.only}_equal_cores.json")
    text = args.cores
    try:
        args.cores = [int(c) for c in text.split(",")]
    except ValueError:
        ap.error(f"--cores {args.cores}: must be core counts separated by commas, e.g. 1,2")
    if any(c < 1 or c > len(os.sched_getaffinity(0)) for c in args.cores):
        ap.error(f"--cores {text}: each must be between 1 and the {len(os.sched_getaffinity(0))} cores here")
    if not args.from_json and not os.path.isfile(os.path.join(args.peers, "settle_data.py")):
        ap.error(f"--peers {args.peers}: not the peers' folder (it holds settle_data.py, liggghts/ and openfoam/; "
                 "give it or set CFDDEM_PEERS)")
    return args


def main(argv=None):
    args = parse(argv)
    if args.from_json:
        with open(args.from_json) as f:
            results = json.load(f)
        args.rounds = results.get("rounds", args.rounds)
        scaling_plot(results["scaling"], os.path.splitext(args.out)[0] + "_scaling.png")
        write_report(args.out, results, os.path.basename(os.path.splitext(args.out)[0] + "_scaling.png"), args)
        return
    peers = os.path.abspath(args.peers)
    have_liggghts = shutil.which("liggghts") is not None
    have_dpmfoam = subprocess.run(["dpkg", "-s", "openfoam-examples"], capture_output=True).returncode == 0
    work = tempfile.mkdtemp(prefix="cfddem-bench-")
    started = time.time()
    data = settle_csv(peers, args.dem_n, work)
    rows = {"ours_dem": [], "liggghts": [], "ours_goldschmidt": [], "dpmfoam": []}
    for k in range(args.rounds):
        for cores in args.cores if args.only != "goldschmidt" else ():
            print(f"round {k + 1}/{args.rounds}: DEM column on {cores} core(s)", file=sys.stderr, flush=True)
            rows["ours_dem"].append(ours("dem", "--data", data, "--steps", str(args.dem_steps), cores=cores))
            if have_liggghts:
                rows["liggghts"].append(liggghts(peers, args.dem_n, args.dem_steps, cores))
        for cores in args.cores if args.only != "dem" else ():
            print(f"round {k + 1}/{args.rounds}: Goldschmidt on {cores} core(s)", file=sys.stderr, flush=True)
            rows["ours_goldschmidt"].append(ours("goldschmidt", "--t-end", str(args.t_end), "--repeats", "2",
                                                 cores=cores))
            if have_dpmfoam:
                rows["dpmfoam"].append(dpmfoam(peers, max(args.t_end, 0.004), cores))
    if args.only == "goldschmidt":
        shutil.rmtree(work, ignore_errors=True)
        first = rows["ours_goldschmidt"][0]
        machine = {k: first.get(k) for k in ("cpu", "jax", "device", "xla_flags", "native_kernels")}
        machine["machine_cores"] = os.cpu_count()
        result = dict(rows={k: rows[k] for k in ("ours_goldschmidt", "dpmfoam")}, rounds=args.rounds,
                      machine=machine, date=datetime.date.today().isoformat(), wall_s=time.time() - started,
                      t_end=args.t_end, dpmfoam_t_end=max(args.t_end, 0.004))
        write_text(args.json, json.dumps(result, indent=1))
        print("\n".join(goldschmidt_table(rows["ours_goldschmidt"], rows["dpmfoam"]) if have_dpmfoam else
                        ["DPMFoam not installed: no comparison"]))
        if os.path.abspath(args.json) == os.path.join(HERE, "goldschmidt_equal_cores.json"):
            current_table.main([])
        print(args.json)
        return
    if args.only == "dem":
        shutil.rmtree(work, ignore_errors=True)
        machine = machine_of(rows)
        result = dict(rows={k: rows[k] for k in ("ours_dem", "liggghts")}, rounds=args.rounds, machine=machine,
                      date=datetime.date.today().isoformat(),
                      wall_s=time.time() - started, steps=args.dem_steps)
        write_text(args.json, json.dumps(result, indent=1))
        print(f"DEM column, {rows['ours_dem'][0]['particles']} spheres, {args.dem_steps} steps, whole runs "
              f"(medians of {args.rounds} rounds): {machine['cpu']}, jax {machine['jax']}")
        print("\n".join(equal_cores_table(rows["ours_dem"], rows["liggghts"]) if have_liggghts else
                        ["LIGGGHTS not installed: no comparison"]))
        if os.path.abspath(args.json) == os.path.join(HERE, "dem_equal_cores.json"):
            current_table.main([])  # its first rows read this record
        print(args.json)
        return
    print("fluid, grad, scaling", file=sys.stderr, flush=True)
    fluid = ours("fluid")
    grad = ours("grad")
    scaling = [ours("dem", "--data", settle_csv(peers, int(n), work), "--steps", str(args.scaling_steps),
                    "--repeats", "2") for n in args.scaling.split(",")]
    shutil.rmtree(work, ignore_errors=True)
    results = dict(rows=rows, fluid=fluid, grad=grad, scaling=scaling, rounds=args.rounds, machine=machine_of(rows),
                   date=datetime.date.today().isoformat(),
                   wall_s=time.time() - started)
    base = os.path.splitext(args.out)[0]
    png = base + "_scaling.png"
    scaling_plot(scaling, png)
    write_report(args.out, results, os.path.basename(png), args)
    write_text(base + ".json", json.dumps(results, indent=1))
    if os.path.abspath(args.out) == current_table.DOC:  # the current table reads this run's record
        current_table.main([])
    print(args.out)


def write_report(path, r, png, args):
    m = r["machine"]
    dem = median(r["rows"]["ours_dem"], "particle_steps_per_s")
    gold = median(r["rows"]["ours_goldschmidt"], "wall_per_sim_second")
    gold_pf = median(r["rows"]["ours_goldschmidt"], "particle_fluid_steps_per_s")
    lines = ["# Performance", ""]
    current = os.path.join(HERE, "performance_current.md")
    if os.path.exists(current):  # the latest figure of every benchmark, this script's among them
        with open(current) as f:
            lines += [f.read().rstrip(), ""]
    lines += [
        "## The last compare.py run", "",
        f"Measured by `python benchmarks/compare.py` in one session ({r['wall_s'] / 60:.0f} min): {m['cpu']}, "
        f"{m.get('machine_cores', m.get('cores'))} cores, jax {m['jax']}, device {m['device']}. Each figure is the median of "
        f"{args.rounds} rounds run alternately with the peer (ours, peer, ours, peer, ...), each in its own process; "
        "compile time excluded (reported) except in the whole-run row, which is the run a user waits for. "
        "LIGGGHTS and DPMFoam run at as many MPI ranks as the cores ours is pinned to (DPMFoam's mesh cut "
        "along y by decomposePar where ranks > 1), "
        "ours with XLA's default threading" + (f" and XLA_FLAGS `{m['xla_flags']}` (set by cfddem_jax/_xla.py)"
                                                if m.get("xla_flags") else "") +
        (", with the compiled contact kernels (cfddem_jax/native.py)" if m.get("native_kernels")
         else ", with the JAX contact law (no compiled kernels)") +
        ". Ratios, not absolute times, are the comparable figures: the machine is shared and noisy.", "",
        "| problem | figure | cfddem-jax | peer | ours / peer | goal |", "| --- | --- | --- | --- | --- | --- |"]
    n = r["rows"]["ours_dem"][0]["particles"]
    if r["rows"]["liggghts"] and all("cores" in row for row in r["rows"]["ours_dem"]):
        dem_table = equal_cores_table(r["rows"]["ours_dem"], r["rows"]["liggghts"])
    else:
        dem_table = ["LIGGGHTS not installed, or cores not recorded: no DEM comparison at equal cores."]
    lines.append(f"| DEM column, N = {n}, all cores | particle-steps/s | {dem:.3g} | (at equal cores: the table "
                 f"below) | | |")
    gold_rows = list(by_cores(r["rows"]["ours_goldschmidt"], r["rows"]["dpmfoam"]))
    for cores, mine, theirs in gold_rows:
        a, b = median(mine, "wall_per_sim_second"), median(theirs, "wall_per_sim_second")
        lines.append(f"| Goldschmidt, {r['rows']['ours_goldschmidt'][0]['particles']} spheres, {cores} core(s) "
                     f"/ rank(s) | wall s per simulated s | {a:.4g} | DPMFoam: {b:.4g} | {a / b:.3f} | <= 0.2 |")
    if not gold_rows:  # DPMFoam not installed, or a record from before the runs at equal cores
        lines.append(f"| Goldschmidt, {r['rows']['ours_goldschmidt'][0]['particles']} spheres | wall s per simulated "
                     f"s | {gold:.4g} | no DPMFoam run at equal cores | | <= 0.2 |")
    lines += [
        f"| Goldschmidt | particle x fluid-steps/s | {gold_pf:.3g} | | | |",
        f"| VANS step alone, 64^3 | cell-steps/s | {r['fluid']['cell_steps_per_s']:.3g} | | | |",
        f"| gradient, {r['grad']['substeps']} substeps, {r['grad']['particles']} spheres | value+grad / value | "
        f"{r['grad']['ratio']:.2f} ({r['grad']['value_and_grad_s']:.2f} s / {r['grad']['value_s']:.2f} s) | | | <= 3 |",
        "", f"DEM column, N = {n}, the whole settle of {r['rows']['ours_dem'][0]['steps']} steps at equal resources "
        "(each process's wall time: start-up, compilation and the run; ours pinned with `taskset`, LIGGGHTS "
        "with as many MPI ranks under the same `taskset`):", "", *dem_table,
        "", "Every round:", ""]
    for key, rows in r["rows"].items():
        for row in rows:
            fig = row.get("particle_steps_per_s", row.get("wall_per_sim_second"))
            windows = (f"; per window (1e6): {', '.join(f'{x / 1e6:.2f}' for x in row['window_rates'])}"
                       if "window_rates" in row else "")
            lines.append(f"- {key}" + (f" on {row['cores']} core(s)" if "cores" in row else "") + f": {fig:.4g}"
                         + (f", whole run {row['process_wall_s']:.1f} s" if "process_wall_s" in row else "")
                         + (f" (compile {row['compile_s']:.1f} s)" if "compile_s" in row else "")
                         + windows)
    lines += ["", "### DEM scaling", "",
              f"The settling column from {r['scaling'][0]['particles']} to {r['scaling'][-1]['particles']} spheres, "
              f"{r['scaling'][0]['steps']} steps each (goal: cost per particle-step within 1.3x over the range).", "",
              "| particles | particle-steps/s | ns per particle-step |", "| --- | --- | --- |"]
    costs = []
    for p in r["scaling"]:
        costs.append(1e9 / p["particle_steps_per_s"])
        lines.append(f"| {p['particles']} | {p['particle_steps_per_s']:.3g} | {costs[-1]:.0f} |")
    lines += ["", f"Cost per particle-step varies {max(costs) / min(costs):.2f}x over the range.", "",
              f"![DEM cost per particle-step]({png})", ""]
    notes = os.path.join(HERE, "performance_notes.md")
    if os.path.exists(notes):  # the analysis, written by hand: profiles, what would close the gaps
        with open(notes) as f:
            lines += ["", f.read().rstrip(), ""]
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        f.write("\n".join(lines))
    os.replace(tmp, path)


if __name__ == "__main__":
    main()
