#!/usr/bin/env bash
# make demo: process the shipped sample session and print the per-lane
# clearance table.  Everything printed comes from arcs' own output files.
set -euo pipefail
ARCS=${1:?arcs executable}; SAMPLE=${2:?sample session}; OUT=${3:?output folder}
PY="$(dirname "$ARCS")/python"

if [ ! -f "$SAMPLE/session.toml" ]; then
  echo "sample session $SAMPLE missing; regenerate it with:"
  echo "  $ARCS simulate data/scenes/sample.toml --out $SAMPLE --seed 1"
  exit 1
fi

echo "== arcs inspect $SAMPLE"
"$ARCS" inspect "$SAMPLE"

echo
echo "== arcs process $SAMPLE --out $OUT"
rm -rf "$OUT"
mkdir -p "$(dirname "$OUT")"
"$ARCS" process "$SAMPLE" --out "$OUT" --force

echo
echo "== per-lane clearance ($OUT/results.json)"
"$PY" - "$OUT" <<'PYEOF'
import json, sys
from pathlib import Path
out = Path(sys.argv[1])
res = json.loads((out / "results.json").read_text())
print(f"session {res['session']}   distance {res['distance_m']:.1f} m")
for m in res.get("missing", []):
    what = "no usable data" if m.get("whole_drive") else \
        f"{m['duration_s']:.1f} s without data, chainage {m['from_chainage_m'] or 0:.1f} to " + \
        (f"{m['to_chainage_m']:.1f} m" if m.get("to_chainage_m") is not None else "the end (no trajectory)")
    print(f"PARTIAL: {m['sensor']} ({m['file']}): {what}")
rows = [(s, l) for s in res.get("structures", []) for l in s.get("lanes", [])]
if not rows:
    print("no structures found")
else:
    hdr = f"{'id':>3} {'kind':<9} {'start m':>8} {'end m':>8} {'lane':>4} {'clear m':>8} {'+-1s m':>7} {'at m':>8} {'from st':>8} {'offset':>7}  sensor"
    print(hdr); print("-" * len(hdr))
    for s, l in rows:
        print(f"{s['id']:>3} {s['kind']:<9} {s['start_chainage_m']:>8.2f} {s['end_chainage_m']:>8.2f} "
              f"{l['lane']:>4} {l['clearance_m']:>8.3f} {l['uncertainty_m']:>7.3f} {l['chainage_m']:>8.2f} "
              f"{l['from_start_m']:>8.2f} {l['offset_from_left_border_m']:>7.2f}  {l['sensor']}"
              + (f"  WITHOUT {','.join(l['without'])}" if l.get("without") else "")
              + ("  NOT TRUSTED: " + l.get("doubt", "") if l.get("trusted") is False else ""))
    for s, l in rows:
        m = l.get("may_be_lower")
        if m:
            where = "elsewhere across the lane" if m["lane"] == l["lane"] else f"seen in lane {m['lane']}"
            print(f"CHECK: structure {s['id']} lane {l['lane']} may be lower: a thin part like the one {where}, "
                  f"between the scans, would leave {l['clearance_m'] - m['by_m']:.3f} m ({m['by_m']:.3f} m less)")
    for s in res.get("structures", []):
        for why in s.get("lane_count_doubt") or []:
            print(f"CHECK: structure {s['id']} lane count not fixed: {why}")
        if s.get("kind_doubt"):
            print(f"CHECK: structure {s['id']} kind not fixed: {s['kind_doubt']}")
    for s in res.get("structures", []):
        if s.get("below_posted"):
            print(f"WARNING: structure {s['id']} ({s.get('name', s['kind'])}) measures below its posted clearance")
for name in ("report.html", "report.pdf", "model.ply", "model.las", "clearances.csv", "quality.json"):
    p = out / name
    print(f"{'wrote' if p.exists() else 'missing':>7} {p}")
PYEOF
