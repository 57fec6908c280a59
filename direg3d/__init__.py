"""direg3d: DIREG3D 3D hand tracking for HMD fisheye cameras.

Subpackages (see ``docs/ARCHITECTURE.md``): ``geometry`` (NumPy camera maths), ``handmodel``
(skeleton, built-in hand, skinning), and the training, export and runtime packages built on
them. Importing ``direg3d`` imports nothing heavy.
"""

__version__ = "0.1.0"
