"""Run an integer program on int8 inputs, exactly: the reference the firmware must match.

Samples are on the first axis. When every tensor keeps the batch dimension (1) first and
no step moves it, all samples run at once (vectorized); otherwise sample by sample.
"""

from __future__ import annotations

import copy
import math
import os
import threading
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from edgevio.errors import UserError
from edgevio.lower.program import Program, Step
from edgevio.refint import blas
from edgevio.refint import kernels as K


def _moves_batch(prog: Program, step: Step) -> bool:
    p = step.params
    shapes = [prog.tensors[n].shape for n in step.inputs + step.outputs if prog.tensors[n].kind != "const"]
    if any(len(s) == 0 or s[0] != 1 for s in shapes):
        return True
    if step.op == "transpose" and p["perm"][0] != 0:
        return True
    if step.op in ("concat", "softmax") and p["axis"] % len(shapes[-1]) == 0:
        return True
    if step.op == "pad" and (p["pads"][0] or p["pads"][len(shapes[0])]):
        return True
    return False


def is_batch_vectorizable(prog: Program) -> bool:
    return _compiled(prog).vectorizable


def sample_shape(shape) -> tuple[int, ...]:
    """One sample of a tensor in a samples-first array: without its leading batch of 1, or
    whole when its first dimension is something else (a recurrent state (2, 1, H)), as
    quant.calibrate.sample_shape does for model inputs."""
    shape = tuple(shape)
    return shape[1:] if shape[:1] == (1,) else shape


def _runtime_shape(shape: tuple[int, ...], n: int | None) -> tuple[int, ...]:
    return shape if n is None else (n,) + tuple(shape[1:])


def _step_binder(prog: Program, step: Step):
    """For the steps _Bound runs with buffers of their own, `bind(x_shape, budget, biased_in,
    biased_out)` -> (run, y_shape): run(x, out) writes the step's result for an input of
    x_shape into `out` (a contiguous int8 array of y_shape), reading x and writing y in the
    biased form (see kernels.fc_runner) when asked; None where it has no such path. Else None."""
    if prog.tensors[step.outputs[0]].dtype != "int8":  # int16 outputs: the generic kernels
        return None
    c = {role: prog.consts[key] for role, key in step.consts.items()}
    params, rounding = step.params, prog.rounding
    if step.op == "fc":
        def bind_fc(x_shape, budget, biased_in=False, biased_out=False):
            plan = K.fc_plan(c["weight"], c["bias"], c["multiplier"], c["shift"], params, rounding,
                             biased_input=biased_in)
            run = K.fc_runner(plan, x_shape, budget, biased_in, biased_out)
            return None if run is None else (run, x_shape[:-1] + plan.wmat.shape[-1:])
        return bind_fc
    if step.op == "conv":
        plan = K.conv_plan(c["weight"], c["bias"], c["multiplier"], c["shift"], params, rounding)

        def bind_conv(x_shape, budget, biased_in=False, biased_out=False):
            run = None if biased_in else (K.conv_runner(plan, c["weight"].shape, params, x_shape, biased_out)
                                          or K.depthwise_runner(plan, c["weight"].shape, params, x_shape, biased_out))
            return None if run is None else (run, (x_shape[0],) + tuple(params["y_shape4"][1:]))
        return bind_conv
    if step.op in ("add", "sub", "mul"):
        table = K.elementwise_table(step.op, params, rounding)
        consts = [prog.consts[name] if prog.tensors[name].kind == "const" else None for name in step.inputs]
        if table is None or len(consts) != 2 or any(k is not None and k.dtype != np.int8 for k in consts):
            return None
        shapes1 = [tuple(prog.tensors[name].shape) for name in step.inputs]

        def bind_elementwise(x_shape, budget, biased_in=False, biased_out=False):
            if biased_in:
                return None
            shapes = [s if k is not None else (x_shape[0],) + s[1:] for s, k in zip(shapes1, consts)]
            y_shape = np.broadcast_shapes(*shapes)
            if y_shape[:1] != x_shape[:1]:  # two constants: the generic path broadcasts them
                return None
            return K.elementwise_runner(table, *shapes, biased_out), y_shape
        return bind_elementwise
    if step.op == "lut":
        table = K.lut_plan(c["table"])
        return lambda x_shape, budget, biased_in=False, biased_out=False: (
            K.lut_runner(table, biased_in, biased_out), x_shape)
    return None


