"""Fit edgevio check's NPU cost coefficients to the STM32N6570-DK figures of REFERENCE.md
section 1, on architecture-equivalent torch models (bench/npu_equivalents.py) and seed 000.

    python -m bench.npu_cost_fit            # fit, then the table of estimates vs board figures

Each model is exported (opset 17, BatchNorm folded), quantized on 4 random inputs, lowered
(partially: nodes edgevio has no integer kernel for are float CPU steps, as ST's tools run
them in software) and placed by the profile's operator table. Its latency is then

    NPU:  dense MACs / (npu_macs_per_cycle * npu_utilization) + depthwise MACs /
          npu_depthwise_macs_per_cycle + elements / npu_elements_per_cycle + npu_cycles_per_step
    CPU:  edgevio's int8 kernels at [cost.cpu_ops] (measured in QEMU), float steps at
          [cost.cpu_ops] cpu (fixed here: a Helium float kernel, ~10 cycles an element)

and the two free NPU coefficients (cycles per step, depthwise MACs per cycle) minimize the
largest ratio between estimate and board figure (TinyBERT's "over 100 ms" counts as met at
or above 100 ms). Four figures and two coefficients: a first-order model, not a simulator.

It then asks whether the Resize steps in software, rather than the depthwise rate, could
carry MoveNet's slowness: the depthwise rate is held at the dense one (a plausible NPU)
and the Resize cost per output element is fitted instead, with the cycles per step.
"""

from __future__ import annotations

import math
import sys
import tempfile
from pathlib import Path

import numpy as np

from bench.npu_equivalents import BOARD_MS, MODELS, build

FLOAT_CYCLES_PER_ELEMENT = 10.0


def quantized(name: str, work: Path) -> Path:
    import torch

    from edgevio import fileio
    from edgevio.export import LoadedModel, deploy_form, to_onnx
    from edgevio.quant.quantize import quantize

    f, c, q = work / f"{name}.onnx", work / f"{name}.calib.npz", work / f"{name}.q.onnx"
    if name in MODELS:
        model, shape = build(name)
        with torch.no_grad():
            torch.onnx.export(deploy_form(model), (torch.zeros(shape),), str(f), dynamo=False, opset_version=17,
                              input_names=["x"], do_constant_folding=True)
        inputs = {"x": shape}
    else:  # a zoo model, exported as `edgevio export` does
        from edgevio import zoo

        net = zoo.get(name).eval()
        data, _ = to_onnx(LoadedModel(net, name, dict(zoo.entry(name).kwargs), "zoo"))
        fileio.write_bytes(f, data)
        inputs = dict(net.input_spec)
    rng = np.random.default_rng(0)
    fileio.write_npz(c, {k: rng.standard_normal((4, *s[1:])).astype(np.float32) for k, s in inputs.items()})
    quantize(f, c, q, sqnr=False, output_bits=8)  # int8 throughout, as the models ST's figures are of
    return q


def features(path: Path, profile) -> dict[str, float]:
    from edgevio import check as ch
    from edgevio.commands.compile import load_program

    prog = load_program(path, profile.rounding, partial=True)
    table, cost = ch.rules(profile), ch.cost_model(profile)
    f = dict(dense=0.0, depthwise=0.0, steps=0.0, elements=0.0, cpu_int8=0.0, float_macs=0.0, float_elements=0.0,
             resize_elements=0.0)
    for step in prog.steps:
        pl = ch.place(prog, step, table, "cpu")
        fa = pl["facts"]
        if fa["op"] == "reshape":
            continue
        if pl["unit"] == "npu":
            f["depthwise" if fa.get("depthwise") else "dense"] += fa["macs"]
            f["steps"] += 1
            f["elements"] += fa["out_elements"]
        elif fa["op"] == "cpu":
            f["float_macs"] += fa["macs"]
            f["float_elements"] += fa["out_elements"]
            if step.params.get("onnx_op") == "Resize":  # a part of float_elements, for the Resize fit
                f["resize_elements"] += fa["out_elements"]
        else:
            f["cpu_int8"] += ch.step_cycles("cpu", fa, cost)
    return f


