"""edgevio quantize MODEL.onnx --calib CALIB.npz -o MODEL.q.onnx"""

import click

from edgevio.commands._common import check_outputs, emit_json, json_option, table_options, table_rows


@click.command("quantize")
@click.argument("model", type=click.Path(dir_okay=False))
@click.option("--calib", required=True, type=click.Path(dir_okay=False), help="Calibration .npz: one array per model input, samples first.")
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False), help="Output QDQ ONNX model.")
@click.option("--method", type=click.Choice(["minmax", "percentile", "entropy", "mse", "auto"]), default="minmax", show_default=True,
              help="Activation range selection (auto: per tensor, the method with the least error on held-back calibration samples).")
@click.option("--percentile", type=float, default=99.99, show_default=True, help="Percentile for --method percentile.")
@click.option("--per-tensor", is_flag=True, help="Per-tensor weight scales instead of per-channel.")
@click.option("--equalization", type=click.Choice(["auto", "on", "off"]), default="off", show_default=True,
              help="Cross-layer equalization of Conv/Gemm pairs (auto: kept when it raises output SQNR on held-back calibration "
                   "samples; off by default: that choice did not carry over to new data on every benchmark model).")
@click.option("--bias-correction", type=click.Choice(["auto", "on", "off"]), default="auto", show_default=True,
              help="Empirical bias correction of the int8 layers' mean output shift, and of the whole network's mean error "
                   "at the outputs (auto: used when it raises output SQNR on held-back calibration samples; off: plain "
                   "--method ranges, as onnxruntime's quantize_static).")
@click.option("--adaround-iters", type=click.IntRange(min=0), default=0, show_default=True,
              help="AdaRound: learned up/down weight rounding, this many steps per layer (0: round to nearest).")
@click.option("--output-bits", type=click.Choice(["8", "16"]), default="16", show_default=True,
              help="Bits of the graph outputs: 16 makes each output int16 (symmetric) where its producer is a "
                   "Conv/Gemm/MatMul/Add/Sub/Mul, through Reshape/Flatten/Squeeze/Unsqueeze/Concat; inputs stay int8.")
@click.option("--batch", type=click.IntRange(min=1), default=64, show_default=True, help="Calibration batch size (bounds memory).")
@click.option("--input-shape", "input_shapes", multiple=True, metavar="NAME=D1,D2,...",
              help="Static shape for a model input with dynamic dimensions, e.g. window=1,50,17 (repeatable).")
@table_options
@json_option
def command(model, calib, output, method, percentile, per_tensor, equalization, bias_correction, adaround_iters, output_bits,
            batch, input_shapes, top, quiet, json_path):
    """Post-training int8 quantization to QDQ ONNX (ST Neural-ART scheme).

    Symmetric per-channel int8 weights, asymmetric per-tensor int8 activations, int32
    biases, int16 graph outputs (--output-bits). Prints per-layer scale, zero point and SQNR against the float model.
    """
    from edgevio.quant.quantize import format_report, quantize

    from edgevio.onnxutil import parse_input_shapes

    shapes = parse_input_shapes(input_shapes)
    check_outputs(inputs=[model, calib], outputs=[output, json_path])
    report = quantize(model, calib, output, method=method, percentile=percentile, per_tensor=per_tensor, batch=batch,
                      input_shapes=shapes, equalization=equalization, bias_correction=bias_correction,
                      adaround_iters=adaround_iters, output_bits=int(output_bits))
    click.echo(format_report(report, table_rows(top, quiet)))
    emit_json(json_path, report)
