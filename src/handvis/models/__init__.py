"""Network components: backbones, heads and the visibility network."""
from handvis.models.backbones import BACKBONES, build_backbone
from handvis.models.heads import HEADS, GAU, KimHead, NoGAUHead, VisibilityHead, build_head
from handvis.models.net import ModelConfig, VisibilityNet, build_model, load_model
from handvis.models.vit import ViT, ViTConfig, hamer_vit, wilor_vit

__all__ = ["BACKBONES", "build_backbone", "HEADS", "GAU", "KimHead", "NoGAUHead", "VisibilityHead", "build_head",
           "ModelConfig", "VisibilityNet", "build_model", "load_model", "ViT", "ViTConfig", "hamer_vit", "wilor_vit"]
