"""The network: ViT-H of WiLoR / HaMeR, the heads, the backbone registry and VisibilityNet."""
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from handvis.errors import ConfigError, ShapeError, WeightsNotFoundError
from handvis.models.backbones import BACKBONES, build_backbone, torchvision_resnet_to_body
from handvis.models.heads import GAU, KimHead, NoGAUHead, VisibilityHead
from handvis.models.net import ModelConfig, VisibilityNet, build_model
from handvis.models.vit import ViT, ViTConfig, hamer_vit, rot6d_to_rotmat, wilor_vit

TINY = dict(depth=2, embed_dim=64, num_heads=4)


def _n(module):
    return sum(p.numel() for p in module.parameters())


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


# --------------------------------------------------------------------------- ViT

def test_full_size_parameter_counts_on_meta():
    with torch.device("meta"):
        w, h = wilor_vit(), hamer_vit()
    assert _n(w) == 630_964_499
    assert _n(h) == 630_912_000
    assert sum(b.numel() for b in w.buffers()) == 109
    assert len(h.state_dict()) == 389  # what HaMeR's loader loads strictly
    assert w.cfg.grid == (16, 12) and w.pos_embed.shape == (1, 193, 1280)
    assert w.patch_embed.proj.padding == (2, 2)
    assert all(m.eps == 1e-6 for m in w.modules() if isinstance(m, torch.nn.LayerNorm))
    rates = [getattr(b.drop_path, "p", 0.0) for b in w.blocks]
    assert rates[0] == 0.0 and math.isclose(rates[-1], 0.55) and np.allclose(np.diff(rates), 0.55 / 31)


def _tiny_plain_reference(vit: ViT, x: torch.Tensor) -> torch.Tensor:
    """Straightforward recomputation of a ViT (any depth), tokens after last_norm."""
    sd = vit.state_dict()
    C, nh = vit.cfg.embed_dim, vit.cfg.num_heads
    t = F.conv2d(F.pad(x, (2, 2, 2, 2)), sd["patch_embed.proj.weight"], sd["patch_embed.proj.bias"], stride=16)
    t = t.flatten(2).transpose(1, 2) + sd["pos_embed"][:, 1:] + sd["pos_embed"][:, :1]
    if vit.cfg.mano_tokens:
        pose = sd["init_hand_pose"].view(16, 6) @ sd["pose_emb.weight"].T + sd["pose_emb.bias"]
        shape = sd["init_betas"] @ sd["shape_emb.weight"].T + sd["shape_emb.bias"]
        cam = sd["init_cam"] @ sd["cam_emb.weight"].T + sd["cam_emb.bias"]
        extra = torch.cat([pose, shape, cam], 0)[None].expand(x.shape[0], -1, -1)
        t = torch.cat([extra, t], 1)
    for i in range(vit.cfg.depth):
        p = {k[len(f"blocks.{i}."):]: v for k, v in sd.items() if k.startswith(f"blocks.{i}.")}
        y = F.layer_norm(t, (C,), p["norm1.weight"], p["norm1.bias"], 1e-6)
        q, k, v = (y @ p["attn.qkv.weight"].T + p["attn.qkv.bias"]).chunk(3, dim=-1)
        heads = lambda z: z.reshape(z.shape[0], z.shape[1], nh, -1).transpose(1, 2)  # noqa: E731
        q, k, v = heads(q), heads(k), heads(v)
        a = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(C // nh), -1) @ v
        t = t + a.transpose(1, 2).reshape(t.shape) @ p["attn.proj.weight"].T + p["attn.proj.bias"]
        y = F.layer_norm(t, (C,), p["norm2.weight"], p["norm2.bias"], 1e-6)
        y = F.gelu(y @ p["mlp.fc1.weight"].T + p["mlp.fc1.bias"])
        t = t + y @ p["mlp.fc2.weight"].T + p["mlp.fc2.bias"]
    return F.layer_norm(t, (C,), sd["last_norm.weight"], sd["last_norm.bias"], 1e-6)


@pytest.mark.parametrize("mano", [True, False])
def test_tiny_vit_matches_straightforward_recomputation(mano):
    vit = ViT(ViTConfig(mano_tokens=mano, **TINY)).eval()
    if mano:
        for name in ("init_hand_pose", "init_betas", "init_cam"):
            getattr(vit, name).normal_()
    x = torch.randn(2, 3, 256, 192)
    ref = _tiny_plain_reference(vit, x)
    n_extra = 18 if mano else 0
    want = ref[:, n_extra:].reshape(2, 16, 12, 64).permute(0, 3, 1, 2)
    with torch.no_grad():
        got = vit(x)
        assert got.shape == (2, 64, 16, 12)
        torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)
        vit.set_attention("math")
        torch.testing.assert_close(vit(x), want, atol=1e-5, rtol=1e-5)
        if mano:
            out = vit.forward_mano(x)
            torch.testing.assert_close(out["betas"], ref[:, 16] @ vit.decshape.weight.T + vit.decshape.bias
                                       + vit.init_betas, atol=1e-5, rtol=1e-5)
            torch.testing.assert_close(out["cam"], ref[:, 17] @ vit.deccam.weight.T + vit.deccam.bias
                                       + vit.init_cam, atol=1e-5, rtol=1e-5)
            assert out["global_orient"].shape == (2, 1, 3, 3) and out["hand_pose"].shape == (2, 15, 3, 3)


