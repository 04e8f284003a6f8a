#!/usr/bin/env bash
# Runs a command with every Embree device (embreex's Embree 4 and Mitsuba's Embree 3) limited
# to the instruction set ISA: scripts/embree_isa.sh sse4.2 .venv/bin/python -m pytest ...
# (ISA: sse2, sse4.2, avx, avx2, avx512; Embree refuses one the CPU lacks). Builds the
# preloaded shim scripts/embree_config.c into build/ on first use (needs a C compiler).
set -euo pipefail
ISA="$1"; shift
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
LIB="$ROOT/build/libembree_config.so"
if [ ! -f "$LIB" ] || [ "$ROOT/scripts/embree_config.c" -nt "$LIB" ]; then
    mkdir -p "$ROOT/build"
    "${CC:-cc}" -shared -fPIC -O2 -o "$LIB" "$ROOT/scripts/embree_config.c" -ldl
fi
export APIT_EMBREE_CONFIG="isa=$ISA${APIT_EMBREE_EXTRA:+,$APIT_EMBREE_EXTRA}"
# Mitsuba and Dr.Jit load their libraries with RTLD_DEEPBIND (Clang builds), which puts their
# own dependencies ahead of a preloaded library: switched off (Dr.Jit reads this variable).
export DRJIT_NO_RTLD_DEEPBIND=1
export LD_PRELOAD="$LIB${LD_PRELOAD:+:$LD_PRELOAD}"
exec "$@"
