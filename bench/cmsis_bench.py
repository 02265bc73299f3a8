"""`python -m bench.run --only cmsis [--cmsis-nn DIR]`: edgevio's Cortex-M55 firmware beside Arm
CMSIS-NN's kernels on the same layer shapes, in instructions counted by QEMU.

edgevio's side: a one-layer PyTorch model per shape, exported, quantized with `edgevio
quantize`, compiled with `edgevio compile --target cortex-m55` and run by `edgevio verify
--sim qemu --profile` (which also checks every output byte against the reference
interpreter). CMSIS-NN's side: the same program's steps mapped to CMSIS-NN calls
(bench/cmsis_nn.py), built and run in QEMU in this same run. Both are SysTick counts under
`-icount shift=0`, requantization included on both sides.
"""

from __future__ import annotations

from pathlib import Path

from bench.table import Table

N_VECTORS = 20

# the S1-S4, as bench/m55_kernels.py defines and builds them (one shape table for both)
LABELS = {"S1": "S1 fully connected 128 -> 256", "S2": "S2 1x1 conv, T=50, 32 -> 96 (Conv1d)",
          "S3": "S3 3x3 conv, 16x16, 16 -> 32, pad 1", "S4": "S4 depthwise k=5, T=50, C=32 (Conv1d groups=C)"}


def edgevio_counts(model: Path, build: Path) -> tuple[object, float, list[float]]:
    """(program, instructions per inference, instructions per step) of the M55 build in QEMU;
    every output byte must match the reference interpreter."""
    from edgevio.commands.compile import compile_model
    from edgevio.lower.program import Program
    from edgevio.verify import verify_build

    compile_model(model, "cortex-m55", build, n_vectors=N_VECTORS, seed=0)
    # the whole-inference count from a run without the per-step hook (it costs instructions)
    runs = [verify_build(build, sim="qemu", profile=profile) for profile in (False, True)]
    for r in runs:
        if r["bytes_differing"]:
            raise RuntimeError(f"{build}: edgevio's M55 firmware differs from the reference on "
                               f"{r['bytes_differing']} bytes")
    total = runs[0]["timing"]["instructions_per_inference"]
    return Program.load(build / "program"), total, [row["instructions"] for row in runs[1]["profile"]]


MAPPING_NOTE = ("CMSIS-NN output vs edgevio reference: the call's output bytes against edgevio's reference "
                "interpreter running the same step on the same random input (NHWC <-> NCHW): 0 shows the call "
                "has the step's shapes, layouts and parameters. mul differs on a few bytes by definition: "
                "edgevio's program shifts the product left before requantizing, CMSIS-NN folds that shift into "
                "its output shift and rounds once less.")


def _differing(calls, results) -> str:
    n = sum(c.out_bytes for c in calls)
    d = sum(r.get("differing") or 0 for r in results)
    return f"{d} of {n:,} bytes differ"


def _step_macs(program, step) -> int:
    from bench.cmsis_nn import map_step

    call = map_step(program, step, 0)
    return call.macs if not isinstance(call, str) else 0