def test_wilor_mano_tokens_take_part_in_attention():
    vit = wilor_vit(**TINY).eval()
    x = torch.randn(1, 3, 256, 192)
    with torch.no_grad():
        a = vit(x)
        vit.init_betas.add_(1.0)
        b = vit(x)
        plain = hamer_vit(**TINY).eval()
        plain.load_state_dict({k: v for k, v in vit.state_dict().items() if k in plain.state_dict()})
        c = plain(x)
    assert not torch.allclose(a, b)          # the shape token changes the patch features
    assert not torch.allclose(b, c)          # a plain ViT with WiLoR weights is not WiLoR


def test_vit_rejects_other_input_sizes():
    with pytest.raises(ShapeError, match="256, 192"):
        hamer_vit(**TINY)(torch.zeros(1, 3, 224, 224))


def test_rot6d_gives_rotations():
    R = rot6d_to_rotmat(torch.randn(5, 16, 6))
    eye = torch.eye(3).expand(5, 16, 3, 3)
    torch.testing.assert_close(R.transpose(-1, -2) @ R, eye, atol=1e-5, rtol=0)
    assert torch.allclose(torch.linalg.det(R), torch.ones(5, 16), atol=1e-5)
    # The first column is the normalised first 3-vector.
    x = torch.tensor([[2.0, 0, 0, 1, 1, 0]])
    torch.testing.assert_close(rot6d_to_rotmat(x)[0, :, 0], torch.tensor([1.0, 0, 0]))


# --------------------------------------------------------------------------- heads

PUBLISHED_HEAD = {
    "conv_in.weight": (256, 1280, 1, 1), "conv_in.bias": (256,), "fc.weight": (256, 256), "fc.bias": (256,),
    "gau.gamma": (2, 128), "gau.beta": (2, 128), "gau.uv_proj.weight": (1152, 256), "gau.uv_proj.bias": (1152,),
    "gau.out_proj.weight": (256, 512), "gau.out_proj.bias": (256,), "gau.norm.weight": (256,),
    "gau.norm.bias": (256,), "conv_out.weight": (21, 256, 1, 1), "conv_out.bias": (21,),
}


def test_published_head_names_shapes_and_counts():
    head = VisibilityHead()
    assert {k: tuple(v.shape) for k, v in head.state_dict().items()} == PUBLISHED_HEAD
    assert _n(head) == 827_541 and _n(head.gau) == 428_416
    for c, n in {384: 598_165, 512: 630_933, 768: 696_469, 1024: 762_005, 2048: 1_024_149}.items():
        assert _n(VisibilityHead(c)) == n
    assert head.gau.norm.eps == 1e-5
    assert torch.count_nonzero(head.gau.beta) == 0 and 0.005 < head.gau.gamma.std() < 0.05


