"""FastAPI service on onnxruntime and the geometry package (no torch)."""

from service.request import decoder_env as _decoder_env

# before anything here imports cv2: OpenCV reads its decoder size limits once, at import
_decoder_env.set_defaults_from_env()
