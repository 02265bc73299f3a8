"""`edgevio flash BUILD/|IMAGE.elf --port PORT`: load firmware through the STM32 system bootloader."""

from __future__ import annotations

import click

from edgevio.commands._common import check_outputs, emit_json, json_option


@click.command("flash")
@click.argument("target", type=click.Path(exists=True))
@click.option("--port", required=True, help="Serial port of the board's bootloader USART: /dev/ttyUSB0, a pty, socket://127.0.0.1:PORT or loop://.")
@click.option("--image", default=None, help="ELF in the build directory (default fw_n6dk_serial.elf, built if missing).")
@click.option("--baud", default=115200, show_default=True, type=click.IntRange(min=1200), help="Baud rate (8E1).")
@click.option("--timeout", default=5.0, show_default=True, type=click.FloatRange(min=0.1), help="Seconds to wait for each answer.")
@click.option("--erase", type=click.Choice(["none", "mass"]), default="none", show_default=True,
              help="Mass-erase first (flash memory); none for an image loaded into RAM.")
@click.option("--verify/--no-verify", default=True, show_default=True, help="Read every byte back and compare.")
@click.option("--go/--no-go", default=True, show_default=True, help="Start the image (Go to its vector table).")
@json_option
def command(target, port, image, baud, timeout, erase, verify, go, json_path):
    """Load TARGET (a build directory's serial harness, or any Cortex-M ELF) through the STM32
    system bootloader's USART protocol (ST AN3155): sync, Get, Get ID, optional mass erase,
    Write Memory in 256-byte blocks, read-back, Go. Exit 1 if the read-back differs, 2 if
    the bootloader does not answer or refuses a command."""
    from pathlib import Path

    from edgevio.serial.flash import flash_build
    from edgevio.verify import build_files

    read = build_files(target) if Path(target).is_dir() else (target,)
    check_outputs(inputs=read, outputs=[json_path])
    r = flash_build(target, port, image, baud=baud, timeout=timeout, erase=erase, verify=verify, go=go)
    segs = ", ".join(f"{s['bytes']} B at {s['address']}" for s in r["segments"])
    click.echo(f"flashed {r['image']} over {port} (bootloader {r['bootloader_version']}, product ID {r['product_id']}): "
               f"{segs} in {r['seconds']:.2f} s" + (", read back identical" if r["verified"] else ""))
    if r["started_at"]:
        click.echo(f"started at {r['started_at']}")
    emit_json(json_path, r)
