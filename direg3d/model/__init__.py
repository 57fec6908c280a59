"""The DIREG3D network in torch (training and export only)."""

from direg3d.model.backbone import BACKBONES, create_backbone
from direg3d.model.network import Direg3dNet, NetworkConfig

__all__ = ["BACKBONES", "Direg3dNet", "NetworkConfig", "create_backbone"]
