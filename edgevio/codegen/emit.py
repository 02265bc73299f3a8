"""Turn each integer step into a kernel call with a const parameter struct (C text).

Everything shape-dependent (broadcast strides, transpose/slice/pad index maps, concat row
lengths) is computed here in Python, so the C side only loops. The result is a plain data
description the jinja2 templates lay out; no C is written here beyond initializers.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

import numpy as np

from edgevio.codegen import safety
from edgevio.errors import UserError
from edgevio.lower.arena import ArenaPlan
from edgevio.lower.program import WIDE_OPS, Program, Step
from edgevio.refint import tflite_softmax

MAX_DIMS = 8
ROUNDING_C = {"double": "EV_ROUND_DOUBLE", "single": "EV_ROUND_SINGLE"}
SUPPORTED_OPS = ("conv", "fc", "add", "sub", "mul", "requantize", "concat", "lut", "maxpool", "avgpool",
                 "softmax", "reshape", "transpose", "pad", "slice", "layernorm")
# kernel source files per kernel function (firmware/kernels/); a step may call several
KERNEL_FILES = {"conv": "ev_conv.c", "fc": "ev_fc.c", "conv_gemm": ("ev_gemm.c", "ev_move.c"),
                "fc_gemm": "ev_fc.c", "dwconv": ("ev_dwconv.c", "ev_move.c"), "add": "ev_eltwise.c", "sub": "ev_eltwise.c",
                "mul": "ev_eltwise.c", "requantize": "ev_requantize.c", "concat": "ev_requantize.c",
                "lut": "ev_lut.c", "maxpool": "ev_pool.c", "avgpool": "ev_pool.c", "softmax": "ev_softmax.c",
                "reshape": "ev_move.c", "transpose": "ev_move.c", "pad": "ev_move.c", "slice": "ev_move.c",
                "layernorm": "ev_layernorm.c", "wide": "ev_wide.c"}


@dataclass
class CArray:
    name: str
    ctype: str      # int8_t | int32_t
    values: list[int]
    key: str        # Program.consts key, for comments and tests

    @property
    def comment(self) -> str:
        return comment_safe(f"{self.key}: {self.ctype} x {len(self.values)}")

    @property
    def text(self) -> str:
        """Initializer body: 16 int8 or 8 int32 values per line."""
        per = 16 if self.ctype == "int8_t" else 8
        rows = [", ".join(c_int(v) for v in self.values[i:i + per]) for i in range(0, len(self.values), per)]
        return ",\n".join("    " + r for r in rows)


@dataclass
class CStep:
    index: int
    name: str
    op: str
    source: str
    decls: list[str]          # static const parameter definitions
    calls: list[str]          # statements
    out_ptr: str
    out_bytes: int


@dataclass
class CModel:
    steps: list[CStep]
    arrays: list[CArray]
    inputs: list[tuple[str, str, int]]   # (tensor name, C identifier, bytes)
    outputs: list[tuple[str, str, int]]
    arena_bytes: int
    kernel_files: list[str]
    rounding: str
    io_comments: dict[str, str] = field(default_factory=dict)


def c_ident(name: str, taken: set[str], prefix: str) -> str:
    base = prefix + re.sub(r"[^A-Za-z0-9_]", "_", name)[:48]
    ident, k = base, 1
    while ident in taken:
        k += 1
        ident = f"{base}_{k}"
    taken.add(ident)
    return ident


def comment_safe(text: str) -> str:
    """Printable ASCII without comment terminators, for names copied into C comments."""
    return re.sub(r"[^ -~]", "?", str(text)).replace("*/", "* /").replace("/*", "/ *")


def c_int(v: int) -> str:
    v = int(v)
    return "(-2147483647 - 1)" if v == -(2**31) else str(v)


def ls(p: dict) -> int:
    # Programs lowered before left_shift existed for these ops mean 0 (no shift).
    return int(p.get("left_shift", 0))


def _contig(shape) -> list[int]:
    strides, acc = [], 1
    for d in reversed(shape):
        strides.append(acc)
        acc *= int(d)
    return strides[::-1]


def _prod(shape) -> int:
    return int(np.prod(shape, dtype=np.int64)) if len(shape) else 1


def _check_rank(step: Step, rank: int) -> None:
    if rank > MAX_DIMS:
        raise UserError(f"step {step.name!r} has rank {rank} > {MAX_DIMS}, which the C kernels do not support.")


def init(**fields) -> str:
    """C99 designated initializer: init(a=1, b=[2, 3], c="X") -> "{.a = 1, .b = {2, 3}, .c = X}".
    Field names make the generated structs readable and immune to member reordering."""
    def val(v):
        if isinstance(v, (list, tuple)):
            return "{" + ", ".join(val(x) for x in v) + "}"
        if isinstance(v, (bool, np.bool_)):
            return "1" if v else "0"
        if isinstance(v, (int, np.integer)):
            return c_int(int(v))
        return str(v)
    return "{" + ", ".join(f".{k} = {val(v)}" for k, v in fields.items()) + "}"


def _dims(vals) -> list[int]:
    return [int(v) for v in vals] + [0] * (MAX_DIMS - len(vals))


def bcast(step: Step, a_shape, b_shape, y_shape) -> str:
    """ev_bcast initializer; axes where y is 1 are dropped (they do not move the odometer)."""
    y = [int(d) for d in y_shape]
    r = len(y)

    def strides_for(s):
        s = [1] * (r - len(s)) + [int(d) for d in s]
        if any(sd not in (1, yd) for sd, yd in zip(s, y)):
            raise UserError(f"step {step.name!r}: shape {tuple(s)} does not broadcast to {tuple(y)}.")
        return [0 if sd == 1 and yd != 1 else st for sd, yd, st in zip(s, y, _contig(s))]

    sa, sb = strides_for(a_shape), strides_for(b_shape)
    keep = [i for i in range(r) if y[i] != 1]
    _check_rank(step, len(keep))
    return init(rank=len(keep), count=_prod(y), shape=_dims([y[i] for i in keep]),
                a_strides=_dims([sa[i] for i in keep]), b_strides=_dims([sb[i] for i in keep]))


def copy_params(step: Step, shape, src_base, src_strides, dst_base, dst_strides) -> str:
    keep = [i for i, d in enumerate(shape) if int(d) != 1]
    _check_rank(step, len(keep))
    return init(rank=len(keep), count=_prod(shape), src_base=src_base, dst_base=dst_base,
                shape=_dims([shape[i] for i in keep]), src_strides=_dims([src_strides[i] for i in keep]),
                dst_strides=_dims([dst_strides[i] for i in keep]))


def shape4(program: Program, step: Step, key: str, tensor: str) -> tuple[int, int, int, int]:
    s = step.params.get(key)
    if s is None:
        s = program.tensors[tensor].shape
    s = tuple(int(v) for v in s)
    if len(s) != 4:
        raise UserError(f"step {step.name!r} needs a 4-D (1, C, H, W) view of {tensor!r}, got {s}.")
    return s


@dataclass
class ConvPlan:
    """How a conv step runs: kernel ev_conv (x - x_zp sums), ev_conv_gemm or ev_dwconv
    (folded bias, padded scratch), with the geometry the C kernels take."""
    kernel: str                  # "conv" | "conv_gemm" | "dwconv"
    x4: tuple[int, int, int, int]
    y4: tuple[int, int, int, int]
    kh: int
    kw: int
    strip_w: int = 0
    strip_h: int = 0
    scratch: int = 0
    bias: np.ndarray | None = None   # folded bias (int32), for the gemm/dw kernels


def conv_plan(program: Program, s: Step, ranges: dict[str, tuple[int, int]]) -> ConvPlan:
    x4, y4 = shape4(program, s, "x_shape4", s.inputs[0]), shape4(program, s, "y_shape4", s.outputs[0])
    w = program.consts[s.consts["weight"]]
    kh, kw = (int(w.shape[2]), int(w.shape[3])) if w.ndim == 4 else (1, int(w.shape[-1]))
    if program.tensors[s.outputs[0]].dtype == "int16":
        return ConvPlan("conv_s16", x4, y4, kh, kw)  # ev_wide.c: x - x_zp sums, no scratch
    p = s.params
    st, dil, pads, groups = p["strides"], p.get("dilations", [1, 1]), p["pads"], int(p["groups"])
    folded = safety.folded_bias(program, s, ranges)
    if folded is None:
        return ConvPlan("conv", x4, y4, kh, kw)
    if (kh, kw) == (1, 1) and tuple(st) == (1, 1) and pads[0] == pads[1] == 0 and x4[2:] == y4[2:]:
        # pointwise: the positions of all rows are one row of h*w (same bytes, NCHW)
        x4, y4 = (x4[0], x4[1], 1, x4[2] * x4[3]), (y4[0], y4[1], 1, y4[2] * y4[3])
    strip_w = (y4[3] - 1) * int(st[1]) + (kw - 1) * int(dil[1]) + 1
    strip_h = (y4[2] - 1) * int(st[0]) + (kh - 1) * int(dil[0]) + 1
    if groups == x4[1]:
        return ConvPlan("dwconv", x4, y4, kh, kw, strip_w, strip_h, strip_h * strip_w, folded)
    cg = x4[1] // groups
    plane = strip_h * strip_w * cg
    # several im2col runs per position: one output row's im2col rows after the plane
    one_run = kh == 1 and (int(dil[1]) == 1 or kw == 1)
    rows = 0 if one_run else y4[3] * cg * kh * kw
    scratch = (plane + 15) // 16 * 16 + rows if rows else plane
    return ConvPlan("conv_gemm", x4, y4, kh, kw, strip_w, strip_h, scratch, folded)


def scratch_bytes(program: Program) -> dict[int, int]:
    """Step index -> scratch bytes its kernel needs in the arena during that step only."""
    ranges = safety.value_ranges(program)
    out = {}
    for i, s in enumerate(program.steps):
        if s.op == "conv":
            n = conv_plan(program, s, ranges).scratch
            if n:
                out[i] = n
    return out


class _LazyConsts(dict):
    """role -> C array name, emitting the array on first use: a step that calls a kernel on
    derived constants (folded bias, OHWI weights) leaves the originals out of weights.c."""

    def __init__(self, emitter: "Emitter", roles: dict[str, str]):
        super().__init__()
        self.emitter, self.roles = emitter, roles

    def __missing__(self, role: str) -> str:
        name = self.emitter.const(self.roles[role])
        self[role] = name
        return name

    def get(self, role: str, default=None):
        return self[role] if role in self.roles else default


class Emitter:
    def __init__(self, program: Program, plan: ArenaPlan):
        self.p = program
        self.plan = plan
        self.rounding = ROUNDING_C[program.rounding]
        self.taken: set[str] = set()
        self.arrays: dict[str, CArray] = {}
        self.io: dict[str, str] = {}
        self.ranges = safety.value_ranges(program)
        self.kernels: set[str] = set()
        for name in program.inputs:
            self.io[name] = c_ident(name, self.taken, "in_")
        for name in program.outputs:
            self.io[name] = c_ident(name, self.taken, "out_")

    def const(self, key: str) -> str:
        if key not in self.arrays:
            arr = np.asarray(self.p.consts[key])
            if arr.dtype == np.int8:
                ctype = "int8_t"
            elif arr.dtype == np.int32:
                ctype = "int32_t"
            else:
                raise UserError(f"integer program constant {key!r} has dtype {arr.dtype}; the C back end takes int8 or int32.")
            self.arrays[key] = CArray(c_ident(key, self.taken, "ev_w_"), ctype, arr.ravel().tolist(), key)
        return self.arrays[key].name

    def derived(self, key: str, arr: np.ndarray) -> str:
        """A constant the generator computes from the program's (folded bias, OHWI weights).
        Keys name their source and step; two steps of one name (a hand-written program) that
        derive different values from one source each get their own array."""
        values = arr.ravel().tolist()
        base, k = key, 1
        while key in self.arrays and self.arrays[key].values != values:
            k += 1
            key = f"{base}.{k}"
        if key not in self.arrays:
            ctype = {np.dtype(np.int8): "int8_t", np.dtype(np.int32): "int32_t"}[arr.dtype]
            self.arrays[key] = CArray(c_ident(key, self.taken, "ev_w_"), ctype, values, key)
        return self.arrays[key].name

    def ptr(self, name: str) -> str:
        if name in self.io:
            return self.io[name]
        t = self.p.tensors[name]
        if t.kind == "const":
            return self.const(name)
        if name not in self.plan.offsets:
            raise UserError(f"tensor {name!r} is read before any step writes it.")
        return f"(ev_arena + {self.plan.offsets[name]})"

    def step(self, i: int, s: Step) -> CStep:
        if s.op not in SUPPORTED_OPS:
            raise UserError(f"step {s.name!r} has op {s.op!r}, which the C back end does not implement.")
        for name in s.inputs + s.outputs:
            dtype = self.p.tensors[name].dtype
            writes = name in s.outputs
            if dtype != "int8" and not (dtype == "int16" and (s.op in WIDE_OPS if writes else s.op in ("concat", "reshape"))):
                raise UserError(f"tensor {name!r} of step {s.name!r} is {dtype}; the C back end moves int8 activations, "
                                "and int16 ones only out of conv, fc, add, sub, mul, concat and reshape.")
        y = s.outputs[0]
        yt = self.p.tensors[y]
        wide = yt.dtype == "int16"  # an int16-output step: the scalar kernels of ev_wide.c
        P = f"ev_p{i}"
        xs = [self.ptr(n) for n in s.inputs]
        yp = self.ptr(y)
        decls: list[str] = []
        calls: list[str] = []
        p = s.params
        c = _LazyConsts(self, s.consts)  # only the arrays a call names get emitted
        op = s.op
        if op == "conv":
            cp = conv_plan(self.p, s, self.ranges)
            x4, y4, kh, kw = cp.x4, cp.y4, cp.kh, cp.kw
            pads, st, dil = p["pads"], p["strides"], p.get("dilations", [1, 1])
            decls.append(f"static const ev_conv_params {P} = " + init(
                c_in=x4[1], h_in=x4[2], w_in=x4[3], c_out=y4[1], h_out=y4[2], w_out=y4[3], kh=kh, kw=kw,
                stride_h=st[0], stride_w=st[1], pad_t=pads[0], pad_l=pads[1], dil_h=dil[0], dil_w=dil[1],
                groups=p["groups"], x_zp=p["x_zp"], y_zp=p["y_zp"], act_min=p["act_min"], act_max=p["act_max"],
                rounding=self.rounding, **({"strip_w": cp.strip_w, "strip_h": cp.strip_h} if cp.scratch else {})) + ";")
            self.kernels.add("wide" if wide else cp.kernel)
            if wide:
                calls.append(f"ev_conv_s16(&{P}, {xs[0]}, {c['weight']}, {c.get('bias', 'NULL')}, {c['multiplier']}, {c['shift']}, {yp});")
            elif cp.kernel == "conv":
                calls.append(f"ev_conv(&{P}, {xs[0]}, {c['weight']}, {c.get('bias', 'NULL')}, {c['multiplier']}, {c['shift']}, {yp});")
            else:
                wkey = s.consts["weight"]
                w = np.asarray(self.p.consts[wkey])
                if cp.kernel == "conv_gemm":  # (Co, C/g, kh, kw) -> (Co, kh, kw, C/g): im2col row order
                    wname = self.derived(f"{wkey}.ohwi", np.ascontiguousarray(
                        w.reshape(w.shape[0], -1, kh, kw).transpose(0, 2, 3, 1)))
                else:
                    wname = self.const(wkey)
                bname = self.derived(f"{s.consts.get('bias', wkey)}.folded_{s.name}", cp.bias)
                scratch = f"(ev_arena + {self.plan.scratch[i]})"
                calls.append(f"ev_{cp.kernel}(&{P}, {xs[0]}, {wname}, {bname}, {c['multiplier']}, {c['shift']}, "
                             f"{scratch}, {yp});")
        elif op == "fc":
            w = self.p.consts[s.consts["weight"]]
            n_out, k = w.shape
            rows = yt.size // n_out
            decls.append(f"static const ev_fc_params {P} = " + init(
                rows=rows, k=k, n=n_out, x_zp=p["x_zp"], y_zp=p["y_zp"], act_min=p["act_min"], act_max=p["act_max"],
                rounding=self.rounding) + ";")
            folded = None if wide else safety.folded_bias(self.p, s, self.ranges)
            if wide:
                self.kernels.add("wide")
                calls.append(f"ev_fc_s16(&{P}, {xs[0]}, {c['weight']}, {c.get('bias', 'NULL')}, {c['multiplier']}, {c['shift']}, {yp});")
            elif folded is None:
                self.kernels.add("fc")
                calls.append(f"ev_fc(&{P}, {xs[0]}, {c['weight']}, {c.get('bias', 'NULL')}, {c['multiplier']}, {c['shift']}, {yp});")
            else:
                self.kernels.add("fc_gemm")
                bname = self.derived(f"{s.consts.get('bias', s.consts['weight'])}.folded_{s.name}", folded)
                calls.append(f"ev_fc_gemm(&{P}, {xs[0]}, {c['weight']}, {bname}, {c['multiplier']}, {c['shift']}, {yp});")
        elif op in ("add", "sub"):
            bc = bcast(s, self.p.tensors[s.inputs[0]].shape, self.p.tensors[s.inputs[1]].shape, yt.shape)
            decls.append(f"static const ev_add_params {P} = " + init(
                bc=bc, a_zp=p["a_zp"], b_zp=p["b_zp"], y_zp=p["y_zp"], left_shift=p["left_shift"],
                a_mult=p["a_mult"], a_shift=p["a_shift"], b_mult=p["b_mult"], b_shift=p["b_shift"],
                y_mult=p["y_mult"], y_shift=p["y_shift"], act_min=p["act_min"], act_max=p["act_max"],
                subtract=op == "sub", rounding=self.rounding) + ";")
            calls.append(f"ev_add{'_s16' if wide else ''}(&{P}, {xs[0]}, {xs[1]}, {yp});")
        elif op == "mul":
            bc = bcast(s, self.p.tensors[s.inputs[0]].shape, self.p.tensors[s.inputs[1]].shape, yt.shape)
            decls.append(f"static const ev_mul_params {P} = " + init(
                bc=bc, a_zp=p["a_zp"], b_zp=p["b_zp"], y_zp=p["y_zp"], left_shift=ls(p), y_mult=p["y_mult"],
                y_shift=p["y_shift"], act_min=p["act_min"], act_max=p["act_max"], rounding=self.rounding) + ";")
            calls.append(f"ev_mul{'_s16' if wide else ''}(&{P}, {xs[0]}, {xs[1]}, {yp});")
        elif op == "requantize":
            decls.append(f"static const ev_requantize_params {P} = " + init(
                count=yt.size, x_zp=p["x_zp"], y_zp=p["y_zp"], left_shift=ls(p), mult=p["mult"], shift=p["shift"],
                rounding=self.rounding) + ";")
            calls.append(f"ev_requantize(&{P}, {xs[0]}, {yp});")
        elif op == "concat":
            rank = len(yt.shape)
            axis = int(p["axis"]) % rank
            outer = _prod(yt.shape[:axis])
            rows = []
            for name, q in zip(s.inputs, p["inputs"]):
                inner = _prod(self.p.tensors[name].shape[axis:])
                in_wide = {"wide": True} if self.p.tensors[name].dtype == "int16" else {}
                rows.append(init(inner=inner, zp=q.get("zp", 0), mult=q.get("mult", 0), shift=q.get("shift", 0),
                                 identity=bool(q.get("identity")), **in_wide))
            decls.append(f"static const ev_concat_input {P}_in[{len(rows)}] = {{{', '.join(rows)}}};")
            decls.append(f"static const ev_concat_params {P} = " + init(
                n_inputs=len(rows), outer=outer, y_zp=p["y_zp"], left_shift=ls(p), rounding=self.rounding,
                **{"in": f"{P}_in"}) + ";")
            calls.append(f"{{ const int8_t *const xs[{len(xs)}] = {{{', '.join(xs)}}}; "
                         f"ev_concat{'_s16' if wide else ''}(&{P}, xs, {yp}); }}")
        elif op == "lut":
            calls.append(f"ev_lut({yt.size}, {c['table']}, {xs[0]}, {yp});")
        elif op in ("maxpool", "avgpool"):
            x4, y4 = shape4(self.p, s, "x_shape4", s.inputs[0]), shape4(self.p, s, "y_shape4", y)
            k, st, pads = p["kernel"], p["strides"], p["pads"]
            dil = p.get("dilations", [1, 1]) if op == "maxpool" else [1, 1]
            geom = init(c=x4[1], h_in=x4[2], w_in=x4[3], h_out=y4[2], w_out=y4[3], kh=k[0], kw=k[1],
                        stride_h=st[0], stride_w=st[1], pad_t=pads[0], pad_l=pads[1], dil_h=dil[0], dil_w=dil[1])
            if op == "maxpool":
                decls.append(f"static const ev_pool_geom {P} = {geom};")
                calls.append(f"ev_maxpool(&{P}, {xs[0]}, {yp});")
            else:
                decls.append(f"static const ev_avgpool_params {P} = " + init(
                    g=geom, count_include_pad=bool(p["count_include_pad"]), x_zp=p["x_zp"], y_zp=p["y_zp"],
                    left_shift=ls(p), rounding=self.rounding) + ";")
                calls.append(f"ev_avgpool(&{P}, {xs[0]}, {c['multiplier']}, {c['shift']}, {yp});")
        elif op == "softmax":
            rank = len(yt.shape)
            axis = int(p["axis"]) % rank
            decls.append(f"static const ev_softmax_params {P} = " + init(
                outer=_prod(yt.shape[:axis]), axis_len=yt.shape[axis], inner=_prod(yt.shape[axis + 1:]),
                prob_shift=31 - p["prob_bits"], requant=not tflite_softmax.requant_is_identity(p),
                y_zp=p["y_zp"], left_shift=ls(p), y_mult=p["y_mult"], y_shift=p["y_shift"],
                rounding=self.rounding) + ";")
            calls.append(f"ev_softmax(&{P}, {c['exp_table']}, {xs[0]}, {yp});")
        elif op == "reshape":
            if yp != xs[0]:  # aliased by the planner: same bytes, nothing to move
                calls.append(f"ev_copy({yt.nbytes}, {xs[0]}, {yp});")
        elif op == "transpose":
            xsh = self.p.tensors[s.inputs[0]].shape
            perm = [int(v) % len(xsh) for v in p["perm"]]
            xst = _contig(xsh)
            ysh = [xsh[d] for d in perm]
            decls.append(f"static const ev_copy_params {P} = "
                         f"{copy_params(s, ysh, 0, [xst[d] for d in perm], 0, _contig(ysh))};")
            calls.append(f"ev_copy_nd(&{P}, {xs[0]}, {yp});")
        elif op == "slice":
            xsh = self.p.tensors[s.inputs[0]].shape
            xst = _contig(xsh)
            starts, ends, steps = p["starts"], p["ends"], p["steps"]
            ysh = [len(range(int(a), int(b), int(st))) for a, b, st in zip(starts, ends, steps)]
            if tuple(ysh) != tuple(yt.shape):
                raise UserError(f"step {s.name!r}: slice gives shape {tuple(ysh)} but {y!r} has {yt.shape}.")
            base = sum(int(a) * st for a, st in zip(starts, xst))
            decls.append(f"static const ev_copy_params {P} = "
                         f"{copy_params(s, ysh, base, [int(k) * st for k, st in zip(steps, xst)], 0, _contig(ysh))};")
            calls.append(f"ev_copy_nd(&{P}, {xs[0]}, {yp});")
        elif op == "pad":
            xsh = self.p.tensors[s.inputs[0]].shape
            r = len(xsh)
            pads = [int(v) for v in p["pads"]]
            if min(pads, default=0) < 0:
                raise UserError(f"step {s.name!r} has negative pads {pads}, which the C back end does not support.")
            yst = _contig(yt.shape)
            base = sum(pads[d] * yst[d] for d in range(r))
            decls.append(f"static const ev_copy_params {P} = {copy_params(s, xsh, 0, _contig(xsh), base, yst)};")
            calls.append(f"ev_fill({yt.size}, {int(p.get('value', 0))}, {yp});")
            calls.append(f"ev_copy_nd(&{P}, {xs[0]}, {yp});")
        elif op == "layernorm":
            c_len = int(yt.shape[-1]) if yt.shape else 1
            decls.append(f"static const ev_layernorm_params {P} = " + init(
                rows=yt.size // c_len, c=c_len, x_zp=p["x_zp"], y_zp=p["y_zp"], frac_bits=p["frac_bits"],
                y_mult=p["y_mult"], y_shift=p["y_shift"], rounding=self.rounding, eps=p["eps"]) + ";")
            calls.append(f"ev_layernorm(&{P}, {c['gamma']}, {c['beta']}, {xs[0]}, {yp});")
        if wide and op in ("add", "sub", "mul", "concat"):
            self.kernels.add("wide")
        elif op not in ("conv", "fc"):
            self.kernels.add(op)
        return CStep(i, comment_safe(s.name), op, comment_safe(s.source), decls, calls, yp, yt.nbytes)


def emit(program: Program, plan: ArenaPlan) -> CModel:
    e = Emitter(program, plan)
    steps = [e.step(i, s) for i, s in enumerate(program.steps)]
    files = sorted({f for k in e.kernels for f in
                    ((KERNEL_FILES[k],) if isinstance(KERNEL_FILES[k], str) else KERNEL_FILES[k])})
    ins = [(n, e.io[n], program.tensors[n].nbytes) for n in program.inputs]
    outs = [(n, e.io[n], program.tensors[n].nbytes) for n in program.outputs]
    comments = {}
    for n in list(program.inputs) + list(program.outputs):
        t = program.tensors[n]
        comments[n] = comment_safe(f"{n}: {t.dtype} {list(t.shape)}, scale {t.scale!r}, zero point {t.zero_point}")
    arrays = sorted(e.arrays.values(), key=lambda a: a.name)
    return CModel(steps, arrays, ins, outs, plan.size, files, program.rounding, comments)
