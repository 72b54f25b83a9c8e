"""The TDCNet network and its building blocks."""

from tdcnet_jax.models.decoder import Decoder, DepthHead, UpSampleBlock
from tdcnet_jax.models.fusion import MultiScaleFusion, dual_branch_sum
from tdcnet_jax.models.mffm import MFFM
from tdcnet_jax.models.resnet import ResNetBranch
from tdcnet_jax.models.swin import SwinBranch
from tdcnet_jax.models.tdcnet import TDCNet, create_model

__all__ = [
    "MFFM",
    "Decoder",
    "DepthHead",
    "MultiScaleFusion",
    "ResNetBranch",
    "SwinBranch",
    "TDCNet",
    "UpSampleBlock",
    "create_model",
    "dual_branch_sum",
]