@torch.no_grad()
def test_gau_against_independent_recomputation():
    gau = GAU(32, s=16)
    with torch.no_grad():
        gau.beta.normal_()
        gau.norm.weight.normal_()
    x = torch.randn(3, 10, 32)
    xn = F.layer_norm(x, (32,), gau.norm.weight, gau.norm.bias, 1e-5)
    uvb = xn @ gau.uv_proj.weight.T + gau.uv_proj.bias
    u, v, base = uvb[..., :64], uvb[..., 64:128], uvb[..., 128:]
    u, v = u * torch.sigmoid(u), v * torch.sigmoid(v)
    q, k = base * gau.gamma[0] + gau.beta[0], base * gau.gamma[1] + gau.beta[1]
    want = torch.zeros_like(x)
    for b in range(3):  # loops, to be obviously different from the vectorised code
        for i in range(10):
            acc = torch.zeros(64)
            for j in range(10):
                acc += max(float(q[b, i] @ k[b, j]) / 4.0, 0.0) ** 2 * v[b, j]
            want[b, i] = x[b, i] + (u[b, i] * acc) @ gau.out_proj.weight.T + gau.out_proj.bias
    torch.testing.assert_close(gau(x), want, atol=1e-4, rtol=1e-4)


def test_head_forward_against_recomputation():
    head = VisibilityHead(in_channels=48, hidden_dim=32, gau_s=16)
    feat = torch.randn(2, 48, 4, 3)
    x = torch.einsum("bchw,dc->bhwd", feat, head.conv_in.weight[:, :, 0, 0]) + head.conv_in.bias
    tokens = x.reshape(2, 12, 32) @ head.fc.weight.T + head.fc.bias   # row-major h*w tokens
    tokens = head.gau(tokens)
    want = (tokens @ head.conv_out.weight[:, :, 0, 0].T + head.conv_out.bias).mean(1)
    torch.testing.assert_close(head(feat), want, atol=1e-5, rtol=1e-5)


def test_ablation_heads_and_presence_output():
    feat = torch.randn(2, 64, 16, 12)
    no_gau = NoGAUHead(64)
    assert not any(k.startswith("gau.") for k in no_gau.state_dict())
    assert no_gau(feat).shape == (2, 21)
    kim = KimHead(64, hidden_dim=32)
    assert set(kim.state_dict()) == {"fc1.weight", "fc1.bias", "fc2.weight", "fc2.bias"}
    torch.testing.assert_close(kim(feat), kim.fc2(F.relu(kim.fc1(feat.mean((2, 3))))))
    pres = VisibilityHead(64, presence=True)
    out = pres.forward_outputs(feat)
    assert set(out) == {"visible", "presence"} and out["presence"].shape == (2, 21)
    assert "conv_presence.weight" in pres.state_dict()
    assert "conv_presence.weight" not in VisibilityHead(64).state_dict()


# --------------------------------------------------------------------------- backbones

def test_registry_names_and_shapes():
    for name in ["wilor", "hamer", "resnet18", "resnet34", "resnet50", "resnet101", "resnet152", "cspnext_tiny",
                 "cspnext_s", "cspnext_m", "cspnext_l", "cspnext_x", "vit_b_16", "mediapipe_hand", "tiny_cnn"]:
        assert name in BACKBONES
    x = torch.randn(1, 3, 256, 256)
    for name, kw, shape in [("wilor", TINY, (64, 16, 12)), ("hamer", TINY, (64, 16, 12)),
                            ("resnet18", {}, (512, 8, 8)), ("cspnext_tiny", {}, (384, 8, 8)),
                            ("tiny_cnn", {}, (32, 8, 8))]:
        bb = build_backbone(name, pretrained=False, **kw).eval()
        with torch.no_grad():
            assert bb(x).shape == (1,) + shape and bb.feat_dim == shape[0]


