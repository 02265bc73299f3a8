"""Attention blocks as torch exports them, through rewrite -> quantize -> check -> compile ->
verify (issue 11), each int8 figure beside onnxruntime's quantize_static on the same float
model; and the integer LayerNorm alone against float and onnxruntime's QDQ LayerNorm.

    python -m bench.run --only attention                 # host verify
    EDGEVIO_BENCH_QEMU=1 python -m bench.run --only attention   # also QEMU (slow)

The blocks (d_model 32, 4 heads, 50 positions; the ViT block 16 patches and a class token)
are exported with torch's TorchScript exporter (dynamo=False, opset 17) and the
nn.MultiheadAttention fast path off, as a user following torch's docs gets them.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

from bench.quant_bench import _data, _ort_quantize, sqnr_db
from bench.table import Table

D_MODEL, HEADS, POSITIONS = 32, 4, 50


def _modules():
    """The block classes (torch imported only when asked)."""
    import torch
    import torch.nn.functional as F
    from torch import nn

    class MHA(nn.Module):  # (1, N, C) in and out, whichever layout the module uses inside
        def __init__(self, batch_first=True, mask=False):
            super().__init__()
            self.batch_first, self.mask = batch_first, mask
            self.att = nn.MultiheadAttention(D_MODEL, HEADS, batch_first=batch_first)

        def forward(self, x):
            n = x.shape[1]
            if not self.batch_first:
                x = x.transpose(0, 1)
            causal = torch.triu(torch.ones(n, n, dtype=torch.bool), 1) if self.mask else None
            y, _ = self.att(x, x, x, attn_mask=causal, need_weights=False)
            return y if self.batch_first else y.transpose(0, 1)

    class Encoder(nn.Module):
        def __init__(self, norm_first=False, activation="relu"):
            super().__init__()
            self.enc = nn.TransformerEncoderLayer(D_MODEL, HEADS, 2 * D_MODEL, dropout=0.0, activation=activation,
                                                  batch_first=True, norm_first=norm_first)

        def forward(self, x):
            return self.enc(x)

    class SDPA(nn.Module):  # the timm / hand-written form: one qkv Linear, a 5-D permute, F.sdpa
        def __init__(self):
            super().__init__()
            self.qkv, self.proj = nn.Linear(D_MODEL, 3 * D_MODEL), nn.Linear(D_MODEL, D_MODEL)

        def forward(self, x):
            b, n, c = x.shape
            q, k, v = self.qkv(x).reshape(b, n, 3, HEADS, c // HEADS).permute(2, 0, 3, 1, 4)
            y = F.scaled_dot_product_attention(q, k, v)
            return self.proj(y.transpose(1, 2).reshape(b, n, c))

    class ViT(nn.Module):  # pre-norm block over a class token and 16 patches; the head reads the class token
        def __init__(self):
            super().__init__()
            self.cls = nn.Parameter(torch.randn(1, 1, D_MODEL) * 0.1)
            self.pos = nn.Parameter(torch.randn(1, 17, D_MODEL) * 0.1)
            self.n1, self.att, self.n2 = nn.LayerNorm(D_MODEL), SDPA(), nn.LayerNorm(D_MODEL)
            self.mlp = nn.Sequential(nn.Linear(D_MODEL, 2 * D_MODEL), nn.GELU(), nn.Linear(2 * D_MODEL, D_MODEL))
            self.head = nn.Linear(D_MODEL, 6)

        def forward(self, x):
            x = torch.cat([self.cls.expand(x.shape[0], -1, -1), x], 1) + self.pos
            x = x + self.att(self.n1(x))
            x = x + self.mlp(self.n2(x))
            return self.head(x[:, 0])

    class LayerNormOnly(nn.Module):
        def __init__(self):
            super().__init__()
            self.norm = nn.LayerNorm(D_MODEL)
            with torch.no_grad():  # a trained LayerNorm's gamma and beta are not 1 and 0
                self.norm.weight.uniform_(0.5, 1.5)
                self.norm.bias.uniform_(-0.5, 0.5)

        def forward(self, x):
            return self.norm(x)

    return {
        "mha": (lambda: MHA(), (POSITIONS, D_MODEL)),
        "mha_seq_first": (lambda: MHA(batch_first=False), (POSITIONS, D_MODEL)),
        "mha_causal_mask": (lambda: MHA(mask=True), (POSITIONS, D_MODEL)),
        "encoder_post_norm_relu": (lambda: Encoder(), (POSITIONS, D_MODEL)),
        "encoder_pre_norm_gelu": (lambda: Encoder(norm_first=True, activation="gelu"), (POSITIONS, D_MODEL)),
        "sdpa": (lambda: SDPA(), (POSITIONS, D_MODEL)),
        "vit_class_token": (lambda: ViT(), (16, D_MODEL)),
        "layernorm": (lambda: LayerNormOnly(), (POSITIONS, D_MODEL)),
    }


BLOCKS = ("mha", "mha_seq_first", "mha_causal_mask", "encoder_post_norm_relu", "encoder_pre_norm_gelu", "sdpa",
          "vit_class_token")


def export_block(name: str, path: str | Path) -> tuple[int, ...]:
    """The float ONNX of a block (fixed seed); returns its per-sample input shape."""
    import io
    import warnings

    import torch

    build, shape = _modules()[name]
    torch.manual_seed(sum(map(ord, name)))
    model = build().eval()
    torch.backends.mha.set_fastpath_enabled(False)
    buf = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(model, torch.randn(1, *shape), buf, dynamo=False, opset_version=17,
                          input_names=["x"], output_names=["y"])
    Path(path).write_bytes(buf.getvalue())
    return shape


def data(shape, n: int, seed: int) -> dict[str, np.ndarray]:
    """n standard-normal samples of the block's input x (quant_bench's held-out data)."""
    return _data("x", tuple(shape), n, seed)


def ort_quantize_static(float_path: Path, calib: dict[str, np.ndarray], out: Path) -> None:
    """onnxruntime's int8 QDQ, per-channel weights, MinMax: the peer edgevio is measured against."""
    _ort_quantize(float_path, calib, "x", out, "minmax")


