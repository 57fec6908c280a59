"""ONNX export and int8 static quantization (torch needed for export, not for the result)."""
