import warnings
from importlib.metadata import EntryPoint

import pytest

from lfplatform import registry as registry_module
from lfplatform.registry import FUSION, REGISTRIES, Registry, RegistryError


def test_register_get_and_names():
    registry = Registry("widget")

    @registry.register("b")
    class B:
        pass

    registry.add("a", int)
    assert registry.get("b") is B
    assert registry.names() == ["a", "b"]
    assert registry.origin("a") == "builtin"
    assert "a" in registry and "c" not in registry


def test_duplicate_rejected():
    registry = Registry("widget")
    registry.add("a", int)
    with pytest.raises(RegistryError, match="already registered"):
        registry.add("a", float)


def test_unknown_name_lists_available():
    registry = Registry("widget")
    registry.add("alpha", int)
    registry.add("beta", int)
    with pytest.raises(RegistryError) as err:
        registry.get("gamma")
    assert str(err.value) == "unknown widget 'gamma'; available: alpha, beta"


def test_builtins_registered():
    assert {"early", "late", "proposed"} <= set(FUSION.names())
    assert {"none", "weight", "uncertainty"} <= set(REGISTRIES["curriculum"].names())
    assert {"vehicle", "multiclass"} <= set(REGISTRIES["head"].names())
    assert {"simulator", "mcap"} <= set(REGISTRIES["source"].names())


def test_entry_point_plugin_is_found():
    pytest.importorskip("lfplatform_gated_fusion", reason="example plugin not installed")
    assert "gated" in FUSION.names()
    assert FUSION.origin("gated") == "lfplatform-gated-fusion"
    assert FUSION.get("gated").__name__ == "GatedFusion"


def test_an_entry_point_with_a_taken_name_is_ignored_with_a_warning_naming_both(monkeypatch):
    """A plugin cannot replace a builtin (or an earlier plugin) silently: the first registration stays, and the
    warning says which distribution was ignored and who holds the name."""
    points = [EntryPoint("alpha", "builtins:float", "lfplatform.widget"),
              EntryPoint("beta", "builtins:complex", "lfplatform.widget")]
    monkeypatch.setattr(registry_module, "entry_points", lambda group: points if group == "lfplatform.widget" else [])
    registry = Registry("widget")
    registry.add("alpha", int)
    with pytest.warns(UserWarning, match=r"ignoring widget plugin 'alpha' from builtins:float: the name is already "
                                         r"registered by builtin; rename the entry point"):
        assert registry.names() == ["alpha", "beta"]
    assert registry.get("alpha") is int and registry.get("beta") is complex


def test_an_entry_point_seen_twice_from_one_distribution_is_no_conflict(monkeypatch):
    point = EntryPoint("alpha", "builtins:float", "lfplatform.widget")
    monkeypatch.setattr(registry_module, "entry_points", lambda group: [point, point])
    registry = Registry("widget")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert registry.names() == ["alpha"]
    assert registry.get("alpha") is float
