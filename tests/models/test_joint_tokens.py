"""The joint-token backbone of the embedded default model, and the head that reads it."""
import numpy as np
import pytest
import torch

from handvis import crop as C
from handvis.models import joint_tokens as JT
from handvis.models.backbones.mediapipe import build_mediapipe_joints
from handvis.models.heads import JointTokenHead
from handvis.models.net import build_model

# Column of each context feature inside a token (after the local features).
CTX = JT.TAP_CHANNELS
X_COL, OUTSIDE_COL, PAD_COL = CTX + 6, CTX + 8, CTX + 9


@pytest.fixture(scope="module")
def backbone():
    return build_mediapipe_joints().eval()


def test_tokens_have_one_column_per_joint(backbone):
    x = C.to_tensor(np.random.default_rng(0).integers(0, 255, (3, 256, 256, 3), dtype=np.uint8))
    with torch.no_grad():
        t = backbone(x)
    assert t.shape == (3, JT.token_channels(), 21, 1)
    onehot = t[:, -21:, :, 0]
    assert torch.equal(onehot, torch.eye(21).expand(3, 21, 21))
    assert torch.isfinite(t).all()


def test_padding_feature_marks_joints_over_the_image_border():
    """A hand crop cut at the image's left edge: joints over the black part are marked, others not."""
    img = torch.full((1, 3, 224, 224), 0.6)
    img[..., :100] = 0                                  # what crop.py pastes outside the image
    u = torch.linspace(-0.95, 0.95, 21)
    uv = torch.stack([u, torch.zeros(21)], -1)[None]
    pad = JT.border_padding(img, uv)[0]
    x_px = (u + 1) / 2 * 224
    assert pad[x_px < 85].min() > 0.99                  # well inside the black part
    assert pad[x_px > 115].max() < 0.01                 # well inside the picture
    outside = JT.border_padding(img, torch.tensor([[[1.5, 0.0], [0.5, -1.2]]]))
    assert torch.equal(outside, torch.ones(1, 2))


def test_tokens_carry_the_padding_of_their_joint(backbone):
    img = np.full((1, 256, 256, 3), 150, np.uint8)
    img[:, :, :128] = 0
    with torch.no_grad():
        t = backbone(C.to_tensor(img))[0, :, :, 0]
    x = t[X_COL]
    expected = JT.border_padding(backbone.network_input(C.to_tensor(img)), torch.stack([x, t[X_COL + 1]], -1)[None])
    assert torch.allclose(t[PAD_COL], expected[0], atol=1e-5)


def test_without_local_features_only_the_context_is_left():
    bb = build_mediapipe_joints(local=False).eval()
    with torch.no_grad():
        t = bb(C.to_tensor(np.zeros((1, 256, 256, 3), np.uint8)))
    assert t.shape == (1, JT.token_channels(local=False), 21, 1)


def test_head_mixes_joints_and_gives_21_logits():
    torch.manual_seed(0)
    head = JointTokenHead(40, hidden_dim=32, presence=True).eval()
    head.gau.gamma.data.normal_(0, 1.0)      # an initialised GAU barely mixes (gamma ~ 0.02); trained ones do
    feat = torch.randn(5, 40, 21, 1)
    out = head.forward_outputs(feat)
    assert out["visible"].shape == (5, 21) and out["presence"].shape == (5, 21)
    # The GAU lets a joint see the others: changing joint 3's token changes joint 4's logit.
    feat2 = feat.clone()
    feat2[:, :, 3] += 5.0
    assert (head(feat2)[:, 4] - head(feat)[:, 4]).abs().max() > 1e-5   # exactly 0 if joints were independent
    with pytest.raises(ValueError, match="joint tokens"):
        head(torch.randn(2, 40, 7, 7))


def _kernel_positive_share(head: JointTokenHead, feat: torch.Tensor) -> float:
    """Share of token pairs whose GAU kernel ReLU(q.k)^2 is alive (q.k > 0), on ``feat``."""
    g = head.gau
    with torch.no_grad():
        tokens = head.proj(head.norm_in(feat[..., 0]).transpose(1, 2))
        base = torch.split(g.uv_proj(g.norm(tokens)), [g.e, g.e, g.s], dim=-1)[2]
        qk = (base * g.gamma[0] + g.beta[0]) @ (base * g.gamma[1] + g.beta[1]).transpose(-1, -2)
    return float((qk > 0).float().mean())