def _step_kernel(prog: Program, step: Step):
    """`run(xs, n) -> y` for one step, its constants prepared once (weights in the product
    dtype, requantization constants, reordered tables)."""
    p = step.params
    c = {role: prog.consts[key] for role, key in step.consts.items()}
    rounding = prog.rounding
    op = step.op

    def shaped(x, n):  # the 4-D view the lowering recorded for conv/pool inputs
        return x.reshape(_runtime_shape(tuple(p["x_shape4"]), n))

    if op == "conv":
        plan, w_shape = K.conv_plan(c["weight"], c["bias"], c["multiplier"], c["shift"], p, rounding), c["weight"].shape
        return lambda xs, n: K.conv_planned(shaped(xs[0], n), plan, w_shape, p)
    if op == "fc":
        plan = K.fc_plan(c["weight"], c["bias"], c["multiplier"], c["shift"], p, rounding)
        return lambda xs, n: K.fc_planned(xs[0], plan)
    if op in ("add", "sub"):
        add_sub = K.add_sub_plan(p, rounding, subtract=(op == "sub"))
        return lambda xs, n: add_sub(xs[0], xs[1])
    if op == "mul":
        mul = K.mul_plan(p, rounding)
        return lambda xs, n: mul(xs[0], xs[1])
    if op == "requantize":
        return lambda xs, n: K.requantize(xs[0], p["x_zp"], p["y_zp"], p["mult"], p["shift"], rounding, p["left_shift"])
    if op == "concat":
        wide = prog.tensors[step.outputs[0]].dtype == "int16"
        return lambda xs, n: K.concat(xs, p, rounding, wide)
    if op == "lut":
        table = K.lut_plan(c["table"])
        return lambda xs, n: K.lut_planned(xs[0], table)
    if op == "maxpool":
        return lambda xs, n: K.maxpool(shaped(xs[0], n), p)
    if op == "avgpool":
        return lambda xs, n: K.avgpool(shaped(xs[0], n), c["multiplier"], c["shift"], p, rounding)
    if op == "softmax":
        if "prob_bits" not in p:
            raise UserError(f"step {step.name!r} is a softmax lowered by an earlier edgevio (a Q16 exp table, not "
                            "TFLite's); lower the model again.")
        return lambda xs, n: K.softmax(xs[0], c["exp_table"], p, rounding)
    if op == "layernorm":
        return lambda xs, n: K.layernorm(xs[0], c["gamma"], c["beta"], p, rounding)
    if op == "reshape":
        return lambda xs, n: xs[0]
    if op == "transpose":
        return lambda xs, n: np.transpose(xs[0], p["perm"])
    if op == "pad":
        return lambda xs, n: K.pad(xs[0], p)
    if op == "slice":
        # in vectorized mode the batch axis is never sliced (see _moves_batch)
        batched = {**p, "starts": [0] + p["starts"][1:], "steps": [1] + p["steps"][1:]}
        return lambda xs, n: K.slice_(xs[0], p if n is None else {**batched, "ends": [n] + p["ends"][1:]})
    raise UserError(f"integer step {step.name!r} has op {op!r}, which the reference interpreter does not know.")


def _structure(prog: Program):
    """Everything a compiled plan depends on but the constant arrays, compared by value."""
    return (prog.rounding, list(prog.inputs), list(prog.outputs),
            [(s.op, s.inputs, s.outputs, s.params, s.consts) for s in prog.steps],
            {k: (t.shape, t.kind) for k, t in prog.tensors.items()})


