"""ModelConfig: everything needed to build a VisibilityNet (no torch here; config.py uses it)."""
from __future__ import annotations

from dataclasses import asdict, dataclass, field

from handvis.errors import ConfigError

# How to initialise the backbone of a freshly built net (training). They are not part of a
# saved model: a model folder records the weights it was trained on (name + sha256) itself.
INIT_FIELDS = ("backbone_weights", "pretrained")


@dataclass
class ModelConfig:
    """The network's architecture, and where a fresh backbone's weights come from.

    ``backbone_weights`` / ``pretrained`` only matter when building a new net
    (``build_model``, training): a file or hub name (None = the backbone's
    default file), and False for a random backbone. ``to_dict()`` leaves
    them out, so saved models and published checkpoints do not carry them.
    """

    backbone: str = "wilor"
    head: str = "gau"            # "gau" (published), "no_gau", "kim", "joint", "joint_relative"
    hidden_dim: int = 256
    dropout: float = 0.1         # Dropout2d on the feature map, training only
    presence: bool = False       # second output: is the joint inside the image?
    members: int = 1             # > 1: that many heads, logits averaged (an ensemble of trained seeds)
    freeze_backbone: bool = True
    backbone_kwargs: dict = field(default_factory=dict)
    backbone_weights: str | None = None
    pretrained: bool = True

    def __post_init__(self):
        from handvis.models.backbones import canonical_name
        from handvis.models.heads import HEADS

        try:
            self.backbone = canonical_name(self.backbone)
        except ValueError as e:
            raise ConfigError(str(e), field="backbone") from None
        if self.head not in HEADS:
            raise ConfigError(f"unknown head {self.head!r}; choose one of {sorted(HEADS)}", field="head")
        if isinstance(self.members, bool) or not isinstance(self.members, int) or self.members < 1:
            raise ConfigError(f"members must be an integer >= 1, got {self.members!r}", field="members")
        if not 0.0 <= float(self.dropout) < 1.0:
            raise ConfigError(f"dropout must be in [0, 1), got {self.dropout}", field="dropout")

    @classmethod
    def from_dict(cls, d: dict) -> "ModelConfig":
        known = {f for f in cls.__dataclass_fields__}
        unknown = set(d) - known
        if unknown:
            raise ConfigError(f"unknown model config keys {sorted(unknown)}", field="model")
        return cls(**d)

    def to_dict(self) -> dict:
        """The architecture (what a saved model's config.json holds): without the init fields."""
        d = asdict(self)
        for k in INIT_FIELDS:
            d.pop(k)
        return d
