"""Synthetic HMD stereo fisheye data (NumPy, OpenCV, numba; torch only in ``torch_dataset``)."""
