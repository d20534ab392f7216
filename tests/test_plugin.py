"""The example plugin in plugins/ trains through the CLI after `pip install -e plugins/...`."""

import pytest

from conftest import TINY_RUN, run_cli
from lfplatform.evaluation.prediction_log import read_prediction_log

pytest.importorskip("lfplatform_gated_fusion", reason="example plugin not installed (make test installs it)")


def test_plugin_config_and_part_are_found(tmp_path, dataset_cache):
    result = run_cli(["plugins", "list"], tmp_path, dataset_cache)
    assert result.returncode == 0
    assert "gated" in result.stdout and "lfplatform-gated-fusion" in result.stdout


@pytest.mark.slow
def test_fit_and_predict_with_plugin_fusion(tmp_path, dataset_cache):
    result = run_cli(["fit", "+fusion=gated", *TINY_RUN, "run_name=gated"], tmp_path, dataset_cache)
    assert result.returncode == 0, (result.stdout + result.stderr)[-4000:]
    checkpoint = tmp_path / "outputs" / "gated" / "checkpoints" / "last.ckpt"
    assert checkpoint.is_file()
    # predict streams the sweeps through the fusion's named steps (encode once, then warp and concatenate)
    out = tmp_path / "gated.mcap"
    result = run_cli(["predict", "+fusion=gated", *TINY_RUN, f"ckpt_path={checkpoint}", f"output={out}",
                      "run_name=gated_predict"], tmp_path, dataset_cache)
    assert result.returncode == 0, (result.stdout + result.stderr)[-4000:]
    assert read_prediction_log(out), "no frames in the predictions log"
