# Sourced by scripts/test-aarch64.sh and scripts/test-cuda.sh: `validate_with RUNNER NAME QUANT`
# validates the quick demo's exported QUANT GGUF ($d/export) against its FP32 checkpoint on
# the first $frames validation frames with RUNNER (a litevla binary or a function wrapping
# one), writing $work/NAME-QUANT/report.json for scripts/compare_validates.py.
validate_with() {
    local rc=0
    "$1" validate --reference "$d/checkpoints/demo-merged" --candidate "$d/export/demo-$3.gguf" \
        --data "$d/data/demo" --max-frames "$frames" --out "$work/$2-$3" || rc=$?
    # 0 pass, 1 fail: both are answers; 2 could not run.
    [ "$rc" -le 1 ] || { echo "$(basename "$0"): $2 validate $3 could not run (exit $rc)" >&2; exit 1; }
}