def estimate_ms(f, cost, per_step, dw_rate, resize_cycles=FLOAT_CYCLES_PER_ELEMENT) -> float:
    npu = (f["dense"] / (cost["npu_macs_per_cycle"] * cost["npu_utilization"]) + f["depthwise"] / dw_rate
           + f["elements"] / cost["npu_elements_per_cycle"] + f["steps"] * per_step) / cost["npu_hz"]
    cpu = (f["cpu_int8"] + f["float_macs"] * cost["cpu_cycles_per_mac"]
           + (f["float_elements"] - f["resize_elements"]) * FLOAT_CYCLES_PER_ELEMENT
           + f["resize_elements"] * resize_cycles) / cost["cpu_hz"]
    return 1e3 * (npu + cpu)


def worst_ratio(feats, cost, per_step, dw_rate, resize_cycles=FLOAT_CYCLES_PER_ELEMENT) -> float:
    worst = 0.0
    for name, f in feats.items():
        r = math.log(estimate_ms(f, cost, per_step, dw_rate, resize_cycles) / BOARD_MS[name])
        worst = max(worst, abs(min(r, 0.0)) if name == "tinybert" else abs(r))
    return math.exp(worst)


def main(argv: list[str]) -> int:
    from edgevio.codegen import targets
    from edgevio.commands.check import check_model
    from edgevio import check as ch

    profile = targets.load("stm32n6-npu")
    cost = ch.cost_model(profile)
    names = [*MODELS, "seed000_csa"]
    with tempfile.TemporaryDirectory(prefix="edgevio-npufit-") as tmp:
        work = Path(tmp)
        paths = {n: quantized(n, work) for n in names}
        feats = {n: features(paths[n], profile) for n in names}
        grid = [(worst_ratio(feats, cost, c, d), c, d) for c in np.arange(5000, 15001, 250)
                for d in (1, 1.5, 2, 2.5, 3, 4, 6, 8, 12, 16, 24, 36, 72, 144)]
        err, per_step, dw_rate = min(grid)
        print(f"fit: npu_cycles_per_step = {per_step:.0f}, npu_depthwise_macs_per_cycle = {dw_rate:g} "
              f"(float CPU steps at {FLOAT_CYCLES_PER_ELEMENT:g} cycles an element); worst ratio {err:.2f}x")
        dense_rate = cost["npu_macs_per_cycle"] * cost["npu_utilization"]
        alt = min((worst_ratio(feats, cost, c, dense_rate, r), c, r) for c in np.arange(5000, 15001, 250)
                  for r in (10, 20, 30, 50, 75, 100, 150, 200, 300, 500, 1000, 2000))
        print("Resize output elements (float, software): "
              + ", ".join(f"{n} {f['resize_elements']:,.0f}" for n, f in feats.items()))
        print(f"alternative: depthwise at the dense rate ({dense_rate:g} MAC/cycle), Resize fitted: "
              f"npu_cycles_per_step = {alt[1]:.0f}, {alt[2]:g} cycles a resized element; worst ratio {alt[0]:.2f}x ("
              + ", ".join(f"{n} {estimate_ms(f, cost, alt[1], dense_rate, alt[2]):.3g} ms" for n, f in feats.items())
              + ")")
        print(f"\nthe profile as it is ({profile.path}):")
        print("| model | MACs | steps (NPU) | check's estimate | board | ratio |\n|---|---:|---:|---:|---:|---:|")
        for n in names:
            s = check_model(str(paths[n]), "stm32n6-npu")["summary"]
            board = BOARD_MS[n]
            est = s["estimated_us"] / 1e3
            if n == "tinybert":  # a lower bound: met at or above it
                ratio = f"{est / board:.2f}x (bound {'met' if est >= board else 'MISSED'})"
            else:
                ratio = f"{est / board:.2f}x"
            print(f"| {n} | {s['macs'] / 1e6:.1f} M | {s['steps']} ({s['npu_steps']}) | {est:.3f} ms | "
                  f"{'>' if n == 'tinybert' else ''}{board:g} ms | {ratio} |")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
