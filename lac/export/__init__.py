"""Export of trained LAC actors: ONNX (jax2onnx) and TFLite (jax2tf + TFLite converter), parity-gated.

Imports the training side's networks and the converters; nothing on the training path imports it.
"""

from lac.export.artifact import export_policy
from lac.export.gate import ExportError, ExportOptions, ParityError, QuantizationGateError

__all__ = ["ExportError", "ExportOptions", "ParityError", "QuantizationGateError", "export_policy"]