def run(cmsis_dir: str | None = None) -> list[Table | str]:
    from bench import cmsis_nn, m55_kernels
    from edgevio.codegen import testmodels

    cmsis, why = cmsis_nn.find_dir(cmsis_dir)
    missing = cmsis_nn.have_tools()
    if missing:
        return [f"### Cortex-M55 kernels beside CMSIS-NN\n\nskipped: {missing} (needed to build and run the M55 firmware)."]
    with cmsis_nn.temp_work() as tmp:
        work = Path(tmp)
        layers = []  # (label, program, edgevio total, per-step)
        for name in m55_kernels.SHAPES:
            prog, total, per_step = edgevio_counts(m55_kernels.quantized_model(name, work), work / f"b_{name}")
            layers.append((LABELS[name], prog, total, per_step))
        csa_q = testmodels.qdq_zoo_model("seed000_csa", work / "models", output_bits=8)  # CMSIS-NN's kernels are int8
        csa_prog, csa_total, csa_steps = edgevio_counts(csa_q, work / "b_csa")

        cm = None
        calls, csa_map = [], []
        if cmsis is not None:
            for label, prog, _, _ in layers:
                mapped = [cmsis_nn.map_step(prog, s, len(calls) + j) for j, s in enumerate(prog.steps)]
                if any(isinstance(m, str) for m in mapped):
                    raise RuntimeError(f"{label}: a step has no CMSIS-NN kernel ({mapped})")
                calls += mapped
            for s in csa_prog.steps:
                m = cmsis_nn.map_step(csa_prog, s, len(calls))
                csa_map.append(m if isinstance(m, str) else len(calls))
                if not isinstance(m, str):
                    calls.append(m)
            lib = cmsis_nn.build_library(cmsis, work)
            cm = cmsis_nn.build_and_run(cmsis, lib, calls, work)
            # each call's output against edgevio's reference on the same input: the mapping's check
            for r, d in zip(cm, cmsis_nn.check_against_reference(calls, cm)):
                r["differing"] = d

    # S1-S4: instructions per MAC
    rows, notes = [], []
    idx = 0
    for label, prog, total, _ in layers:
        macs = sum(_step_macs(prog, s) for s in prog.steps)
        ev = total / macs
        row = [label, f"{macs:,}", f"{ev:.2f}"]
        if cm is not None:
            results = cm[idx: idx + len(prog.steps)]
            kernels = ", ".join(c.kernel for c in calls[idx: idx + len(prog.steps)])
            idx += len(prog.steps)
            if any("refused" in r for r in results):
                row += [f"refused: {results}", "-", kernels, "-"]
            else:
                c = sum(r["instructions"] for r in results) / macs
                row += [f"{c:.2f}", f"{ev / c:.2f}x", kernels, _differing(calls[idx - len(prog.steps): idx], results)]
        rows.append(row)
    cols = ["shape", "MACs", "edgevio insns/MAC"]
    if cm is not None:
        cols += ["CMSIS-NN insns/MAC", "edgevio / CMSIS-NN", "CMSIS-NN call", "CMSIS-NN output vs edgevio reference"]
        fc_prep = [r.get("prepare", 0) for r in cm[:1]]
        notes.append(f"CMSIS-NN: {cmsis}, every non-float Source/*/*.c built -mcpu=cortex-m55 -mthumb "
                     "-mfloat-abi=hard -O2, timed per Eval call; not counted: TFLM's Prepare work (scratch size "
                     f"query; S1's kernel sums with arm_vector_sum_s8: {fc_prep[0]:,.0f} instructions, once).")
    else:
        notes.append(f"CMSIS-NN not measured: {why}.")
    notes.append("edgevio: one-layer QDQ model, `edgevio compile --target cortex-m55` + `edgevio verify --sim qemu "
                 "--profile` (0 bytes differing), instructions per inference / MACs. Both sides: QEMU mps3-an547 "
                 "-icount shift=0, SysTick ticks x 31.25, requantization included.")
    if cm is not None:
        notes.append(MAPPING_NOTE)
    shapes_t = Table("Cortex-M55 instructions per MAC, edgevio beside CMSIS-NN", cols, rows, notes)

    # seed000_csa: per step
    srows = []
    ev_mapped = cm_mapped = ev_unmapped = 0.0
    for i, s in enumerate(csa_prog.steps):
        ev = csa_steps[i]
        row = [i, s.op, s.name, round(ev)]
        if cm is not None:
            m = csa_map[i]
            if isinstance(m, str):
                ev_unmapped += ev
                row += ["-", f"no kernel: {m}; edgevio's count used"]
            elif "refused" in cm[m]:
                ev_unmapped += ev
                row += ["-", f"{calls[m].kernel} refused ({cm[m]['refused']}); edgevio's count used"]
            else:
                ev_mapped += ev
                cm_mapped += cm[m]["instructions"]
                row += [round(cm[m]["instructions"]), calls[m].kernel, _differing([calls[m]], [cm[m]])]
        srows.append(row)
    scols = ["step", "op", "name", "edgevio insns"] + (["CMSIS-NN insns", "CMSIS-NN call", "CMSIS-NN output vs edgevio "
                                                        "reference"] if cm is not None else [])
    snotes = [f"edgevio per inference (whole run, QEMU): {csa_total:,.0f} instructions; per-step counts from --profile."]
    summary = [["edgevio", f"{csa_total:,.0f}", "-", "-"]]
    if cm is not None:
        summary = [["edgevio", f"{csa_total:,.0f}", f"{ev_mapped:,.0f}", f"{ev_unmapped:,.0f}"],
                   ["CMSIS-NN (unmapped steps at edgevio's count)", f"{cm_mapped + ev_unmapped:,.0f}",
                    f"{cm_mapped:,.0f}", f"{ev_unmapped:,.0f}"]]
        snotes.append("CMSIS-NN total = its calls on the mapped steps + edgevio's own count for the steps it has no "
                      "kernel for (listed in the step table).")
        snotes.append(MAPPING_NOTE)
    sum_t = Table("seed000_csa (zoo): instructions per inference on the Cortex-M55",
                  ["", "per inference", "steps with a CMSIS-NN kernel", "steps without"], summary, snotes)
    step_t = Table("seed000_csa per step", scols, srows, [])
    return [shapes_t, sum_t, step_t]