class Session:
    """A program prepared for repeated runs, as onnxruntime's InferenceSession is: its steps
    compiled once into prepared kernels, its batch facts worked out, and per thread and
    batch size the buffers of small runs bound (see _Bound).

    A session runs the program as it was when the session was made: compiling freezes the
    constant arrays, and later edits of the program are not seen. run_program(prog, ...)
    keeps one session per program and makes a new one when the program has changed.
    """

    def __init__(self, prog: Program):
        for arr in prog.consts.values():
            arr.flags.writeable = False  # prepared copies would go stale if an array changed
        self.structure = copy.deepcopy(_structure(prog))
        # The constants by identity, held here so no new array can reuse a freed one's id;
        # compiling freezes them, so they cannot change in place.
        self.consts = dict(prog.consts)
        self.const_ids = _const_ids(prog)
        self.inputs, self.outputs = list(prog.inputs), list(prog.outputs)
        self.shapes_by_name = {k: tuple(t.shape) for k, t in prog.tensors.items()}
        self.dtypes = {k: np.int16 if t.dtype == "int16" else np.int8 for k, t in prog.tensors.items()}
        self.sample_shapes = [(k, sample_shape(self.shapes_by_name[k])) for k in self.inputs]
        self.activations = [k for k, t in prog.tensors.items() if t.kind != "const"]
        # The kernels read their steps' parameters when they run: they get copies, so that
        # no later edit of the program reaches the session.
        steps = copy.deepcopy(prog.steps)
        # per step: kernel, input names, output name, per-sample output shape (batch axis dropped)
        self.steps = [(_step_kernel(prog, s), tuple(s.inputs), s.outputs[0], tuple(prog.tensors[s.outputs[0]].shape[1:]))
                      for s in steps]
        self.binders = [_step_binder(prog, s) for s in steps]
        self.shapes = [tuple(prog.tensors[s.outputs[0]].shape) for s in prog.steps]
        self.const_env = _const_env(prog)
        self.vectorizable = not any(_moves_batch(prog, s) for s in prog.steps)
        self.per_sample = sum(math.prod(t.shape) for t in prog.tensors.values() if t.kind != "const")
        # Per step, the activations it reads for the last time: dropped after it unless every
        # tensor is kept, so a run holds only the live ones (the arena planner's liveness).
        last_use = {name: i for i, s in enumerate(prog.steps) for name in s.inputs}
        keep = set(prog.outputs) | {k for k, t in prog.tensors.items() if t.kind == "const"}
        self.dead_after = [[] for _ in prog.steps]
        for name, i in last_use.items():
            if name not in keep:
                self.dead_after[i].append(name)
        self._local = threading.local()  # this thread's _Bound runs, by (batch, BLAS budget)

    def run(self, inputs: dict[str, np.ndarray], keep_all: bool = False,
            threads: int | None = None) -> dict[str, np.ndarray]:
        """Execute the program on int8 inputs (samples first). Returns the outputs, or every
        tensor.

        Large batches are split over `threads` worker threads (default: the CPU count), and
        very large ones run block by block (memory stays bounded unless keep_all)."""
        n = None if keep_all else self._small_batch(inputs)
        if n is not None:  # the common case, with the fewest Python steps: one bound run
            with blas.one_thread(allow=_CPUS):
                return _run_batch(self, inputs, self.outputs, False, 0, n)
        n = _check_inputs(self.inputs, self.shapes_by_name, inputs)
        names = self.activations if keep_all else self.outputs
        if n == 0:
            return {k: np.zeros((0,) + sample_shape(self.shapes_by_name[k]), self.dtypes[k]) for k in names}
        block = max(1, _BLOCK_ELEMENTS // max(self.per_sample, 1))
        if not keep_all and n > block:
            parts = [self.run({k: inputs[k][i:i + block] for k in self.inputs}, threads=threads)
                     for i in range(0, n, block)]
            return {k: np.concatenate([p[k] for p in parts]) for k in names}
        if self.vectorizable:
            chunks = _split(n, threads, self.per_sample)
            # One BLAS thread per chunk (see blas); a single chunk may give a product them all
            with blas.one_thread(allow=_CPUS if len(chunks) == 1 else 1):
                if len(chunks) == 1:
                    return _run_batch(self, inputs, names, keep_all, 0, n)
                # numpy releases the GIL inside its kernels: sample chunks run in parallel
                # threads, the first one on this thread
                futures = [_pool().submit(_run_batch, self, inputs, names, keep_all, *c) for c in chunks[1:]]
                parts = [_run_batch(self, inputs, names, keep_all, *chunks[0])] + [f.result() for f in futures]
            return {k: np.concatenate([p[k] for p in parts]) for k in names}
        per_sample: list[dict[str, np.ndarray]] = []
        for i in range(n):
            env = dict(self.const_env)
            env.update({k: np.asarray(inputs[k][i]).reshape(self.shapes_by_name[k]) for k in self.inputs})
            _execute(env, None, self)
            per_sample.append(env)
        result = {}
        for k in names:
            stacked = np.stack([env[k] for env in per_sample])
            shape = self.shapes_by_name[k]
            result[k] = stacked.reshape((n,) + tuple(shape[1:])) if shape[:1] == (1,) else stacked
        return result

    def _small_batch(self, inputs) -> int | None:
        """The number of samples when the inputs are valid and small enough for one bound run
        (one chunk, one block), else None: the general path then checks them and says why."""
        if not isinstance(inputs, dict):
            return None
        n = None
        for name, want in self.sample_shapes:
            arr = inputs.get(name)
            if arr.__class__ is not np.ndarray or arr.dtype != np.int8 or arr.shape[1:] != want \
                    or (n is not None and arr.shape[0] != n):
                return None
            n = arr.shape[0]
        if not n or not self.vectorizable:
            return None
        total = n * self.per_sample
        if total > _BOUND_ELEMENTS or total >= 2 * _MIN_CHUNK_ELEMENTS or total > _BLOCK_ELEMENTS:
            return None
        return n

    def bound(self, n: int, budget: int) -> "_Bound":
        """This thread's _Bound run of n samples (a few batch sizes kept)."""
        runs = self._local.__dict__.setdefault("runs", {})
        run = runs.get((n, budget))
        if run is None:
            if len(runs) >= 4:
                runs.clear()
            run = runs[(n, budget)] = _Bound(self, n, budget)
        return run


# A sample chunk of at most this many activation elements runs as a _Bound (buffers bound
# once per batch size): the per-call costs it saves matter beside small runs' arithmetic only.
_BOUND_ELEMENTS = 1 << 22


class _Bound:
    """One thread's run of a session on n samples with its buffers made once.

    Values live in a list by position rather than a dict by name. fc steps (small, fused
    requantization), conv steps at stride 1 (im2col or depthwise, fused requantization),
    add / sub / mul tables and lut steps write into int8 buffers of their own, kept from
    run to run: a program output gets a fresh array each run instead, and an output that
    is a view of anything is copied, so no result a caller holds is ever overwritten. A buffer whose
    every reader is such a step holds its values in the biased form (x + 128 as uint8 bits,
    see kernels.fc_runner), which saves a pass each side. Every other step runs its kernel
    as _execute does. The values are _execute's.
    """

    def __init__(self, sess: Session, n: int, budget: int):
        slots = {name: i for i, name in enumerate(list(sess.const_env) + sess.activations)}
        self.vals = [None] * len(slots)
        for name, arr in sess.const_env.items():
            self.vals[slots[name]] = arr
        self.inputs = [(name, slots[name]) for name in sess.inputs]
        self.outputs = [(name, slots[name]) for name in sess.outputs]
        outputs = set(sess.outputs)
        shapes = {name: (n,) + s[1:] for name, s in sess.shapes_by_name.items()}
        x_shapes = [shapes[names[0]] for _, names, _, _ in sess.steps]
        # the steps that bind, and the tensors to hold biased: produced by a bound step, not
        # an output, read only by bound steps that can read the biased form
        plain = [None if bind is None else bind(x, budget) for bind, x in zip(sess.binders, x_shapes)]
        binds = [b is not None for b in plain]
        readers: dict[str, list[int]] = {}
        for i, (_, names, _, _) in enumerate(sess.steps):
            for name in names:
                readers.setdefault(name, []).append(i)
        biased = {output for i, (_, _, output, _) in enumerate(sess.steps)
                  if binds[i] and output not in outputs and readers.get(output)
                  and all(binds[j] and len(sess.steps[j][1]) == 1
                          and sess.binders[j](x_shapes[j], budget, True) is not None for j in readers[output])}
        self.calls = []
        self.biased = biased
        for (run, names, output, rest), bind, x_shape, bound in zip(sess.steps, sess.binders, x_shapes, plain):
            args, o, shape = [slots[k] for k in names], slots[output], (n,) + rest
            if bound is None:
                self.calls.append(self._generic(run, args, o, n, shape))
                continue
            flags = (names[0] in biased, output in biased)
            runner, y_shape = bind(x_shape, budget, *flags) if any(flags) else bound
            if len(args) == 2:  # add / sub / mul
                self.calls.append(self._buffered2(runner, y_shape, args, o, shape, output in outputs))
            else:
                self.calls.append(self._buffered(runner, y_shape, args[0], o, shape, output in outputs))

    @staticmethod
    def _generic(run, args, o, n, shape):
        def call(vals):
            y = run([vals[a] for a in args], n).reshape(shape)
            vals[o] = y if y.dtype in _ACT_DTYPES and y.flags.c_contiguous else _contiguous(y)
        return call

    @staticmethod
    def _buffered(runner, y_shape, a, o, shape, fresh):
        if fresh:
            def call(vals):
                out = np.empty(shape, np.int8)
                runner(vals[a], out.reshape(y_shape))
                vals[o] = out
            return call
        buf = np.empty(shape, np.int8)
        view = buf.reshape(y_shape)

        def call(vals):
            runner(vals[a], view)
            vals[o] = buf
        return call

    @staticmethod
    def _buffered2(runner, y_shape, args, o, shape, fresh):
        """_buffered for a step of two operands."""
        a, b = args
        if fresh:
            def call(vals):
                out = np.empty(shape, np.int8)
                runner(vals[a], vals[b], out.reshape(y_shape))
                vals[o] = out
            return call
        buf = np.empty(shape, np.int8)
        view = buf.reshape(y_shape)

        def call(vals):
            runner(vals[a], vals[b], view)
            vals[o] = buf
        return call

    def __call__(self, inputs, start: int, stop: int) -> dict[str, np.ndarray]:
        vals = list(self.vals)  # a fresh list: nothing but the buffers outlives the run
        for name, i in self.inputs:
            vals[i] = inputs[name][start:stop]
        for call in self.calls:
            call(vals)
        out = {}
        for name, i in self.outputs:
            out[name] = _owned(vals[i])
        return out


def _const_ids(prog: Program) -> tuple:
    """The constants' names and identities: a plan holds its arrays, so no other array can
    take one of their ids while it lives."""
    return tuple(prog.consts), tuple(map(id, prog.consts.values()))


def _compiled(prog: Program) -> Session:
    """The program's cached Session, remade if the program changed since."""
    sess = prog.__dict__.get("_refint_compiled")
    if sess is not None:
        try:
            if sess.const_ids == _const_ids(prog) and sess.structure == _structure(prog):
                return sess
        except ValueError:  # a parameter holding an array: compare fails, so rebuild
            pass
    sess = prog.__dict__["_refint_compiled"] = Session(prog)
    return sess


def _execute(env: dict[str, np.ndarray], n: int | None, sess: Session, free: bool = False) -> None:
    """Run every step; n is the batch size in vectorized mode, None in per-sample mode.
    free: drop each activation after its last reader (env keeps the outputs only)."""
    for (run, inputs, output, rest), shape, dead in zip(sess.steps, sess.shapes, sess.dead_after):
        y = run([env[name] for name in inputs], n)
        y = y.reshape(shape if n is None else (n,) + rest)
        env[output] = y if y.dtype in _ACT_DTYPES and y.flags.c_contiguous else _contiguous(y)
        if free:
            for name in dead:
                del env[name]


_ACT_DTYPES = (np.dtype(np.int8), np.dtype(np.int16))


def _contiguous(y: np.ndarray) -> np.ndarray:
    """A step's result as a contiguous activation: int16 stays int16 (program.py), else int8."""
    return np.ascontiguousarray(y, dtype=np.int16 if y.dtype == np.int16 else np.int8)


def _const_env(prog: Program) -> dict[str, np.ndarray]:
    """Const operands; numpy broadcasting lines them up with batched operands."""
    return {name: prog.consts[name] for name, t in prog.tensors.items() if t.kind == "const"}


def _check_inputs(names, shapes: dict, inputs: dict[str, np.ndarray]) -> int:
    counts = set()
    for name in names:
        if name not in inputs:
            raise UserError(f"input {name!r} of the integer program is missing (got {sorted(inputs)}).")
        arr = inputs[name]
        want = shapes[name]
        if arr.dtype != np.int8:
            raise UserError(f"input {name!r} has dtype {arr.dtype}, expected int8.")
        if tuple(arr.shape[1:]) != sample_shape(want):
            raise UserError(f"input {name!r} has per-sample shape {tuple(arr.shape[1:])}, expected {sample_shape(want)}.")
        counts.add(arr.shape[0])
    if len(counts) != 1:
        raise UserError(f"inputs disagree on the number of samples: {sorted(counts)}.")
    return counts.pop()


def check_inputs(prog: Program, inputs: dict[str, np.ndarray]) -> int:
    """Validate names, dtypes and shapes; return the number of samples."""
    return _check_inputs(prog.inputs, {k: t.shape for k, t in prog.tensors.items()}, inputs)


# Below this many activation elements per chunk a worker thread costs more than it saves
# (start-up, and the GIL held between numpy calls): a small model or batch runs in one chunk.
_MIN_CHUNK_ELEMENTS = 1 << 18
_CPUS = os.cpu_count() or 1
# Activation elements of one block of samples (int8; the kernels' float temporaries are a
# few times larger): beyond it run_program goes block by block.
_BLOCK_ELEMENTS = 1 << 25


def _split(n: int, threads: int | None, per_sample: int = _MIN_CHUNK_ELEMENTS) -> list[tuple[int, int]]:
    """Sample chunks for worker threads; small batches are not worth a thread's start-up.

    per_sample is the number of activation elements one sample produces."""
    threads = min(threads or _CPUS, 8, n * per_sample // _MIN_CHUNK_ELEMENTS)
    if n < 2 or threads < 2:
        return [(0, n)]
    bounds = np.linspace(0, n, threads + 1).astype(int)
    return [(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:]) if b > a]


_POOL: ThreadPoolExecutor | None = None
_POOL_LOCK = threading.Lock()


def _pool() -> ThreadPoolExecutor:
    """The worker threads, kept for the process: a thread's start-up, and above all its first
    touch of fresh kernel scratch buffers (page faults, see kernels._scratch), cost as much as
    a small model's whole run."""
    global _POOL
    with _POOL_LOCK:
        if _POOL is None:
            _POOL = ThreadPoolExecutor(max_workers=7, thread_name_prefix="refint")
        return _POOL


def _run_batch(sess: Session, inputs, names, keep_all: bool, start: int, stop: int) -> dict[str, np.ndarray]:
    """Samples start:stop, as one _Bound run when small (and not keeping every tensor)."""
    if not keep_all and (stop - start) * sess.per_sample <= _BOUND_ELEMENTS:
        return sess.bound(stop - start, blas.allowed())(inputs, start, stop)
    env = dict(sess.const_env)
    for k in sess.inputs:
        env[k] = np.asarray(inputs[k][start:stop])
    _execute(env, stop - start, sess, not keep_all)
    return {k: _owned(env[k]) for k in names}


def _owned(y: np.ndarray) -> np.ndarray:
    """y, or a copy of it when it is a view (of the caller's input, say): no result a caller
    holds changes when the caller reuses its arrays, or when a later run reuses buffers."""
    return y if y.flags.owndata else y.copy()


def run_program(prog: Program, inputs: dict[str, np.ndarray], keep_all: bool = False,
                threads: int | None = None) -> dict[str, np.ndarray]:
    """Execute `prog` on int8 inputs (samples first). Returns the outputs, or every tensor.
    See Session.run; the program's Session is kept and remade when the program changes."""
    return _compiled(prog).run(inputs, keep_all, threads)


def quantize_inputs(prog: Program, float_inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Float model inputs -> int8 program inputs, as QuantizeLinear does (round half to even)."""
    out = {}
    for fname, qname in prog.float_inputs.items():
        if fname not in float_inputs:
            raise UserError(f"model input {fname!r} is missing from the inputs (got {sorted(float_inputs)}).")
        t = prog.tensors[qname]
        x = np.asarray(float_inputs[fname], dtype=np.float32)
        if tuple(x.shape[1:]) != sample_shape(t.shape):
            raise UserError(f"model input {fname!r} has per-sample shape {tuple(x.shape[1:])}, expected {sample_shape(t.shape)}.")
        with np.errstate(over="ignore"):  # a huge finite input overflows to inf: it saturates below
            q = np.rint(x / np.float32(t.scale)) + t.zero_point
        out[qname] = np.clip(q, -128, 127).astype(np.int8)
    return out


def dequantize_outputs(prog: Program, int8_outputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """int8 (or int16) program outputs -> float model outputs (scale * (q - zp)), keyed by float name."""
    out = {}
    for fname, qname in prog.float_outputs.items():
        t = prog.tensors[qname]
        out[fname] = ((int8_outputs[qname].astype(np.float32) - t.zero_point) * np.float32(t.scale)).astype(np.float32)
    return out