def test_attention_across_joints_is_alive_at_init_for_every_seed():
    # With independent signs for the query and key scales, some seeds start with q.k < 0 for most
    # pairs, where ReLU^2 has no gradient: the attention never learns (a seed of the embedded
    # recipe trained 0.03 mAP lower that way). Tokens that share structure, as real ones do:
    feat = torch.randn(64, 40, 21, 1) + torch.randn(1, 40, 1, 1)
    shares = []
    for seed in range(10):
        torch.manual_seed(seed)
        shares.append(_kernel_positive_share(JointTokenHead(40, hidden_dim=32, presence=True), feat))
    assert min(shares) > 0.75, shares
    # The published GAU (VisibilityHead, bit-exact with the authors' code) keeps its own init.
    from handvis.models.heads import VisibilityHead
    torch.manual_seed(1)
    assert (VisibilityHead(40, hidden_dim=32).gau.gamma < 0).any()


def test_built_model_trains_on_tokens():
    net = build_model({"backbone": "mediapipe_joints", "head": "joint", "hidden_dim": 32, "presence": True})
    assert net.feat_dim == JT.token_channels()
    feat = torch.randn(8, net.feat_dim, 21, 1)
    target = (torch.arange(21) % 2).float().expand(8, 21)
    opt = torch.optim.AdamW(net.head.parameters(), 1e-2)
    net.train()
    first = None
    for _ in range(30):
        loss = torch.nn.functional.binary_cross_entropy_with_logits(net.head_logits(feat), target)
        first = first if first is not None else loss.item()
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss.item() < 0.5 * first


def test_config_layer_knows_every_head():
    from handvis.training.config import HEAD_KINDS
    from handvis.models.heads import HEADS

    assert set(HEAD_KINDS) == set(HEADS)


@pytest.mark.parametrize("name", ["lite", "lite-hint", "lite-upright"])
def test_shipped_configs_build_the_lite_architecture(name):
    from handvis.training.config import load_config

    cfg = load_config(name, [])
    assert cfg.model.backbone.startswith("mediapipe_joints") and cfg.model.head == "joint"
    assert (cfg.model.backbone == "mediapipe_joints_upright") == (name == "lite-upright")


def test_upright_rotation_turns_the_wrist_to_knuckle_line_up():
    from handvis.models.backbones.mediapipe import upright_rotation

    rng = np.random.default_rng(0)
    lm = torch.tensor(rng.uniform(0, 224, (5, 21, 3)), dtype=torch.float32)
    R = upright_rotation(lm)
    mid = ((lm[:, 5, :2] + lm[:, 13, :2]) / 2 + lm[:, 9, :2]) / 2
    d = torch.einsum("bij,bj->bi", R, mid - lm[:, 0, :2])
    assert torch.allclose(d[:, 0], torch.zeros(5), atol=1e-4) and (d[:, 1] < 0).all()      # straight up
    assert torch.allclose(R @ R.transpose(1, 2), torch.eye(2).expand(5, 2, 2), atol=1e-5)  # a rotation
    assert torch.allclose(torch.linalg.det(R), torch.ones(5), atol=1e-5)                   # not a mirror
    assert torch.equal(upright_rotation(torch.zeros(1, 21, 3)), torch.eye(2)[None])        # collapsed: as it is


def test_rotated_image_shows_each_point_where_rotate_points_puts_it():
    from handvis.models.backbones.mediapipe import rotate_images, rotate_points, upright_rotation

    img = torch.zeros(1, 1, 224, 224)
    img[0, 0, 60:64, 150:154] = 1.0                                  # a dot centred at (x, y) = (151.5, 61.5)
    lm = torch.zeros(1, 21, 2)
    lm[0, 9] = torch.tensor([10.0, 0.0])                             # the hand points along +x: turn it 90 degrees
    R = upright_rotation(lm)
    out = rotate_images(img, R)[0, 0]
    ys, xs = torch.nonzero(out > 0.5, as_tuple=True)
    seen = torch.stack([xs.float().mean(), ys.float().mean()])
    want = rotate_points(torch.tensor([[[151.5, 61.5]]]), R, 224)[0, 0]
    assert torch.allclose(seen, want, atol=0.6), (seen, want)
    assert not torch.allclose(seen, torch.tensor([151.5, 61.5]), atol=5)


