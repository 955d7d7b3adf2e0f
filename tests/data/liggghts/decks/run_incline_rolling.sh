#!/usr/bin/env bash
# Runs in.incline_rolling for the rolling-resistance cases of `jaxchute validate` and writes
# ../incline_rolling.csv (the layout of incline.csv, with the rolling model and mu_r).
# Needs `liggghts` (Debian's liggghts 3.8.0) on PATH. Usage: ./run_incline_rolling.sh
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
out="$here/../incline_rolling.csv"
work="$(mktemp -d)"
echo "case,model,theta_deg,mu,mu_r,t_s,y_m,z_m,vy_mps,vz_mps,omegax_radps" > "$out"
for spec in "epsd2 15 0.3 0.05" "epsd2 30 0.3 0.1" "epsd2 15 0.3 0.3" "cdt 15 0.3 0.05" "cdt 30 0.3 0.1"; do
  read -r model ang mu mur <<< "$spec"
  case="${model}_a${ang}_mu${mu}_mur${mur}"
  mkdir -p "$work/$case"
  (cd "$work/$case" && liggghts -in "$here/in.incline_rolling" -var MODEL "$model" -var ANG "$ang" \
     -var MU "$mu" -var MUR "$mur" -var ODIR . -log log.liggghts > /dev/null)
  awk -v c="$case" -v m="$model" -v a="$ang" -v mu="$mu" -v r="$mur" \
    '!/^#/ {printf "%s,%s,%s,%s,%s,%s,%s,%s,%s,%s,%s\n", c, m, a, mu, r, $1, $2, $3, $4, $5, $6}' \
    "$work/$case/incline_series.txt" >> "$out"
done
rm -rf "$work"
