"""FastAPI service on onnxruntime and the geometry package (no torch)."""
