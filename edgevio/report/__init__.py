"""`edgevio report`: one page (Markdown, or HTML with figures) from the JSON reports the
other commands write. This module collects and checks the reports and renders Markdown;
html.py renders the HTML page, plots.py its figures, verdict.py the verdicts.

Reads the `--json` reports of export, rewrite, quantize, check, compile, verify, validate,
evaluate and train (and a build directory's build.json), recognized by their contents
rather than their file names, and renders what a reviewer asks: what runs where, what it
costs in memory and time, how accurate the int8 model is, and whether the firmware matched
the reference byte for byte. Deterministic: the same reports give the same bytes.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Callable, NamedTuple

from edgevio import fileio
from edgevio.errors import UserError
from edgevio.report import verdict as verdicts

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
    ("run", lambda d: isinstance(d.get("steps"), list) and bool(d["steps"])
     and all(isinstance(s, dict) and "command" in s for s in d["steps"])),  # the demo's demo.json
]


def kind_of(data: Any) -> str | None:
    if not isinstance(data, dict):
        return None
    return next((k for k, test in KINDS if test(data)), None)


# fields that differ between two copies of one report (compile --json adds them to build.json)
_INCIDENTAL = {"compile_seconds", "out", "seconds"}


def _same(a: dict, b: dict) -> bool:
    return {k: v for k, v in a.items() if k not in _INCIDENTAL} == {k: v for k, v in b.items() if k not in _INCIDENTAL}


# ---- what render reads of each kind, and its type ---------------------------------------
# A type name ("str", "int", "num", "bool", "list", "dict"), a {key: spec} table (other keys
# allowed), ("list", spec) or ("map", spec) for the items / values, ("opt", spec) where a
# missing or null field is normal (rendered "-"). A report that holds a field of another
# type is refused with one sentence naming the file and the field (a hand-edited or
# foreign report), rather than a traceback or a page with a wrong number on it.
_STR_LIST = ("list", "str")
# verify/validate --float: per output the five figures (l2r null where the float output is 0)
_FLOAT = {"model": "str", "inputs": "str", "samples": "int",
          "outputs": ("map", {"rmse": "num", "mae": "num", "max_error": "num", "cosine": "num", "l2r": ("opt", "num")})}
_MEMORY = {"arena_bytes": "int", "liveness_lower_bound": "int",
           "placement": ("list", {"offset": "int", "bytes": "int", "first_step": "int", "last_step": "int", "tensor": "str"})}
SCHEMAS: dict[str, dict[str, Any]] = {
    "train": {"model": "str", "epochs_done": "int", "steps": "int", "seconds": "num", "data": "str",
              "val_loss": "num", "evaluation": ("opt", {"model": ("opt", {"ate_rmse_m": ("opt", "num")})})},
    "export": {"model": "str", "params": "int", "opset": "int", "bytes": "int", "max_abs_diff": "num",
               "tolerance": "num", "op_types": ("map", "int"), "non_npu_nodes": ("opt", _STR_LIST)},
    "rewrite": {"changes": ("list", {"rule": "str", "node": "str", "applied": "bool", "detail": "str"}),
                "dynamic_matmuls_before": "list", "dynamic_matmuls_after": "list",
                "max_relative_diff": ("opt", "num")},
    "quantize": {"method": "str", "calibration_samples": "int", "weights": "str", "quantized_nodes": "int",
                 "nodes": "int", "output_sqnr_db": ("map", ("opt", "num")),
                 "layers": ("map", {"op": "str", "sqnr_db": ("opt", "num")}),
                 "float_nodes": ("list", {"node": "str", "op": "str", "reason": "str"})},
    "check": {"target": "str",
              "summary": {"npu_steps": "int", "steps": "int", "npu_mac_share": "num", "macs": "int",
                          "estimated_us": ("opt", "num"), "estimated_npu_us": ("opt", "num"),
                          "estimated_cpu_us": ("opt", "num")},
              "memory": {"weights_bytes": "int", "arena_bytes": "int",
                         "regions": ("map", {"region": "str", "use": ("opt", "num"), "fits": "bool"})},
              "steps": ("list", {"step": "str", "op": "str", "unit": "str", "macs": "int", "us": ("opt", "num"),
                                 "reasons": _STR_LIST, "notes": _STR_LIST})},
    "compile": {"target": "str", "rounding": "str", "steps": "int", "kernels": _STR_LIST,
                "memory": {"weights_bytes": "int", "arena_bytes": "int", "liveness_lower_bound": "int",
                           "io_bytes": ("map", "int")}},
    "verify": {"sim": "str", "vectors": "int", "bytes_compared": "int", "bytes_differing": "int",
               "timing": ("opt", {"instructions_per_inference": ("opt", "num"), "seconds_per_inference": ("opt", "num")}),
               "float": ("opt", _FLOAT), "memory": ("opt", _MEMORY)},
    "validate": {"device": "str", "vectors": "int", "bytes_compared": "int", "bytes_differing": "int",
                 "timing": ("opt", {"instructions_per_inference": ("opt", "num"), "seconds_per_inference": ("opt", "num")}),
                 "float": ("opt", _FLOAT)},
    "evaluate": {"est": "str", "ate_rmse_m": "num", "are_rmse_deg": "num", "rpe_trans_rmse_m": ("opt", "num"),
                 "rpe_rot_rmse_deg": ("opt", "num"), "align": "str", "label": ("opt", "str"),
                 "series": ("opt", {"t_s": ("list", "num"), "ref_xyz": ("list", ("list", "num")),
                                    "est_xyz": ("list", ("list", "num")), "ate_m": ("list", "num"),
                                    "are_deg": ("list", "num")})},
    "run": {"steps": ("list", {"command": "str", "seconds": "num", "exit": "int", "stage": ("opt", "str")})},
}
_WANT = {"str": "a string", "int": "an integer", "num": "a number", "bool": "true or false",
         "list": "a list", "dict": "an object"}
_IS = {"str": lambda v: isinstance(v, str),
       "int": lambda v: isinstance(v, int) and not isinstance(v, bool),
       "num": lambda v: isinstance(v, (int, float)) and not isinstance(v, bool),
       "bool": lambda v: isinstance(v, bool), "list": lambda v: isinstance(v, list), "dict": lambda v: isinstance(v, dict)}


def _shown(v: Any) -> str:
    text = json.dumps(v)
    return text if len(text) <= 40 else text[:37] + "..."


def _conform(value: Any, spec: Any, field: str, file: str) -> None:
    """UserError naming `file` (e.g. "verify report r.json") and `field` where `value` is not
    what `spec` says."""
    if isinstance(spec, tuple) and spec[0] == "opt":
        if value is not None:
            _conform(value, spec[1], field, file)
        return
    if isinstance(spec, str):
        if not _IS[spec](value):
            raise UserError(f"{file}: field {field} is {_shown(value)}, not {_WANT[spec]}.")
        return
    if isinstance(spec, tuple):  # ("list", item) or ("map", value)
        container = spec[0]
        _conform(value, "list" if container == "list" else "dict", field, file)
        items = enumerate(value) if container == "list" else value.items()
        for k, v in items:
            _conform(v, spec[1], f"{field}[{k!r}]" if container == "map" else f"{field}[{k}]", file)
        return
    _conform(value, "dict", field, file)
    for key, sub in spec.items():
        if key not in value and not (isinstance(sub, tuple) and sub[0] == "opt"):
            raise UserError(f"{file}: field {field + '.' if field else ''}{key} is missing.")
        _conform(value.get(key), sub, f"{field}.{key}" if field else key, file)


def _regular_files(directory: Path) -> list[Path]:
    """A directory's *.json and */build.json that are regular files: a FIFO or device named
    x.json would block the read (or never end), so it is not a report."""
    return [f for f in sorted(directory.glob("*.json")) + sorted(directory.glob("*/build.json")) if f.is_file()]


class ReadInput(NamedTuple):
    """One file report reads, read and parsed once (input_files and collect both use it)."""
    given: Path          # the path on the command line
    file: Path | None    # the file read (None: `given` does not exist or is not a regular file)
    explicit: bool       # given by name, not found in a directory
    data: Any            # its JSON, or the exception that stopped the read


def read_inputs(paths: list[str | Path]) -> list[ReadInput]:
    """Each file given by name, and a directory's *.json and */build.json, in order."""
    read = []
    for p in map(Path, paths):
        if p.is_dir():
            files, explicit = _regular_files(p), False
        elif p.is_file():
            files, explicit = [p], True
        else:
            why = ("is not a regular file (a FIFO or device is never read)" if p.exists() else "does not exist")
            read.append(ReadInput(p, None, True, UserError(f"report input {p} {why}.")))
            continue
        for f in files:
            try:
                data = fileio.json_loads(f.read_text())
            except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
                data = exc
            read.append(ReadInput(p, f, explicit, data))
    return read


