"""Graph rewrites on float ONNX models."""
