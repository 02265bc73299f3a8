"""int8 post-training quantization to QDQ ONNX (edgevio.quant.quantize.quantize)."""