def test_hand_vits_take_the_centre_columns():
    bb = build_backbone("hamer", pretrained=False, **TINY).eval()
    x = torch.randint(0, 256, (1, 3, 256, 256), dtype=torch.uint8)
    mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
    with torch.no_grad():   # the backbone normalises the crop itself (ImageNet mean/std), then takes the centre
        torch.testing.assert_close(bb(x), bb.encoder((x[..., 32:-32].float() / 255 - mean) / std))
    assert list(bb.state_dict())[0].startswith("vit.")
    assert list(build_backbone("wilor", pretrained=False, **TINY).state_dict())[0].startswith("backbone.")


def test_resnet_and_cspnext_layouts():
    with torch.device("meta"):
        r50 = build_backbone("resnet50", pretrained=False)
        r152 = build_backbone("resnet152", pretrained=False)
        cx = build_backbone("cspnext_x", pretrained=False)
    assert _n(r50) == 25_557_032 - 2_049_000   # torchvision resnet50 minus its fc
    assert _n(r152) == 60_192_808 - 2_049_000
    sd = r50.state_dict()
    assert "body.0.weight" in sd and "body.4.0.conv1.weight" in sd and "body.7.2.bn3.running_var" in sd
    tv = {"conv1.weight": 1, "bn1.running_mean": 2, "layer3.1.conv2.weight": 3, "fc.weight": 4}
    assert torchvision_resnet_to_body(tv) == {"body.0.weight": 1, "body.1.running_mean": 2,
                                              "body.6.1.conv2.weight": 3}
    assert 47e6 < _n(cx) < 49e6 and cx.feat_dim == 1280   # "48M" in the paper's table 2
    csd = cx.state_dict()
    assert "stem.0.conv.weight" in csd and "stage4.1.conv1.conv.weight" in csd   # SPP in stage 4
    assert "stage1.1.attention.fc.weight" in csd and "stage2.1.blocks.0.conv2.depthwise_conv.conv.weight" in csd
    assert all(m.eps == 1e-3 for m in cx.modules() if isinstance(m, torch.nn.BatchNorm2d))


def test_published_backbones_are_never_silently_random(tmp_path, monkeypatch):
    monkeypatch.setenv("HANDVIS_CACHE", str(tmp_path))
    monkeypatch.setenv("HANDVIS_OFFLINE", "1")
    with pytest.raises(WeightsNotFoundError, match="wilor_final.ckpt"):
        build_backbone("wilor", **TINY)
    with pytest.raises(WeightsNotFoundError, match="resnet18"):
        build_model(ModelConfig("resnet18"))


def test_optional_backbones_fail_clearly(monkeypatch):
    try:
        import torchvision  # noqa: F401
    except Exception:
        with pytest.raises(ImportError, match="torchvision"):
            build_backbone("vit_b_16", pretrained=False)
        return
    with torch.device("meta"):   # torchvision is here: the ViT builds, and its keyword arguments reach torchvision
        bb = build_backbone("vit_b_16", pretrained=False, image_size=64)
    assert bb.feat_dim == 768 and bb.grid == 4
    with pytest.raises(ConfigError, match="backbone_kwargs"):
        build_backbone("vit_b_16", pretrained=False, no_such_argument=1)


def test_mediapipe_wrapper_feeds_unit_range_224():
    seen = {}

    class Fake(torch.nn.Module):
        feat_dim = 1152

        def forward(self, x):
            seen["x"] = x
            return torch.zeros(x.shape[0], 1152, 7, 7)

    from handvis.crop import to_tensor
    from handvis.models.backbones import MediaPipeHandWrapper

    crops = np.full((2, 256, 256, 3), 200, np.uint8)
    out = MediaPipeHandWrapper(Fake())(to_tensor(crops))
    assert out.shape == (2, 1152, 7, 7) and seen["x"].shape == (2, 3, 224, 224)
    torch.testing.assert_close(seen["x"], torch.full_like(seen["x"], 200 / 255), atol=1e-5, rtol=0)


