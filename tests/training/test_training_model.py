"""U-Net, loss, augmentation, decoding and ONNX export of the tooth model (no real data)."""

from __future__ import annotations

import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("onnx")

from toothseg.auto.decode import check_metadata, decode_logits, decode_probs, remove_small  # noqa: E402
from toothseg.errors import ModelError  # noqa: E402
from toothseg.training.augment import AugmentConfig, augment_batch, sampling_grid  # noqa: E402
from toothseg.training.export import export_onnx, read_metadata  # noqa: E402
from toothseg.training.loss import boundary_weighted_loss  # noqa: E402
from toothseg.training.unet import ExportWrapper, UNet, count_parameters  # noqa: E402

NO_AUG = AugmentConfig(
    p_small_rotation=0,
    p_rot180=0,
    p_hflip=0,
    p_vflip=0,
    shift_long=0,
    shift_short=0,
    p_warp=0,
    p_contrast=0,
    p_blur=0,
    p_noise=0,
    p_holes=0,
    p_islands=0,
)


def test_unet_shapes_and_size() -> None:
    net = UNet(1, 3, base=16, depth=4)
    # base-16 U-Net: 1.9 M parameters (the reference net); fits the 15 MB ONNX bar
    assert 1.5e6 < count_parameters(net) < 2.5e6
    y = net(torch.zeros(2, 1, 32, 64))
    assert y.shape == (2, 3, 32, 64)


def test_export_wrapper_pools_and_upsamples() -> None:
    net = UNet(1, 2, base=4, depth=2).eval()
    w = ExportWrapper(net, 2).eval()
    x = torch.randn(1, 1, 32, 128)
    with torch.no_grad():
        y = w(x)
        small = net(torch.nn.functional.avg_pool2d(x, 2))
    assert y.shape == (1, 2, 32, 128)
    # bilinear x2 upsampling keeps the block means close to the low-res logits
    assert torch.allclose(
        torch.nn.functional.avg_pool2d(y, 2), small, atol=0.5 * float(small.abs().max())
    )


def test_loss_matches_eq7_by_hand() -> None:
    logits = torch.tensor([[[[2.0, -1.0]], [[0.0, 1.0]]]])  # (1, 2, 1, 2)
    tooth = torch.tensor([[[0, 1]]])
    weight = torch.tensor([[[20.0, 1.0]]])
    p_bg0 = math.exp(2) / (math.exp(2) + 1)
    p_t1 = math.exp(1) / (math.exp(1) + math.exp(-1))
    expected = (20 * -math.log(p_bg0) + 1 * -math.log(p_t1)) / 21
    got = boundary_weighted_loss(logits, tooth, weight)
    assert got.item() == pytest.approx(expected, rel=1e-6)


def test_loss_core_channel_and_errors() -> None:
    logits = torch.zeros(1, 3, 4, 4)
    t = torch.zeros(1, 4, 4)
    w = torch.ones(1, 4, 4)
    # CE of uniform softmax = log 2, BCE of logit 0 = log 2; core weight 0.5
    got = boundary_weighted_loss(logits, t, w, core=t, core_weight=0.5)
    assert got.item() == pytest.approx(1.5 * math.log(2), rel=1e-6)
    with pytest.raises(ValueError, match="core target"):
        boundary_weighted_loss(logits, t, w)
    with pytest.raises(ValueError, match="logits must be"):
        boundary_weighted_loss(torch.zeros(1, 5, 4, 4), t, w)


def test_identity_augmentation_is_exact() -> None:
    g = torch.Generator().manual_seed(0)
    img = torch.randn(2, 1, 16, 64)
    tg = torch.stack(
        [(torch.rand(2, 16, 64) > 0.5).float()] * 2 + [torch.full((2, 16, 64), 20.0)], 1
    )
    out, tout = augment_batch(img, tg, torch.zeros(2), NO_AUG, g)
    assert torch.allclose(out, img, atol=1e-5)
    assert torch.equal(tout, tg)


def test_rotation_180_and_flips_are_exact_permutations() -> None:
    cfg = AugmentConfig(**{**NO_AUG.__dict__, "p_rot180": 1.0})
    g = torch.Generator().manual_seed(1)
    img = torch.randn(1, 1, 16, 64)
    tg = torch.zeros(1, 3, 16, 64)
    tg[:, 2] = 1
    out, _ = augment_batch(img, tg, torch.zeros(1), cfg, g)
    assert torch.allclose(out, torch.flip(img, dims=(2, 3)), atol=1e-4)
    cfg = AugmentConfig(**{**NO_AUG.__dict__, "p_hflip": 1.0})
    out, _ = augment_batch(img, tg, torch.zeros(1), cfg, g)
    assert torch.allclose(out, torch.flip(img, dims=(3,)), atol=1e-4)


