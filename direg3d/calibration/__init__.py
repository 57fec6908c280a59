"""Calibration data for int8 static quantization (onnxruntime's CalibrationDataReader protocol)."""

from direg3d.calibration.readers import (
    CalibrationMethod,
    RecordedCropsReader,
    SynthCalibrationReader,
    stratified_crops,
)

__all__ = ["CalibrationMethod", "RecordedCropsReader", "SynthCalibrationReader", "stratified_crops"]
