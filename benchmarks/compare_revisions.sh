#!/usr/bin/env bash
# Same-session comparison of the benchmarks at another revision and at the working tree.
#
#   bash benchmarks/compare_revisions.sh REV [OUTDIR]     (after `make setup` and the bench extra)
#
# Checks REV out into a temporary worktree (its kernels and datasets linked where an installed
# copy has them), then runs each benchmark at REV and at the working tree in turn, writing their
# logs and JSON to OUTDIR (default /tmp/spacedeform-compare), and ends with an interleaved A/B of
# the float32 MVC and Green binds of 100,000 points (best of 15, three alternations), the figures
# most exposed to per-call overheads. Nothing else should run meanwhile: the machine is shared.
set -euo pipefail
rev=${1:?usage: compare_revisions.sh REV [OUTDIR]}
out=${2:-/tmp/spacedeform-compare}
root=$(cd "$(dirname "$0")/.." && pwd)
py=$root/.venv/bin/python
old=$(mktemp -d)/old
mkdir -p "$out"
git -C "$root" worktree add -q --detach "$old" "$rev"
trap 'git -C "$root" worktree remove --force "$old"' EXIT
ln -s "$old/kernels" "$old/spacedeform/_kernels"
ln -s "$old/datasets" "$old/spacedeform/datasets"
export SPACEDEFORM_SHARED_DATA=${SPACEDEFORM_SHARED_DATA:-$(cd "$root/.." && pwd)/shared/data}

run() {  # label tree script args...
  local label=$1 tree=$2; shift 2
  echo "$label $(date +%T)"
  if [ "$tree" = old ]; then
    (cd "$old" && PYTHONPATH="$old" "$py" "$@") > "$out/$label.log" 2>&1
  else
    (cd "$root" && "$py" "$@") > "$out/$label.log" 2>&1
  fi
}
for tree in old new; do run "mvc-$tree" $tree benchmarks/bench_mvc.py --json "$out/mvc-$tree.json"; done
for tree in old new; do run "green-$tree" $tree benchmarks/bench_green.py --json "$out/green-$tree.json"; done
for tree in old new; do run "harmonic-$tree" $tree benchmarks/bench_harmonic.py; done
for tree in old new; do run "pmvc-$tree" $tree benchmarks/bench_pmvc.py --work-group --json "$out/pmvc-$tree.json"; done
for tree in old new; do run "volume-$tree" $tree benchmarks/bench_volume.py --json "$out/volume-$tree.json"; done

cat > "$out/ab.py" <<'PY'
import json, time
import spacedeform as sd
from spacedeform.datasets import icosphere, uniform_ball
points = uniform_ball(100_000, 1.0, seed=1)
best = {}
for subdivisions in (1, 2, 3):
    cage = sd.Cage(*icosphere(subdivisions, 1.3))
    for name, function in (("mvc", sd.mean_value_coordinates), ("green", sd.green_coordinates)):
        function(points[:1000], cage, progress=False)
        times = []
        for _ in range(15 if subdivisions < 3 else 5):
            start = time.perf_counter()
            function(points, cage, progress=False)
            times.append(time.perf_counter() - start)
        best[f"{name}-{len(cage.vertices)}"] = min(times)
print(json.dumps({"spacedeform": sd.__file__, "best_seconds": best}))
PY
for round in 1 2 3; do
  (cd "$old" && PYTHONPATH="$old" "$py" "$out/ab.py") 2>/dev/null | tee -a "$out/ab-old.jsonl"
  (cd "$root" && "$py" "$out/ab.py") 2>/dev/null | tee -a "$out/ab-new.jsonl"
done
