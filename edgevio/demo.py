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

    python -m edgevio.demo [BUILD_DIR] [--train]

By default the model is the checkpoint shipped in the package (edgevio/zoo/checkpoints/,
written by scripts/train_demo_checkpoint.py with the same `edgevio train` settings);
--train (`make demo TRAIN=1`) trains it here first.
"""

from __future__ import annotations

import json
import resource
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
N_TRAIN = 24  # training sequences
CALIB_SEQUENCES = 6  # the first training sequences, where the 512 calibration windows come from
FIRMWARE_VECTORS = 64
# `make demo TRAIN=1` and scripts/train_demo_checkpoint.py train with these settings
TRAIN_SETTINGS = ["--epochs", "12", "--num-sequences", str(N_TRAIN), "--eval-sequences", "3", "--seed", "0"]


def shipped_checkpoint() -> Path:
    """The checkpoint the demo uses unless asked to train (scripts/train_demo_checkpoint.py)."""
    return Path(__file__).parent / "zoo" / "checkpoints" / f"{MODEL}.pt"


class Stages:
    """Runs the demo's commands, each as a numbered stage with its time: the CLI a user
    would type, printed before it runs."""

    def __init__(self, total: int):
        self.total, self.done, self.log = total, 0, []

    def run(self, title: str, args: list) -> None:
        self.done += 1
        cmd = [str(a) for a in args]
        prefix = [sys.executable, "-m", "edgevio.cli"]
        words = ["edgevio", *cmd[3:]] if cmd[:3] == prefix else cmd  # as a user types it
        shown = " ".join(shlex.quote(c) for c in words)
        print(f"\n[{self.done}/{self.total}] {title}\n$ {shown}", flush=True)
        t0 = time.perf_counter()
        res = subprocess.run(cmd)
        seconds = round(time.perf_counter() - t0, 1)
        self.log.append({"stage": title, "command": shown, "seconds": seconds, "exit": res.returncode})
        if res.returncode != 0:
            print(f"demo: stage {title!r} failed with exit code {res.returncode}: {shown}", file=sys.stderr)
            sys.exit(res.returncode)
        print(f"  ({seconds:.1f} s)", flush=True)

    def note(self, title: str, seconds: float) -> None:
        """A stage done in this process (data preparation, the rollouts)."""
        self.done += 1
        self.log.append({"stage": title, "command": "(python, edgevio.demo)", "seconds": round(seconds, 1), "exit": 0})
        print(f"[{self.done}/{self.total}] {title} ({seconds:.1f} s)", flush=True)


def edgevio(*args) -> list[str]:
    return [sys.executable, "-m", "edgevio.cli", *map(str, args)]


def main(argv: list[str]) -> int:
    train = "--train" in argv
    args = [a for a in argv if not a.startswith("--")]
    build = Path(args[0] if args else "build/demo")
    build.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    have_arm = shutil.which("arm-none-eabi-gcc") is not None
    have_qemu = shutil.which("qemu-system-arm") is not None
    on_m55 = have_arm and have_qemu
    st = Stages(16 + (2 if on_m55 else 0))

    ckpt = build / "ckpt.pt"
    if train:
        print(f"edgevio demo: {MODEL}, training it now (`make demo` without TRAIN=1 uses the shipped checkpoint), "
              f"from PyTorch to verified int8 firmware, in {build}/")
    else:
        print(f"edgevio demo: {MODEL} from the shipped checkpoint {shipped_checkpoint().name} (trained by "
              f"scripts/train_demo_checkpoint.py; `make demo TRAIN=1` trains it here), from PyTorch to verified "
              f"int8 firmware, in {build}/")
    if train:
        st.run("train (synthetic trajectories)", edgevio("train", MODEL, "--data", "synthetic", "-o", ckpt,
                                                         *TRAIN_SETTINGS, "--quiet", "--json", build / "train.json"))
    else:
        t0 = time.perf_counter()
        shutil.copyfile(shipped_checkpoint(), ckpt)
        (build / "train.json").unlink(missing_ok=True)  # an earlier TRAIN=1 run's report is not this model's
        st.note("shipped checkpoint copied", time.perf_counter() - t0)
    st.run("export to ONNX", edgevio("export", ckpt, "-o", build / "model.onnx", "--json", build / "export.json"))

    # Calibration windows come from training trajectories; evaluation from unseen ones.
    t0 = time.perf_counter()
    from edgevio.data.windows import seed000_dataset, windows_to_trajectory
    from edgevio.data.loaders import write_tum_trajectory

    export_report = json.loads((build / "export.json").read_text())
    import onnx

    meta = {p.key: p.value for p in onnx.load(str(build / "model.onnx")).metadata_props}
    scaler = json.loads(meta["edgevio.input_scaler"])
    mean, scale = np.asarray(scaler["mean"]), np.asarray(scaler["scale"])
    input_name = export_report["inputs"][0]["name"]
    # the first CALIB_SEQUENCES training trajectories (same generator seed) give 512 windows
    train_set = seed000_dataset(num_sequences=CALIB_SEQUENCES, seed=0)
    pick = np.random.default_rng(0).permutation(len(train_set["inputs"]))[:512]
    fileio.write_npz(build / "calib.npz", {input_name: ((train_set["inputs"][pick] - mean) / scale).astype(np.float32)})
    held = seed000_dataset(num_sequences=1, seed=HELD_OUT_SEED)
    heldout = {input_name: ((held["inputs"] - mean) / scale).astype(np.float32)}
    fileio.write_npz(build / "heldout.npz", heldout)
    # the firmware's own test vectors: FIRMWARE_VECTORS held-out windows spread over the
    # sequence (QEMU runs each in ~1.8 M instructions); verify on the host takes them all
    every = np.linspace(0, len(held["inputs"]) - 1, FIRMWARE_VECTORS).round().astype(int)
    fileio.write_npz(build / "vectors.npz", {k: v[every] for k, v in heldout.items()})
    st.note("calibration and held-out windows written", time.perf_counter() - t0)

    st.run("quantize to int8 (QDQ)", edgevio("quantize", build / "model.onnx", "--calib", build / "calib.npz",
                                             "-o", build / "model.q.onnx", "--quiet", "--json", build / "quantize.json"))
    st.run("check against the STM32N6", edgevio("check", build / "model.q.onnx", "--target", "stm32n6-npu",
                                                "--quiet", "--json", build / "check.json"))
    st.run("int8 inference, reference interpreter", edgevio("infer", build / "model.q.onnx", "--inputs",
                                                            build / "heldout.npz", "-o", build / "y_ref.npz"))
    st.run("int8 inference, onnxruntime", edgevio("infer", build / "model.q.onnx", "--inputs", build / "heldout.npz",
                                                  "-o", build / "y_ort.npz", "--engine", "ort"))
    y_ref, y_ort = fileio.read_npz(build / "y_ref.npz"), fileio.read_npz(build / "y_ort.npz")
    k = next(iter(y_ref))
    agree = float(np.mean(np.isclose(y_ref[k], y_ort[k], rtol=0, atol=1e-7)))

    # Auto-regressive rollouts on the held-out trajectories: float (onnxruntime on the float
    # model), int8 (the integer reference: what the firmware computes), IMU dead reckoning.
    t0 = time.perf_counter()
    from edgevio.infer import reference_predictor
    from edgevio.train.evaluate import dead_reckoning, rollout_with

    int8_raw = reference_predictor(build / "model.q.onnx")
    import onnxruntime

    float_session = onnxruntime.InferenceSession(str(build / "model.onnx"), providers=["CPUExecutionProvider"])
    out_name = float_session.get_outputs()[0].name

    def float_raw(x):  # batch 1 graph: one window at a time, one session for the whole rollout
        return np.concatenate([float_session.run([out_name], {input_name: w[None]})[0] for w in x])

    # The graph outputs the pose increment (metadata edgevio.output_kind): the host composes
    # the absolute pose in float, as the Cortex-M does after the NPU.
    from edgevio.zoo.postprocess import composer_from_metadata

    compose = composer_from_metadata(meta)
    ids, stamps = held["sequence_ids"], held["timestamps"]
    s0 = int(np.unique(ids)[0])
    ix = np.flatnonzero(ids == s0)  # the rollouts run on the first held-out sequence
    x0 = held["inputs"][ix]
    est = {"int8": rollout_with(int8_raw, x0, ids[ix], mean, scale, compose),
           "float": rollout_with(float_raw, x0, ids[ix], mean, scale, compose),
           "dead_reckoning": dead_reckoning(x0, stamps[ix], held["gt_trajectories"][s0], 200.0)}
    write_tum_trajectory(build / "gt.tum", windows_to_trajectory(stamps[ix], held["targets"][ix]))
    for who, poses in est.items():
        write_tum_trajectory(build / f"{who}.tum", windows_to_trajectory(stamps[ix], poses))
    st.note(f"rollouts on held-out sequence {s0}: float, int8, IMU dead reckoning", time.perf_counter() - t0)
    results = {}
    for who in est:
        st.run(f"evaluate the {who} trajectory", edgevio(
            "evaluate", "--ref", build / "gt.tum", "--est", build / f"{who}.tum", "--align", "none",
            "--label", who, "--json", build / f"evaluate_{who}.json"))
        results[who] = json.loads((build / f"evaluate_{who}.json").read_text())

    st.run("compile to C for the Cortex-M55", edgevio("compile", build / "model.q.onnx", "--target", "cortex-m55",
                                                      "-o", build / "fw", "--inputs", build / "vectors.npz",
                                                      "--json", build / "compile.json"))
    st.run("build the firmware (host" + (" and Cortex-M55)" if have_arm else ")"),
           ["make", "-s", "-C", build / "fw", "firmware" if have_arm else "host"])
    st.run("verify on the host, and against the float model",
           edgevio("verify", build / "fw", "--sim", "host", "--no-placement", "--float", build / "model.onnx",
                   "--inputs", build / "heldout.npz", "--json", build / "verify_host.json"))
    if on_m55:
        st.run("verify on the Cortex-M55 (QEMU mps3-an547), instructions per step",
               edgevio("verify", build / "fw", "--sim", "qemu", "--profile", "--no-placement", "--json",
                       build / "verify_qemu.json"))
        # the same firmware behind its UART, as on a board: the test vectors over a socket
        st.run("validate over the Cortex-M55's UART (QEMU), and against the float model",
               edgevio("validate", build / "fw", "--sim", "qemu", "--inputs", build / "vectors.npz",
                       "--float", build / "model.onnx", "--json", build / "validate_qemu.json"))
    else:
        print("\n(skipping the Cortex-M55 run: install gcc-arm-none-eabi libnewlib-arm-none-eabi qemu-system-arm)")
    fileio.write_json(build / "demo.json", {"steps": st.log, "model": MODEL,
                                            "checkpoint": "trained here" if train else "shipped"})
    st.run("report (HTML with figures, and Markdown)", edgevio("report", build, "-o", build / "report.html"))
    st.run("report (Markdown)", edgevio("report", build, "-o", build / "report.md"))
    summary(build, results, agree, len(y_ref[k]), s0, held, time.perf_counter() - t_start)
    return 0


def summary(build: Path, results: dict, agree: float, n_windows: int, s0: int, held: dict, seconds: float) -> None:
    q = json.loads((build / "quantize.json").read_text())
    chk = json.loads((build / "check.json").read_text())
    vh = json.loads((build / "verify_host.json").read_text())
    cs, cm = chk["summary"], chk["memory"]
    print("\n== edgevio demo summary ==")
    print(f"model {MODEL}: {q['quantized_nodes']}/{q['nodes']} nodes int8; output SQNR on calibration "
          + ", ".join(f"{v:.1f} dB" for v in q["output_sqnr_db"].values() if v is not None))
    print(f"int8 reference interpreter and onnxruntime agree on {agree:.2%} of {n_windows} held-out windows' outputs")
    print(f"held-out sequence {s0} ({held['shapes'][s0]}), unaligned:")
    for who in ("float", "int8", "dead_reckoning"):
        r = results[who]
        print(f"  {who:15s} ATE {r['ate_rmse_m']:.3f} m   ARE {r['are_rmse_deg']:.2f} deg")
    if vh.get("float"):
        from edgevio.accuracy import summary_lines

        print("firmware " + "\n".join(summary_lines(vh["float"])))
    print(f"STM32N6 (estimate): {cs['npu_steps']}/{cs['steps']} steps on the NPU, weights "
          f"{cm['weights_bytes'] / 1024:.1f} KiB, activations {cm['arena_bytes'] / 1024:.1f} KiB, "
          f"{cs['estimated_us'] / 1000:.3f} ms")
    runs = [("host", "verify_host.json"), ("Cortex-M55 in QEMU", "verify_qemu.json"),
            ("Cortex-M55 over UART in QEMU", "validate_qemu.json")]
    for where, f in runs:
        if (build / f).exists():
            r = json.loads((build / f).read_text())
            per = (r.get("timing") or {}).get("instructions_per_inference")
            print(f"firmware on the {where}: {r['vectors']} vectors, {r['bytes_differing']} of "
                  f"{r['bytes_compared']:,} output bytes differ from the reference"
                  + (f"; {per:,.0f} instructions per inference" if per else ""))
    ru = [resource.getrusage(who) for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN)]
    cpu = sum(r.ru_utime + r.ru_stime for r in ru)
    print(f"total {seconds:.0f} s ({cpu:.0f} s of CPU time in this process and the commands it ran; on a busy "
          f"machine the wall time is the longer one)")
    print(f"report: {(build / 'report.html').resolve()}")


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
