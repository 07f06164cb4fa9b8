"""Compares `litevla validate` reports of one policy made by two builds (x86 vs aarch64, CPU vs
CUDA) on the same frames, field by field, for each exported type.

    python3 scripts/compare_validates.py WORK A B OUT [KEY=VALUE ...]

reads WORK/A-Q/report.json and WORK/B-Q/report.json for Q in f32 and q4_k_m, writes OUT (JSON,
KEY=VALUE pairs added as numbers where they parse), and exits non-zero when the F32 GGUF's
figures differ: same weights, same frames, same llama.cpp CPU code, so the answers must match.
"""

import json
import sys

FIELDS = ("frames", "drift", "conversion", "quantization", "quality", "worst", "verdict")


def load(work, build, quant):
    r = json.load(open(f"{work}/{build}-{quant}/report.json"))
    for w in r["worst"]:
        w.pop("copy", None)  # where the frame was copied: differs by folder only
    return {k: r[k] for k in FIELDS}


def main():
    work, a, b, out_path, *extra = sys.argv[1:]
    out = {}
    for pair in extra:
        key, value = pair.split("=", 1)
        try:
            out[key] = float(value) if "." in value else int(value)
        except ValueError:
            out[key] = value
    for quant in ("f32", "q4_k_m"):
        x, y = load(work, a, quant), load(work, b, quant)
        out[quant] = {
            "frames": x["frames"],
            "token_agreement_with_fp32": {
                a: x["drift"]["token_agreement"],
                b: y["drift"]["token_agreement"],
            },
            "quality": {a: x["quality"], b: y["quality"]},
            "verdict": {a: x["verdict"]["pass"], b: y["verdict"]["pass"]},
            "differing_fields": sorted(k for k in x if x[k] != y[k]),
        }
    with open(out_path, "w") as f:
        json.dump(out, f, indent=1)
    print(json.dumps(out, indent=1))
    bad = out["f32"]["differing_fields"]
    if bad:
        sys.exit(f"compare_validates: the F32 policy answers differently with {b}: {bad}")
    print(f"F32 answers with {b} equal the {a} run's")


if __name__ == "__main__":
    main()
