"""Lowering of QDQ ONNX models into the integer program (edgevio.lower.program)."""
