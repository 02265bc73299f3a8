"""`edgevio report`: one Markdown page from the JSON reports the other commands write.

Reads the `--json` reports of export, rewrite, quantize, check, compile, verify, validate,
evaluate and train (and a build directory's build.json), recognized by their contents
rather than their file names, and renders what a reviewer asks: what runs where, what it
costs in memory and time, how accurate the int8 model is, and whether the firmware matched
the reference byte for byte. Deterministic: the same reports give the same bytes.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Callable

from edgevio import fileio
from edgevio.errors import UserError

KINDS: list[tuple[str, Callable[[dict], bool]]] = [
    ("train", lambda d: "epochs_done" in d and "history" in d),
    ("export", lambda d: "op_types" in d and "max_abs_diff" in d),
    ("rewrite", lambda d: "dynamic_matmuls_before" in d),
    ("quantize", lambda d: "output_sqnr_db" in d and "layers" in d),
    ("check", lambda d: isinstance(d.get("summary"), dict) and "npu_steps" in d["summary"]),
    ("compile", lambda d: "kernels" in d and "accumulator_bounds" in d),
    ("verify", lambda d: "bytes_compared" in d and "sim" in d),
    ("validate", lambda d: "bytes_compared" in d and "device" in d),
    ("evaluate", lambda d: "ate_rmse_m" in d and "are_rmse_deg" in d),
]


def kind_of(data: Any) -> str | None:
    if not isinstance(data, dict):
        return None
    return next((k for k, test in KINDS if test(data)), None)


# fields that differ between two copies of one report (compile --json adds them to build.json)
_INCIDENTAL = {"compile_seconds", "out", "seconds"}


def _same(a: dict, b: dict) -> bool:
    return {k: v for k, v in a.items() if k not in _INCIDENTAL} == {k: v for k, v in b.items() if k not in _INCIDENTAL}


def collect(paths: list[str | Path]) -> dict[str, list[tuple[str, dict]]]:
    """Reports by kind, each as (file name, contents), in file-name order. A directory
    contributes every report among its *.json files (and its fw/build.json-style
    subdirectories' build.json); a file given by name must be a report."""
    found: dict[str, list[tuple[str, dict]]] = {k: [] for k, _ in KINDS}
    for p in map(Path, paths):
        if p.is_dir():
            files = sorted(p.glob("*.json")) + sorted(p.glob("*/build.json"))
            explicit = False
        elif p.is_file():
            files, explicit = [p], True
        else:
            raise UserError(f"report input {p} does not exist.")
        for f in files:
            try:
                data = json.loads(f.read_text())
            except (OSError, UnicodeDecodeError, json.JSONDecodeError):
                if explicit:
                    raise UserError(f"report input {f} is not a JSON file.") from None
                continue
            kind = kind_of(data)
            if kind is None:
                if explicit:
                    raise UserError(f"report input {f} is not a report of an edgevio command.")
                continue
            name = str(f.relative_to(p)) if not explicit else f.name
            if any(_same(data, seen) for _, seen in found[kind]):
                continue  # the same report twice (compile --json and the build's build.json)
            found[kind].append((name, data))
    if not any(found.values()):
        raise UserError(f"no edgevio JSON reports found in {', '.join(map(str, paths))} "
                        "(write them with each command's --json).")
    return found


def _kib(n) -> str:
    return f"{n / 1024:.1f} KiB"


def _table(header: list[str], rows: list[list[Any]]) -> list[str]:
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return out


def _timing(t: dict) -> str:
    if "instructions_per_inference" in t:
        return f"{t['instructions_per_inference']:,.0f} instructions"
    if "seconds_per_inference" in t:
        return f"{t['seconds_per_inference'] * 1e6:.1f} us"
    return "-"


def render(found: dict[str, list[tuple[str, dict]]]) -> str:
    model = next((d.get("model") for k in ("export", "quantize", "check", "compile") for _, d in found[k] if d.get("model")), "model")
    lines = [f"# edgevio report: {Path(str(model)).name}", ""]
    for name, d in found["train"]:
        ev = d.get("evaluation", {})
        lines += ["## Training", "", f"- `{name}`: {d['model']}, {d['epochs_done']} epochs, {d['steps']} steps in "
                  f"{d['seconds']:.0f} s on {d['data']}; validation loss {d['val_loss']:.4g}"
                  + (f"; held-out rollout ATE {ev['ate_m']:.3f} m" if "ate_m" in ev else ""), ""]
    for name, d in found["export"]:
        bad = d.get("non_npu_nodes") or []
        lines += ["## Model", "", f"- `{name}`: {d['model']}, {d['params']:,} parameters, opset {d['opset']}, "
                  f"{d['bytes']:,} bytes; onnxruntime parity {d['max_abs_diff']:.2g} (tolerance {d['tolerance']:g})",
                  "- ops: " + ", ".join(f"{k} x{v}" for k, v in sorted(d["op_types"].items())),
                  f"- NPU operators only: {'yes' if not bad else 'no: ' + ', '.join(bad[:8])}", ""]
    for name, d in found["rewrite"]:
        applied = [c for c in d["changes"] if c["applied"]]
        skipped = [c for c in d["changes"] if not c["applied"]]
        lines += ["## Rewrites", "", f"- `{name}`: {len(applied)} applied, {len(skipped)} skipped; MatMuls of two runtime "
                  f"tensors {len(d['dynamic_matmuls_before'])} -> {len(d['dynamic_matmuls_after'])}"
                  + (f"; onnxruntime equivalence {d['max_relative_diff']:.2g} of the output's magnitude"
                     if "max_relative_diff" in d else "")]
        by_rule: dict[str, int] = {}
        for c in applied:
            by_rule[c["rule"]] = by_rule.get(c["rule"], 0) + 1
        lines += [f"- {rule}: {n}" for rule, n in sorted(by_rule.items())]
        lines += [f"- skipped {c['rule']} at {c['node']}: {c['detail']}" for c in skipped] + [""]
    for name, d in found["quantize"]:
        worst = sorted(((v["sqnr_db"], k, v["op"]) for k, v in d["layers"].items() if v.get("sqnr_db") is not None))[:5]
        lines += ["## Quantization", "", f"- `{name}`: {d['method']}, {d['calibration_samples']} calibration samples, "
                  f"{d['weights']} weights; {d['quantized_nodes']}/{d['nodes']} nodes int8",
                  "- output SQNR (int8 vs float, calibration set): "
                  + ", ".join(f"{k} {v:.1f} dB" for k, v in sorted(d["output_sqnr_db"].items()))]
        if worst:
            lines += ["- lowest layer SQNR: " + ", ".join(f"{k} ({op}) {s:.1f} dB" for s, k, op in worst)]
        lines += [f"- left in float: {f['node']} ({f['op']}): {f['reason']}" for f in d["float_nodes"]] + [""]
    for name, d in found["check"]:
        s, m = d["summary"], d["memory"]
        lines += [f"## Placement on {d['target']} (`{name}`)", "",
                  f"- {s['npu_steps']}/{s['steps']} steps on the NPU, {100 * s['npu_mac_share']:.1f}% of {s['macs']:,} MACs"
                  + (f"; estimated {s['estimated_us'] / 1000:.3f} ms (NPU {s['estimated_npu_us'] / 1000:.3f}, "
                     f"CPU {s['estimated_cpu_us'] / 1000:.3f}; first-order cost model)" if s.get("estimated_us") is not None else ""),
                  f"- weights {_kib(m['weights_bytes'])}, activation arena {_kib(m['arena_bytes'])}: "
                  + ", ".join(f"{k} in {r['region']} {100 * r['use']:.1f}% ({'fits' if r['fits'] else 'DOES NOT FIT'})"
                              for k, r in sorted(m["regions"].items()))]
        cpu = [st for st in d["steps"] if st["unit"] == "cpu"]
        if cpu:
            lines += ["", "CPU steps:", ""] + _table(["step", "op", "MACs", "est. us", "why"], [
                [st["step"], st["op"], f"{st['macs']:,}", st["us"] if st["us"] is not None else "-",
                 "; ".join(st["reasons"] + st["notes"]) or "-"] for st in cpu[:20]])
            if len(cpu) > 20:
                lines += [f"", f"... and {len(cpu) - 20} more"]
        lines += [""]
    for name, d in found["compile"]:
        m = d["memory"]
        lines += [f"## Firmware (`{name}`)", "", f"- target {d['target']}, rounding {d['rounding']}, {d['steps']} steps, "
                  f"kernels {', '.join(d['kernels'])}",
                  f"- weights {m['weights_bytes']:,} B, arena {m['arena_bytes']:,} B (liveness lower bound "
                  f"{m['liveness_lower_bound']:,} B), I/O {sum(m['io_bytes'].values()):,} B", ""]
    runs = [(n, "verify --sim " + d["sim"], d) for n, d in found["verify"]] + [(n, "validate on " + d["device"], d) for n, d in found["validate"]]
    if runs:
        lines += ["## Firmware against the reference interpreter", ""] + _table(
            ["report", "run", "vectors", "bytes compared", "bytes differing", "per inference"],
            [[f"`{n}`", what, d["vectors"], f"{d['bytes_compared']:,}", d["bytes_differing"], _timing(d.get("timing", {}))]
             for n, what, d in runs]) + [""]
    if found["evaluate"]:
        lines += ["## Odometry accuracy", ""] + _table(
            ["report", "estimate", "ATE RMSE m", "ARE RMSE deg", "RPE trans m", "RPE rot deg", "alignment"],
            [[f"`{n}`", d["est"], f"{d['ate_rmse_m']:.3f}", f"{d['are_rmse_deg']:.2f}",
              f"{d['rpe_trans_rmse_m']:.3f}" if d.get("rpe_trans_rmse_m") is not None else "-",
              f"{d['rpe_rot_rmse_deg']:.2f}" if d.get("rpe_rot_rmse_deg") is not None else "-", d["align"]]
             for n, d in found["evaluate"]]) + [""]
    differing = sum(d["bytes_differing"] for _, _, d in runs)
    verdict = ("every compared firmware output byte equals the reference" if runs and not differing
               else f"{differing} firmware output bytes differ from the reference" if runs else "no firmware run reported")
    lines += ["## Verdict", "", f"- {verdict}."]
    return "\n".join(lines) + "\n"


def report(paths: list[str | Path], output: str | Path) -> dict[str, Any]:
    fileio.check_writable(output)
    found = collect(paths)
    fileio.write_text(output, render(found))
    return {"output": str(output), "reports": {k: [n for n, _ in v] for k, v in found.items() if v}}
