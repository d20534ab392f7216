"""The built wheel carries its configs: installed non-editable, the CLI works from any directory."""

from __future__ import annotations

import os
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

from conftest import REPO, TINY_RUN


@pytest.mark.slow
def test_wheel_install_runs_from_another_directory(tmp_path, dataset_cache):
    dist = tmp_path / "dist"
    subprocess.run(
        [sys.executable, "-m", "build", "--wheel", "--no-isolation", "--outdir", str(dist), str(REPO)],
        check=True, capture_output=True, text=True,
    )
    wheel = next(dist.glob("lfplatform-*.whl"))
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    python = venv / "bin" / "python"
    # The fresh venv gets lfplatform from the wheel only; its dependencies come from this environment's
    # site-packages through a .pth path entry (whose own .pth files, e.g. editable finders, are not run).
    purelib = subprocess.run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                             check=True, capture_output=True, text=True).stdout.strip()
    Path(purelib, "deps-from-test-env.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    subprocess.run([str(python), "-m", "pip", "install", "--quiet", "--no-deps", "--no-index", str(wheel)],
                   check=True)

    workdir = tmp_path / "elsewhere"
    workdir.mkdir()
    env = {**os.environ, "WANDB_MODE": "disabled", "LFPLATFORM_CACHE": str(dataset_cache)}
    env.pop("LFPLATFORM_COMMAND", None)
    where = subprocess.run([str(python), "-c", "import lfplatform.configs as c; print(c.__file__)"],
                           cwd=workdir, env=env, check=True, capture_output=True, text=True).stdout
    assert str(venv) in where, where
    assert Path(where.strip()).with_name("lfplatform.yaml").is_file()
    result = subprocess.run([str(venv / "bin" / "lfplatform"), "fit", *TINY_RUN, "trainer.max_steps=2",
                             "trainer.val_check_interval=2"], cwd=workdir, env=env, capture_output=True, text=True)
    assert result.returncode == 0, (result.stdout + result.stderr)[-4000:]
    assert list((workdir / "outputs").glob("*/checkpoints/last.ckpt"))
    # The shipped study definitions are in the wheel too.
    status = subprocess.run([str(venv / "bin" / "lfplatform"), "ablate", "--status"], cwd=workdir, env=env,
                            capture_output=True, text=True)
    assert status.returncode == 0, status.stderr
    assert "proposed/seed0: pending" in status.stdout and "zero_motion/seed1: pending" in status.stdout
