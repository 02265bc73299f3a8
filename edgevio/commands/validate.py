"""`edgevio validate BUILD/ --port PORT | --sim qemu`: the firmware over a serial line,
every output byte against the reference."""

from __future__ import annotations

import click

from edgevio.accuracy import summary_lines
from edgevio.commands._common import check_outputs, emit_json, float_option, inputs_option, json_option, timing_line
from edgevio.errors import CheckFailed
from edgevio.verify import build_files


@click.command("validate")
@click.argument("build_dir", type=click.Path(exists=True, file_okay=False))
@click.option("--port", default=None, help="Serial port of the board: /dev/ttyACM0, a pty, socket://127.0.0.1:PORT or loop://.")
@click.option("--sim", type=click.Choice(["qemu"]), default=None,
              help="Run the serial harness in QEMU mps3-an547, UART0 on a loopback socket.")
@inputs_option
@click.option("--baud", default=921600, show_default=True, type=click.IntRange(min=1200),
              help="Baud rate (the STM32N6570-DK harness's USART1 runs at 921600; ignored by --sim qemu).")
@click.option("--timeout", default=10.0, show_default=True, type=click.FloatRange(min=0.1),
              help="Seconds to wait for each reply.")
@click.option("--quit/--no-quit", "quit_after", default=None,
              help="Ask the harness to return from main when done (default: only in QEMU).")
@float_option("the device's")
@json_option
def command(build_dir, port, sim, inputs, baud, timeout, quit_after, float_model, json_path):
    """Send BUILD_DIR's test vectors to its serial harness (`make -C BUILD_DIR m55-serial` or
    `n6dk-serial`, flashed on the board; built and started for --sim qemu), and compare every
    output byte with the reference interpreter. Exit 1 if a byte differs, 2 if the link or
    the device misbehaves (no reply within --timeout, a bad CRC, another model)."""
    from edgevio.serial.validate import validate_build

    check_outputs(inputs=(inputs, float_model) + build_files(build_dir), outputs=(json_path,))
    r = validate_build(build_dir, port, sim, inputs, baud, timeout, quit_after, float_model)
    click.echo(f"validate {build_dir} on {r['device']}: {r['vectors']} vectors, {r['bytes_compared']} bytes "
               f"compared, {r['bytes_differing']} bytes differing")
    line = timing_line(r["timing"], "the device")
    if line:
        click.echo(line)
    if r["float"]:
        for line in summary_lines(r["float"]):
            click.echo(line)
    emit_json(json_path, r)
    if not r["ok"]:
        raise CheckFailed(f"{r['bytes_differing']} of {r['bytes_compared']} output bytes differ "
                          f"(first at vector {r['first_mismatching_vector']}).")
