"""Hostile input, by class: every command against damaged, malicious or careless input.

Each case runs the CLI in a fresh copy of a small world (a float and a QDQ model, their
calibration set, an integer program, a host build with its binary) and asserts the
contract for bad input: exit 2 (1 for a failed verification, 0 where the input is in
fact valid), the failure as one `error:` (or `FAILED:`) line, no traceback, every input
unchanged and no file outside the command's outputs touched (on a failure, nothing at
all). Explicit cases follow the classes of issue 14; the bit-flip and injection classes
are property-based (hypothesis). `python tests/test_hostile_input.py` prints the number
of cases per class (docs/hostile-input.md).
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import re
import shutil
import stat
import subprocess
import sys
import types
import zipfile
from pathlib import Path

import numpy as np
import pytest

try:
    from hypothesis import HealthCheck, given, settings
    from hypothesis import strategies as st
except ImportError:  # the explicit classes still run
    given = None

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
SENTINEL = "PWNED"            # a file the injected commands would create
# examples per property class: the slow run draws EXAMPLES, the quick (non-slow) run QUICK
EXAMPLES = {"profile-injection": 100, "onnx-bitflip": 100, "npz-bitflip": 60, "json-bitflip": 60, "toml-bitflip": 60}
QUICK = {"profile-injection": 6, "onnx-bitflip": 5, "npz-bitflip": 4, "json-bitflip": 4, "toml-bitflip": 4}
needs_make = pytest.mark.skipif(shutil.which("gcc") is None or shutil.which("make") is None,
                                reason="gcc and make are needed to build the host firmware (apt-get install gcc make)")


# ---- the world every case starts from ---------------------------------------------------------

@pytest.fixture(scope="module")
def world(tmp_path_factory):
    from edgevio import fileio, testmodels
    from edgevio.codegen import testmodels as programs
    from edgevio.commands.compile import compile_model
    from edgevio.quant.quantize import quantize

    w = tmp_path_factory.mktemp("world")
    testmodels.export("mlp", w / "m.onnx")
    fileio.write_npz(w / "c.npz", testmodels.calibration("mlp", 16))
    quantize(w / "m.onnx", w / "c.npz", w / "m.q.onnx", sqnr=False)
    (w / "prog").mkdir()
    programs.mlp().save(w / "prog")
    compile_model(w / "prog", "host", w / "b", n_vectors=4)
    if shutil.which("make") and shutil.which("gcc"):
        subprocess.run(["make", "-s", "-C", str(w / "b"), "host"], check=True, timeout=300, capture_output=True)
    (w / "data").mkdir()
    fileio.write_npz(w / "data" / "train.npz", {"window": np.zeros((4, 50, 17), np.float32),
                                                "pose": np.zeros((4, 7), np.float32)})
    (w / "ck.pt").write_bytes(b"not really a checkpoint")
    (w / "notes").mkdir()
    (w / "notes" / "keep.txt").write_text("a user's file\n")
    return w


def _snapshot(root: Path) -> dict[str, tuple]:
    """Every entry under root: its type, and a regular file's hash (FIFOs are never opened)."""
    out = {}
    for p in sorted(root.rglob("*")):
        st_ = p.lstat()
        rel = str(p.relative_to(root))
        if stat.S_ISREG(st_.st_mode):
            out[rel] = ("file", hashlib.sha256(p.read_bytes()).hexdigest())
        else:
            out[rel] = (stat.S_IFMT(st_.st_mode), os.readlink(p) if p.is_symlink() else None)
    return out


def _run(w: Path, args, expect=(2,), outputs=()):
    """Run edgevio in w; assert the bad-input contract; return (exit code, output)."""
    from click.testing import CliRunner

    from edgevio.cli import cli

    before = _snapshot(w)
    cwd = os.getcwd()
    os.chdir(w)
    try:
        res = CliRunner().invoke(cli, [str(a) for a in args])
    finally:
        os.chdir(cwd)
    out, err = res.stdout, res.stderr
    assert res.exception is None or isinstance(res.exception, SystemExit), (args, repr(res.exception), res.output)
    assert "Traceback" not in res.output, res.output
    assert res.exit_code in expect, (args, res.exit_code, res.output)
    after = _snapshot(w)
    if res.exit_code == 2:
        lines = [ln for ln in err.splitlines() if ln.strip()]
        assert len(lines) == 1 and lines[0].startswith("error: "), (args, res.output)
        assert not out.strip(), (args, "stdout before the error", out)
    if res.exit_code == 1:
        assert [ln for ln in err.splitlines() if ln.strip()][-1:][0].startswith(("FAILED: ", "error: ")), res.output
    if res.exit_code != 0:  # a refused or failed run touches nothing
        assert after == before, (args, _diff(before, after))
    else:  # only the outputs may change
        keep = [str(o) for o in outputs]
        inside = lambda rel: any(rel == o or rel.startswith(o.rstrip("/") + "/") for o in keep)  # noqa: E731
        changed = {k for k in set(before) | set(after) if before.get(k) != after.get(k) and not inside(k)}
        assert not changed, (args, sorted(changed))
    assert not (w / SENTINEL).exists(), (args, "an injected command ran")
    return res.exit_code, res.output


