import pytest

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
