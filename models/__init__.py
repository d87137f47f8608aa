"""Networks (DeepBark, SqueezeBark), training, ONNX export and the shipped weights.

The service uses `models.runtime` (onnxruntime alone) and `models.files` (the durable-write
helper); torch is imported by training and export only.
"""
