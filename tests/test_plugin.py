"""The example plugin in plugins/ trains through the CLI after `pip install -e plugins/...`."""

import pytest

from conftest import TINY_RUN, run_cli

pytest.importorskip("lfplatform_gated_fusion", reason="example plugin not installed (make test installs it)")


def test_plugin_config_and_part_are_found(tmp_path, dataset_cache):
    result = run_cli(["plugins", "list"], tmp_path, dataset_cache)
    assert result.returncode == 0
    assert "gated" in result.stdout and "lfplatform-gated-fusion" in result.stdout


@pytest.mark.slow
def test_fit_with_plugin_fusion(tmp_path, dataset_cache):
    result = run_cli(["fit", "+fusion=gated", *TINY_RUN, "run_name=gated"], tmp_path, dataset_cache)
    assert result.returncode == 0, (result.stdout + result.stderr)[-4000:]
    assert (tmp_path / "outputs" / "gated" / "checkpoints" / "last.ckpt").is_file()