def input_files(read: list[ReadInput]) -> list[Path]:
    """The files collect reads as reports: each file given by name, and a directory's *.json
    and */build.json that are edgevio reports (not, say, the page's own --json from an
    earlier run, which report may overwrite) or cannot be read (collect names those; never
    overwrite one)."""
    return [r.file for r in read if r.file is not None
            and (r.explicit or isinstance(r.data, Exception) or kind_of(r.data) is not None)]


def collect(paths: list[str | Path], read: list[ReadInput]) -> dict[str, list[tuple[str, dict]]]:
    """Reports by kind from read_inputs(paths), each as (file name, contents), in file-name order. A directory
    contributes every report among its *.json files (and its fw/build.json-style
    subdirectories' build.json); a file given by name must be a report."""
    found: dict[str, list[tuple[str, dict]]] = {k: [] for k, _ in KINDS}
    for p, f, explicit, data in read:
        if f is None:
            raise data
        if isinstance(data, Exception):
            # in a directory too: an unreadable *.json there is most likely a report cut
            # short (a copy interrupted, a disk full), and a page rendered without it would
            # look complete while a section (and maybe the verdict) is missing. A reviewer
            # reads the page, not stderr, so a warning is not enough: stop and name it.
            if explicit:
                raise UserError(f"report input {f} is not a JSON file ({_reason(data)}).")
            raise UserError(f"report input {f} is not a JSON file ({_reason(data)}): repair it or move it "
                            f"out of {p}.")
        kind = kind_of(data)
        if kind is None:
            if explicit:
                raise UserError(f"report input {f} is not a report of an edgevio command.")
            continue  # valid JSON of another tool's: not ours to render
        _conform(data, SCHEMAS[kind], "", f"{kind} report {f}")
        name = str(f.relative_to(p)) if not explicit else f.name
        if any(_same(data, seen) for _, seen in found[kind]):
            continue  # the same report twice (compile --json and the build's build.json)
        found[kind].append((name, data))
    if not any(found.values()):
        raise UserError(f"no edgevio JSON reports found in {', '.join(map(str, paths))} "
                        "(write them with each command's --json).")
    return found


