#!/usr/bin/env bash
# The paper study on the GPU: Table 1 on cuda_ad_rgb (the `mitsuba` backend is OptiX there),
# and the pixel-agreement check of the three scenes, printing everything it measures.
#
# On a machine with one NVIDIA GPU (H100 class) and this project set up
# (`bash scripts/setup.sh`), or on the `device` tool's machine after
# `bash experiments/gpu_prepare.sh` here (carry .gpu). Sized for well under 10 minutes
# (21 cells x 12 frames of at most ~1 s each on a GPU, plus kernel compilation); it has not
# run on a GPU yet, and until it has, reports/table1.md says the GPU column is not measured. Results: reports/table1_cuda.json (+ _machine.json), reports/scenes_cuda.json, and
# copies under $OUT when that is set (the device tool's output folder).
#
# GPU_STUDY_VARIANT=llvm runs the same script on the CPU (to check the script itself).
set -uo pipefail
cd "$(dirname "$0")/.."
export PYTHONUNBUFFERED=1
VARIANT="${GPU_STUDY_VARIANT:-cuda}"
PY=python3
if [ -x .venv/bin/python ]; then PY=.venv/bin/python; fi
if [ -d .gpu/wheels ] && ! $PY -c "import mitsuba" 2>/dev/null; then
  mkdir -p /tmp/site
  for w in .gpu/wheels/*.whl; do $PY -m zipfile -e "$w" /tmp/site >/dev/null; done
  export PYTHONPATH="/tmp/site:$PWD:$PWD/plugin/..:${PYTHONPATH:-}"
  # the package apit_mitsuba lives in plugin/: expose it without installing
  mkdir -p /tmp/site_pkg && ln -sfn "$PWD/plugin" /tmp/site_pkg/apit_mitsuba
  export PYTHONPATH="/tmp/site_pkg:$PYTHONPATH"
fi
[ -d .gpu/meshes ] && export APIT_DATA_DIR="$PWD/.gpu/meshes"
export APIT_DATA_DIR="${APIT_DATA_DIR:-$PWD/../shared/data/meshes}"
nvidia-smi 2>/dev/null | head -15 || true
$PY -c "import apit_drjit, drjit as dr; print('variant', apit_drjit.mitsuba_variant())" || exit 1
FRAMES="${GPU_STUDY_FRAMES:-10}"
t0=$(date +%s)
echo "== Table 1 on $VARIANT ($FRAMES timed frames per cell) =="
$PY experiments/table1.py --variant "$VARIANT" --frames "$FRAMES" --warmup 2 \
  ${GPU_STUDY_ARGS:-} --out "${GPU_STUDY_REPORTS:-reports}" || echo "table1 failed: rc $?"
echo "== pixel agreement of the paper scenes on $VARIANT =="
APIT_VARIANT="$VARIANT" $PY experiments/paper_scenes.py --spp 4 --tag "$VARIANT" \
  ${GPU_STUDY_SCENE_ARGS:-} --out "${GPU_STUDY_REPORTS:-reports}" || echo "paper_scenes failed: rc $?"
R="${GPU_STUDY_REPORTS:-reports}"
echo "== megakernel against wavefront on $VARIANT =="
APIT_VARIANT="$VARIANT" $PY experiments/bench_wavefront.py --scenes default paper_bunny \
  --backends mitsuba apit_fast --out "$R/bench_wavefront_$VARIANT.json" \
  || echo "bench_wavefront failed: rc $?"
cat "$R/table1.md"
[ -f "$R/bench_wavefront_$VARIANT.md" ] && cat "$R/bench_wavefront_$VARIANT.md"
[ -f "$R/scenes_$VARIANT.json" ] && $PY - "$R/scenes_$VARIANT.json" <<'PY'
import json, sys
for r in json.load(open(sys.argv[1])):
    print(f"{r['scene']:16s} {r['backend']:8s} differing {r['differing_pixels']:6d}  hits differ "
          f"{r['hits_differ_pixels']:6d}  unexplained {r['unexplained_pixels']}")
PY
echo "gpu_study: $(( $(date +%s) - t0 )) s"
if [ -n "${OUT:-}" ]; then
  mkdir -p "$OUT"
  suffix=$([ "$VARIANT" = llvm ] && echo "" || echo "_$VARIANT")
  cp "$R"/table1${suffix}.json "$R"/table1${suffix}_machine.json "$R"/table1.md "$OUT"/ 2>/dev/null
  cp "$R"/scenes_"$VARIANT".json "$OUT"/ 2>/dev/null
  cp "$R"/bench_wavefront_"$VARIANT".json "$R"/bench_wavefront_"$VARIANT".md "$OUT"/ 2>/dev/null
  true
fi
