"""`make demo`: the longest end-to-end chain edgevio has, on its embedded default.

Seed 000's MCU model (CSA transformer VIO), trained on synthetic trajectories, exported,
quantized with a calibration set of training windows, checked against the STM32N6's
operator table and memory (`edgevio check`), run auto-regressively in int8 with
the integer reference on held-out trajectories (ATE/ARE against float and IMU dead
reckoning, via `edgevio evaluate`; the graph outputs the pose increment and the host
composes the absolute pose in float, as the ONNX metadata edgevio.output_kind says), compiled to C, built for the host and a Cortex-M55,
and verified byte for byte on both (QEMU mps3-an547 when installed), then validated over
the Cortex-M55's UART as a board would be (`edgevio validate`). Every stage is the real
CLI command, printed before it runs.

    python -m edgevio.demo [BUILD_DIR] [--quick]
"""

from __future__ import annotations

import json
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from edgevio import fileio

MODEL = "seed000_csa_mcu"
HELD_OUT_SEED = 1000


def sh(args: list[str], log: list) -> None:
    cmd = [str(a) for a in args]
    shown = " ".join(shlex.quote(c) for c in cmd)
    print(f"\n$ {shown}", flush=True)
    t0 = time.perf_counter()
    res = subprocess.run(cmd)
    log.append({"command": shown, "seconds": round(time.perf_counter() - t0, 1), "exit": res.returncode})
    if res.returncode != 0:
        print(f"demo: step failed with exit code {res.returncode}: {shown}", file=sys.stderr)
        sys.exit(res.returncode)


def edgevio(*args) -> list[str]:
    return [sys.executable, "-m", "edgevio.cli", *map(str, args)]


