"""Networks (DeepBark, SqueezeBark), training, ONNX export and the shipped weights.

`models.runtime` is the only module the service uses, and it needs onnxruntime alone: torch is
imported by training and export only.
"""
