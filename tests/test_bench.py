"""`lfplatform bench`: the report's structure, the staged pipeline, the BEV comparison network."""

from __future__ import annotations

import json
import math

import pytest
import torch

from lfplatform.bench.bev import BEVConfigError, BEVGrid, BEVNet, BEVUNet, voxelize_sweeps
from lfplatform.bench.configs import build_rv_network
from lfplatform.bench.options import DEFAULT_SECTIONS, build_parser, parse_sensor
from lfplatform.bench.pipeline import StagedPipeline, simulate_inputs
from lfplatform.bench.report import to_markdown
from lfplatform.bench.run import main
from lfplatform.model.blocks import NetworkInputError

from conftest import group_config

TINY = [
    "--quick", "--sensors", "8x128", "--num-sweeps", "3", "--runs", "2", "--warmup", "1",
    "--ranges", "10,20", "--bev-resolution", "2.0", "--scaling-runs", "1",
    "--train-steps", "1", "--loader-batches", "2", "--data-scenes", "1", "--data-sweeps", "6",
    "--data-sensor", "8x128", "--loader-workers", "0", "--train-warmup", "1", "--train-rounds", "1",
]  # fmt: skip


@pytest.fixture(scope="module")
def tiny_report(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench")
    assert main(TINY + ["--out", str(out)]) == 0
    return out, json.loads((out / "bench.json").read_text())


def _positive(value) -> bool:
    return isinstance(value, float) and math.isfinite(value) and value > 0


def test_tiny_bench_writes_every_section_with_positive_ratios(tiny_report, capsys):
    out, report = tiny_report
    assert set(DEFAULT_SECTIONS) <= set(report)
    assert (out / "bench.md").read_text().startswith("# lfplatform bench")
    latency = report["latency"]["8x128"]
    assert latency["shape"] == [8, 128] and latency["runs"] == 2
    assert list(latency["stages_ms"]) == [
        "range_images", "feature_cnn", "transformer", "warp", "backbone", "heads", "decode"
    ]
    assert all(_positive(ms) for ms in latency["stages_ms"].values())
    # per run, end to end is the sum of all stages and the network time a part of that sum
    assert latency["end_to_end_ms"] >= latency["network_ms"] > 0
    # only the point transform of the warp is a matmul; convolutions dominate
    assert latency["gflop"]["backbone"] > 100 * latency["gflop"]["warp"] > 0
    # the feature maps alone take (S+1) x 16 channels x 8 x 128 pixels x 4 bytes = 0.19 MiB
    assert latency["peak_memory_mib"] > 0.1 and "VmHWM" in latency["peak_memory_method"]
    streaming = report["streaming"]["8x128"]
    assert streaming["mode"] == "cached"
    assert _positive(streaming["speedup"]) and _positive(streaming["speedup_with_range_images"])
    range_image = latency["range_image"]
    assert range_image["differing_pixels"] <= 0.01 * range_image["filled_pixels"] and _positive(range_image["ratio"])
    assert latency["folded_max_abs_difference"] < 1e-4 and _positive(latency["forward_folded_ms"])
    # the network runs in the shipped memory format; the other one is the same function
    assert latency["memory_format"] == "channels_last" and latency["other_format"] == "contiguous"
    assert latency["other_format_max_abs_difference"] < 1e-4 and _positive(latency["forward_other_format_ms"])
    assert _positive(latency["forward_gflops_per_s"]) and _positive(latency["matmul_in_turn_gflops_per_s"])
    assert latency["forward_matmul_share"] == pytest.approx(
        latency["forward_gflops_per_s"] / latency["matmul_in_turn_gflops_per_s"])
    assert latency["forward_folded_matmul_share"] == pytest.approx(
        latency["forward_matmul_share"] * latency["forward_ms"] / latency["forward_folded_ms"])
    if "bf16_skipped" not in latency:  # bf16 autocast: the same network, to bf16's 8-bit mantissa
        assert _positive(latency["bf16_speedup"]) and 0 < latency["bf16_max_abs_difference"] < 1.0
    training = report["training"]
    assert _positive(training["loader_to_train_ratio"]) and _positive(training["train_samples_per_s"])
    assert training["meets_target"] == (training["loader_to_train_ratio"] >= 2.0)
    # each variant ran in its own process, with the runtime settings its overrides ask for
    variants = training["variants"]
    assert set(variants) == {"current", "levers_off"} and not training["variant_errors"]
    assert variants["current"]["runtime"]["channels_last"] and not variants["levers_off"]["runtime"]["channels_last"]
    assert variants["current"]["current_over_this"] == 1.0 and _positive(variants["levers_off"]["current_over_this"])
    assert 0 < training["train_step_matmul_share"] and training["train_step_gflop"] > 0
    collate = training["collate"]
    assert 0 < collate["collate_share"] < 1 and _positive(collate["collate_ms"]) and collate["batch_size"] >= 1
    assert "CUDA" in training["pinned_memory"]["skipped"] or _positive(training["pinned_memory"]["pinned_speedup"])
    assert "fit" not in report  # two real fits only when asked for
    assert _positive(report["compute"]["gflops_per_s"])
    assert "skipped" in report["cuda"] or "device_name" in report["cuda"]
    scaling = report["scaling"]
    assert scaling["forward_only"] and scaling["bev_resolution_coarse"]
    assert [row["range_m"] for row in scaling["rows"]] == [10.0, 20.0]
    stride = 2 ** group_config("model", "small")["backbone"]["num_stages"]  # the BEV U-Net has the RV one's stages
    # ceil(2 R / 2 m) cells per side, padded up to a multiple of the backbone's total stride
    assert [row["bev_cells"][0] for row in scaling["rows"]] == [math.ceil(r / stride) * stride for r in (10, 20)]
    for row in scaling["rows"]:
        assert _positive(row["rv_ratio"]) and _positive(row["bev_ratio"]) and _positive(row["bev_over_rv"])
        assert row["bev_resolution_m"] == 2.0 and row["bev_coarse"] and "bev_fallback" not in row
    assert scaling["rows"][0]["rv_ratio"] == scaling["rows"][0]["bev_ratio"] == 1.0


def test_help_describes_every_option():
    parser = build_parser()
    options = [action for action in parser._actions if action.option_strings and action.dest != "help"]
    assert {"--sensors", "--runs", "--warmup", "--out", "--quick"} <= {o for a in options for o in a.option_strings}
    assert all(action.help and len(action.help) > 15 for action in options)
    text = parser.format_help()
    assert all(action.option_strings[0] in text for action in options)


def test_bad_options_exit_2_with_a_one_line_error(capsys):
    assert main(["--sensors", "hdl99"]) == 2
    error = capsys.readouterr().err.strip()
    assert "unknown sensor 'hdl99'" in error and "BEAMSxCOLUMNS" in error and "\n" not in error
    assert main(["--sections", "latency,speed"]) == 2
    assert "unknown sections ['speed']" in capsys.readouterr().err


def test_parse_sensor():
    assert parse_sensor("hdl64e").height == 64 and parse_sensor("hdl64e").width == 2048
    custom = parse_sensor("16x256")
    assert (custom.height, custom.width) == (16, 256)
    assert custom.elevations_deg[0] == pytest.approx(10.667) and custom.elevations_deg[-1] == pytest.approx(-30.667)


def test_staged_pipeline_reproduces_the_network_forward():
    sensor = parse_sensor("8x128")
    scene, builder = simulate_inputs(sensor, num_sweeps=3, frames=1, seed=1)
    network = build_rv_network("small", "proposed", builder, seed=0).eval()
    pipeline = StagedPipeline(network, scene, builder, 2, {"score_threshold": 0.5}, torch.device("cpu"))
    state: dict = {}
    seconds = pipeline.run(state)
    assert list(seconds) == pipeline.stage_names and all(s > 0 for s in seconds.values())
    with torch.no_grad():
        full = network(builder.collate([builder.build(scene, 2)]))
    assert torch.allclose(state["head"].logits, full.logits, atol=1e-5)
    assert torch.allclose(state["head"].displacement, full.displacement, atol=1e-5)
    # decode sees the ground-truth classes: one detection per labelled vehicle with enough points at most
    assert state["detections"][0]["labels"].eq(1).all()


def test_bev_network_output_shape():
    net = BEVNet(num_sweeps=3, num_time_steps=4, height_slices=5, channels=8, num_stages=2, blocks_per_stage=1).eval()
    with torch.no_grad():
        out = net(torch.zeros(1, 15, 24, 24))
    assert out.logits.shape == (1, 2, 24, 24)
    assert out.displacement.shape == (1, 4, 2, 24, 24) and out.log_dims.shape == (1, 2, 24, 24)
    with pytest.raises(NetworkInputError, match="stride=4"):
        BEVUNet(15, channels=8, num_stages=2)(torch.zeros(1, 15, 22, 22))
    # the strided blocks halve both axes
    assert BEVUNet(4, channels=8, num_stages=2).encoder[0](torch.zeros(1, 8, 24, 24)).shape == (1, 8, 12, 12)


def test_voxelize_sweeps_stacks_sweeps_as_height_slices():
    grid = BEVGrid(range_m=4.0, resolution_m=1.0, z_min=-1.0, z_max=1.0, height_slices=2, stride=4)
    assert grid.cells == 8
    current = torch.tensor([[0.5, -3.5, 0.5], [0.5, -3.5, -0.5], [4.5, 0.0, 0.0], [0.0, 0.0, 1.5]])
    previous = torch.tensor([[0.5, 0.5, -0.5]])
    moved = torch.eye(4).repeat(2, 1, 1)
    moved[1, 0, 3] = 2.0  # the previous sweep's frame is 2 m behind: x + 2 in the current frame
    occupancy = voxelize_sweeps([current, previous], moved, grid)
    assert occupancy.shape == (1, 4, 8, 8)
    # cell i covers x in [-4 + i, -3 + i): x = 0.5 -> 4, y = -3.5 -> 0; z = 0.5 -> slice 1, z = -0.5 -> slice 0
    expected = torch.zeros(1, 4, 8, 8)
    expected[0, 1, 4, 0] = expected[0, 0, 4, 0] = 1.0
    expected[0, 2 + 0, 6, 4] = 1.0  # previous sweep (channels 2, 3): x = 2.5 -> 6, y = 0.5 -> 4, slice 0
    assert torch.equal(occupancy, expected)  # x = 4.5 (out of range) and z = 1.5 (above the band) dropped
    with pytest.raises(BEVConfigError, match="resolution_m"):
        BEVGrid(range_m=10.0, resolution_m=0.0)


def test_markdown_renders_cuda_variants_and_skipped_bev_rows(tiny_report):
    _, report = tiny_report
    report = json.loads(json.dumps(report))
    report["cuda"] = {
        "device_name": "NVIDIA H100", "paper_end_to_end_ms": 60.0,
        "8x128": {"end_to_end_ms": 12.5, "fp32_ms": 4.0, "bf16_autocast_ms": 2.5,
                  "compile_error": "BackendCompilerFailed: no triton"},
    }  # fmt: skip
    last = report["scaling"]["rows"][-1]
    del last["bev_ms"], last["bev_ratio"], last["bev_over_rv"]
    last["bev_skipped"] = "needs about 9.9 GiB, more than this machine has free"
    last.update(bev_resolution_m=0.8, bev_coarse=True)
    text = to_markdown(report)
    assert "| 8x128 | 12.5 | 60.0 | 4.0 | 2.5 | BackendCompilerFailed: no triton | - |" in text
    assert "skipped (needs about 9.9 GiB" in text and "Device: NVIDIA H100." in text
    cells = last["bev_cells"]  # the grid side follows the backbone's column stride (model=small's num_stages)
    assert f"| 0.8 (coarse) | {cells[0]}x{cells[1]} | skipped" in text


@pytest.mark.slow
def test_fit_section_times_two_real_fits_and_the_probe_beside_them(tmp_path):
    """Section fit: `lfplatform fit` at two step counts in fresh processes, the training probe before and after."""
    out = tmp_path / "bench"
    argv = TINY + ["--sections", "fit", "--fit-steps", "1,3", "--out", str(out)]
    assert main(argv) == 0
    fit = json.loads((out / "bench.json").read_text())["fit"]
    assert fit["steps"] == [1, 3] and fit["seconds"][1] > 0 and fit["seconds"][0] > 0
    assert math.isfinite(fit["probe_over_fit"]) and all(_positive(v) for v in fit["probe_samples_per_s"])
    assert "End to end: `lfplatform fit`" in (out / "bench.md").read_text()
