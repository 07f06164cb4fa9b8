# Sourced by scripts/test-aarch64.sh and scripts/test-cuda.sh. `validate_with RUNNER NAME QUANT`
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

# `read_check_args "$@"`: the options both checks take, `--frames N` (default 40) and
# `--work DIR` (default a new temp folder, created); anything else is left in `rest` for the
# caller.
read_check_args() {
    frames=40 work="" rest=()
    while [ $# -gt 0 ]; do
        case "$1" in
            --frames) frames="$2"; shift ;;
            --work) work="$2"; shift ;;
            *) rest+=("$1") ;;
        esac
        shift
    done
    work="${work:-$(mktemp -d)}"
    mkdir -p "$work"
}
