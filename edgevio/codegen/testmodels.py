"""Models the back end is tested and benchmarked on, all with fixed seeds.

- Hand-built integer programs (allops: every step op; mlp; convnet; random_program: random
  step geometry), independent of the ONNX lowering. Parameters follow
  edgevio/lower/program.py exactly; multipliers come from arith.quantize_multiplier.
- qdq_testmodel / qdq_zoo_model: edgevio.testmodels' torch models and zoo models taken
  through export and `edgevio quantize` to QDQ ONNX, the way a user's model arrives.
"""

from __future__ import annotations

import math

import numpy as np

from edgevio.lower.program import Program, Step, Tensor
from edgevio.refint import tflite_softmax
from edgevio.refint.arith import quantize_multiplier, quantize_multipliers


class _B:
    def __init__(self, seed: int, rounding: str):
        self.rng = np.random.default_rng(seed)
        self.t: dict[str, Tensor] = {}
        self.steps: list[Step] = []
        self.consts: dict[str, np.ndarray] = {}
        self.rounding = rounding

    def tensor(self, name, shape, kind="activation", scale=None, zp=None):
        scale = float(self.rng.uniform(0.01, 0.1)) if scale is None else scale
        zp = int(self.rng.integers(-20, 21)) if zp is None else zp
        self.t[name] = Tensor(name, tuple(shape), "int8", scale, zp, kind)
        return self.t[name]

    def const_tensor(self, name, shape):
        t = self.tensor(name, shape, kind="const")
        self.consts[name] = self.rng.integers(-128, 128, size=shape, dtype=np.int8)
        return t

    def add_step(self, op, name, inputs, output, params=None, consts=None):
        self.steps.append(Step(op, name, list(inputs), [output], params or {}, consts or {}, source=f"/{name}"))

    def _gain(self, n: int, fan_in: int) -> np.ndarray:
        """Real multipliers mapping a typical accumulator (|w| ~ 73, |x - zp| ~ 45) to ~40 LSB,
        so outputs use the int8 range without saturating most of the time."""
        return self.rng.uniform(0.5, 1.5, size=n) * 40.0 / (73.0 * 45.0 * math.sqrt(fan_in))

    def conv(self, name, x, y, co, k, stride, pad, groups=1, dil=1, relu=False):
        xt, yt = self.t[x], self.t[y]
        ci = xt.shape[1]
        w = self.rng.integers(-127, 128, size=(co, ci // groups, k, k), dtype=np.int8)
        bias = self.rng.integers(-5000, 5000, size=co).astype(np.int32)
        m, s = quantize_multipliers(self._gain(co, (ci // groups) * k * k))
        for role, arr in (("weight", w), ("bias", bias), ("multiplier", m), ("shift", s)):
            self.consts[f"{name}.{role}"] = arr
        self.add_step("conv", name, [x], y, {
            "strides": [stride, stride], "pads": [pad] * 4, "dilations": [dil, dil], "groups": groups,
            "x_zp": xt.zero_point, "y_zp": yt.zero_point, "act_min": yt.zero_point if relu else -128, "act_max": 127,
            "x_shape4": list(xt.shape), "y_shape4": list(yt.shape)},
            {r: f"{name}.{r}" for r in ("weight", "bias", "multiplier", "shift")})

    def fc(self, name, x, y):
        xt, yt = self.t[x], self.t[y]
        k, n = xt.shape[-1], yt.shape[-1]
        w = self.rng.integers(-127, 128, size=(n, k), dtype=np.int8)
        bias = self.rng.integers(-20000, 20000, size=n).astype(np.int32)
        m, s = quantize_multipliers(self._gain(n, k))
        for role, arr in (("weight", w), ("bias", bias), ("multiplier", m), ("shift", s)):
            self.consts[f"{name}.{role}"] = arr
        self.add_step("fc", name, [x], y, {"x_zp": xt.zero_point, "y_zp": yt.zero_point, "act_min": -128, "act_max": 127},
                      {r: f"{name}.{r}" for r in ("weight", "bias", "multiplier", "shift")})

    def addsub(self, op, name, a, b, y):
        at, bt, yt = self.t[a], self.t[b], self.t[y]
        two = 2 * max(at.scale, bt.scale)
        am, ash = quantize_multiplier(at.scale / two)
        bm, bsh = quantize_multiplier(bt.scale / two)
        ym, ysh = quantize_multiplier(two / ((1 << 20) * yt.scale))
        self.add_step(op, name, [a, b], y, {"a_zp": at.zero_point, "b_zp": bt.zero_point, "y_zp": yt.zero_point,
                                            "left_shift": 20, "a_mult": am, "a_shift": ash, "b_mult": bm, "b_shift": bsh,
                                            "y_mult": ym, "y_shift": ysh, "act_min": -128, "act_max": 127})

    def mul(self, name, a, b, y, ls=10):
        at, bt, yt = self.t[a], self.t[b], self.t[y]
        ym, ysh = quantize_multiplier(at.scale * bt.scale / yt.scale / 2**ls)
        self.add_step("mul", name, [a, b], y, {"a_zp": at.zero_point, "b_zp": bt.zero_point, "y_zp": yt.zero_point,
                                               "left_shift": ls, "y_mult": ym, "y_shift": ysh, "act_min": -100,
                                               "act_max": 120})

    def requantize(self, name, x, y, ls=8):
        xt, yt = self.t[x], self.t[y]
        m, s = quantize_multiplier(xt.scale / yt.scale / 2**ls)
        self.add_step("requantize", name, [x], y, {"x_zp": xt.zero_point, "y_zp": yt.zero_point, "left_shift": ls,
                                                   "mult": m, "shift": s})

    def lut(self, name, x, y):
        xt, yt = self.t[x], self.t[y]
        q = np.arange(-128, 128)
        real = 1.0 / (1.0 + np.exp(-(q - xt.zero_point) * xt.scale))
        table = np.clip(np.round(real / yt.scale) + yt.zero_point, -128, 127).astype(np.int8)
        self.consts[f"{name}.table"] = table
        self.add_step("lut", name, [x], y, {"function": "Sigmoid"}, consts={"table": f"{name}.table"})

    def pool(self, op, name, x, y, k, stride, pads, include_pad=False):
        xt, yt = self.t[x], self.t[y]
        p = {"kernel": [k, k], "strides": [stride, stride], "pads": pads, "x_shape4": list(xt.shape),
             "y_shape4": list(yt.shape)}
        consts = {}
        if op == "maxpool":
            p["dilations"] = [1, 1]
        else:
            ls = 12
            p.update({"count_include_pad": include_pad, "x_zp": xt.zero_point, "y_zp": yt.zero_point, "left_shift": ls})
            pairs = [(0, 0)] + [quantize_multiplier(xt.scale / (yt.scale * n) / 2**ls) for n in range(1, k * k + 1)]
            self.consts[f"{name}.multiplier"] = np.array([a for a, _ in pairs], dtype=np.int32)
            self.consts[f"{name}.shift"] = np.array([b for _, b in pairs], dtype=np.int32)
            consts = {"multiplier": f"{name}.multiplier", "shift": f"{name}.shift"}
        self.add_step(op, name, [x], y, p, consts)

    def softmax(self, name, x, y):
        xt, yt = self.t[x], self.t[y]
        params, table = tflite_softmax.step_constants(xt.scale, yt.scale, self.rounding)
        self.consts[f"{name}.exp_table"] = table
        self.add_step("softmax", name, [x], y, {"axis": -1, "x_zp": xt.zero_point, "y_zp": yt.zero_point, **params},
                      {"exp_table": f"{name}.exp_table"})

    def layernorm(self, name, x, y, eps):
        """Random gamma and beta at the kernel's bounds (program.py), output scale ~ their size."""
        xt, yt = self.t[x], self.t[y]
        c = xt.shape[-1]
        frac = 15 - ((c - 1).bit_length() + 1) // 2
        gamma = self.rng.integers(-(1 << 14) + 1, 1 << 14, size=c).astype(np.int32)
        beta = self.rng.integers(-(1 << 29), (1 << 29) + 1, size=c).astype(np.int32) >> int(self.rng.integers(0, 12))
        m, s = quantize_multiplier(40.0 / (2.0 ** frac * (1 << 14)))
        self.consts[f"{name}.gamma"], self.consts[f"{name}.beta"] = gamma, beta
        self.add_step("layernorm", name, [x], y, {"x_zp": xt.zero_point, "y_zp": yt.zero_point, "eps": int(eps),
                                                  "frac_bits": frac, "y_mult": m, "y_shift": s},
                      {"gamma": f"{name}.gamma", "beta": f"{name}.beta"})

    def program(self, inputs, outputs) -> Program:
        for n in inputs:
            self.t[n].kind = "input"
        for n in outputs:
            self.t[n].kind = "output"
        return Program(self.t, self.steps, list(inputs), list(outputs), self.consts, self.rounding,
                       {f"{n}_f": n for n in inputs}, {f"{n}_f": n for n in outputs}, {"testmodel": True})


def allops(seed: int = 0, rounding: str = "double") -> Program:
    """Every step op once or more, two outputs, broadcast consts, in-place candidates."""
    b = _B(seed, rounding)
    b.tensor("x", (1, 4, 8, 8))
    b.tensor("c1", (1, 8, 8, 8))
    b.conv("conv1", "x", "c1", 8, 3, 1, 1, relu=True)
    b.tensor("c2", (1, 8, 4, 4))
    b.conv("dw2", "c1", "c2", 8, 3, 2, 1, groups=8)
    b.tensor("l1", (1, 8, 4, 4))
    b.lut("sig", "c2", "l1")
    b.tensor("mp", (1, 8, 4, 4))
    b.pool("maxpool", "pool_max", "l1", "mp", 2, 1, [0, 0, 1, 1])
    b.tensor("a1", (1, 8, 4, 4))
    b.addsub("add", "res_add", "l1", "mp", "a1")
    b.const_tensor("k8", (1, 8, 1, 1))
    b.tensor("m1", (1, 8, 4, 4))
    b.mul("scale_mul", "a1", "k8", "m1")
    b.tensor("ap", (1, 8, 4, 4))
    b.pool("avgpool", "pool_avg", "c2", "ap", 3, 1, [1, 1, 1, 1])
    b.tensor("cc", (1, 16, 4, 4))
    b.t["cc"].scale, b.t["cc"].zero_point = b.t["m1"].scale, b.t["m1"].zero_point
    m, s = quantize_multiplier(b.t["ap"].scale / b.t["cc"].scale / 2**16)
    b.add_step("concat", "cat", ["m1", "ap"], "cc", {"axis": 1, "y_zp": b.t["cc"].zero_point, "left_shift": 16, "inputs": [
        {"identity": True, "zp": b.t["m1"].zero_point, "mult": 0, "shift": 0},
        {"identity": False, "zp": b.t["ap"].zero_point, "mult": m, "shift": s}]})
    b.tensor("tr", (1, 4, 4, 16), scale=b.t["cc"].scale, zp=b.t["cc"].zero_point)
    b.add_step("transpose", "nhwc", ["cc"], "tr", {"perm": [0, 2, 3, 1]})
    b.tensor("pd", (1, 5, 5, 16), scale=b.t["cc"].scale, zp=b.t["cc"].zero_point)
    b.add_step("pad", "pad", ["tr"], "pd", {"pads": [0, 0, 1, 0, 0, 1, 0, 0], "value": b.t["cc"].zero_point})
    b.tensor("sl", (1, 3, 5, 5), scale=b.t["cc"].scale, zp=b.t["cc"].zero_point)
    b.add_step("slice", "slice", ["pd"], "sl", {"starts": [0, 0, 0, 1], "ends": [1, 5, 5, 16], "steps": [1, 2, 1, 3]})
    b.tensor("fl", (1, 75), scale=b.t["cc"].scale, zp=b.t["cc"].zero_point)
    b.add_step("reshape", "flatten", ["sl"], "fl")
    b.tensor("f1", (1, 10))
    b.fc("fc", "fl", "f1")
    b.const_tensor("k10", (10,))
    b.tensor("s1", (1, 10))
    b.addsub("sub", "bias_sub", "f1", "k10", "s1")
    b.tensor("r1", (1, 10))
    b.requantize("requant", "s1", "r1")
    b.tensor("probs", (1, 10), scale=1 / 256, zp=-128)
    b.softmax("softmax", "r1", "probs")
    b.tensor("aux", (1, 8, 4, 4))
    b.requantize("aux_requant", "mp", "aux", ls=0)
    return b.program(["x"], ["probs", "aux"])


def norms(seed: int = 0, rounding: str = "double") -> Program:
    """The layernorm step on row lengths 1 (every row constant: eps 0 reaches D = 1), 33 and
    700, eps from 0 to the kernel's 2^40."""
    b = _B(seed, rounding)
    outs = []
    for i, (shape, eps) in enumerate((((1, 3, 1), 0), ((1, 5, 33), 1000), ((1, 2, 700), 1 << 40), ((1, 4, 33), 0))):
        b.tensor(f"x{i}", shape)
        b.tensor(f"y{i}", shape)
        b.layernorm(f"ln{i}", f"x{i}", f"y{i}", eps)
        outs.append(f"y{i}")
    return b.program([f"x{i}" for i in range(len(outs))], outs)


def mlp(seed: int = 1, rounding: str = "double", widths=(32, 64, 64, 7)) -> Program:
    """An MLP head like seed 000's: fc layers with a LUT activation between them."""
    b = _B(seed, rounding)
    b.tensor("x", (1, widths[0]))
    prev = "x"
    for i, w in enumerate(widths[1:]):
        y = f"h{i}"
        b.tensor(y, (1, w))
        b.fc(f"fc{i}", prev, y)
        prev = y
        if i < len(widths) - 2:
            b.tensor(f"a{i}", (1, w))
            b.lut(f"act{i}", y, f"a{i}")
            prev = f"a{i}"
    return b.program(["x"], [prev])


def convnet(seed: int = 2, rounding: str = "double") -> Program:
    """A small conv stack with a residual add and a global average pool."""
    b = _B(seed, rounding)
    b.tensor("img", (1, 3, 16, 16))
    b.tensor("c1", (1, 8, 8, 8))
    b.conv("stem", "img", "c1", 8, 3, 2, 1, relu=True)
    b.tensor("c2", (1, 8, 8, 8))
    b.conv("dw", "c1", "c2", 8, 3, 1, 1, groups=8, relu=True)
    b.tensor("c3", (1, 8, 8, 8))
    b.conv("pw", "c2", "c3", 8, 1, 1, 0)
    b.tensor("r", (1, 8, 8, 8))
    b.addsub("add", "residual", "c1", "c3", "r")
    b.tensor("g", (1, 8, 1, 1))
    b.pool("avgpool", "gap", "r", "g", 8, 1, [0, 0, 0, 0])
    b.tensor("gf", (1, 8), scale=b.t["g"].scale, zp=b.t["g"].zero_point)
    b.add_step("reshape", "flatten", ["g"], "gf")
    b.tensor("out", (1, 4))
    b.fc("head", "gf", "out")
    return b.program(["img"], ["out"])


MODELS = {"allops": allops, "mlp": mlp, "convnet": convnet}


def qdq_testmodel(name: str, workdir, n_calib: int = 64, method: str = "minmax"):
    """edgevio.testmodels' torch model `name` exported, calibrated and quantized to QDQ ONNX
    with edgevio quantize (fixed seeds); returns the .q.onnx path inside workdir."""
    from pathlib import Path

    from edgevio import fileio
    from edgevio import testmodels as torch_models
    from edgevio.quant.quantize import quantize

    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    fp, calib, q = workdir / f"{name}.onnx", workdir / f"{name}.calib.npz", workdir / f"{name}.q.onnx"
    if not q.is_file():
        torch_models.export(name, fp)
        fileio.write_npz(calib, torch_models.calibration(name, n_calib, seed=0))
        quantize(fp, calib, q, method=method, sqnr=False, bias_correction="off")  # fixed numerics: the goldens
    return q


def _out_len(n: int, k: int, s: int, p0: int, p1: int, d: int) -> int:
    return (n + p0 + p1 - d * (k - 1) - 1) // s + 1


def random_program(seed: int, rounding: str = "double", branches: int = 14) -> Program:
    """Independent branches from one input, each one step with random geometry (strides,
    asymmetric pads, dilations, groups, broadcast shapes, permutations, slices), all outputs."""
    rng = np.random.default_rng(1000 + seed)
    b = _B(seed, rounding)
    c, h, w = int(rng.integers(2, 5)) * 2, int(rng.integers(5, 12)), int(rng.integers(5, 14))
    b.tensor("x", (1, c, h, w))
    outs = []
    for i in range(branches):
        kind = ["conv", "dwconv", "maxpool", "avgpool", "add", "mul", "transpose", "pad", "slice", "softmax",
                "concat", "lut"][i % 12]
        y = f"y{i}_{kind}"
        if kind in ("conv", "dwconv", "maxpool", "avgpool"):
            kh, kw = int(rng.integers(1, 4)), int(rng.integers(1, 5))
            sh, sw = int(rng.integers(1, 3)), int(rng.integers(1, 4))
            dh, dw = (int(rng.integers(1, 3)), int(rng.integers(1, 3))) if kind != "avgpool" else (1, 1)
            pads = [int(v) for v in rng.integers(0, 3, size=4)]
            pads = [min(pads[0], kh - 1), min(pads[1], kw - 1), min(pads[2], kh - 1), min(pads[3], kw - 1)]
            ho, wo = _out_len(h, kh, sh, pads[0], pads[2], dh), _out_len(w, kw, sw, pads[1], pads[3], dw)
            if ho < 1 or wo < 1:
                kh = kw = sh = sw = dh = dw = 1
                pads = [0, 0, 0, 0]
                ho, wo = h, w
            if kind in ("conv", "dwconv"):
                groups = c if kind == "dwconv" else int(rng.choice([g for g in (1, 2) if c % g == 0]))
                co = c * int(rng.integers(1, 3)) if kind == "dwconv" else int(rng.integers(1, 9)) * groups
                b.tensor(y, (1, co, ho, wo))
                name = f"b{i}_{kind}"
                ci = c // groups
                wts = b.rng.integers(-127, 128, size=(co, ci, kh, kw), dtype=np.int8)
                bias = b.rng.integers(-3000, 3000, size=co).astype(np.int32)
                m, s = quantize_multipliers(b._gain(co, ci * kh * kw))
                for role, arr in (("weight", wts), ("bias", bias), ("multiplier", m), ("shift", s)):
                    b.consts[f"{name}.{role}"] = arr
                lo = int(rng.integers(-128, 0))
                b.add_step("conv", name, ["x"], y, {
                    "strides": [sh, sw], "pads": pads, "dilations": [dh, dw], "groups": groups,
                    "x_zp": b.t["x"].zero_point, "y_zp": b.t[y].zero_point, "act_min": lo, "act_max": int(rng.integers(lo + 1, 128)),
                    "x_shape4": [1, c, h, w], "y_shape4": [1, co, ho, wo]},
                    {r: f"{name}.{r}" for r in ("weight", "bias", "multiplier", "shift")})
            else:
                xt = b.t["x"]
                b.tensor(y, (1, c, ho, wo), scale=xt.scale if kind == "maxpool" else None,
                         zp=xt.zero_point if kind == "maxpool" else None)
                p = {"kernel": [kh, kw], "strides": [sh, sw], "pads": pads, "x_shape4": [1, c, h, w],
                     "y_shape4": [1, c, ho, wo], "dilations": [dh, dw]}
                consts = {}
                if kind == "avgpool":
                    ls = int(rng.integers(0, 14))
                    p.update({"count_include_pad": bool(rng.integers(0, 2)), "x_zp": xt.zero_point,
                              "y_zp": b.t[y].zero_point, "left_shift": ls})
                    yt = b.t[y]
                    pairs = [(0, 0)] + [quantize_multiplier(xt.scale / (yt.scale * n) / 2**ls) for n in range(1, kh * kw + 1)]
                    b.consts[f"b{i}.multiplier"] = np.array([a for a, _ in pairs], dtype=np.int32)
                    b.consts[f"b{i}.shift"] = np.array([s for _, s in pairs], dtype=np.int32)
                    consts = {"multiplier": f"b{i}.multiplier", "shift": f"b{i}.shift"}
                b.add_step(kind, f"b{i}_{kind}", ["x"], y, p, consts)
        elif kind in ("add", "mul"):
            shape = [1] + [int(d) if rng.random() < 0.5 else 1 for d in (c, h, w)]
            shape = shape[int(rng.integers(0, 3)):]  # also lower-rank operands
            k = f"k{i}"
            b.const_tensor(k, tuple(shape))
            b.tensor(y, (1, c, h, w))
            args = ["x", k] if rng.random() < 0.5 else [k, "x"]
            if kind == "add":
                b.addsub(str(rng.choice(["add", "sub"])), f"b{i}_add", args[0], args[1], y)
            else:
                b.mul(f"b{i}_mul", args[0], args[1], y, ls=int(rng.integers(0, 16)))
        elif kind == "transpose":
            perm = [0] + [int(v) + 1 for v in rng.permutation(3)]
            shp = b.t["x"].shape
            b.tensor(y, tuple(shp[d] for d in perm), scale=b.t["x"].scale, zp=b.t["x"].zero_point)
            b.add_step("transpose", f"b{i}_transpose", ["x"], y, {"perm": perm})
        elif kind == "pad":
            pads = [0] + [int(v) for v in rng.integers(0, 3, size=3)] + [0] + [int(v) for v in rng.integers(0, 3, size=3)]
            shp = b.t["x"].shape
            b.tensor(y, tuple(shp[d] + pads[d] + pads[d + 4] for d in range(4)), scale=b.t["x"].scale, zp=b.t["x"].zero_point)
            b.add_step("pad", f"b{i}_pad", ["x"], y, {"pads": pads, "value": int(rng.integers(-128, 128))})
        elif kind == "slice":
            shp = b.t["x"].shape
            starts, ends, steps = [0], [1], [1]
            for d in shp[1:]:
                st = int(rng.integers(0, d))
                starts.append(st)
                ends.append(int(rng.integers(st + 1, d + 1)))
                steps.append(int(rng.integers(1, 4)))
            b.tensor(y, tuple(len(range(a, e, s)) for a, e, s in zip(starts, ends, steps)),
                     scale=b.t["x"].scale, zp=b.t["x"].zero_point)
            b.add_step("slice", f"b{i}_slice", ["x"], y, {"starts": starts, "ends": ends, "steps": steps})
        elif kind == "softmax":
            b.tensor(y, (1, c, h, w), scale=1 / 256, zp=-128)
            b.softmax(f"b{i}_softmax", "x", y)
        elif kind == "concat":
            axis = int(rng.integers(1, 4))
            k = f"k{i}"
            shp = list(b.t["x"].shape)
            shp[axis] = int(rng.integers(1, 4))
            b.const_tensor(k, tuple(shp))
            out = list(b.t["x"].shape)
            out[axis] += shp[axis]
            b.tensor(y, tuple(out))
            ls = int(rng.integers(0, 20))
            ins = []
            for n in ("x", k):
                m, s = quantize_multiplier(b.t[n].scale / b.t[y].scale / 2**ls)
                ins.append({"identity": False, "zp": b.t[n].zero_point, "mult": m, "shift": s})
            b.add_step("concat", f"b{i}_concat", ["x", k], y, {"axis": axis - 4 if rng.random() < 0.5 else axis,
                                                               "y_zp": b.t[y].zero_point, "left_shift": ls, "inputs": ins})
        else:
            b.tensor(y, (1, c, h, w))
            b.lut(f"b{i}_lut", "x", y)
        outs.append(y)
    return b.program(["x"], outs)


def qdq_zoo_model(name: str, workdir, n_calib: int = 32, method: str = "minmax", output_bits: int = 16):
    """A zoo model exported (edgevio.export, parity-checked), calibrated on standard normal
    inputs (seed 0) and quantized with edgevio quantize (`output_bits` 8: all int8, as the
    CMSIS-NN comparison needs); returns the .q.onnx path."""
    from pathlib import Path

    from edgevio import export, fileio
    from edgevio.quant.quantize import quantize

    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    q_name = f"{name}.q.onnx" if output_bits == 16 else f"{name}.out{output_bits}.q.onnx"
    fp, calib, q = workdir / f"{name}.onnx", workdir / f"{name}.calib.npz", workdir / q_name
    if not q.is_file():
        export.export(name, fp)
        feeds = export.example_inputs(export.load(name).model)
        rng = np.random.default_rng(0)
        fileio.write_npz(calib, {k: rng.standard_normal((n_calib,) + v.shape[1:]).astype(np.float32)
                                 for k, v in feeds.items()})
        quantize(fp, calib, q, method=method, sqnr=False, bias_correction="off",  # fixed numerics: the goldens
                 output_bits=output_bits)
    return q