def test_upright_backbone_reads_a_rotated_crop_and_gives_landmarks_back_unrotated():
    from handvis.models.backbones.mediapipe import build_mediapipe_joints_upright

    up = build_mediapipe_joints_upright().eval()
    x = C.to_tensor(np.random.default_rng(3).integers(0, 255, (2, 256, 256, 3), dtype=np.uint8))
    given = torch.tensor(np.random.default_rng(4).uniform(40, 210, (2, 21, 3)), dtype=torch.float32)
    with torch.no_grad():
        t_plain, _ = up.features_and_landmarks(x)
        up.upright = False
        t_axis, _ = up.features_and_landmarks(x)
        up.upright = True
        t_given, heads = up.features_and_landmarks(x, landmarks=given)
    assert t_plain.shape == t_axis.shape and not torch.allclose(t_plain, t_axis)   # another crop is read
    # The given joints come back where they were given (224-px units of the unrotated crop) ...
    at_224 = (given[..., :2] + 0.5) * 224 / 256 - 0.5
    assert torch.allclose(heads["landmarks"][..., :2], at_224, atol=1e-3)
    # ... while the tokens read them in the rotated crop: same distances between joints, other positions.
    uv = (t_given[:, X_COL:X_COL + 2, :, 0].transpose(1, 2) + 1) * 112
    assert torch.allclose(torch.cdist(uv, uv), torch.cdist(at_224, at_224), atol=1e-2)
    assert not torch.allclose(uv, at_224, atol=1.0)


def test_upright_min_flag_leaves_crops_without_a_found_hand_unturned():
    from handvis.models.backbones.mediapipe import build_mediapipe_joints_upright

    x = C.to_tensor(np.random.default_rng(3).integers(0, 255, (2, 256, 256, 3), dtype=np.uint8))
    up = build_mediapipe_joints_upright().eval()
    with torch.no_grad():
        flag = up.landmarks(x)["hand_flag"]
        turned = up(x)
        up.upright = False
        axis = up(x)
        up.upright = True
        up.upright_min_flag = float(flag.max()) + 1e-3  # no crop passes: every crop read as it is
        gated = up(x)
        up.upright_min_flag = float(flag.min())          # every crop passes: all turned
        all_pass = up(x)
    assert torch.allclose(gated, axis, atol=1e-3) and not torch.allclose(gated, turned, atol=1e-3)
    assert torch.allclose(all_pass, turned)


def test_upright_training_cache_turns_the_true_joints_with_the_crop(tmp_path):
    """lite-upright's true-joint copy: the render's joints, turned by the same rotation as its crop."""
    from handvis.training.config import load_config
    from handvis.synth.writer import write_hint_dataset
    from handvis.training.trainer import build_net, prepare_cache

    write_hint_dataset(tmp_path / "data", 6, seed=5, val_frac=0.0, test_frac=0.0)
    common = [f"data.root={tmp_path / 'data'}", "data.train_subsets=TRAIN_synth_img", "data.num_workers=0",
              "data.landmark_noise=[0,0]"]
    caches = {}
    for name in ("lite", "lite-upright"):
        cfg = load_config(name, common)
        caches[name] = prepare_cache(build_net(cfg).eval(), cfg, "train", tmp_path / name, device="cpu",
                                     progress=False).load_all()[..., 0]
    n = len(caches["lite"]) // 2
    uv = {k: (v[n:, X_COL:X_COL + 2].transpose(1, 2) + 1) * 112 for k, v in caches.items()}  # true copies
    # same distances between joints (to the float16 cache's precision), other positions: turned, not moved
    assert torch.allclose(torch.cdist(uv["lite"], uv["lite"]), torch.cdist(uv["lite-upright"], uv["lite-upright"]),
                          atol=0.5)
    assert not torch.allclose(uv["lite"], uv["lite-upright"], atol=1.0)


def test_integral_image_padding_equals_the_box_filter():
    """border_padding reads box sums from an integral image; that must equal a 15x15 box mean sampled by grid_sample."""
    import torch.nn.functional as F

    img = (torch.rand(2, 3, 224, 224) > 0.7).float()
    uv = torch.rand(2, 21, 2) * 2 - 1
    mask = (img.amax(1, keepdim=True) <= 1e-3).float()
    box = F.avg_pool2d(mask, 15, stride=1, padding=7, count_include_pad=False)
    want = F.grid_sample(box, uv[:, :, None], mode="bilinear", padding_mode="zeros", align_corners=False)
    assert torch.allclose(JT.border_padding(img, uv), want.reshape(2, 21), atol=1e-5)


