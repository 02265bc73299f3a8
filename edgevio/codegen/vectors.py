"""The binary test-vector file the firmware harness reads (host, or QEMU via semihosting).

Layout (little endian): b"EVVEC1\\0\\0", uint32 n_vectors, uint32 n_inputs, uint32 bytes per
input (each), then vector-major data: for each vector, each input's int8 bytes in the
program's input order. A plain format so the C harness needs no parser beyond fread.
"""

from __future__ import annotations

import struct

import numpy as np

from edgevio.errors import UserError
from edgevio.lower.program import Program

MAGIC = b"EVVEC1\0\0"


def encode(program: Program, inputs: dict[str, np.ndarray]) -> bytes:
    arrays = [np.ascontiguousarray(inputs[name], dtype=np.int8) for name in program.inputs]
    n = arrays[0].shape[0] if arrays else 0
    sizes = [program.tensors[name].size for name in program.inputs]
    for name, arr, size in zip(program.inputs, arrays, sizes):
        if arr.shape[0] != n or arr[0].size != size:
            raise UserError(f"input {name!r} has shape {arr.shape}, expected ({n}, ...) with {size} values per sample.")
    head = MAGIC + struct.pack("<II", n, len(arrays)) + struct.pack(f"<{len(sizes)}I", *sizes)
    body = b"".join(b"".join(arr[i].tobytes() for arr in arrays) for i in range(n))
    return head + body


def count(inputs: dict[str, np.ndarray]) -> int:
    return int(next(iter(inputs.values())).shape[0]) if inputs else 0
