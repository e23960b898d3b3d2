#!/usr/bin/env bash
# MCAP ingest against its Python peer on the same file (issue 48), in alternating runs:
# `alldaynav ingest` into a fresh lake (creating the lake included) and
# scripts/bench/ingest_peer.py (mcap + mcap-ros2-support + numpy + pyarrow, JPEG passthrough)
# to Parquet, without and with the scan topic. Prints each run and the medians.
#   scripts/bench/ingest_vs_python.sh FILE.mcap [ROUNDS] [PYTHON]
# PYTHON needs: pip install mcap mcap-ros2-support numpy pyarrow
# Make FILE.mcap with scripts/bench/ingest.sh (its zstd.mcap: 300 expert episodes of S1).
set -euo pipefail
cd "$(dirname "$0")/../.."
file=$1
rounds=${2:-5}
py=${3:-python3}
bin="${CARGO_TARGET_DIR:-target}/tuned/alldaynav"
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
wall() { local s e; s=$(date +%s.%N); "$@" > /dev/null 2>&1; e=$(date +%s.%N); awk "BEGIN { printf \"%.3f\", $e - $s }"; }
ours=() peer=() peer_scan=()
for i in $(seq "$rounds"); do
  rm -rf "$work/lake"
  ours+=("$(wall "$bin" --lake "$work/lake" ingest "$file" --run robot)")
  peer+=("$(wall "$py" scripts/bench/ingest_peer.py "$file" "$work/peer" --no-scan)")
  peer_scan+=("$(wall "$py" scripts/bench/ingest_peer.py "$file" "$work/peer")")
  echo "round $i: ours ${ours[-1]} s, peer ${peer[-1]} s, peer with /scan ${peer_scan[-1]} s"
done
"$py" - "${#ours[@]}" "${ours[@]}" "${peer[@]}" "${peer_scan[@]}" <<'PY'
import statistics, sys
n = int(sys.argv[1]); v = list(map(float, sys.argv[2:]))
ours, peer, scan = v[:n], v[n:2 * n], v[2 * n:]
m = statistics.median
print(f"median: ours {m(ours):.3f} s, peer {m(peer):.3f} s ({m(peer) / m(ours):.2f}x), "
      f"peer with /scan {m(scan):.3f} s ({m(scan) / m(ours):.2f}x)")
PY