def _reason(exc: Exception) -> str:
    if isinstance(exc, json.JSONDecodeError):
        return f"{exc.msg}: line {exc.lineno} column {exc.colno}"
    if isinstance(exc, UnicodeDecodeError):
        return "not UTF-8 text"
    return exc.strerror or type(exc).__name__


def _kib(n) -> str:
    return f"{n / 1024:.1f} KiB"


def _pct(use) -> str:
    """A region's share used; null where the region is unbounded (capacity 0)."""
    return "-" if use is None else f"{100 * use:.1f}%"


def _table(header: list[str], rows: list[list[Any]]) -> list[str]:
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return out


def _timing(t: dict) -> str:
    if t.get("instructions_per_inference") is not None:
        return f"{t['instructions_per_inference']:,.0f} instructions"
    if t.get("seconds_per_inference") is not None:
        return f"{t['seconds_per_inference'] * 1e6:.1f} us"
    return "-"


def render(found: dict[str, list[tuple[str, dict]]], tolerance: float = verdicts.DEFAULT_TOLERANCE) -> str:
    model = next((d.get("model") for k in ("export", "quantize", "check", "compile") for _, d in found[k] if d.get("model")), "model")
    lines = [f"# edgevio report: {Path(str(model)).name}", ""]
    for name, d in found["train"]:
        ate = ((d.get("evaluation") or {}).get("model") or {}).get("ate_rmse_m")  # train's held-out rollout
        lines += ["## Training", "", f"- `{name}`: {d['model']}, {d['epochs_done']} epochs, {d['steps']} steps in "
                  f"{d['seconds']:.0f} s on {d['data']}; validation loss {d['val_loss']:.4g}"
                  + (f"; held-out rollout ATE {ate:.3f} m" if ate is not None else ""), ""]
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
                     if d.get("max_relative_diff") is not None else "")]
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
                  + ", ".join(f"{k} {v:.1f} dB" if v is not None else f"{k} -"  # null: the output stays float
                              for k, v in sorted(d["output_sqnr_db"].items()))]
        if worst:
            lines += ["- lowest layer SQNR: " + ", ".join(f"{k} ({op}) {s:.1f} dB" for s, k, op in worst)]
        lines += [f"- left in float: {f['node']} ({f['op']}): {f['reason']}" for f in d["float_nodes"]] + [""]
    for name, d in found["check"]:
        s, m = d["summary"], d["memory"]
        lines += [f"## Placement on {d['target']} (`{name}`)", "",
                  f"- {s['npu_steps']}/{s['steps']} steps on the NPU, {100 * s['npu_mac_share']:.1f}% of {s['macs']:,} MACs"
                  + (f"; estimated {s['estimated_us'] / 1000:.3f} ms (NPU {s['estimated_npu_us'] / 1000:.3f}, "
                     f"CPU {s['estimated_cpu_us'] / 1000:.3f}; first-order cost model)"
                     if all(s.get(k) is not None for k in ("estimated_us", "estimated_npu_us", "estimated_cpu_us")) else ""),
                  f"- weights {_kib(m['weights_bytes'])}, activation arena {_kib(m['arena_bytes'])}: "
                  + ", ".join(f"{k} in {r['region']} {_pct(r.get('use'))} ({'fits' if r['fits'] else 'DOES NOT FIT'})"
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
    runs = verdicts.firmware_runs(found)
    if runs:
        lines += ["## Firmware against the reference interpreter", ""] + _table(
            ["report", "run", "vectors", "bytes compared", "bytes differing", "per inference"],
            [[f"`{n}`", what, d["vectors"], f"{d['bytes_compared']:,}", d["bytes_differing"], _timing(d.get("timing") or {})]
             for n, what, d in runs]) + [""]
    if found["evaluate"]:
        lines += ["## Odometry accuracy", ""] + _table(
            ["report", "estimate", "ATE RMSE m", "ARE RMSE deg", "RPE trans m", "RPE rot deg", "alignment"],
            [[f"`{n}`", d["est"], f"{d['ate_rmse_m']:.3f}", f"{d['are_rmse_deg']:.2f}",
              f"{d['rpe_trans_rmse_m']:.3f}" if d.get("rpe_trans_rmse_m") is not None else "-",
              f"{d['rpe_rot_rmse_deg']:.2f}" if d.get("rpe_rot_rmse_deg") is not None else "-", d["align"]]
             for n, d in found["evaluate"]]) + [""]
    floats = [(n, what, d["float"]) for n, what, d in runs if d.get("float")]
    if floats:
        lines += ["## Firmware against the float model", ""] + _table(
            ["report", "run", "output", "samples", "RMSE", "MAE", "max error", "cosine", "L2 relative"],
            [[f"`{n}`", what, out, f["samples"], *float_cells(m)] for n, what, f in floats
             for out, m in f["outputs"].items()]) + [""]
    lines += ["## Verdict", ""] + [f"- {what}: {verdicts.word(v)}: {v.sentence}." for what, v in (
        ("firmware", verdicts.firmware(found)), ("accuracy", verdicts.accuracy(found, tolerance)))]
    return "\n".join(lines) + "\n"


def float_cells(m: dict) -> list[str]:
    """RMSE, MAE, max error, cosine, L2 relative error of a --float comparison, as shown."""
    return [f"{m['rmse']:.4g}", f"{m['mae']:.4g}", f"{m['max_error']:.4g}", f"{m['cosine']:.6f}",
            "-" if m["l2r"] is None else f"{m['l2r']:.4g}"]


def report(paths: list[str | Path], output: str | Path, json_path: str | Path | None = None,
           tolerance: float = verdicts.DEFAULT_TOLERANCE) -> dict[str, Any]:
    """The page at `output`: HTML with figures for .html / .htm, else Markdown. Returns what
    was read and the verdicts."""
    from edgevio.commands._common import check_outputs

    read = read_inputs(paths)
    # before any other work: `report build -o build/build.json` would replace an input
    check_outputs(inputs=list(paths) + input_files(read), outputs=(output, json_path))
    if not (tolerance >= 0 and tolerance != float("inf")):
        raise UserError(f"--tolerance must be a finite fraction >= 0 (0.25 = int8 up to 25% worse), got {tolerance}.")
    found = collect(paths, read)
    if Path(output).suffix.lower() in (".html", ".htm"):
        from edgevio.report.html import render_html

        fileio.write_text(output, render_html(found, tolerance))
    else:
        fileio.write_text(output, render(found, tolerance))
    fw, acc = verdicts.firmware(found), verdicts.accuracy(found, tolerance)
    return {"output": str(output), "reports": {k: [n for n, _ in v] for k, v in found.items() if v},
            "verdict": {"firmware": {"ok": fw.ok, "sentence": fw.sentence},
                        "accuracy": {"ok": acc.ok, "sentence": acc.sentence, "tolerance": tolerance}}}