def test_translation_range_scales_with_resolution() -> None:
    cfg = AugmentConfig(**{**NO_AUG.__dict__, "shift_long": 100.0, "shift_short": 20.0})
    g = torch.Generator().manual_seed(2)
    h, w = 128, 512
    grid = sampling_grid(200, h, w, cfg, g)
    dx = grid[..., 0].mean(dim=(1, 2)) * w / 2  # shift in training-resolution pixels
    dy = grid[..., 1].mean(dim=(1, 2)) * h / 2
    assert float(dx.abs().max()) <= 50.0 + 1e-3 and float(dx.abs().max()) > 40.0
    assert float(dy.abs().max()) <= 10.0 + 1e-3 and float(dy.abs().max()) > 8.0


def test_sinusoidal_warp_amplitude() -> None:
    cfg = AugmentConfig(**{**NO_AUG.__dict__, "p_warp": 1.0})
    g = torch.Generator().manual_seed(3)
    h, w = 256, 1024
    ident = sampling_grid(1, h, w, NO_AUG, torch.Generator().manual_seed(0))
    grid = sampling_grid(50, h, w, cfg, g)
    disp_x = (grid[..., 0] - ident[..., 0]) * w / 2
    amp = disp_x.abs().amax(dim=(1, 2))
    assert float(amp.max()) <= 15.0 + 1e-2
    assert float(amp.min()) >= 2.0  # a in [10, 15]; sin may not reach its peak over 256 rows


def test_augmented_targets_stay_binary_and_weights_valid() -> None:
    g = torch.Generator().manual_seed(4)
    img = torch.randn(4, 1, 32, 128)
    tooth = (torch.rand(4, 32, 128) > 0.6).float()
    w = torch.where(torch.rand(4, 32, 128) > 0.9, 20.0, 1.0)
    out, tg = augment_batch(
        img, torch.stack([tooth, tooth, w], 1), torch.zeros(4), AugmentConfig(), g
    )
    assert out.shape == img.shape and torch.isfinite(out).all()
    assert set(torch.unique(tg[:, 0]).tolist()) <= {0.0, 1.0}
    assert set(torch.unique(tg[:, 2]).tolist()) <= {1.0, 20.0}


def _two_touching_teeth() -> tuple[np.ndarray, np.ndarray]:
    yy, xx = np.mgrid[0:40, 0:100]
    a = ((xx - 30) / 20.0) ** 2 + ((yy - 20) / 12.0) ** 2 <= 1
    b = ((xx - 68) / 20.0) ** 2 + ((yy - 20) / 12.0) ** 2 <= 1
    prob = np.where(a | b, 0.9, 0.05).astype(np.float32)
    core = np.zeros_like(prob)
    core[((xx - 30) / 8.0) ** 2 + ((yy - 20) / 5.0) ** 2 <= 1] = 0.95
    core[((xx - 68) / 8.0) ** 2 + ((yy - 20) / 5.0) ** 2 <= 1] = 0.95
    return prob, core


def test_core_watershed_splits_touching_teeth() -> None:
    prob, core = _two_touching_teeth()
    cc = decode_probs(prob, None)
    ws = decode_probs(prob, core)
    assert cc.max() == 1  # the masks touch: one component
    assert ws.max() == 2
    assert ws[20, 30] != ws[20, 68] and ws[20, 30] > 0 and ws[20, 68] > 0
    assert ((ws > 0) == (prob > 0.5)).all()  # watershed only partitions the mask


def test_unseeded_component_is_kept_and_islands_removed() -> None:
    prob, core = _two_touching_teeth()
    prob[2:12, 90:99] = 0.9  # a third blob with no core, 90 px (> 10 % of mean area)
    prob[35:37, 2:4] = 0.9  # a 4 px speck: removed as an island
    ws = decode_probs(prob, core)
    assert ws.max() == 3
    assert ws[5, 95] > 0 and ws[36, 3] == 0