def pipeline(name: str, work: Path, sims=("host",), n_calib: int = 64, n_held: int = 200) -> dict:
    """One block end to end; every figure of its table row."""
    import onnx

    from edgevio import fileio
    from edgevio.check import check
    from edgevio.codegen import targets
    from edgevio.commands.compile import compile_model
    from edgevio.graph.rewrite import dynamic_matmuls, rewrite_file
    from edgevio.infer import run_onnxruntime, run_reference
    from edgevio.lower.from_qdq import lower_qdq
    from edgevio.quant.quantize import quantize
    from edgevio.verify import verify_build

    f, rw, q = work / f"{name}.onnx", work / f"{name}.rw.onnx", work / f"{name}.q.onnx"
    shape = export_block(name, f)
    calib, held = data(shape, n_calib, 0), data(shape, n_held, 1)
    fileio.write_npz(work / f"{name}.cal.npz", calib)
    rep = rewrite_file(f, rw)
    quantize(rw, work / f"{name}.cal.npz", q, sqnr=False)
    prog = lower_qdq(q)
    chk = check(prog, targets.load("stm32n6-npu"))
    ref = run_onnxruntime(f, held)["y"]
    ours = run_reference(q, held)["y"]
    q_mse = work / f"{name}.mse.q.onnx"  # the MSE range search: products of attention are peaky
    quantize(rw, work / f"{name}.cal.npz", q_mse, method="mse", sqnr=False)
    ours_mse = run_reference(q_mse, held)["y"]
    ort_q = work / f"{name}.ort.q.onnx"
    try:
        ort_quantize_static(f, calib, ort_q)
        ort = sqnr_db(ref, run_onnxruntime(ort_q, held)["y"])
    except Exception as exc:  # noqa: BLE001 - reported in the row, not fatal to the table
        ort = f"fails ({type(exc).__name__})"
    new = onnx.load(str(rw))
    row = {
        "block": name, "rewrites": rep["applied"], "max_relative_diff": rep["max_relative_diff"],
        "runtime_matmuls": len(dynamic_matmuls(new)), "gathers": sum(n.op_type == "Gather" for n in new.graph.node),
        "unlowered_steps": chk["summary"]["unlowered_steps"], "npu_steps": chk["summary"]["npu_steps"],
        "steps": chk["summary"]["steps"], "npu_mac_share": chk["summary"]["npu_mac_share"],
        "cpu_ops": sorted({s["op"] for s in chk["steps"] if s["unit"] == "cpu"}),
        "estimated_us": chk["summary"]["estimated_us"], "sqnr_db": round(sqnr_db(ref, ours), 1),
        "sqnr_db_mse": round(sqnr_db(ref, ours_mse), 1), "ort_sqnr_db": round(ort, 1) if isinstance(ort, float) else ort,
    }
    for sim in sims:
        target = "host" if sim == "host" else "stm32n6-npu"
        out = work / f"{name}.build.{sim}"
        compile_model(q, target, out, n_vectors=20 if sim == "qemu" else 100)
        v = verify_build(out, sim=sim)
        row[f"bytes_differing_{sim}"] = v["bytes_differing"]
        row[f"bytes_compared_{sim}"] = v["bytes_compared"]
    return row