def test_given_landmarks_replace_the_networks_own(backbone):
    """Tokens built on given crop-pixel joints sit where those joints are; NaN rows keep the network's."""
    x = C.to_tensor(np.random.default_rng(1).integers(0, 255, (2, 256, 256, 3), dtype=np.uint8))
    rng = np.random.default_rng(2)
    given = torch.tensor(np.concatenate([rng.uniform(40, 210, (2, 21, 2)), rng.normal(0, 20, (2, 21, 1))], -1),
                         dtype=torch.float32)
    given[1] = float("nan")
    with torch.no_grad():
        own, _ = backbone.features_and_landmarks(x)
        t, heads = backbone.features_and_landmarks(x, landmarks=given)
    uv = t[0, X_COL:X_COL + 2, :, 0].T                                    # (21, 2): 224-px landmarks / 112 - 1
    at_224 = (given[0, :, :2] + 0.5) * 224 / 256 - 0.5                     # crop pixel centres -> network input's
    assert torch.allclose(uv, at_224 / 112 - 1, atol=1e-5)
    assert torch.allclose(heads["landmarks"][0, :, 2] * JT.Z_SCALE, given[0, :, 2] * 224 / 256, atol=1e-4)
    assert torch.equal(t[1], own[1])
    assert not torch.allclose(t[0], own[0])


def test_jitter_is_per_sample_and_sized_by_the_hand():
    pts = torch.zeros(2, 21, 3)
    pts[:, 9, 1] = torch.tensor([100.0, 10.0])                           # hand scales 100 and 10 px
    a = JT.jitter_landmarks(pts, ["a", "b"], xy=0.1, z=0.3, seed=0)
    b = JT.jitter_landmarks(pts[[1, 0]], ["b", "a"], xy=0.1, z=0.3, seed=0)
    assert torch.equal(a, b[[1, 0]])                                      # batching does not change a sample's noise
    d = a - pts
    assert 5 < d[0, :, :2].std() < 20 and 15 < d[0, :, 2].std() < 45      # about 0.1 and 0.3 of 100 px
    assert d[1].abs().max() < d[0].abs().max()
    assert not torch.equal(a, JT.jitter_landmarks(pts, ["a", "b"], xy=0.1, z=0.3, seed=1))
    nan = JT.jitter_landmarks(torch.full((1, 21, 3), float("nan")), ["c"], xy=0.1, z=0.3)
    assert torch.isnan(nan).all()


def test_training_cache_of_both_holds_each_hand_on_predicted_and_on_true_joints(tmp_path):
    """data.landmarks=both: copy 0 = the backbone's own tokens (as a plain cache), copy 1 = tokens on the truth."""
    from handvis.training.config import load_config
    from handvis.synth.writer import write_hint_dataset
    from handvis.training.trainer import build_net, prepare_cache

    write_hint_dataset(tmp_path / "data", 10, seed=4, val_frac=0.0, test_frac=0.0)
    common = [f"data.root={tmp_path / 'data'}", "data.train_subsets=TRAIN_synth_img", "data.num_workers=0"]
    net = build_net(load_config("lite", common)).eval()
    plain = prepare_cache(net, load_config("lite", common + ["data.landmarks=predicted"]), "train", tmp_path / "plain",
                          device="cpu", progress=False)
    both = prepare_cache(net, load_config("lite", common + ["data.landmarks=both"]), "train", tmp_path / "both",
                         device="cpu", progress=False)
    n = len(plain)
    assert len(both) == 2 * n and list(both.copy) == [0] * n + [1] * n and list(both.ids[n:]) == list(plain.ids)
    a, b = both.load_all()[..., 0], plain.load_all()[..., 0]
    assert torch.equal(a[:n], b)
    # The true copy's joints sit (within the jitter) where the renderer put them; the network's do not.
    from handvis.training.trainer import build_datasets

    ds = build_datasets(load_config("lite", common), "train", augment=False)
    gt = torch.stack([ds[i]["keypoints"] for i in range(n)])                 # crop pixels
    uv = lambda t: (t[:, X_COL:X_COL + 2].transpose(1, 2) + 1) * 112 * 256 / 224  # noqa: E731  (approx. crop px)
    scale = (gt[:, 9] - gt[:, 0]).norm(dim=-1)[:, None]
    err_true = ((uv(a[n:]) - gt).norm(dim=-1) / scale).median()
    err_pred = ((uv(a[:n]) - gt).norm(dim=-1) / scale).median()
    assert err_true < 0.25 and err_true < 0.5 * err_pred, (err_true, err_pred)