def test_remove_small_relabels_sequentially() -> None:
    inst = np.zeros((10, 10), np.int32)
    inst[0:5, 0:5] = 7
    inst[6:10, 6:10] = 3
    inst[9, 0] = 9
    out = remove_small(inst)
    assert sorted(np.unique(out).tolist()) == [0, 1, 2]
    assert out[9, 0] == 0


def test_decode_logits_contract() -> None:
    prob, core = _two_touching_teeth()
    lg = np.stack(
        [
            np.zeros_like(prob),
            np.log(prob / (1 - prob)),
            np.log(core + 1e-4) - np.log(1 - core + 1e-4),
        ]
    )
    inst = decode_logits(lg[None], "background,tooth,core")
    assert inst.dtype == np.int32 and inst.max() == 2
    up = decode_logits(lg, "background,tooth,core", out_shape=(80, 200))
    assert up.shape == (80, 200) and up.max() == 2
    assert decode_logits(lg[:2], "background,tooth").max() == 1
    with pytest.raises(ModelError, match="unknown model outputs"):
        decode_logits(lg, "background,tooth")
    with pytest.raises(ModelError, match="one image"):
        decode_logits(np.stack([lg, lg]), "background,tooth,core")


def test_check_metadata_rejects_foreign() -> None:
    good = {
        "producer": "toothseg",
        "model_format": "toothseg-unet-v1",
        "input_height": "256",
        "input_width": "1024",
        "outputs": "background,tooth,core",
    }
    assert check_metadata(good) is good
    with pytest.raises(ModelError, match="lacks"):
        check_metadata({"producer": "toothseg"})
    with pytest.raises(ModelError, match="foreign"):
        check_metadata({**good, "producer": "someone-else"})
    with pytest.raises(ModelError, match="unknown outputs"):
        check_metadata({**good, "outputs": "a,b,c,d"})
    with pytest.raises(ModelError, match="integers"):
        check_metadata({**good, "input_height": "tall"})


def test_onnx_export_matches_torch(tmp_path) -> None:
    torch.manual_seed(0)
    net = UNet(1, 3, base=4, depth=2)
    # non-trivial batch-norm statistics so eval mode differs from identity
    net.train()
    with torch.no_grad():
        for _ in range(3):
            net(torch.randn(2, 1, 32, 128) * 2 + 0.5)
    meta = export_onnx(
        net,
        tmp_path / "m.onnx",
        "background,tooth,core",
        scale=2,
        height=64,
        width=256,
        training="test",
    )
    assert meta["max_abs_diff"] < 1e-3
    got = read_metadata(tmp_path / "m.onnx")
    assert got["input_height"] == "64" and got["input_width"] == "256"
    assert got["outputs"] == "background,tooth,core" and got["training"] == "test"
    import onnx

    model = onnx.load(str(tmp_path / "m.onnx"))
    assert max(o.version for o in model.opset_import if o.domain in ("", "ai.onnx")) >= 17


def test_corrupt_onnx_gives_model_error(tmp_path) -> None:
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"\x08\x07not really onnx" * 10)
    with pytest.raises(ModelError, match="not a loadable ONNX"):
        read_metadata(bad)
    with pytest.raises(ModelError, match="does not exist"):
        read_metadata(tmp_path / "missing.onnx")


def test_bf16_defaults_to_what_the_cpu_runs_natively() -> None:
    from toothseg.training.train import TrainConfig, build_parser, cpu_bf16_is_fast, resolve_bf16

    # on an AVX2-only CPU bf16 autocast was measured 8x slower than fp32, so "auto"
    # must follow the CPU; explicit choices are kept
    cap = str(torch.backends.cpu.get_cpu_capability()).upper()
    assert cpu_bf16_is_fast() == (cap.startswith("AVX512") or "AMX" in cap)
    assert resolve_bf16(TrainConfig()).bf16 is cpu_bf16_is_fast()
    assert resolve_bf16(TrainConfig(bf16=True)).bf16 is True
    assert resolve_bf16(TrainConfig(bf16=False)).bf16 is False
    p = build_parser()
    assert p.parse_args(["d", "--out", "m.onnx"]).bf16 is None
    assert p.parse_args(["d", "--out", "m.onnx", "--fp32"]).bf16 is False
    assert p.parse_args(["d", "--out", "m.onnx", "--bf16"]).bf16 is True
    with pytest.raises(SystemExit):
        p.parse_args(["d", "--out", "m.onnx", "--bf16", "--fp32"])