def layernorm_row(work: Path, n_calib: int = 256, n_held: int = 500) -> dict:
    """The integer LayerNorm alone: SQNR vs float, onnxruntime's QDQ LayerNorm (quantize_static:
    the same int8 input and output, float math between) vs float, and how far the two int8
    outputs are apart in output steps."""
    from edgevio import fileio
    from edgevio.infer import run_onnxruntime
    from edgevio.lower.from_qdq import lower_qdq
    from edgevio.quant.quantize import quantize
    from edgevio.refint.interpreter import quantize_inputs, run_program

    f, q = work / "layernorm.onnx", work / "layernorm.q.onnx"
    shape = export_block("layernorm", f)
    calib, held = data(shape, n_calib, 0), data(shape, n_held, 1)
    held["x"] = held["x"] * np.linspace(0.2, 3.0, n_held, dtype=np.float32)[:, None, None]  # rows of many scales
    calib["x"] = calib["x"] * np.linspace(0.2, 3.0, n_calib, dtype=np.float32)[:, None, None]
    fileio.write_npz(work / "layernorm.cal.npz", calib)
    quantize(f, work / "layernorm.cal.npz", q, sqnr=False)
    prog = lower_qdq(q)
    yq = run_program(prog, quantize_inputs(prog, held))[prog.outputs[0]].astype(np.int64)
    yt = prog.tensors[prog.outputs[0]]
    ours = (yq - yt.zero_point) * yt.scale
    ref = run_onnxruntime(f, held)["y"]
    # onnxruntime running edgevio's own QDQ model: the same qparams, float LayerNorm between
    qdq_same = run_onnxruntime(q, held)["y"]
    steps = np.rint(qdq_same / yt.scale).astype(np.int64) + yt.zero_point
    ort_q = work / "layernorm.ort.q.onnx"
    ort_quantize_static(f, calib, ort_q)
    return {"block": "layernorm (C=32)", "sqnr_db": round(sqnr_db(ref, ours), 1),
            "ort_qdq_sqnr_db": round(sqnr_db(ref, run_onnxruntime(ort_q, held)["y"]), 1),
            "float_between_same_qparams_sqnr_db": round(sqnr_db(ref, qdq_same), 1),
            "max_steps_from_float_between": int(np.abs(steps - yq).max()),
            "share_equal": round(float((steps == yq).mean()), 4)}


def run() -> list[Table]:
    sims = ("host", "qemu") if os.environ.get("EDGEVIO_BENCH_QEMU") else ("host",)
    with tempfile.TemporaryDirectory() as tmp:
        rows = [pipeline(name, Path(tmp), sims) for name in BLOCKS]
        ln = layernorm_row(Path(tmp))
    cols = ["block", "rewrites", "runtime MatMul / Gather / unlowered after", "NPU steps", "CPU step ops",
            "est. us (N6)", "int8 SQNR dB (edgevio minmax)", "(edgevio --method mse)",
            "int8 SQNR dB (ort quantize_static)"]
    cols += [f"bytes differing ({s})" for s in sims]
    table = Table("Attention blocks: rewrite -> quantize -> check -> compile -> verify", cols, [
        [r["block"], r["rewrites"], f"{r['runtime_matmuls']} / {r['gathers']} / {r['unlowered_steps']}",
         f"{r['npu_steps']}/{r['steps']}", ", ".join(r["cpu_ops"]), r["estimated_us"], r["sqnr_db"], r["sqnr_db_mse"],
         r["ort_sqnr_db"]]
        + [f"{r[f'bytes_differing_{s}']} of {r[f'bytes_compared_{s}']:,}" for s in sims] for r in rows],
        ["SQNR: the int8 output against float on 200 held-out standard-normal inputs (64 calibration samples, "
         "--method minmax, the default, and mse); "
         "edgevio's through its reference interpreter (what the firmware computes, bit for bit), "
         "onnxruntime's quantize_static (QDQ, per-channel, MinMax) of the same float export run in onnxruntime."])
    ln_table = Table("Integer LayerNorm (d_model 32, trained-like gamma and beta)",
                     ["model", "int8 SQNR dB (edgevio kernel)", "int8 SQNR dB (ort quantize_static QDQ)",
                      "same qparams, float LayerNorm between: SQNR dB", "max output steps apart", "outputs equal"],
                     [[ln["block"], ln["sqnr_db"], ln["ort_qdq_sqnr_db"], ln["float_between_same_qparams_sqnr_db"],
                       ln["max_steps_from_float_between"], ln["share_equal"]]],
                     ["500 held-out rows of standard-normal inputs scaled 0.2 to 3.0 (256 calibration rows); "
                      "'float between' is onnxruntime running edgevio's own QDQ model (float LayerNorm between "
                      "the same int8 input and output), the ideal an int8-in, int8-out kernel can reach."])
    return [table, ln_table]
