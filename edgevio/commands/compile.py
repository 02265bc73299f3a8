"""`edgevio compile MODEL --target T -o BUILD/`: integer program -> C sources, harness, vectors."""

from __future__ import annotations

import time
from pathlib import Path

import click

from edgevio import fileio
from edgevio.codegen import generate, targets
from edgevio.commands._common import check_outputs, emit_json, json_option, model_inputs, target_option
from edgevio.errors import UserError
from edgevio.lower.program import Program

QDQ_OPS = {"QuantizeLinear", "DequantizeLinear"}


def load_program(model: str | Path, rounding: str, partial: bool = False) -> Program:
    """A QDQ ONNX file (lowered here) or a saved integer program directory. partial: nodes
    without a lowering become opaque "cpu" steps (check) instead of an error."""
    path = Path(model)
    if path.is_dir():
        try:
            return Program.load(path)
        except (KeyError, TypeError, ValueError, AttributeError, IndexError, RecursionError) as exc:
            raise UserError(f"{path} is not a valid integer program directory (program.json: "
                            f"{exc.__class__.__name__}); re-lower it with `edgevio compile`.") from None
    if not path.is_file():
        raise UserError(f"model {path} does not exist.")
    if path.suffix.lower() != ".onnx":
        raise UserError(f"model {path} is neither a .onnx file nor an integer program directory.")
    from edgevio.onnxutil import load_model

    # parse + validation (versions, checker, declared sizes, scales) before the lowering reads it
    proto = load_model(path, "model")
    if not proto.graph.node:  # an empty file parses as an empty model
        raise UserError(f"model {path} is empty: no graph nodes (a truncated or zero-byte file?).")
    if not any(n.op_type in QDQ_OPS for n in proto.graph.node):
        raise UserError(f"model {path} is a float model (no QuantizeLinear/DequantizeLinear nodes); "
                        "quantize it first with `edgevio quantize`.")
    try:
        from edgevio.lower.from_qdq import lower_qdq
    except ImportError:
        raise UserError("the QDQ lowering (edgevio.lower.from_qdq) is not available in this installation.") from None
    return lower_qdq(proto, rounding=rounding, partial=partial)


def compile_model(model: str | Path, target: str, out: str | Path, n_vectors: int = generate.DEFAULT_VECTORS,
                  seed: int = generate.DEFAULT_SEED, inputs: str | Path | None = None,
                  rounding: str | None = None) -> dict:
    """Library form of the command; returns the build report."""
    out = Path(out)
    profile = targets.load(target)
    fileio.check_writable(out, is_dir=True)
    t0 = time.perf_counter()
    program = load_program(model, rounding or profile.rounding)
    if rounding and program.rounding != rounding:
        raise UserError(f"integer program {model} uses {program.rounding!r} rounding, not {rounding!r}; re-lower it.")
    vecs = None
    if inputs is not None:
        from edgevio.verify import load_inputs
        vecs, _ = load_inputs(program, inputs)
    sha = generate.file_sha256(model) if Path(model).is_file() else ""
    build = generate.render(program, profile, vecs, n_vectors, seed, Path(model).name, sha)
    generate.write(build, out)
    report = dict(build.report)
    report["compile_seconds"] = round(time.perf_counter() - t0, 3)
    report["out"] = str(out)
    return report


@click.command("compile")
@click.argument("model", type=click.Path())
@target_option
@click.option("-o", "--out", "out", required=True, type=click.Path(), help="Build directory to write.")
@click.option("--vectors", "n_vectors", default=generate.DEFAULT_VECTORS, show_default=True, type=click.IntRange(1),
              help="Number of random int8 test vectors (ignored with --inputs).")
@click.option("--seed", default=generate.DEFAULT_SEED, show_default=True, type=int, help="Test vector seed.")
@click.option("--inputs", type=click.Path(dir_okay=False), default=None,
              help="Use these inputs (.npz, calibration format) as the build's test vectors.")
@click.option("--rounding", type=click.Choice(["double", "single"]), default=None,
              help="Requantization rounding (default: the target profile's).")
@json_option
def command(model, target, out, n_vectors, seed, inputs, rounding, json_path):
    """Lower MODEL.q.onnx (or an integer program directory) and generate firmware sources into OUT."""
    # a --json path inside OUT is written after OUT is created: only OUT itself is checked then
    inside = json_path is not None and Path(out).resolve() in Path(json_path).resolve().parents
    if inside:  # it must not replace a file of the build itself
        import fnmatch

        from edgevio.verify import BUILT_PATTERNS

        rel = str(Path(json_path).resolve().relative_to(Path(out).resolve()))
        if rel in ("build.json", "memory.json") or any(fnmatch.fnmatch(rel, p) for p in BUILT_PATTERNS):
            raise UserError(f"--json {json_path} names a file of the build {out} writes: name another file.")
    # the profile file is read too: a --target inside OUT would be deleted by the swap
    check_outputs(inputs=(*model_inputs(model, target), inputs), outputs=() if inside else (json_path,),
                  dirs=(out,))
    report = compile_model(model, target, out, n_vectors, seed, inputs, rounding)
    mem = report["memory"]
    click.echo(f"compiled {report['model']} for {report['target']} ({report['rounding']} rounding): "
               f"{report['steps']} steps, kernels {', '.join(report['kernels'])}")
    scratch = (f"; kernel scratch up to {mem['scratch_max_bytes']} B included"
               if mem.get("scratch_max_bytes") else "")
    click.echo(f"weights {mem['weights_bytes']} B, arena {mem['arena_bytes']} B "
               f"(liveness lower bound {mem['liveness_lower_bound']} B, x{mem['arena_over_bound']}{scratch}), "
               f"{report['vectors']} test vectors -> {out} in {report['compile_seconds']} s")
    click.echo(f"next: make -C {out} firmware && edgevio verify {out}")
    emit_json(json_path, report)
