import pytest
import torch
import torchvision
from safetensors.torch import save_file

from driveworld.models.backbone import ModulatedDeformConv3x3, ResNetBackbone, load_backbone_weights
from driveworld.models.neck import FPNNeck


@pytest.mark.parametrize("depth", [18, 50])
def test_state_dict_keys_follow_torchvision(depth):
    ours = ResNetBackbone(depth).state_dict()
    theirs = getattr(torchvision.models, f"resnet{depth}")().state_dict()
    assert set(ours) == {k for k in theirs if not k.startswith("fc.")}
    assert all(ours[k].shape == theirs[k].shape for k in ours)


@pytest.mark.parametrize("suffix", [".safetensors", ".pt"])
def test_loads_torchvision_weights_and_reproduces_features(tmp_path, suffix):
    torch.manual_seed(0)
    reference = torchvision.models.resnet18().eval()
    path = tmp_path / f"r18{suffix}"
    state = {k: v.contiguous() for k, v in reference.state_dict().items()}
    if suffix == ".safetensors":
        save_file(state, str(path))
    else:
        torch.save(state, path)
    ours = ResNetBackbone(18, out_stages=(2, 3, 4))
    load_backbone_weights(ours, path)
    x = torch.randn(1, 3, 64, 96)
    with torch.no_grad():
        c3, c4, c5 = ours.eval()(x)
        ref = reference.layer4(reference.layer3(reference.layer2(reference.layer1(
            reference.maxpool(reference.relu(reference.bn1(reference.conv1(x))))))))
    assert [f.shape[1] for f in (c3, c4, c5)] == [128, 256, 512]
    assert ours.out_strides == [8, 16, 32]
    # our activations run channels-last (another convolution kernel than torchvision's NCHW one), so float rounding
    # differs by up to about 1e-5 over the 17 layers; a wrong weight mapping would be off by O(1)
    torch.testing.assert_close(c5, ref, rtol=1e-4, atol=1e-4)


def test_loading_rejects_a_mismatched_checkpoint(tmp_path):
    path = tmp_path / "r18.safetensors"
    save_file({k: v.contiguous() for k, v in torchvision.models.resnet18().state_dict().items()}, str(path))
    with pytest.raises((ValueError, RuntimeError)):
        load_backbone_weights(ResNetBackbone(34), path)


def test_dcn_starts_as_half_a_regular_convolution():
    net = ResNetBackbone(18, base_width=16, dcn_stages=(3, 4))
    convs = [m for m in net.modules() if isinstance(m, ModulatedDeformConv3x3)]
    assert len(convs) == 4 and all(torch.count_nonzero(c.conv_offset.weight) == 0 for c in convs)
    assert "layer3.0.conv2.conv_offset.weight" in net.state_dict()
    conv = convs[0]
    x = torch.randn(2, conv.in_channels, 9, 13)
    regular = torch.nn.functional.conv2d(x, conv.weight, stride=conv.stride, padding=conv.padding)
    torch.testing.assert_close(conv(x), 0.5 * regular, atol=1e-5, rtol=1e-4)
    out = net(torch.randn(1, 3, 32, 64))
    assert [f.shape for f in out] == [torch.Size([1, 64, 2, 4]), torch.Size([1, 128, 1, 2])]


def test_neck_fuses_to_the_requested_stride():
    backbone = ResNetBackbone(18, base_width=16, out_stages=(2, 3, 4))
    neck = FPNNeck(backbone.out_channels, backbone.out_strides, out_channels=24, out_stride=8)
    out = neck(backbone(torch.randn(2, 3, 32, 88)))
    assert out.shape == (2, 24, 4, 11)
    with pytest.raises(ValueError):
        FPNNeck(backbone.out_channels, backbone.out_strides, 24, out_stride=4)


def test_channels_last_activations_keep_values_and_a_contiguous_state_dict():
    torch.manual_seed(0)
    net = ResNetBackbone(18, out_stages=(2, 3, 4))
    x = torch.randn(2, 3, 64, 96)
    assert net.channels_last  # the default: NHWC activations
    fast = net(x)
    assert fast[0].is_contiguous(memory_format=torch.channels_last)
    net.channels_last = False
    plain = net(x)
    assert plain[0].is_contiguous()
    for a, b in zip(fast, plain, strict=True):
        assert a.shape == b.shape and torch.allclose(a, b, rtol=1e-4, atol=1e-4)
    # the weights stay in their layout, so safetensors (which refuses strided tensors) saves the state dict as is
    assert all(t.is_contiguous() for t in net.state_dict().values())
    loss = fast[-1].square().mean()
    loss.backward()
    assert all(p.grad.is_contiguous() for p in net.parameters() if p.grad is not None)