def test_true_landmarks_on_data_without_3d_joints_is_refused(tmp_path):
    """Renders written before joints_3d existed would train on the predicted landmarks twice: say so."""
    import json

    from handvis.training.config import load_config
    from handvis.errors import ConfigError
    from handvis.synth.writer import write_hint_dataset
    from handvis.training.trainer import build_net, prepare_cache

    write_hint_dataset(tmp_path / "data", 4, seed=5, val_frac=0.0, test_frac=0.0)
    for f in (tmp_path / "data" / "TRAIN_synth_img").glob("*.json"):
        rec = json.loads(f.read_text())
        del rec["joints_3d"], rec["K"]
        f.write_text(json.dumps(rec))
    cfg = load_config("lite", [f"data.root={tmp_path / 'data'}", "data.train_subsets=TRAIN_synth_img",
                               "data.num_workers=0", "data.landmarks=both"])
    with pytest.raises(ConfigError, match="joints_3d") as exc:
        prepare_cache(build_net(cfg), cfg, "train", tmp_path / "cache", device="cpu", progress=False)
    assert exc.value.field == "data.landmarks" and not (tmp_path / "cache").exists()


def test_hand_relative_head_ignores_hand_wide_changes_of_the_local_features():
    # What differs between renders and photos is mostly hand-wide (light, skin, blur): the
    # relative head must not see a shift or scaling common to all 21 joints of a hand, yet must
    # still see a change at one joint (an occluder) and any change of the geometry channels.
    from handvis.models.heads import HandRelativeJointTokenHead

    torch.manual_seed(0)
    rel = HandRelativeJointTokenHead(40, hidden_dim=32, presence=True, local_channels=30).eval()
    plain = JointTokenHead(40, hidden_dim=32, presence=True).eval()
    feat = torch.randn(4, 40, 21, 1)
    hand_wide = feat.clone()
    hand_wide[:, :30] = hand_wide[:, :30] * 3.0 + torch.randn(4, 30, 1, 1) * 2
    with torch.no_grad():
        assert torch.allclose(rel(hand_wide), rel(feat), atol=2e-3)     # up to the eps of the std
        assert (plain(hand_wide) - plain(feat)).abs().max() > 1e-2       # the plain head does see it
        one_joint = feat.clone()
        one_joint[:, :30, 7] += 3.0
        assert (rel(one_joint) - rel(feat)).abs().max() > 1e-2
        geometry = feat.clone()
        geometry[:, 30:] += 1.0
        assert (rel(geometry) - rel(feat)).abs().max() > 1e-2
    with pytest.raises(ValueError, match="local_channels"):
        HandRelativeJointTokenHead(40, local_channels=40)


def test_hand_relative_head_builds_on_the_embedded_tokens():
    net = build_model({"backbone": "mediapipe_joints", "head": "joint_relative", "hidden_dim": 32, "presence": True})
    assert net.head.local_channels == JT.TAP_CHANNELS < net.feat_dim


def test_evaluate_runs_each_backbone_setting_on_its_own(tmp_path):
    """Nets whose frozen backbones share weights but read different crops (upright or not) must not
    share one feature pass in `handvis evaluate`."""
    import handvis
    from handvis.data import build_dataset
    from handvis.evaluation.evaluate import predict_subsets
    from handvis.synth.writer import write_hint_dataset

    write_hint_dataset(tmp_path / "data", 4, seed=6, val_frac=0.0, test_frac=0.0)
    ds = build_dataset("hint", tmp_path / "data", subsets=["TRAIN_synth_img"], augment="none")
    plain, turned = handvis.load_model("lite"), handvis.load_model("lite")
    turned.backbone.upright = True
    together = predict_subsets({"plain": plain, "turned": turned}, {"s": ds}, progress=False)
    alone = predict_subsets({"turned": turned}, {"s": ds}, progress=False)
    assert np.allclose(together["turned"]["s"].probs, alone["turned"]["s"].probs, atol=1e-6)
    assert not np.allclose(together["plain"]["s"].probs, together["turned"]["s"].probs, atol=1e-3)
