#!/usr/bin/env bash
# Build SARSOP (AdaCompNUS/sarsop, GPL-2.0) from source into build/sarsop/ (ignored by git), for
# benchmarks/bench_sarsop.py only: fabric_jax itself never needs it.
#
#   bash tools/build_sarsop.sh [SOURCE]
#
# SOURCE: a git directory (bare or not) or a clone URL; default $SARSOP_SRC, else
# https://github.com/AdaCompNUS/sarsop.git. The commit built is written to build/sarsop/COMMIT.
# Products: build/sarsop/src/{pomdpsol,pomdpsim,pomdpeval,pomdpconvert}; the example models
# (Hallway, Hallway2, RockSample_7_8, TagAvoid, ...) under build/sarsop/examples/.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
out="$root/build/sarsop"
src="${1:-${SARSOP_SRC:-https://github.com/AdaCompNUS/sarsop.git}}"
jobs="${JOBS:-2}"
if [[ -x "$out/src/pomdpsol" && -f "$out/COMMIT" ]]; then
  echo "SARSOP already built at $out (commit $(cat "$out/COMMIT")); remove $out to rebuild"
  exit 0
fi
rm -rf "$out"
mkdir -p "$out"
if [[ -d "$src" ]]; then
  gitdir="$src"
  [[ -d "$src/.git" ]] && gitdir="$src/.git"
  # a partial mirror may lack its largest blobs (e.g. examples/POMDP/RockSample_7_8.pomdp): leave those out
  excl=()
  while read -r _ _ h p; do
    git --git-dir="$gitdir" cat-file -e "$h" 2>/dev/null || { echo "not in $src, left out: $p"; excl+=(":(exclude)$p"); }
  done < <(git --git-dir="$gitdir" ls-tree -r HEAD)
  git --git-dir="$gitdir" archive HEAD -- . "${excl[@]}" | tar -x -C "$out"
  git --git-dir="$gitdir" rev-parse HEAD > "$out/COMMIT"
else
  tmp="$(mktemp -d)"
  git clone --depth 1 "$src" "$tmp/sarsop"
  git -C "$tmp/sarsop" archive HEAD | tar -x -C "$out"
  git -C "$tmp/sarsop" rev-parse HEAD > "$out/COMMIT"
  rm -rf "$tmp"
fi
# the Makefile's own flags (-O3) plus -fcommon: the C parser and the bison output both define `IR`, which
# g++/gcc >= 10 (-fno-common by default) refuse to link. Default target: libappl, pomdpsol, pomdpsim,
# pomdpeval, polgraph, pomdpconvert.
make -C "$out/src" -j"$jobs" CFLAGS='-g -w -O3 $(INCDIR) -msse2 -mfpmath=sse -fcommon'
# pomdpsol --help prints its usage and exits 255: check the usage line, not the exit status
usage=$("$out/src/pomdpsol" --help 2>&1 || true)
grep -q "^Usage: .*pomdpsol" <<< "$usage" || { echo "pomdpsol does not run: $usage" >&2; exit 1; }
echo "built SARSOP $(cat "$out/COMMIT") into $out/src"
