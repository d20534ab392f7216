"""Speed-only settings: channels-last memory format, BatchNorm folding, the runtime config, torch.compile."""

from __future__ import annotations

import copy
import dataclasses

import pytest
import torch

from lfplatform.bench.run import compose_config
from lfplatform.model.blocks import NetworkInputError
from lfplatform.model.fold import count_batchnorms, fold_batchnorm
from lfplatform.model.network import build_network
from lfplatform.model.runtime import RuntimeConfig, configure_network, memory_format_of, set_memory_format
from conftest import REPO, group_config
from test_network import SENSOR, SMALL_BACKBONE, STEPS, make_batch

FIELDS = ("logits", "log_dims", "displacement", "rotation", "log_scale")


def _network(fusion: str = "proposed", seed: int = 0):
    torch.manual_seed(seed)
    return build_network(
        group_config("fusion", fusion), {**SMALL_BACKBONE, "channels": 16}, group_config("head", "vehicle"),  # NHWC needs >= 16
        in_channels=5, num_sweeps=3, num_time_steps=STEPS, sensor=SENSOR,
    )  # fmt: skip


def _randomise_batchnorm(network: torch.nn.Module, seed: int = 1) -> None:
    """Non-trivial running statistics and affine parameters, so that folding has something to fold."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for module in network.modules():
            if isinstance(module, torch.nn.BatchNorm2d):
                n = module.num_features
                module.running_mean.copy_(torch.randn(n, generator=gen) * 0.5)
                module.running_var.copy_(torch.rand(n, generator=gen) * 2.0 + 0.1)
                module.weight.copy_(torch.randn(n, generator=gen) * 0.5 + 1.0)
                module.bias.copy_(torch.randn(n, generator=gen) * 0.2)


def _max_difference(a, b) -> float:
    return max(float((getattr(a, f) - getattr(b, f)).detach().abs().max()) for f in FIELDS)


@pytest.mark.parametrize("fusion", ["proposed", "late", "early"])
def test_channels_last_forward_and_gradients_match_nchw(fusion):
    batch = make_batch(channels=5)
    reference = _network(fusion).train()
    nhwc = set_memory_format(copy.deepcopy(reference), True)
    assert memory_format_of(reference) == torch.contiguous_format
    assert memory_format_of(nhwc) == torch.channels_last
    out_ref, out_nhwc = reference(batch), nhwc(batch)
    assert _max_difference(out_ref, out_nhwc) < 1e-4
    # Gradients in float64: in float32 the two layouts sum in different orders, and a pre-activation that rounds
    # to the other side of a ReLU's kink flips that element's gradient, which BatchNorm's backward spreads over
    # its channel (one such flip moved this small network's gradients by 12 % with one thread).
    reference, nhwc = reference.double(), nhwc.double()
    batch = dataclasses.replace(batch, **{
        name: value.double() for name, value in vars(batch).items()
        if isinstance(value, torch.Tensor) and value.is_floating_point()
    })  # fmt: skip
    out_ref, out_nhwc = reference(batch), nhwc(batch)
    assert memory_format_of(nhwc) == torch.channels_last
    (out_ref.logits.square().sum() + out_ref.displacement.sum()).backward()
    (out_nhwc.logits.square().sum() + out_nhwc.displacement.sum()).backward()
    for (name, p_ref), p_nhwc in zip(reference.named_parameters(), nhwc.parameters()):
        scale = float(p_ref.grad.abs().max()) + 1e-12
        assert float((p_ref.grad - p_nhwc.grad).abs().max()) <= 1e-9 * scale, name
    # the parameters are the same values, only stored NHWC: a checkpoint of one loads into the other
    reference.load_state_dict(nhwc.state_dict())


@pytest.mark.parametrize("channels_last", [False, True])
@pytest.mark.parametrize("fusion", ["proposed", "late", "early"])
def test_folded_batchnorm_network_equals_eval_network(fusion, channels_last):
    network = set_memory_format(_network(fusion), channels_last)
    _randomise_batchnorm(network)
    network.eval()
    folded = fold_batchnorm(network)
    assert count_batchnorms(network) > 0 and count_batchnorms(folded) == 0
    assert memory_format_of(folded) == memory_format_of(network)
    batch = make_batch(channels=5)
    with torch.no_grad():
        expected, actual = network(batch), folded(batch)
    for field in FIELDS:
        torch.testing.assert_close(getattr(actual, field), getattr(expected, field), rtol=1e-5, atol=1e-5)
    assert count_batchnorms(network) > 0  # the original is untouched and still trainable
    assert all(p.requires_grad for p in network.parameters())


def test_folding_a_train_mode_network_uses_running_statistics_not_batch_statistics():
    network = _network()
    _randomise_batchnorm(network)
    network.train()
    folded = fold_batchnorm(network)
    assert not folded.training and network.training
    batch = make_batch(channels=5)
    with torch.no_grad():
        expected = copy.deepcopy(network).eval()(batch)
        torch.testing.assert_close(folded(batch).logits, expected.logits, rtol=1e-5, atol=1e-5)


def test_runtime_config_defaults_and_one_line_errors():
    assert RuntimeConfig.from_config(None) == RuntimeConfig()
    assert RuntimeConfig.from_config({"intra_op_threads": 1}).intra_op_threads == 1
    for bad in ({"channel_last": True}, {"channels_last": "yes"}, {"intra_op_threads": -1},
                {"loader_nice": 1.5}, {"compile_mode": "fast"}):  # fmt: skip
        with pytest.raises(NetworkInputError, match="trainer.runtime"):
            RuntimeConfig.from_config(bad)


def test_shipped_trainer_configs_carry_the_runtime_block():
    for trainer in ("cpu", "gpu", "ddp", "ddp_cpu"):
        cfg = compose_config([f"trainer={trainer}"])
        config = RuntimeConfig.from_config(cfg.trainer.runtime)
        assert config.channels_last and not config.compile
    assert (REPO / "configs" / "trainer" / "cpu.yaml").read_text().count("runtime:") == 1


def test_configure_network_sets_threads_and_format():
    previous = torch.get_num_threads()
    try:
        network = configure_network(_network(), {"channels_last": True, "intra_op_threads": 1})
        assert torch.get_num_threads() == 1
        assert memory_format_of(network) == torch.channels_last
        configure_network(network, {"channels_last": False})
        assert memory_format_of(network) == torch.contiguous_format
    finally:
        torch.set_num_threads(previous)


@pytest.mark.parametrize(
    ("environment", "expected", "set_here"),
    [
        ({}, "unset", False),
        ({"LFPLATFORM_OMP_PASSIVE": "0"}, "unset", False),
        ({"LFPLATFORM_OMP_PASSIVE": "1"}, "PASSIVE", True),
        ({"LFPLATFORM_OMP_PASSIVE": "True"}, "PASSIVE", True),
        ({"LFPLATFORM_OMP_PASSIVE": "sleep"}, "unset", False),
        ({"OMP_WAIT_POLICY": "ACTIVE"}, "ACTIVE", False),
        ({"OMP_WAIT_POLICY": "ACTIVE", "LFPLATFORM_OMP_PASSIVE": "1"}, "ACTIVE", False),
    ],
)
def test_importing_lfplatform_leaves_openmp_its_wait_policy_unless_told_to_sleep(environment, expected, set_here):
    import os
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k not in ("OMP_WAIT_POLICY", "LFPLATFORM_OMP_PASSIVE")}
    code = "import os, lfplatform; print(os.environ.get('OMP_WAIT_POLICY', 'unset'), lfplatform.OMP_WAIT_POLICY_SET)"
    done = subprocess.run([sys.executable, "-c", code], env={**env, **environment}, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == [expected, str(set_here)]
    # a value that is neither on nor off is named, not silently read as one of them
    named = "LFPLATFORM_OMP_PASSIVE='sleep' is not 0 or 1" in done.stderr
    assert named == (environment.get("LFPLATFORM_OMP_PASSIVE") == "sleep")


def test_networks_under_sixteen_channels_stay_nchw(caplog):
    """NHWC training of an 8-channel U-Net corrupts the heap on this torch build; such a network stays NCHW."""
    from lfplatform.model.runtime import NHWC_MIN_CHANNELS, channels_last_supported

    narrow = build_network(
        group_config("fusion", "proposed"), {**SMALL_BACKBONE, "channels": NHWC_MIN_CHANNELS // 2}, group_config("head", "vehicle"),
        in_channels=5, num_sweeps=3, num_time_steps=STEPS, sensor=SENSOR,
    )  # fmt: skip
    assert not channels_last_supported(narrow)
    with caplog.at_level("WARNING"):
        set_memory_format(narrow, True)
    assert memory_format_of(narrow) == torch.contiguous_format
    assert "fewer than 16 channels" in caplog.text
    wide = build_network(
        group_config("fusion", "proposed"), {**SMALL_BACKBONE, "channels": NHWC_MIN_CHANNELS}, group_config("head", "vehicle"),
        in_channels=5, num_sweeps=3, num_time_steps=STEPS, sensor=SENSOR,
    )  # fmt: skip
    assert channels_last_supported(wide)
    assert memory_format_of(set_memory_format(wide, True)) == torch.channels_last
