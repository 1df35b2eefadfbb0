"""Backbones: crops (B, 3, 256, 256) in 0..255 -> feature map (B, C, h, w), by registry name.

One file per family registers its :class:`BackboneSpec` s next to its builder and
its checkpoint key filter: ``hand_vit`` (WiLoR, HaMeR), ``resnet``, ``cspnext``,
``tv_vit`` (torchvision ViTs), ``mediapipe`` (MediaPipe's landmark network: its
7x7 map, or one token per joint), ``tiny`` (a random test CNN). The registry is in
``registry``; each backbone normalises its own input (the spec's mean/std).

Published backbones are never silently random: ``build_backbone(name)`` loads
pretrained weights (from ``weights=`` or the spec's default file, see handvis.models.hub)
and building without them needs an explicit ``pretrained=False``.

State-dict layouts match the published HVD full checkpoints: wilor
``backbone.<vit key>``, hamer ``vit.<key>``, resnet ``body.{0..7}.*``, cspnext
``stem.*`` / ``stageN.*``, torchvision ViT ``vit.*``.
"""
from handvis.io import weights as _weights
from handvis.models.backbones.registry import (ALIASES, BACKBONES, IMAGENET_MEAN, IMAGENET_STD, Backbone,
                                               BackboneSpec, backbone_names, backbones_with_width, build_backbone,
                                               canonical_name, published_models, register_backbone)
# importing a family registers its specs
from handvis.models.backbones.hand_vit import HaMeRBackbone, WiLoRBackbone, build_hamer, build_wilor
from handvis.models.backbones.resnet import (BasicBlock, Bottleneck, ResNetBackbone, build_resnet,
                                             torchvision_resnet_to_body)
from handvis.models.backbones.cspnext import CSPNeXtBackbone, build_cspnext
from handvis.models.backbones.tv_vit import TorchvisionViT
from handvis.models.backbones.mediapipe import MediaPipeHandWrapper, MediaPipeJointTokens, build_mediapipe_hand
from handvis.models.backbones.tiny import TinyCNN, build_tiny_cnn

# error messages about a file's feature width name the backbones that have it
_weights.set_width_hint(backbones_with_width)

__all__ = ["ALIASES", "BACKBONES", "IMAGENET_MEAN", "IMAGENET_STD", "Backbone", "BackboneSpec", "backbone_names",
           "backbones_with_width", "build_backbone", "canonical_name", "published_models", "register_backbone",
           "HaMeRBackbone", "WiLoRBackbone", "build_hamer", "build_wilor", "BasicBlock", "Bottleneck",
           "ResNetBackbone", "build_resnet", "torchvision_resnet_to_body", "CSPNeXtBackbone", "build_cspnext",
           "TorchvisionViT", "MediaPipeHandWrapper", "MediaPipeJointTokens", "build_mediapipe_hand", "TinyCNN",
           "build_tiny_cnn"]
