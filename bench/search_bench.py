"""The search bench: what the pre-filter rejects and costs, and what the search finds.

    python -m bench.search_bench --space seed000_mcu --trials 40 -o build/search-mcu
    python -m bench.search_bench --space seed000 --trials 8 -o build/search-seed000

Runs `edgevio search SPACE --trials N` (resuming if DIR holds the study), then trains and
scores the zoo's hand-picked model (the space's [search] model with its registered
arguments and `train`'s default settings) under the same per-trial budget, data and int8
scoring, and prints: trials finished, rejected by the pre-filter (never trained), pruned,
failed; the share of trial time that is not training (pre-filter + int8 scoring); the
best feasible int8 ATE beside the hand-picked model's. Options --epochs/--num-sequences
override the space's budget (a copy of the space is written to DIR).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tomllib
from pathlib import Path


def _space_copy(space: str, out: Path, epochs: int | None, num_sequences: int | None) -> Path:
    from edgevio.search import space as spaces

    text = spaces.space_path(space).read_text()
    raw = tomllib.loads(text)
    if epochs is None and num_sequences is None:
        return spaces.space_path(space)
    budget = raw.setdefault("budget", {})
    if epochs is not None:
        budget["epochs"] = epochs
    if num_sequences is not None:
        budget["num_sequences"] = num_sequences
    lines = []
    for section in ("search", "budget", "params"):
        lines.append(f"[{section}]")
        for k, v in raw.get(section, {}).items():
            lines.append(f"{k} = {_toml(v)}")
    path = out / f"{Path(space).stem}.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def _toml(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_toml(x)}" for k, x in v.items()) + " }"
    return repr(v)


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.search_bench")
    ap.add_argument("--space", default="seed000_mcu")
    ap.add_argument("--trials", type=int, default=40)
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--epochs", type=int, default=None)
    ap.add_argument("--num-sequences", type=int, default=None)
    ap.add_argument("--timeout", type=float, default=None)
    ap.add_argument("-o", "--output", default="build/search-bench")
    a = ap.parse_args(argv)
    out = Path(a.output)
    out.mkdir(parents=True, exist_ok=True)
    space_file = _space_copy(a.space, out, a.epochs, a.num_sequences)
    cmd = [sys.executable, "-m", "edgevio.cli", "search", str(space_file), "--trials", str(a.trials),
           "--jobs", str(a.jobs), "-o", str(out / "results"), "--quiet"]
    if a.timeout:
        cmd += ["--timeout", str(a.timeout)]
    print("$", " ".join(cmd), flush=True)
    res = subprocess.run(cmd)
    if res.returncode:
        return res.returncode
    summary = json.loads((out / "results" / "results.json").read_text())

    from edgevio.search import space as spaces
    from edgevio.search.objective import run_config

    sp = spaces.load(str(space_file))
    base_file = out / "baseline.json"
    if base_file.is_file():
        base = json.loads(base_file.read_text())
    else:
        base = run_config(sp, {}, {}, summary["target"], out / "results", out / "baseline", "synthetic")
        base_file.write_text(json.dumps(base, indent=1, default=str))
    c, t = summary["counts"], summary["time_s"]
    b = summary["best"]
    print(f"\nsearch bench: space {a.space} ({sp.model}), budget {sp.budget['epochs']} epochs x "
          f"{sp.budget['num_sequences']} sequences, target {summary['target']}, latency budget "
          f"{sp.latency_budget_us:.0f} us")
    print("| | value |\n|---|---|")
    print(f"| trials finished | {c['finished']} (+{c['failed']} failed) |")
    print(f"| rejected by the pre-filter (not trained) | {c['infeasible']} |")
    print(f"| pruned on validation loss | {c['pruned']} |")
    print(f"| trained and scored | {c['complete'] - c['infeasible']} |")
    if t["other_share"] is not None:
        print(f"| trial time not training (pre-filter + int8 scoring) | {t['other_share']:.1%} "
              f"(pre-filter {t['prefilter']:.0f} s = {t['prefilter'] / t['total']:.1%}, scoring {t['score']:.0f} s, "
              f"of {t['total']:.0f} s) |")
    cpu = summary.get("cpu_s")
    if cpu and cpu["other_share"] is not None:
        print(f"| trial CPU time not training (pre-filter + int8 scoring) | {cpu['other_share']:.1%} "
              f"(pre-filter {cpu['prefilter']:.0f} s = {cpu['prefilter'] / cpu['total']:.1%}, scoring {cpu['score']:.0f} s, "
              f"of {cpu['total']:.0f} s) |")
    ws = summary.get("worker_start")
    if ws and ws["workers"]:
        print(f"| worker start-up (imports before the first trial, not in the trials) | {ws['s']:.1f} s, "
              f"{ws['cpu_s']:.1f} CPU s ({ws['workers']} worker{'s' if ws['workers'] > 1 else ''}) |")
    if b is not None:
        print(f"| best feasible int8 ATE (trial {b['number']}) | {b['ate_m']:.3f} m, {b['latency_us']:.0f} us, "
              f"{b['weights_bytes']:,} B |")
    bp = base["prefilter"]
    if "score" in base:
        print(f"| zoo {sp.model} (hand-picked), same budget | {base['score']['ate_m']:.3f} m, {bp['latency_us']:.0f} us, "
              f"{bp['weights_bytes']:,} B |")
        print(f"| IMU dead reckoning, same sequences | {base['score']['dead_reckoning_ate_m']:.3f} m |")
    else:
        print(f"| zoo {sp.model} (hand-picked) | infeasible here: {'; '.join(bp['reasons'])} |")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
