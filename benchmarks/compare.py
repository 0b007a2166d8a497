"""Side-by-side benchmarks against the peers, measured in one session; writes docs/performance.md.

Runs ``cfddem bench dem`` (N = 20,000 column, the whole settle of ``--dem-steps``, compilation
included) and ``cfddem bench goldschmidt`` alternating with LIGGGHTS (``peers/liggghts/run_settle.sh``)
and DPMFoam (``peers/openfoam/run_goldschmidt.sh``)
where those are installed: A B A B ..., ``--rounds`` times, each in its own process, so both
see the same machine. Then ``bench fluid``, ``bench grad``, and the DEM cost per particle-step
from 5,000 to 160,000 spheres (a PNG). Medians and ratios go to the Markdown report with the
machine (CPU, cores, jax version), between the current figures (``performance_current.md``) and
the notes (``performance_notes.md``), both written by hand; the raw figures to a JSON file beside it.

    python benchmarks/compare.py [--peers benchmarks/peers] [--rounds 3] [--out docs/performance.md]
        [--scaling 5000,10000,20000,40000,80000,160000] [--from-json docs/performance.json]
"""

import argparse
import json
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)


def run(cmd, cwd=None, env=None):
    t0 = time.perf_counter()
    p = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True)
    if p.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({p.returncode}):\n{p.stdout[-2000:]}\n{p.stderr[-2000:]}")
    return p.stdout, time.perf_counter() - t0


def ours(kind, *args):
    out, _ = run([sys.executable, "-m", "cfddem_jax.cli", "bench", kind, "--json", *args], cwd=ROOT)
    return json.loads(out.strip().splitlines()[-1])


def liggghts(peers, n, steps):
    out, _ = run(["bash", os.path.join(peers, "liggghts", "run_settle.sh"), str(n), str(steps), "1"])
    m = re.search(r"(\d+) spheres, (\d+) steps, (\d+) ranks, ([0-9.]+) s, ([0-9.e+]+) particle-steps/s", out)
    windows = re.search(r"windows of (\d+) steps: (.*)", out)
    return dict(particles=int(m.group(1)), steps=int(m.group(2)), wall_s=float(m.group(4)),
                particle_steps_per_s=float(m.group(5)), window_steps=int(windows.group(1)),
                window_rates=[float(x) for x in windows.group(2).split()])


def dpmfoam(peers, t_end):
    out, _ = run(["bash", os.path.join(peers, "openfoam", "run_goldschmidt.sh"), str(t_end)])
    m = re.search(r"([0-9.]+) s wall, ([0-9.]+) wall-s per simulated s, ([0-9.e+]+) particle-fluid-steps/s", out)
    return dict(wall_s=float(m.group(1)), wall_per_sim_second=float(m.group(2)),
                particle_fluid_steps_per_s=float(m.group(3)))


def window_ratios(ours_rows, peer_rows):
    """Per round, ours / the peer's rate in each window (the windows both runs have)."""
    return [[a / b for a, b in zip(o["window_rates"], p["window_rates"])] for o, p in zip(ours_rows, peer_rows)]


def median(rows, key):
    return statistics.median(r[key] for r in rows)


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
    ap.add_argument("--dem-n", type=int, default=20000)
    ap.add_argument("--dem-steps", type=int, default=20000,
                    help="DEM steps of each whole run (default 20000: the full settle, packing included)")
    ap.add_argument("--t-end", type=float, default=0.0004, help="simulated s per Goldschmidt timing")
    ap.add_argument("--scaling", default="5000,10000,20000,40000,80000,160000")
    ap.add_argument("--scaling-steps", type=int, default=200)
    ap.add_argument("--out", default=os.path.join(ROOT, "docs", "performance.md"))
    ap.add_argument("--from-json", default=None, help="re-write the report from a saved JSON (no runs)")
    args = ap.parse_args(argv)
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
        print(f"round {k + 1}/{args.rounds}", file=sys.stderr, flush=True)
        rows["ours_dem"].append(ours("dem", "--data", data, "--steps", str(args.dem_steps)))
        if have_liggghts:
            rows["liggghts"].append(liggghts(peers, args.dem_n, args.dem_steps))
        rows["ours_goldschmidt"].append(ours("goldschmidt", "--t-end", str(args.t_end), "--repeats", "2"))
        if have_dpmfoam:
            rows["dpmfoam"].append(dpmfoam(peers, max(args.t_end, 0.004)))
    print("fluid, grad, scaling", file=sys.stderr, flush=True)
    fluid = ours("fluid")
    grad = ours("grad")
    scaling = [ours("dem", "--data", settle_csv(peers, int(n), work), "--steps", str(args.scaling_steps),
                    "--repeats", "2") for n in args.scaling.split(",")]
    shutil.rmtree(work, ignore_errors=True)
    machine = {k: rows["ours_dem"][0].get(k) for k in ("cpu", "cores", "jax", "device", "xla_flags", "native_kernels")}
    results = dict(rows=rows, fluid=fluid, grad=grad, scaling=scaling, rounds=args.rounds, machine=machine,
                   wall_s=time.time() - started)
    base = os.path.splitext(args.out)[0]
    png = base + "_scaling.png"
    scaling_plot(scaling, png)
    write_report(args.out, results, os.path.basename(png), args)
    tmp = base + ".json.tmp"
    with open(tmp, "w") as f:
        json.dump(results, f, indent=1)
    os.replace(tmp, base + ".json")
    print(args.out)


