#!/usr/bin/env bash
# Sweep payloads with `qftjax retune`: one warm-started re-design per payload, starting from a
# previous run, keeping only the designs that pass the classical verifier (exit code 0).
#
#   experiments/examples/retune_payloads.sh RUN_DIR [OUT_ROOT]
#
# RUN_DIR: a `qftjax run`, `qftjax design` or `qftjax retune` output (e.g. runs/default).
# OUT_ROOT: where the per-payload retunes go (default runs/payloads).
#
# A payload is given as MASS_KG[:IYY_KG_M2]. There is no payload key in the config: the payload
# is the vehicle's new total mass (vehicle.mass: hover thrust, the fuzzy z universe, ArduCopter's
# hover throttle in the simulator) and, for the QFT attitude problem, the pitch inertia it gives
# the vehicle (vehicle.iyy, and vehicle.ixx for roll). The attitude plant 1/(I s^2 (tau_m s + 1))
# does not contain the mass: a payload entry without an inertia changes only the simulator, and
# retune reports "qft_problem_changed": false. Nothing derives an inertia from a mass: give it
# (measured, or computed from where the payload hangs). The inertias below are placeholders.
#
# Exit codes of qftjax retune: 0 verified, 1 not verified (outputs kept, marked in retune.json),
# 2 bad input (nothing written). Anything else (3 numerical failure, 130/143 interrupted) stops
# the sweep.
set -u

RUN_DIR=${1:?usage: $0 RUN_DIR [OUT_ROOT]}
OUT_ROOT=${2:-runs/payloads}
QFTJAX=${QFTJAX:-qftjax}              # e.g. QFTJAX="python -m qftjax"
# total mass (kg) [: pitch inertia (kg m^2), nominal; the [vehicle] range is kept as written]
PAYLOADS=${PAYLOADS:-"1.6 1.7:0.031 1.8:0.033 2.0:0.036"}
# extra retune flags, e.g. RETUNE_ARGS="--keep-if-verified --n-starts 16" (keep the previous design
# where it still verifies: a mass-only payload then costs one verification, no tuning)
read -r -a extra <<< "${RETUNE_ARGS:-}"

mkdir -p "$OUT_ROOT"
verified=()
failed=()
for p in $PAYLOADS; do
  mass=${p%%:*}
  args=(--set "vehicle.mass=$mass")
  if [[ $p == *:* ]]; then
    iyy=${p#*:}
    # nominal and a +-20 % range around it (the range must contain the nominal)
    lo=$(python -c "print(round($iyy*0.8, 6))")
    hi=$(python -c "print(round($iyy*1.2, 6))")
    args+=(--set "vehicle.iyy={nominal = $iyy, range = [$lo, $hi]}")
    args+=(--set "vehicle.ixx={nominal = $iyy, range = [$lo, $hi]}")
  fi
  out="$OUT_ROOT/payload_${mass}kg${iyy:+_iyy$iyy}"
  unset iyy
  echo "== $p -> $out"
  $QFTJAX retune --from "$RUN_DIR" "${args[@]}" ${extra[@]+"${extra[@]}"} --out "$out" --no-progress
  rc=$?
  case $rc in
    0) verified+=("$out") ;;
    1) failed+=("$out") ;;
    2) echo "bad input for payload $p (nothing written)"; exit 2 ;;
    *) echo "retune stopped (exit $rc)"; exit "$rc" ;;
  esac
done

echo
echo "verified designs (${#verified[@]}):"
for d in ${verified[@]+"${verified[@]}"}; do
  python - "$d" <<'EOF'
import json, sys
r = json.load(open(f"{sys.argv[1]}/retune.json"))
kf = r["key_figures"]
hf = kf["controller_hf_gain"]["new"]
pm = (kf.get("sampled") or kf.get("continuous") or {}).get("min_phase_margin_deg", {}).get("new")
sets = ", ".join(f"{s['key']}={s['new']}" for s in r["set"])
print(f"  {sys.argv[1]}: {sets}; HF gain {hf:.4g}; min PM {pm if pm is None else round(pm, 2)} deg; "
      f"header {sys.argv[1]}/design/qft_controller.h")
EOF
done
if ((${#failed[@]})); then
  echo "not verified (kept for inspection, nothing exported): ${failed[*]}"
fi
