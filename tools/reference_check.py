"""One-off check: handvis's ViT + head against the published reference modules.

Not run by the tests. It needs the reference code on disk, outside this repo
(we do not ship it): a folder with

  wilor_vit.py        warmshao/WiLoR-mini wilor_mini/models/vit.py (needs
                      mano_mean_params.npz beside it; any values will do)
  hamer_vit.py        HaMeR's plain ViT (HVD backbones/hamer_vit.py)
  visibility_net.py   ryhara/hand_visibility_detector visibility_net.py
  timm/               only if timm is not installed: drop_path, to_2tuple,
                      trunc_normal_ in timm/models/layers.py

Procedure: build the reference encoder and head with random weights (also
randomising LayerNorm affines, GAU beta and the init_* buffers so nothing is
left at a symmetric value), load the *same* state dicts strictly into
handvis's modules, run one random 256x256 uint8 crop batch through both in fp32 on
the CPU (handvis normalises it itself; the reference gets it ImageNet-normalised in
float32), and print max |difference| of the feature maps, the MANO decoder outputs
and the 21 logits, for handvis's SDPA and explicit-softmax attention paths.

    python tools/reference_check.py /tmp/hvd_ref            # full ViT-H (~5 GB RAM)
    python tools/reference_check.py /tmp/hvd_ref --tiny     # depth 2, width 64
"""
from __future__ import annotations

import argparse
import gc
import sys

import torch


def _randomise(module: torch.nn.Module, gen: torch.Generator) -> None:
    with torch.no_grad():
        for name, p in module.named_parameters():
            if name.endswith(("norm1.weight", "norm2.weight", "last_norm.weight", "norm.weight")):
                p.copy_(1 + 0.1 * torch.randn(p.shape, generator=gen))
            elif name.endswith(("norm1.bias", "norm2.bias", "last_norm.bias", "norm.bias", "beta")):
                p.copy_(0.1 * torch.randn(p.shape, generator=gen))
        for name, b in module.named_buffers():
            if name.startswith("init_"):
                b.copy_(torch.randn(b.shape, generator=gen))


def _diff(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a.double() - b.double()).abs().max())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("ref_dir", help="folder with the reference modules (see above)")
    ap.add_argument("--tiny", action="store_true", help="depth 2, width 64, 4 heads instead of ViT-H")
    ap.add_argument("--batch", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--tol", type=float, default=1e-4)
    args = ap.parse_args(argv)

    sys.path.insert(0, args.ref_dir)
    import hamer_vit as ref_hamer  # noqa: E402  (the reference modules)
    import visibility_net as ref_hvd  # noqa: E402
    import wilor_vit as ref_wilor  # noqa: E402

    from handvis.models.net import ModelConfig, build_model

    torch.set_grad_enabled(False)
    kw = dict(depth=2, embed_dim=64, num_heads=4) if args.tiny else {}
    gen = torch.Generator().manual_seed(args.seed)
    # handvis's nets take the uint8 crop and normalise it themselves; the reference takes the normalised crop
    crops = torch.randint(0, 256, (args.batch, 3, 256, 256), generator=gen, dtype=torch.uint8)
    mean = torch.tensor((0.485, 0.456, 0.406)).view(1, 3, 1, 1)
    std = torch.tensor((0.229, 0.224, 0.225)).view(1, 3, 1, 1)
    x = (crops.float() / 255.0 - mean) / std
    worst = 0.0
    rows = []
    for name, ref_mod in (("wilor", ref_wilor), ("hamer", ref_hamer)):
        torch.manual_seed(args.seed)
        ref_vit = ref_mod.vit(**kw).eval()
        _randomise(ref_vit, gen)
        C = ref_vit.pos_embed.shape[-1]
        ref_head = ref_hvd.VisibilityHead(in_channels=C).eval()
        _randomise(ref_head, gen)
        if name == "wilor":
            ref_out = ref_vit(x[..., 32:-32])
            ref_feat = ref_out[3]
            ref_logits = ref_head(ref_hvd._WiLoRBackboneWrapper(ref_vit)(x))
        else:
            ref_feat = ref_vit(x[..., 32:-32])
            ref_logits = ref_head(ref_feat)

        net = build_model(ModelConfig(name, backbone_kwargs=kw, dropout=0.0), pretrained=False).eval()
        net.backbone.encoder.load_state_dict(ref_vit.state_dict(), strict=True)
        net.head.load_state_dict(ref_head.state_dict(), strict=True)
        del ref_vit, ref_head
        gc.collect()
        for impl in ("sdpa", "math"):
            net.backbone.encoder.set_attention(impl)
            feat = net.features(crops)
            logits = net(crops)
            d = {"img_feat": _diff(feat, ref_feat), "logits": _diff(logits, ref_logits)}
            if name == "wilor":
                mano = net.backbone.forward_mano(crops)
                d["global_orient"] = _diff(mano["global_orient"], ref_out[0]["global_orient"])
                d["hand_pose"] = _diff(mano["hand_pose"], ref_out[0]["hand_pose"])
                d["betas"] = _diff(mano["betas"], ref_out[0]["betas"])
                d["cam"] = _diff(mano["cam"], ref_out[1])
            rows.append((name, impl, d))
            worst = max(worst, d["logits"], d["img_feat"])
        del net
        gc.collect()

    size = "tiny (depth 2, width 64)" if args.tiny else "ViT-H/16 (630.96M / 630.91M params)"
    print(f"reference check, {size}, fp32 CPU, batch {args.batch}; max |handvis - reference|")
    for name, impl, d in rows:
        print(f"  {name:6s} {impl:5s} " + "  ".join(f"{k} {v:.2e}" for k, v in d.items()))
    ok = worst <= args.tol
    print(f"worst feature/logit difference {worst:.2e} -> {'OK' if ok else 'FAIL'} (tol {args.tol:g})")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
