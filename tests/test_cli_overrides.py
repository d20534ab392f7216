import pytest

from lfplatform.cli import UserError, normalise_overrides


def test_filled_defaults_stay_in_one_positional_run():
    assert normalise_overrides(["-m", "a=1", "b=2"])[0] == [
        "-m", "a=1", "b=2", "+fusion=proposed", "+curriculum=uncertainty", "+head=vehicle"]
    assert normalise_overrides(["a=1", "--cfg", "job"])[0][:2] == ["a=1", "+fusion=proposed"]
    assert normalise_overrides(["--cfg", "job"])[0][-2:] == ["--cfg", "job"]


def test_groups_get_their_plus_and_explicit_choices_are_kept():
    overrides, filled = normalise_overrides(["fusion=early", "+head=multiclass"])
    assert overrides[:2] == ["+fusion=early", "+head=multiclass"]
    assert filled == ["+curriculum=uncertainty"]


def test_sweep_values_are_checked():
    assert normalise_overrides(["+fusion=early,late"])[0][0] == "+fusion=early,late"
    with pytest.raises(UserError, match="unknown fusion 'nope'"):
        normalise_overrides(["+fusion=early,nope"])


def test_every_config_group_choice_is_checked():
    with pytest.raises(UserError, match=r"unknown data 'nope'; available: .*sim_small.* \(use data=NAME\)"):
        normalise_overrides(["data=nope"])
    assert "trainer=ddp_cpu" in normalise_overrides(["trainer=ddp_cpu"])[0]
    assert "data.batch_size=2" in normalise_overrides(["data.batch_size=2"])[0]
