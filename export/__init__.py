"""Checkpoint to one ONNX graph (custom-op lowering), parity check against PyTorch, int8."""