def main(argv: list[str]) -> int:
    quick = "--quick" in argv
    args = [a for a in argv if not a.startswith("--")]
    build = Path(args[0] if args else "build/demo")
    build.mkdir(parents=True, exist_ok=True)
    log: list = []
    t_start = time.perf_counter()
    epochs, n_train = (3, 8) if quick else (12, 24)

    print(f"edgevio demo: {MODEL} from PyTorch to verified int8 firmware, in {build}/")
    sh(edgevio("zoo", MODEL), log)
    sh(edgevio("train", MODEL, "--data", "synthetic", "-o", build / "ckpt.pt", "--epochs", epochs,
               "--num-sequences", n_train, "--eval-sequences", 3, "--quiet", "--json", build / "train.json"), log)
    sh(edgevio("export", build / "ckpt.pt", "-o", build / "model.onnx", "--json", build / "export.json"), log)

    # Calibration windows come from training trajectories; evaluation from unseen ones.
    from edgevio.data.windows import seed000_dataset, windows_to_trajectory
    from edgevio.data.loaders import write_tum_trajectory

    export_report = json.loads((build / "export.json").read_text())
    import onnx

    meta = {p.key: p.value for p in onnx.load(str(build / "model.onnx")).metadata_props}
    scaler = json.loads(meta["edgevio.input_scaler"])
    mean, scale = np.asarray(scaler["mean"]), np.asarray(scaler["scale"])
    input_name = export_report["inputs"][0]["name"]
    train = seed000_dataset(num_sequences=n_train, seed=0)
    pick = np.random.default_rng(0).permutation(len(train["inputs"]))[:512]
    fileio.write_npz(build / "calib.npz", {input_name: ((train["inputs"][pick] - mean) / scale).astype(np.float32)})
    held = seed000_dataset(num_sequences=2 if quick else 4, seed=HELD_OUT_SEED)
    fileio.write_npz(build / "heldout.npz", {input_name: ((held["inputs"] - mean) / scale).astype(np.float32)})

    sh(edgevio("quantize", build / "model.onnx", "--calib", build / "calib.npz", "-o", build / "model.q.onnx",
               "--json", build / "quantize.json"), log)
    sh(edgevio("check", build / "model.q.onnx", "--target", "stm32n6-npu", "--json", build / "check.json"), log)
    sh(edgevio("infer", build / "model.q.onnx", "--inputs", build / "heldout.npz", "-o", build / "y_ref.npz"), log)
    sh(edgevio("infer", build / "model.q.onnx", "--inputs", build / "heldout.npz", "-o", build / "y_ort.npz",
               "--engine", "ort"), log)
    y_ref, y_ort = fileio.read_npz(build / "y_ref.npz"), fileio.read_npz(build / "y_ort.npz")
    k = next(iter(y_ref))
    agree = float(np.mean(np.isclose(y_ref[k], y_ort[k], rtol=0, atol=1e-7)))
    print(f"reference interpreter vs onnxruntime on {len(y_ref[k])} held-out windows: {agree:.2%} of outputs identical")

    # Auto-regressive rollouts on the held-out trajectories: float (onnxruntime on the float
    # model), int8 (the integer reference: what the firmware computes), IMU dead reckoning.
    from edgevio.infer import run_onnxruntime
    from edgevio.lower.from_qdq import lower_qdq
    from edgevio.refint.interpreter import dequantize_outputs, quantize_inputs, run_program
    from edgevio.train.evaluate import dead_reckoning, rollout_with

    prog = lower_qdq(build / "model.q.onnx")
    out_name = next(iter(prog.float_outputs))

    def int8_raw(x):
        return dequantize_outputs(prog, run_program(prog, quantize_inputs(prog, {input_name: x})))[out_name]

    def float_raw(x):
        return run_onnxruntime(build / "model.onnx", {input_name: x})[out_name]

    # The graph outputs the pose increment (metadata edgevio.output_kind): the host composes
    # the absolute pose in float, as the Cortex-M does after the NPU.
    from edgevio.zoo.postprocess import composer_from_metadata

    compose = composer_from_metadata(meta)
    ids, stamps = held["sequence_ids"], held["timestamps"]
    est = {"int8": rollout_with(int8_raw, held["inputs"], ids, mean, scale, compose),
           "float": rollout_with(float_raw, held["inputs"], ids, mean, scale, compose)}
    dr = np.empty_like(est["int8"])
    for s in np.unique(ids):
        ix = np.flatnonzero(ids == s)
        dr[ix] = dead_reckoning(held["inputs"][ix], stamps[ix], held["gt_trajectories"][s], 200.0)
    est["dead_reckoning"] = dr
    results = {}
    s0 = int(np.unique(ids)[0])
    ix = np.flatnonzero(ids == s0)
    write_tum_trajectory(build / "gt.tum", windows_to_trajectory(stamps[ix], held["targets"][ix]))
    for who, poses in est.items():
        write_tum_trajectory(build / f"{who}.tum", windows_to_trajectory(stamps[ix], poses[ix]))
        sh(edgevio("evaluate", "--ref", build / "gt.tum", "--est", build / f"{who}.tum", "--align", "none",
                   "--json", build / f"evaluate_{who}.json"), log)
        results[who] = json.loads((build / f"evaluate_{who}.json").read_text())

    sh(edgevio("compile", build / "model.q.onnx", "--target", "cortex-m55", "-o", build / "fw",
               "--inputs", build / "heldout.npz", "--json", build / "compile.json"), log)
    have_arm = shutil.which("arm-none-eabi-gcc") is not None
    have_qemu = shutil.which("qemu-system-arm") is not None
    sh(["make", "-s", "-C", build / "fw", "firmware" if have_arm else "host"], log)
    sh(edgevio("verify", build / "fw", "--sim", "host", "--no-placement", "--json", build / "verify_host.json"), log)
    if have_arm and have_qemu:
        sh(edgevio("verify", build / "fw", "--sim", "qemu", "--profile", "--no-placement", "--json", build / "verify_qemu.json"), log)
        # the same firmware behind its UART, as on a board: 64 held-out windows over a socket
        heldout = fileio.read_npz(build / "heldout.npz", "held-out windows")
        fileio.write_npz(build / "serial.npz", {k: v[:64] for k, v in heldout.items()})
        sh(edgevio("validate", build / "fw", "--sim", "qemu", "--inputs", build / "serial.npz",
                   "--json", build / "validate_qemu.json"), log)
    else:
        print("\n(skipping the Cortex-M55 run: install gcc-arm-none-eabi libnewlib-arm-none-eabi qemu-system-arm)")

    sh(edgevio("report", build, "-o", build / "report.md"), log)

    q = json.loads((build / "quantize.json").read_text())
    print("\n== edgevio demo summary ==")
    print(f"model {MODEL}: int8 output SQNR on calibration {q['output_sqnr_db'][out_name]:.1f} dB, "
          f"{q['quantized_nodes']}/{q['nodes']} nodes int8")
    kind = meta.get("edgevio.output_kind", "pose")
    print(f"graph output {out_name} ({kind}{', composed on the host in float' if compose else ''}): "
          f"int8 scale {q['tensors'][out_name]['scale']:.3g} per LSB")
    print(f"held-out sequence {s0} ({held['shapes'][s0]}), unaligned, window ends:")
    for who in ("float", "int8", "dead_reckoning"):
        r = results[who]
        print(f"  {who:15s} ATE {r['ate_rmse_m']:.3f} m   ARE {r['are_rmse_deg']:.2f} deg")
    if results["int8"]["are_rmse_deg"] > 5 * results["float"]["are_rmse_deg"] + 1.0:
        print("  (the int8 rollout is far from the float one: see quantize.json's per-layer SQNR)")
    chk = json.loads((build / "check.json").read_text())
    cs, cm = chk["summary"], chk["memory"]
    print(f"on the STM32N6 (edgevio check): {cs['npu_steps']}/{cs['steps']} steps on the NPU, weights "
          f"{cm['weights_bytes'] / 1024:.1f} KiB, activations {cm['arena_bytes'] / 1024:.1f} KiB, "
          f"estimated {cs['estimated_us'] / 1000:.3f} ms")
    vh = json.loads((build / "verify_host.json").read_text())
    print(f"firmware vs reference: {json.dumps({k: vh[k] for k in vh if k in ('vectors', 'bytes_compared', 'bytes_differing')})} (host)")
    if (build / "verify_qemu.json").exists():
        vq = json.loads((build / "verify_qemu.json").read_text())
        print(f"firmware vs reference: {json.dumps({k: vq[k] for k in vq if k in ('vectors', 'bytes_compared', 'bytes_differing')})} (Cortex-M55, QEMU)")
    if (build / "validate_qemu.json").exists():
        va = json.loads((build / "validate_qemu.json").read_text())
        print(f"firmware vs reference over UART0: {json.dumps({k: va[k] for k in va if k in ('vectors', 'bytes_compared', 'bytes_differing')})} (serial harness, QEMU)")
    print(f"total {time.perf_counter() - t_start:.0f} s; artefacts in {build}/")
    fileio.write_json(build / "demo.json", {"steps": log, "evaluate": results})
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
