"""The integer program: the one artefact both back ends (reference interpreter, C codegen) consume.

A program is an ordered list of integer steps over named tensors. Every tensor carries its
shape (ONNX layout, batch dimension 1 first), dtype, scale and zero point; every constant is
already quantized, with its requantization multipliers and shifts (TFLite QuantizeMultiplier).
Serialized as `program.json` (structure, readable) plus `consts.npz` (constant arrays), and
round-trips exactly.

Step semantics (x, y int8 unless said; zp = zero point; requant(v, M, s) is
edgevio.refint.arith.multiply_by_quantized_multiplier with the program's rounding mode;
clamp to [act_min, act_max] then narrow to int8):

conv        inputs [x (1,C,H,W)], consts weight int8 (Co, C/groups, kh, kw), bias int32 (Co),
            multiplier int32 (Co), shift int32 (Co). params: strides [sh, sw], pads
            [top, left, bottom, right], dilations [dh, dw], groups, x_zp, y_zp, act_min, act_max.
            acc[co] = bias[co] + sum (x_padded - x_zp) * w, where padding holds x_zp
            (so padded taps contribute 0). y = clamp(requant(acc, M[co], s[co]) + y_zp).
            1-D convs are lowered with H = 1.
fc          inputs [x (..., K)], consts weight int8 (N, K), bias int32 (N), multiplier (N),
            shift (N). params x_zp, y_zp, act_min, act_max. Rows = all leading dims.
add, sub    inputs [a, b] (numpy broadcasting to y's shape; either may be a const tensor).
            params a_zp, b_zp, y_zp, left_shift (20; 22 for an int16 y), a_mult, a_shift, b_mult, b_shift,
            y_mult, y_shift, act_min, act_max (TFLite int8 ADD):
            sa = requant((a - a_zp) << left_shift, a_mult, a_shift), likewise sb;
            y = clamp(requant(sa +/- sb, y_mult, y_shift) + y_zp).
mul         inputs [a, b] broadcasting. params a_zp, b_zp, y_zp, left_shift, y_mult, y_shift,
            act_min, act_max:
            y = clamp(requant(((a - a_zp) * (b - b_zp)) << left_shift, y_mult, y_shift) + y_zp).
requantize  inputs [x]. params x_zp, y_zp, left_shift, mult, shift:
            y = sat8(requant((x - x_zp) << left_shift, M, s) + y_zp).
concat      inputs [x0, x1, ...], params axis, and per input: zp, mult, shift, (identity flag
            when the input already has y's scale and zero point), and one left_shift. Each
            input is requantized as `requantize` into y's qparams, then placed along axis.
lut         inputs [x], consts table int8 (256,): y = table[x + 128]. Every elementwise
            function of one int8 input (sigmoid, tanh, hardswish, leaky relu, relu with a
            scale change, ...). Table entries are computed in float64 once, at lowering.
maxpool     inputs [x (1,C,H,W)], params kernel [kh, kw], strides, pads, dilations.
            Padded taps are ignored (-inf). y has x's qparams.
avgpool     inputs [x (1,C,H,W)], params kernel, strides, pads, count_include_pad, x_zp, y_zp,
            left_shift, consts multiplier (kh*kw+1,), shift (kh*kw+1,) indexed by the number
            of taps counted at that position:
            y = sat8(requant(sum(x - x_zp) << left_shift, M[n], s[n]) + y_zp),
            M[n], s[n] = quantize_multiplier(x_scale / (y_scale * n) / 2^left_shift).
            GlobalAveragePool and ReduceMean over trailing spatial axes lower to this.
softmax     inputs [x], params axis (last), x_zp, y_zp, input_multiplier, input_left_shift,
            diff_min, prob_bits, left_shift, y_mult, y_shift; consts exp_table int32 (256,).
            TFLite's int8 softmax (reference_ops::Softmax; CMSIS-NN arm_softmax_s8), with
            gemmlowp's fixed point (edgevio/refint/tflite_softmax.py; SRDHM, RDBPOT as arith):
            exp_table[d] = exp_on_negative_values(requant(-d, input_multiplier,
            input_left_shift)) in Q0.31 (exp(-d * x_scale)), 0 where -d < diff_min; the
            multiplier, shift and diff_min are TFLite's Prepare of x_scale (beta 1), the
            requant in the program's rounding (TFLite's two builds).
            d = max(x) - x along axis; e = exp_table[d]; S = sum RDBPOT(e, 12) (Q12.19, int32:
            rows of at most 4095 elements); r, n = GetReciprocal(S) (2^19 / S = r * 2^(-31 - n));
            prob = RDBPOT(SRDHM(r, e), n + 31 - prob_bits), the probability in Q(prob_bits)
            (RDBPOT of a shift >= 32 is 0 here: prob < 2^-prob_bits / 2);
            y = sat8(requant(prob << left_shift, y_mult, y_shift) + y_zp), y_mult/shift from
            2^-prob_bits / y_scale / 2^left_shift. prob_bits = k when y_scale is 2^-k
            (0 <= k <= 23), which makes the requantization exactly the identity: for TFLite's
            int8 output (1/256, zp -128) y is TFLite's result; else prob_bits = 23.
layernorm   inputs [x (..., C)] normalized over the last axis, consts gamma int32 (C,),
            beta int32 (C,). params x_zp, y_zp, eps (int), frac_bits F, y_mult, y_shift. Per row:
            e = x - x_zp; S = sum e; D = max(C * sum e^2 - S^2 + eps, 1) (int64; D is
            C^2 var / x_scale^2, eps = round(epsilon C^2 / x_scale^2));
            k = (62 - bit_length(D)) // 2; R = isqrt(D << 2k) (floor); inv = 2^61 // R;
            n = (C e - S) * inv >> (61 - k - F), rounded half up (n ~ 2^F (x - mean) / std);
            y = sat8(requant(n * gamma + beta, y_mult, y_shift) + y_zp), where gamma, beta are
            the float gamma_c, beta_c * 2^F on one scale s_g and y_mult/shift from
            s_g 2^-F / y_scale. Bounds (checked at lowering): C <= 2^16, |n| < 2^15,
            |gamma| < 2^14, |beta| <= 2^29, so every product fits its integer type.
reshape     inputs [x]: y = x with y's shape (pure data movement; same qparams and dtype).
transpose   inputs [x], params perm.
pad         inputs [x], params pads (ONNX order: begins then ends, per axis), value (int8).
slice       inputs [x], params starts, ends, steps: one entry per axis of x, normalized
            (0 <= start, end <= dim, step >= 1): y = x[start:end:step, ...].

left_shift (mul, requantize, concat, avgpool, softmax) is chosen at lowering so the shifted
value still fits int32 (|v| << left_shift < 2^31): it gives "double" rounding's first
rounding (SRDHM) enough bits; with "single" rounding it changes nothing.

int16 outputs (quantize --output-bits 16, TFLite's 16x8 idea on the output head only): a
tensor of dtype "int16" is symmetric (zero point 0) and is written only by conv, fc, add,
sub, mul (act_min -32768, act_max 32767: the clamp narrows to int16), concat and reshape;
read only by concat and reshape, or a program output. Every other input stays int8. concat
takes int8 and int16 inputs alike (left_shift 14 when an input is int16: |x - zp| < 2^16).
Tensor bytes count 2 per int16 element, little endian (host and Cortex-M alike).

conv, maxpool and avgpool also carry x_shape4 / y_shape4: the (1, C, H, W) view of x and y
(1-D: H = 1); reshape y to the y tensor's shape afterwards. The tensor table holds every
const operand of add/sub/mul/concat as a tensor of kind "const" whose data is
Program.consts[tensor name]; step-private constants (weights, tables) are only in consts.
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from edgevio import fileio
from edgevio.errors import UserError

PROGRAM_VERSION = 1
STEP_OPS = (
    "conv", "fc", "add", "sub", "mul", "requantize", "concat", "lut", "maxpool", "avgpool",
    "softmax", "reshape", "transpose", "pad", "slice", "layernorm",
)
DTYPES = ("int8", "int16", "int32")
WIDE_OPS = ("conv", "fc", "add", "sub", "mul", "concat", "reshape")  # the steps that may write int16
ITEMSIZE = {"int8": 1, "int16": 2, "int32": 4, "float32": 4}


@dataclass
class Tensor:
    """A named int8/int16/int32 tensor. kind: input | output | activation | const."""

    name: str
    shape: tuple[int, ...]
    dtype: str = "int8"
    scale: float = 1.0
    zero_point: int = 0
    kind: str = "activation"

    @property
    def size(self) -> int:
        return int(np.prod(self.shape, dtype=np.int64)) if self.shape else 1

    @property
    def nbytes(self) -> int:
        return self.size * ITEMSIZE.get(self.dtype, 4)

    def to_json(self) -> dict[str, Any]:
        return {"name": self.name, "shape": list(self.shape), "dtype": self.dtype,
                "scale": float(self.scale), "zero_point": int(self.zero_point), "kind": self.kind}

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> "Tensor":
        return cls(d["name"], tuple(int(v) for v in d["shape"]), d["dtype"], float(d["scale"]),
                   int(d["zero_point"]), d["kind"])


@dataclass
class Step:
    """One integer operation. `consts` maps a role (e.g. "weight") to a key in Program.consts."""

    op: str
    name: str
    inputs: list[str]
    outputs: list[str]
    params: dict[str, Any] = field(default_factory=dict)
    consts: dict[str, str] = field(default_factory=dict)
    source: str = ""  # the ONNX node(s) this step came from, for reports

    def to_json(self) -> dict[str, Any]:
        return {"op": self.op, "name": self.name, "inputs": list(self.inputs),
                "outputs": list(self.outputs), "params": _jsonable(self.params),
                "consts": dict(self.consts), "source": self.source}

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> "Step":
        return cls(d["op"], d["name"], list(d["inputs"]), list(d["outputs"]), dict(d["params"]),
                   dict(d["consts"]), d.get("source", ""))


def _jsonable(v: Any) -> Any:
    if isinstance(v, dict):
        return {k: _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, np.floating):
        return float(v)
    if isinstance(v, np.ndarray):
        return _jsonable(v.tolist())
    return v


@dataclass
class Program:
    """Ordered integer steps plus tensor table; inputs/outputs are the model's I/O (int8
    inputs; int8 or int16 outputs)."""

    tensors: dict[str, Tensor]
    steps: list[Step]
    inputs: list[str]
    outputs: list[str]
    consts: dict[str, np.ndarray] = field(default_factory=dict)
    rounding: str = "single"  # see edgevio.refint.arith.DEFAULT_ROUNDING
    # Float I/O of the original model: name -> int8 tensor name it is (de)quantized to/from.
    float_inputs: dict[str, str] = field(default_factory=dict)
    float_outputs: dict[str, str] = field(default_factory=dict)
    meta: dict[str, Any] = field(default_factory=dict)

    def tensor(self, name: str) -> Tensor:
        return self.tensors[name]

    def __getstate__(self) -> dict[str, Any]:
        """Pickle the program, not the reference interpreter's compiled plan cached on it."""
        return {k: v for k, v in self.__dict__.items() if k != "_refint_compiled"}

    def to_json(self) -> dict[str, Any]:
        return {
            "version": PROGRAM_VERSION,
            "rounding": self.rounding,
            "inputs": list(self.inputs),
            "outputs": list(self.outputs),
            "float_inputs": dict(self.float_inputs),
            "float_outputs": dict(self.float_outputs),
            "tensors": [self.tensors[k].to_json() for k in self.tensors],
            "steps": [s.to_json() for s in self.steps],
            "consts": {k: {"dtype": str(v.dtype), "shape": list(v.shape)} for k, v in sorted(self.consts.items())},
            "meta": _jsonable(self.meta),
        }

    @classmethod
    def from_json(cls, d: dict[str, Any], consts: dict[str, np.ndarray]) -> "Program":
        if d.get("version") != PROGRAM_VERSION:
            raise UserError(f"integer program version {d.get('version')!r} is not supported (expected {PROGRAM_VERSION}).")
        tensors = {t["name"]: Tensor.from_json(t) for t in d["tensors"]}
        prog = cls(tensors, [Step.from_json(s) for s in d["steps"]], list(d["inputs"]), list(d["outputs"]),
                   {}, d["rounding"], dict(d["float_inputs"]), dict(d["float_outputs"]), dict(d.get("meta", {})))
        for key, info in d["consts"].items():
            if key not in consts:
                raise UserError(f"integer program constant {key!r} is missing from the .npz file.")
            arr = consts[key]
            if str(arr.dtype) != info["dtype"] or list(arr.shape) != info["shape"]:
                raise UserError(f"integer program constant {key!r} has dtype/shape {arr.dtype}{arr.shape}, expected {info['dtype']}{tuple(info['shape'])}.")
            prog.consts[key] = arr
        return prog

    def save(self, directory: str | Path) -> None:
        """Write program.json and consts.npz into `directory` (each atomically)."""
        directory = Path(directory)
        fileio.write_text(directory / "program.json", json.dumps(self.to_json(), indent=1, sort_keys=True) + "\n")
        fileio.write_npz(directory / "consts.npz", self.consts)

    @classmethod
    def load(cls, directory: str | Path) -> "Program":
        directory = Path(directory)
        path = directory / "program.json"
        if not path.is_file():
            raise UserError(f"{path} does not exist: not an edgevio integer program directory.")
        try:
            d = fileio.json_loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise UserError(f"{path} is not valid JSON ({exc}).") from None
        return cls.from_json(d, fileio.read_npz(directory / "consts.npz", "integer program constants"))

    def summary(self) -> dict[str, Any]:
        ops: dict[str, int] = {}
        for s in self.steps:
            ops[s.op] = ops.get(s.op, 0) + 1
        weights = sum(int(v.nbytes) for v in self.consts.values())
        return {"steps": len(self.steps), "ops": ops, "const_bytes": weights, "rounding": self.rounding}