def write_report(path, r, png, args):
    m = r["machine"]
    dem = median(r["rows"]["ours_dem"], "particle_steps_per_s")
    gold = median(r["rows"]["ours_goldschmidt"], "wall_per_sim_second")
    gold_pf = median(r["rows"]["ours_goldschmidt"], "particle_fluid_steps_per_s")
    lines = ["# Performance", ""]
    current = os.path.join(HERE, "performance_current.md")
    if os.path.exists(current):  # the latest figure of every benchmark, this script's among them, kept by hand
        with open(current) as f:
            lines += [f.read().rstrip(), ""]
    lines += [
        "## The last compare.py run", "",
        f"Measured by `python benchmarks/compare.py` in one session ({r['wall_s'] / 60:.0f} min): {m['cpu']}, "
        f"{m['cores']} cores, jax {m['jax']}, device {m['device']}. Each figure is the median of "
        f"{args.rounds} rounds run alternately with the peer (ours, peer, ours, peer, ...), each in its own process; "
        "compile time excluded (reported) except in the whole-run row, which is the run a user waits for. "
        "The peers run with their defaults (LIGGGHTS 1 MPI rank; DPMFoam serial), "
        "ours with XLA's default threading" + (f" and XLA_FLAGS `{m['xla_flags']}` (set by cfddem_jax/_xla.py)"
                                                if m.get("xla_flags") else "") +
        (", with the compiled contact kernels (cfddem_jax/native.py)" if m.get("native_kernels")
         else ", with the JAX contact law (no compiled kernels)") +
        ". Ratios, not absolute times, are the comparable figures: the machine is shared and noisy.", "",
        "| problem | figure | cfddem-jax | peer | ours / peer | goal |", "| --- | --- | --- | --- | --- | --- |"]
    n = r["rows"]["ours_dem"][0]["particles"]
    if r["rows"]["liggghts"]:
        lig = median(r["rows"]["liggghts"], "particle_steps_per_s")
        lines.append(f"| DEM column, N = {n} | particle-steps/s | {dem:.3g} | LIGGGHTS 3.8: {lig:.3g} | "
                     f"{dem / lig:.3f} | >= 1 |")
        if "total_s" in r["rows"]["ours_dem"][0]:
            # The whole run as a user waits for it: ours with the first compilation, LIGGGHTS' loop time.
            total = median(r["rows"]["ours_dem"], "total_s")
            lig_s = n * r["rows"]["ours_dem"][0]["steps"] / lig
            lines.append(f"| DEM column, whole run of {r['rows']['ours_dem'][0]['steps']} steps | wall s, compile "
                         f"included | {total:.1f} | LIGGGHTS: {lig_s:.1f} | {lig_s / total:.2f} (speed) | >= 1.5 |")
            if "window_rates" in r["rows"]["liggghts"][0]:
                # Window by window, round by round (ours and LIGGGHTS' run of the same round).
                ratios = window_ratios(r["rows"]["ours_dem"], r["rows"]["liggghts"])
                worst = statistics.median(min(x) for x in ratios)
                where = statistics.median(x.index(min(x)) + 1 for x in ratios)
                lines.append(f"| DEM column, slowest window of {r['rows']['ours_dem'][0]['window_steps']} steps | "
                             f"ours / LIGGGHTS in the same window | | | {worst:.2f} (window {where:.0f}) | >= 1 |")
            else:
                slowest = statistics.median(min(x["window_rates"]) for x in r["rows"]["ours_dem"])
                lines.append(f"| DEM column, slowest window of {r['rows']['ours_dem'][0]['window_steps']} steps | "
                             f"particle-steps/s | {slowest:.3g} | LIGGGHTS' whole-run rate: {lig:.3g} | "
                             f"{slowest / lig:.2f} | >= 1 |")
    else:
        lines.append(f"| DEM column, N = {n} | particle-steps/s | {dem:.3g} | LIGGGHTS not installed | | >= 1 |")
    if r["rows"]["dpmfoam"]:
        dpm = median(r["rows"]["dpmfoam"], "wall_per_sim_second")
        lines.append(f"| Goldschmidt, {r['rows']['ours_goldschmidt'][0]['particles']} spheres | wall s per "
                     f"simulated s | {gold:.4g} | DPMFoam: {dpm:.4g} | {gold / dpm:.2f} | <= 0.2 |")
    else:
        lines.append(f"| Goldschmidt, {r['rows']['ours_goldschmidt'][0]['particles']} spheres | wall s per simulated "
                     f"s | {gold:.4g} | DPMFoam not installed | | <= 0.2 |")
    lines += [
        f"| Goldschmidt | particle x fluid-steps/s | {gold_pf:.3g} | | | |",
        f"| VANS step alone, 64^3 | cell-steps/s | {r['fluid']['cell_steps_per_s']:.3g} | | | |",
        f"| gradient, {r['grad']['substeps']} substeps, {r['grad']['particles']} spheres | value+grad / value | "
        f"{r['grad']['ratio']:.2f} ({r['grad']['value_and_grad_s']:.2f} s / {r['grad']['value_s']:.2f} s) | | | <= 4 |",
        "", "Every round:", ""]
    for key, rows in r["rows"].items():
        for row in rows:
            fig = row.get("particle_steps_per_s", row.get("wall_per_sim_second"))
            windows = (f"; per window (1e6): {', '.join(f'{x / 1e6:.2f}' for x in row['window_rates'])}"
                       if "window_rates" in row else "")
            lines.append(f"- {key}: {fig:.4g}" + (f" (compile {row['compile_s']:.1f} s)" if "compile_s" in row else "")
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