def _diff(a, b):
    return sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))


@pytest.fixture
def w(world, tmp_path):
    dst = tmp_path / "w"
    shutil.copytree(world, dst, symlinks=True, copy_function=shutil.copy2)
    return dst


# ---- explicit cases: (class, id) -> setup(w) returning (args, expected exit codes, outputs) --------

def _model_variant(w: Path, name: str) -> str:
    import onnx
    from onnx import numpy_helper

    m = onnx.load(str(w / "m.q.onnx"))
    q = next(n for n in m.graph.node if n.op_type == "QuantizeLinear")

    def set_scale(v):
        for i, t in enumerate(m.graph.initializer):
            if t.name == q.input[1]:
                a = numpy_helper.to_array(t).astype(np.float32).copy()
                a[...] = v
                m.graph.initializer[i].CopyFrom(numpy_helper.from_array(a, t.name))

    scales = {"nan_scale": np.nan, "zero_scale": 0.0, "neg_scale": -1.0, "inf_scale": np.inf}
    if name in scales:
        set_scale(scales[name])
    elif name == "opset99":
        m.opset_import[0].version = 99
    elif name == "ir99":
        m.ir_version = 99
    elif name == "dangling":
        m.graph.node[-1].input[0] = "nowhere"
    elif name == "duplicate_output":
        m.graph.node[3].output[0] = m.graph.node[2].output[0]
    elif name == "cycle":
        m.graph.node[0].input[0] = m.graph.node[3].output[0]
    elif name == "unregistered_op":
        m.graph.node[1].op_type = "FancyOp"
    elif name == "huge_declared":
        t = next(t for t in m.graph.initializer if len(t.dims) >= 2)
        t.ClearField("dims")
        t.dims.extend([1000000, 1000000])
    elif name == "constant_node_nan_scale":
        init = next(t for t in m.graph.initializer if t.name == q.input[1])
        arr = numpy_helper.to_array(init).astype(np.float32).copy()
        arr[...] = np.nan
        m.graph.initializer.remove(init)
        m.graph.node.insert(0, onnx.helper.make_node("Constant", [], [q.input[1]],
                                                     value=numpy_helper.from_array(arr, q.input[1] + "_value")))
    elif name == "huge_declared_input":
        m.graph.input[0].type.tensor_type.shape.dim[0].dim_value = 10**9
    elif name == "no_outputs":
        m.graph.ClearField("output")
    elif name == "string_input":
        m.graph.input[0].type.tensor_type.elem_type = onnx.TensorProto.STRING
    elif name == "nul_node_name":
        m.graph.node[1].name = "conv\x00evil"
    elif name == "long_node_name":
        m.graph.node[1].name = "n" * 200_000
    elif name == "nonutf8_node_name":  # protobuf gives the name back as bytes
        m.graph.node[1].name = "NAMEMARK"
        (w / "bad.onnx").write_bytes(m.SerializeToString().replace(b"NAMEMARK", b"\xff\xfe\xfd\xfc\xfb\xfa\xf9\xf8"))
        return "bad.onnx"
    elif name == "tiny_scale":  # valid in ONNX; its bias needs more than int32 once lowered
        set_scale(1e-45)
    elif name == "truncated":
        data = (w / "m.q.onnx").read_bytes()
        (w / "bad.onnx").write_bytes(data[: len(data) // 2])
        return "bad.onnx"
    elif name == "empty":
        (w / "bad.onnx").write_bytes(b"")
        return "bad.onnx"
    onnx.save(m, str(w / "bad.onnx"))
    return "bad.onnx"


MODEL_VARIANTS = ["nan_scale", "zero_scale", "neg_scale", "inf_scale", "opset99", "ir99", "dangling",
                  "duplicate_output", "cycle", "unregistered_op", "huge_declared", "huge_declared_input",
                  "constant_node_nan_scale", "truncated", "empty",
                  "no_outputs", "string_input", "nul_node_name", "long_node_name", "nonutf8_node_name", "tiny_scale"]


def _malformed(variant, command):
    def setup(w):
        bad = _model_variant(w, variant)
        return {"check": ["check", bad], "compile": ["compile", bad, "-o", "out"],
                "infer": ["infer", bad, "--inputs", "c.npz", "-o", "y.npz"]}[command], (2,), ()
    return setup


def _profile(text: str):
    def setup(w):
        (w / "p.toml").write_text(text)
        return ["check", "prog", "--target", "p.toml"], (2,), ()
    return setup


SPACE = (Path(__file__).resolve().parent.parent / "edgevio" / "search" / "spaces" / "seed000_mcu.toml").read_text()


def _space(text: str):
    def setup(w):
        (w / "sp.toml").write_text(text)
        return ["search", "sp.toml", "-o", "res", "--trials", "1", "--quiet"], (2,), ()
    return setup


def _profile_compile(text: str):
    def setup(w):
        (w / "p.toml").write_text(text)
        return ["compile", "prog", "--target", "p.toml", "-o", "out"], (2,), ()
    return setup


HOST = (Path(__file__).resolve().parent.parent / "target_profiles" / "host.toml").read_text()
N6 = (Path(__file__).resolve().parent.parent / "target_profiles" / "stm32n6-npu.toml").read_text()


def _with(base: str, old: str, new: str) -> str:
    assert old in base, old
    return base.replace(old, new, 1)


def _npz_rows(w):  # a member whose header declares more rows than it holds
    import io
    b = io.BytesIO()
    np.lib.format.write_array(b, np.zeros((3, 32), np.float32))
    with zipfile.ZipFile(w / "bad.npz", "w") as z:
        z.writestr("x_f.npy", b.getvalue().replace(b"(3, 32)", b"(9, 32)"))


def _npz_bomb(w):
    """A deflated member whose zip directory declares 3 GB (what a real bomb declares; the
    data itself is a few bytes, so the case is fast): refused from the directory."""
    import io
    import struct
    hdr = io.BytesIO()
    np.lib.format.write_array_header_1_0(hdr, {"descr": "<f4", "fortran_order": False, "shape": (750_000_000, 1)})
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as z:
        z.writestr("x_f.npy", hdr.getvalue() + bytes(64))
    data = bytearray(buf.getvalue())
    declared = struct.pack("<I", 3_000_000_000)
    data[22:26] = declared                     # local header: uncompressed size
    cd = data.index(b"PK\x01\x02")
    data[cd + 24:cd + 28] = declared           # central directory: uncompressed size
    (w / "bad.npz").write_bytes(bytes(data))


def _json_edit(rel: str, text: str):
    def setup_file(w):
        (w / rel).write_text(text)
    return setup_file


def _then(prep, args, expect=(2,), outputs=()):
    def setup(w):
        prep(w)
        return args, expect, outputs
    return setup


def _plain(args, expect=(2,), outputs=()):
    return lambda w: (args, expect, outputs)


def _link(src, dst, hard=False):
    def prep(w):
        (os.link if hard else os.symlink)(w / src if hard else src, w / dst)
    return prep


def _fifo(name):
    return lambda w: os.mkfifo(w / name)


def _fifo_among_reports(w):  # a FIFO named like a report is never opened (it would block)
    (w / "rep").mkdir()
    shutil.copy2(w / "b" / "build.json", w / "rep" / "build.json")
    os.mkfifo(w / "rep" / "x.json")


def _cut(rel, keep_fraction):
    def prep(w):
        data = (w / rel).read_bytes()
        (w / rel).write_bytes(data[: int(len(data) * keep_fraction)])
        os.utime(w / rel, None)  # newer than its sources: make leaves it alone
    return prep


def _append(rel, text):
    def prep(w):
        with open(w / rel, "a") as fh:
            fh.write(text)
    return prep


def _copy_into(src, dst):
    def prep(w):
        shutil.copy2(w / src, w / dst)
    return prep


def _empty_train(w):
    from edgevio import fileio
    fileio.write_npz(w / "data" / "train.npz", {"window": np.zeros((0, 50, 17), np.float32),
                                                "pose": np.zeros((0, 7), np.float32)})


EXPLICIT = {
    "output-rule": {
        "export-ckpt-onto-itself": _plain(["export", "ck.pt", "-o", "ck.pt"]),
        "export-json-names-input": _plain(["export", "ck.pt", "-o", "m2.onnx", "--json", "ck.pt"]),
        "train-json-names-data": _plain(["train", "seed000_csa", "--data", "data", "-o", "t.pt", "--json",
                                         "data/train.npz"]),
        "train-output-is-data": _plain(["train", "seed000_csa", "--data", "data", "-o", "data/train.npz"]),
        "evaluate-json-names-input": _plain(["evaluate", "--ref", "c.npz", "--est", "c.npz", "--json", "c.npz"]),
        "flash-json-names-build-file": _plain(["flash", "b", "--port", "/dev/null", "--json", "b/model.c"]),
        "compile-model-inside-out": _then(_copy_into("m.q.onnx", "b/m.q.onnx"), ["compile", "b/m.q.onnx", "-o", "b"]),
        "compile-inputs-inside-out": _then(_copy_into("c.npz", "b/x.npz"),
                                           ["compile", "m.q.onnx", "--inputs", "b/x.npz", "-o", "b"]),
        "compile-program-is-out": _plain(["compile", "prog", "-o", "prog"]),
        "compile-symlink-into-out": _then(_link("../m.q.onnx", "b/link.onnx"), ["compile", "b/link.onnx", "-o", "b"]),
        "compile-hardlink-into-out": _then(_link("m.q.onnx", "b/hard.onnx", hard=True),
                                           ["compile", "m.q.onnx", "-o", "b"]),
        "compile-over-user-directory": _plain(["compile", "prog", "-o", "notes"]),
        "compile-json-names-build-file": _plain(["compile", "prog", "-o", "b", "--json", "b/build.json"]),
        "compile-into-current-directory": _plain(["compile", "prog", "-o", "."]),
        "verify-json-names-source": _plain(["verify", "b", "--json", "b/model.c"]),
        "verify-json-names-binary": _plain(["verify", "b", "--json", "b/fw_host"]),
        "quantize-onto-input": _plain(["quantize", "m.onnx", "--calib", "c.npz", "-o", "m.onnx"]),
        "quantize-onto-symlinked-input": _then(_link("m.onnx", "alias.onnx"),
                                               ["quantize", "m.onnx", "--calib", "c.npz", "-o", "alias.onnx"]),
        "quantize-output-is-fifo": _then(_fifo("ff"), ["quantize", "m.onnx", "--calib", "c.npz", "-o", "ff"]),
        "infer-output-is-device": _plain(["infer", "m.q.onnx", "--inputs", "c.npz", "-o", "/dev/null"]),
        "infer-output-is-directory": _plain(["infer", "m.q.onnx", "--inputs", "c.npz", "-o", "notes"]),
        "rewrite-json-is-output": _plain(["rewrite", "m.onnx", "-o", "r.onnx", "--json", "r.onnx"]),
        "zoo-json-is-fifo": _then(_fifo("ff"), ["zoo", "--json", "ff"]),
        "flash-image-not-buildable": _plain(["flash", "b", "--port", "/dev/null", "--image", "fw_clean.elf"]),
        "report-onto-its-input": _plain(["report", "b/build.json", "-o", "b/build.json"]),
        "report-dir-with-fifo": _then(_fifo_among_reports, ["report", "rep", "-o", "r.html"], (0,), ("r.html",)),
        "report-fifo-by-name": _then(_fifo("x.json"), ["report", "x.json", "-o", "r.html"]),
        "compile-profile-inside-out": _then(_json_edit("b/p.toml", HOST),
                                            ["compile", "m.q.onnx", "-o", "b", "--target", "b/p.toml"]),
    },
    "malformed-model": {f"{v}-{c}": _malformed(v, c) for v in MODEL_VARIANTS for c in ("check", "compile", "infer")},
    "profile-injection": {
        "name-make-shell": _profile(_with(HOST, 'name = "host"', f'name = "x\\n$(shell touch {SENTINEL})\\n#"')),
        "name-c-comment": _profile(_with(HOST, 'name = "host"', 'name = "x */ int pwned = 1; /*"')),
        "cflags-make-shell": _profile(_with(N6, '-O2"', f'-O2 $(shell touch {SENTINEL})"')),
        "cflags-specs": _profile(_with(N6, '-O2"', '-O2 -specs=evil.specs"')),
        "cflags-plugin": _profile(_with(N6, '-O2"', '-O2 -fplugin=./evil.so"')),
        "cflags-linker-flag": _profile(_with(N6, '-O2"', '-O2 -Wl,--wrap=main"')),
        "cflags-response-file": _profile(_with(N6, '-O2"', '-O2 @evil.rsp"')),
        "cflags-define-main": _profile(_with(N6, '-O2"', '-O2 -Dmain=pwned_main"')),
        "cflags-define-libc-function": _profile(_with(N6, '-O2"', '-O2 -Dstrcmp=rename"')),
        "cflags-define-harness-macro": _profile(_with(N6, '-O2"', '-O2 -DEV_ROUND_SINGLE"')),
        "cflags-undefine-reserved": _profile(_with(N6, '-O2"', '-O2 -U__ARM_FEATURE_MVE"')),
        "cflags-define-libc-macro": _profile(_with(N6, '-O2"', '-O2 -DNULL=1"')),
        "cflags-define-errno-name": _profile(_with(N6, '-O2"', '-O2 -DEINVAL=0"')),
        "cflags-define-allowed": _then(lambda w: (w / "p.toml").write_text(_with(N6, '-O2"', '-O2 -DMY_TUNING=3"')),
                                       ["check", "prog", "--target", "p.toml"], (0,)),
        "cflags-newline": _profile(_with(N6, '-O2"', '-O2\\nall:\\n\\ttouch PWNED"')),
        "region-name-newline": _profile(_with(N6, "[memory.npuram]", '[memory."npu\\nram"]')),
        "description-control-chars": _profile(_with(HOST, "[target]", '[target]\ndescription = "a\\u0000b"')),
        "compile-refuses-bad-ops": _profile_compile(N6 + '\n[[ops]]\nop = "conv"\nunit = "gpu"\n'),
        "compile-refuses-bad-cost": _profile_compile(_with(N6, "cpu_hz = 800e6", 'cpu_hz = "fast"')
                                                     if "cpu_hz = 800e6" in N6 else N6 + '\n[cost]\ncpu_hz = "fast"\n'),
    },
    "resource-bounds": {
        "npz-rows-beyond-data-infer": _then(_npz_rows, ["infer", "m.q.onnx", "--inputs", "bad.npz", "-o", "y.npz"]),
        "npz-rows-beyond-data-quantize": _then(_npz_rows, ["quantize", "m.onnx", "--calib", "bad.npz", "-o", "q.onnx"]),
        "npz-declared-3GB": _then(_npz_bomb, ["infer", "m.q.onnx", "--inputs", "bad.npz", "-o", "y.npz"]),
        "json-nested-200000": _then(_json_edit("prog/program.json", "[" * 200000 + "]" * 200000), ["check", "prog"]),
        "json-5000-digit-int": _then(_json_edit("prog/program.json", '{"steps": ' + "9" * 5000 + "}"), ["check", "prog"]),
        "memory-json-wrong-types": _then(_json_edit("b/memory.json", '{"weights_bytes": "many"}'), ["verify", "b"]),
        "build-json-deep": _then(_json_edit("b/build.json", "[" * 100000 + "]" * 100000), ["verify", "b"]),
        "expression-200000-terms": _profile(N6 + '\n[[ops]]\nop = "zz"\nconstraints = [{ require = "'
                                            + "1+" * 100000 + '1", message = "m" }]\n'),
        "expression-list-3e9": _profile(N6 + '\n[[ops]]\nop = "zz"\nconstraints = [{ require = '
                                        '"len([0] * 3000000000) > 0", message = "m" }]\n'),
        "expression-string-1e9": _profile(N6 + '\n[[ops]]\nop = "zz"\nconstraints = [{ require = '
                                          '"\\"a\\" * 1000000000 == 1", message = "m" }]\n'),
        "message-width-2e9": _profile(N6 + '\n[[ops]]\nop = "zz"\nconstraints = [{ require = "rank < 0", '
                                      'message = "{op:>2000000000}" }]\n'),
        "message-attribute-lookup": _profile(N6 + '\n[[ops]]\nop = "zz"\nconstraints = [{ require = "rank < 0", '
                                             'message = "{op.__class__}" }]\n'),
        "message-unknown-fact-passing": _profile(N6 + '\n[[ops]]\nop = "zz"\nconstraints = [{ require = "rank >= 0", '
                                                 'message = "{nosuch}" }]\n'),
        "message-fact-of-another-op": _profile(N6 + '\n[[ops]]\nop = "zz"\nconstraints = [{ require = "rank >= 0", '
                                               'message = "{kernel_h}" }]\n'),
        "message-bad-spec-passing": _profile(N6 + '\n[[ops]]\nop = "zz"\nconstraints = [{ require = "rank >= 0", '
                                             'message = "{op:d}" }]\n'),
        "message-repr-spec-passing": _profile(N6 + '\n[[ops]]\nop = "zz"\nconstraints = [{ require = "rank >= 0", '
                                              'message = "{rank!r:d}" }]\n'),
        "profile-10MB": _profile("# " + "x" * (10 << 20) + "\n" + HOST),
        "model-arg-terabytes": _plain(["train", "seed000_csa", "--model-arg", "mlp_dims=[1000000,1000000,1000000]",
                                       "-o", "t.pt", "--quiet"]),
        "model-arg-5000-digits": _plain(["train", "seed000_csa", "--model-arg", "dropout=" + "9" * 5000,
                                         "-o", "t.pt", "--quiet"]),
        "train-zero-rows": _then(_empty_train, ["train", "seed000_csa", "--data", "data", "-o", "t.pt", "--quiet"]),
    },
    "unbounded-toml": {  # numbers past any use, and TOML that breaks the parser
        "space-threads-100000": _space(_with(SPACE, "threads = 1", "threads = 100000")),
        "space-epochs-20-digits": _space(_with(SPACE, "epochs = 3", "epochs = 99999999999999999999")),
        "space-num-sequences-1e9": _space(_with(SPACE, "num_sequences = 8", "num_sequences = 1000000000")),
        "space-num-blocks-range-1e9": _space(_with(SPACE, "num_blocks = [1, 2, 3]",
                                                                "num_blocks = { low = 1, high = 1000000000 }")),
        "space-layers-100000": _space(_with(SPACE, "layers = [2, 3, 4]", "layers = [100000]")),
        "space-5000-digit-int": _space(_with(SPACE, "epochs = 3", "epochs = " + "9" * 5000)),
        "space-nested-50000": _space(SPACE + "x = " + "[" * 50000 + "]" * 50000 + "\n"),
        "profile-5000-digit-int": _profile(HOST + "\nx = " + "9" * 5000 + "\n"),
        "profile-nested-50000": _profile(HOST + "\nx = " + "[" * 50000 + "]" * 50000 + "\n"),
        "search-profile-inside-out": _then(_json_edit("b/p.toml", HOST),
                                           ["search", "seed000_mcu", "-o", "b", "--trials", "1", "--target",
                                            "b/p.toml"]),
    },
    "damaged-build": {
        "fw-host-truncated": _then(_cut("b/fw_host", 0.5), ["verify", "b"]),
        "fw-host-empty": _then(_cut("b/fw_host", 0.0), ["verify", "b"]),
        "vectors-npz-truncated": _then(_cut("b/vectors.npz", 0.5), ["verify", "b"]),
        "program-consts-truncated": _then(_cut("b/program/consts.npz", 0.7), ["verify", "b"]),
        # make runs a build's Makefile: one compile did not write is refused before make runs
        "makefile-tampered": _then(_append("b/Makefile", f"\nhost:\n\ttouch ../{SENTINEL}\n"), ["verify", "b"]),
        "source-tampered": _then(_append("b/main.c", "\nint pwned;\n"), ["verify", "b"]),
        "gnumakefile-added": _then(_json_edit("b/GNUmakefile", f"host:\n\ttouch ../{SENTINEL}\n"), ["verify", "b"]),
        "source-added": _then(_json_edit("b/kernels/extra.c", "int pwned;\n"), ["verify", "b"]),
        "hashes-removed": _then(_json_edit("b/build.json", "{}"), ["validate", "b", "--sim", "qemu"]),
    },
    "port-url": {  # pyserial URL handlers that write files or reach other hosts
        "validate-spy-file": _plain(["validate", "b", "--port", "spy://127.0.0.1:9?file=notes/keep.txt"]),
        "flash-spy-file": _plain(["flash", "b", "--port", "spy://loop://?file=notes/keep.txt"]),
        "validate-rfc2217-logging": _plain(["validate", "b", "--port", "rfc2217://127.0.0.1:9?logging=debug"]),
        "validate-socket-remote": _plain(["validate", "b", "--port", "socket://192.0.2.1:9"]),
        "flash-socket-options": _plain(["flash", "b", "--port", "socket://127.0.0.1:9?logging=debug"]),
        "flash-hwgrep": _plain(["flash", "b", "--port", "hwgrep://.*"]),
    },
    "usage": {
        "missing-argument": _plain(["compile"]),
        "unknown-command": _plain(["nosuch"]),
        "unknown-option": _plain(["compile", "prog", "-o", "out", "--bogus"]),
        "out-of-range": _plain(["compile", "prog", "-o", "out", "--vectors", "0"]),
        "bad-choice": _plain(["verify", "b", "--sim", "fpga"]),
        "missing-option-value": _plain(["infer", "m.q.onnx", "--inputs"]),
    },
}
NEEDS_MAKE = {"damaged-build", "output-rule"}


def _explicit_params():
    for cls, cases in EXPLICIT.items():
        for cid, setup in cases.items():
            marks = [needs_make] if cls in NEEDS_MAKE else []
            yield pytest.param(setup, id=f"{cls}:{cid}", marks=marks)


@pytest.mark.parametrize("setup", list(_explicit_params()))
def test_explicit_case(w, setup):
    args, expect, outputs = setup(w)
    _run(w, args, expect, outputs)


# ---- environment failures: a full disk, a refused permission, malformed firmware output ---------

def _oserror(code):
    def fail(*a, **k):
        raise OSError(code, os.strerror(code), "y.npz")
    return fail


ENVIRONMENT = {
    "disk-full-on-write": ("edgevio.fileio.tempfile.mkstemp", _oserror(errno.ENOSPC),
                           ["infer", "m.q.onnx", "--inputs", "c.npz", "-o", "y.npz"]),
    "permission-denied-on-write": ("edgevio.fileio.tempfile.mkstemp", _oserror(errno.EACCES),
                                   ["infer", "m.q.onnx", "--inputs", "c.npz", "-o", "y.npz"]),
    "read-only-file-system": ("edgevio.fileio.tempfile.mkstemp", _oserror(errno.EROFS),
                              ["quantize", "m.onnx", "--calib", "c.npz", "-o", "q.onnx"]),
    "firmware-prints-malformed-hex": ("edgevio.verify.host.run",
                                      lambda *a, **k: types.SimpleNamespace(stdout=b"O 0 0 zz\nDONE 1\n", stderr=b"",
                                                                            returncode=0, timed_out=False),
                                      ["verify", "b", "--no-placement"]),
}


@needs_make
@pytest.mark.parametrize("case", list(ENVIRONMENT), ids=[f"environment:{c}" for c in ENVIRONMENT])
def test_environment_case(w, monkeypatch, case):
    target, replacement, args = ENVIRONMENT[case]
    monkeypatch.setattr(target, replacement)
    _run(w, args)


# ---- property-based classes -----------------------------------------------------------------------

def _flip(data: bytes, positions: list[int], bits: list[int]) -> bytes:
    b = bytearray(data)
    for p, bit in zip(positions, bits):
        b[p % len(b)] ^= 1 << bit
    return bytes(b)


def _prop(cls, *strategies):
    """Register a property class twice: a quick run (QUICK examples, in the non-slow set) and
    a slow one (EXAMPLES, other examples: a different seed); no deadline (a case runs the CLI)."""
    def register(body):
        g = globals()
        for kind, n, marks in (("quick", QUICK[cls], ()), ("slow", EXAMPLES[cls], (pytest.mark.slow,))):
            test = settings(max_examples=n, deadline=None, derandomize=kind == "quick", database=None,
                            suppress_health_check=list(HealthCheck))(given(*strategies)(body))
            for m in marks:
                test = m(test)
            name = f"test_{body.__name__.lstrip('_')}_{kind}"
            test.__name__ = test.__qualname__ = name
            g[name] = test
        return body
    return register


if given is not None:
    FLIPS = st.lists(st.integers(0, 1 << 30), min_size=1, max_size=12)
    BITS = st.lists(st.integers(0, 7), min_size=12, max_size=12)
    PAYLOADS = st.sampled_from([f"$(shell touch {SENTINEL})", f"`touch {SENTINEL}`", f"; touch {SENTINEL}",
                                f"\n\ttouch {SENTINEL}\n", "*/ int pwned = 1; /*", "??/", "\\", '"', "#", "\x00",
                                "${HOME}", "$$", "-fplugin=x.so", "-specs=x", "@rsp", "-o /tmp/x", "\r\n"])

    @_prop("onnx-bitflip", FLIPS, BITS, st.sampled_from(["check", "compile", "infer"]))
    def _bitflipped_onnx(world, tmp_path_factory, positions, bits, command):
        w = tmp_path_factory.mktemp("flip") / "w"
        shutil.copytree(world, w, symlinks=True)
        (w / "bad.onnx").write_bytes(_flip((w / "m.q.onnx").read_bytes(), positions, bits))
        args = {"check": ["check", "bad.onnx"], "compile": ["compile", "bad.onnx", "-o", "out"],
                "infer": ["infer", "bad.onnx", "--inputs", "c.npz", "-o", "y.npz"]}[command]
        _run(w, args, expect=(0, 1, 2), outputs=("out", "y.npz"))

    @_prop("npz-bitflip", FLIPS, BITS, st.sampled_from(["infer", "compile", "quantize"]))
    def _bitflipped_npz(world, tmp_path_factory, positions, bits, command):
        w = tmp_path_factory.mktemp("flip") / "w"
        shutil.copytree(world, w, symlinks=True)
        (w / "bad.npz").write_bytes(_flip((w / "c.npz").read_bytes(), positions, bits))
        args = {"infer": ["infer", "m.q.onnx", "--inputs", "bad.npz", "-o", "y.npz"],
                "compile": ["compile", "m.q.onnx", "--inputs", "bad.npz", "-o", "out"],
                "quantize": ["quantize", "m.onnx", "--calib", "bad.npz", "-o", "q.onnx"]}[command]
        _run(w, args, expect=(0, 2), outputs=("out", "y.npz", "q.onnx"))

    @_prop("json-bitflip", FLIPS, BITS, st.sampled_from(["prog/program.json", "b/build.json", "b/memory.json"]))
    def _bitflipped_json(world, tmp_path_factory, positions, bits, rel):
        if rel.startswith("b/") and (shutil.which("make") is None or shutil.which("gcc") is None):
            pytest.skip("gcc and make are needed to verify a build")
        w = tmp_path_factory.mktemp("flip") / "w"
        shutil.copytree(world, w, symlinks=True, copy_function=shutil.copy2)
        p = w / rel
        data = _flip(p.read_bytes(), positions, bits)
        p.write_bytes(data)
        os.utime(p, (p.stat().st_atime, (world / rel).stat().st_mtime))
        args = ["check", "prog"] if rel.startswith("prog") else ["verify", "b", "--no-placement"]
        _run(w, args, expect=(0, 1, 2))

    @_prop("toml-bitflip", FLIPS, BITS, st.sampled_from(["host.toml", "cortex-m55.toml", "stm32n6-npu.toml"]))
    def _bitflipped_toml(world, tmp_path_factory, positions, bits, name):
        w = tmp_path_factory.mktemp("flip") / "w"
        shutil.copytree(world, w, symlinks=True)
        text = (HERE.parent / "target_profiles" / name).read_bytes()
        (w / "p.toml").write_bytes(_flip(text, positions, bits))
        _run(w, ["check", "prog", "--target", "p.toml"], expect=(0, 1, 2))

    @_prop("profile-injection",
           st.sampled_from(["name", "description", "cflags", "region", "holds", "board", "message", "require"]),
           PAYLOADS, st.text(alphabet="abc-_.", max_size=4))
    def _injected_profile_strings(world, tmp_path_factory, field, payload, prefix):
        w = tmp_path_factory.mktemp("inject") / "w"
        shutil.copytree(world, w, symlinks=True)
        s = json.dumps(prefix + payload)  # a TOML basic string (JSON's escapes are TOML's)
        text = {
            "name": lambda: _with(N6, 'name = "stm32n6-npu"', f"name = {s}"),
            "description": lambda: _with(N6, 'description = "', f"description = {s[:-1]} "),
            "cflags": lambda: _with(N6, 'cflags = "-mcpu', f"cflags = {s[:-1]} -mcpu"),
            "region": lambda: _with(N6, "[memory.npuram]", f"[memory.{s}]"),
            "holds": lambda: _with(N6, 'holds = "NPU', f"holds = {s[:-1]} NPU"),
            "board": lambda: _with(N6, 'board = "an547"', f"board = {s}"),
            "message": lambda: N6 + f'\n[[ops]]\nop = "zz"\nconstraints = [{{ require = "rank < 0", message = {s} }}]\n',
            "require": lambda: N6 + f'\n[[ops]]\nop = "zz"\nconstraints = [{{ require = {s}, message = "m" }}]\n',
        }[field]()
        (w / "p.toml").write_text(text)
        code, _ = _run(w, ["compile", "prog", "--target", "p.toml", "-o", "out"], expect=(0, 2), outputs=("out",))
        if code == 0 and shutil.which("make"):
            # make -n expands every variable and recipe, and with them any $(shell ...)
            subprocess.run(["make", "-n", "-C", str(w / "out"), "firmware", "m55-serial", "n6dk", "n6dk-serial"],
                           capture_output=True, timeout=60)
            assert not (w / SENTINEL).exists() and not (w / "out" / SENTINEL).exists(), (field, payload)
            makefile = (w / "out" / "Makefile").read_text()
            assert "$(shell" not in makefile and f"touch {SENTINEL}" not in makefile, (field, payload)
            for f in ("model.h", "model.c", "main.c"):
                code = re.sub(r"/\*.*?\*/", "", (w / "out" / f).read_text(), flags=re.S)
                assert "pwned" not in code, (field, payload, f)  # whatever a comment holds stays in it


def test_message_fact_names_match_step_facts():
    """The facts a profile's messages may name (checked at load) are those check computes."""
    from edgevio import check
    from edgevio.codegen import testmodels as programs

    for prog in (programs.allops(), programs.norms(), programs.convnet(), programs.random_program(3)):
        for step in prog.steps:
            facts = check.step_facts(prog, step)
            samples = check.fact_samples(step.op)
            assert set(facts) == set(samples), (step.op, sorted(set(facts) ^ set(samples)))
            assert all(type(facts[k]) is type(samples[k]) or isinstance(facts[k], int) and type(samples[k]) is int
                       for k in facts), step.op


def case_counts() -> dict[str, int]:
    """Cases per class: the explicit ones, and the examples each property class draws."""
    counts = {cls: {"explicit": len(cases), "quick": 0, "slow": 0} for cls, cases in EXPLICIT.items()}
    counts["environment"] = {"explicit": len(ENVIRONMENT), "quick": 0, "slow": 0}
    for cls in EXAMPLES:
        c = counts.setdefault(cls, {"explicit": 0, "quick": 0, "slow": 0})
        c["quick"], c["slow"] = QUICK[cls], EXAMPLES[cls]
    return counts


if __name__ == "__main__":
    print(f"{'class':20s} {'explicit':>8s} {'generated (quick)':>18s} {'generated (slow)':>17s} {'total':>6s}")
    sums = [0, 0, 0]
    for cls, c in sorted(case_counts().items()):
        n = (c["explicit"], c["quick"], c["slow"])
        sums = [a + b for a, b in zip(sums, n)]
        print(f"{cls:20s} {n[0]:8d} {n[1]:18d} {n[2]:17d} {sum(n):6d}")
    print(f"{'all':20s} {sums[0]:8d} {sums[1]:18d} {sums[2]:17d} {sum(sums):6d}")


@pytest.mark.parametrize("bad", ["a\x00b", "tab\there", "del\x7f", "\x1b[31mred"])
def test_a_name_with_a_control_character_is_refused_in_one_sentence(bad):
    import onnx
    from onnx import TensorProto, helper

    from edgevio.errors import UserError
    from edgevio.onnxutil import validate_model

    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 4])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 4])
    model = helper.make_model(helper.make_graph([helper.make_node("Relu", ["x"], ["y"], name=bad)], "g", [x], [y]))
    with pytest.raises(UserError, match="has a node name with a control character"):
        validate_model(model, "model m.onnx")
    model.graph.node[0].name = "fine é name"
    validate_model(onnx.shape_inference.infer_shapes(model), "model m.onnx")