# --------------------------------------------------------------------------- VisibilityNet

def _tiny_net(**cfg):
    return build_model(ModelConfig("wilor", backbone_kwargs=TINY, **cfg), pretrained=False)


def test_net_freezing_modes_and_paths():
    net = _tiny_net(dropout=0.5).train()
    assert not net.backbone.training and net.head.training
    assert all(not p.requires_grad for p in net.backbone.parameters())
    x = torch.rand(2, 3, 256, 256) * 255
    f1, f2 = net.features(x), net.features(x)
    assert not f1.requires_grad and torch.equal(f1, f2)          # no drop-path in the frozen backbone
    assert not torch.equal(net.head_logits(f1), net.head_logits(f1))   # feature dropout in train mode
    net.eval()
    torch.testing.assert_close(net(x), net.head_logits(f1))
    torch.testing.assert_close(net.forward_outputs(x)["visible"], net.head_outputs(f1)["visible"])
    with pytest.raises(ShapeError, match="crops"):   # features are not crops: no guessing by channel count
        net.forward_outputs(f1)
    p = net.predict_proba(x)
    assert p.dtype == torch.float32 and ((p > 0) & (p < 1)).all()
    logits = net.head_logits(f1.requires_grad_(False))
    net.train()
    loss = net.head_logits(f1).sum()
    loss.backward()
    assert net.head.conv_in.weight.grad is not None and logits.shape == (2, 21)


def test_net_predict_on_an_image_and_bf16():
    net = _tiny_net(dropout=0.0).eval()
    img = np.random.default_rng(0).integers(0, 255, (120, 160, 3), dtype=np.uint8)
    boxes = np.array([[10, 20, 60, 90], [70, 10, 150, 100], [5, 5, 40, 40]], float)
    out = net.predict(img, boxes, [True, False, True], batch_size=2)
    assert out.shape == (3, 21) and out.dtype == np.float32
    from handvis.crop import crop_hands, to_tensor

    crops = crop_hands(img, boxes, np.array([True, False, True]))
    crops = crops[0] if isinstance(crops, tuple) else crops
    want = net.predict_proba(to_tensor(crops)).numpy()
    np.testing.assert_allclose(out, want, atol=1e-6)
    assert net.predict(img, np.zeros((0, 4)), []).shape == (0, 21)
    net.to_dtype(torch.bfloat16)
    assert net.backbone_dtype == torch.bfloat16
    out16 = net.predict(img, boxes, [True, False, True])
    assert np.abs(out16 - out).max() < 0.05


def test_model_config_validation():
    with pytest.raises(ConfigError, match="backbone"):
        ModelConfig("no_such_backbone")
    with pytest.raises(ConfigError, match="head"):
        ModelConfig("wilor", head="mlp")
    assert ModelConfig("cspnext").backbone == "cspnext_m"
    net = build_model(ModelConfig("tiny_cnn", head="kim", hidden_dim=16, presence=True), pretrained=False)
    assert isinstance(net, VisibilityNet)
    out = net.forward_outputs(torch.randn(1, 3, 256, 256))
    assert out["visible"].shape == out["presence"].shape == (1, 21)


def test_mediapipe_backbone_through_the_registry():
    mp = pytest.importorskip("handvis.models.mediapipe_hand")
    try:
        bb = build_backbone("mediapipe_hand")
    except WeightsNotFoundError:
        pytest.skip("MediaPipe assets not installed")
    crops = np.random.default_rng(0).integers(0, 255, (2, 256, 256, 3), dtype=np.uint8)
    from handvis.crop import to_tensor

    with torch.no_grad():
        got = bb(to_tensor(crops))
        want = mp.load_mediapipe_hand_backbone()(mp.crop_to_input(crops))
    assert got.shape == (2, 1152, 7, 7) and bb.feat_dim == 1152
    torch.testing.assert_close(got, want, atol=1e-3, rtol=1e-3)
