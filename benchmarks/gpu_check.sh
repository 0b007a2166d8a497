#!/usr/bin/env bash
# The GPU figures in one short run (at most about 4 minutes): bench dem (the peers' column, a
# 2,000-step whole run), bench goldschmidt (0.001 s simulated) and bench grad, each as JSON with
# the card's name. Run it on a machine with a CUDA jax installed (pip install "jax[cuda12]"), from
# the repository root:  bash benchmarks/gpu_check.sh [OUT_DIR]
# Each benchmark has its own time limit, so one that hangs does not eat the others' time.
set -uo pipefail
out=${1:-gpu-check}
mkdir -p "$out"
card=$(nvidia-smi --query-gpu=name,memory.total --format=csv,noheader 2>/dev/null | head -1)
echo "card: ${card:-none found by nvidia-smi}"
python - <<'PY' || { echo "gpu_check.sh: jax sees no GPU (install a CUDA jax)" >&2; exit 1; }
import jax
devices = jax.devices()
print("jax", jax.__version__, "devices:", devices)
assert devices[0].platform == "gpu", devices
PY
run() {  # name, limit (s), command...
    local name=$1 limit=$2
    shift 2
    if timeout "$limit" "$@" --json >"$out/$name.log" 2>&1; then
        tail -1 "$out/$name.log" | tee "$out/$name.json"
    else
        echo "$name: failed or ran past ${limit} s (see $out/$name.log)"
    fi
}
run dem 90 python -m cfddem_jax.cli bench dem --particles 20000 --steps 2000
run goldschmidt 90 python -m cfddem_jax.cli bench goldschmidt --t-end 0.001 --repeats 1
run grad 60 python -m cfddem_jax.cli bench grad --repeats 3
echo "card: ${card:-unknown}; figures in $out/*.json"
