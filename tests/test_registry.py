"""Registries: validation, wildcard listing, helpful errors, entry-point plugins."""

from __future__ import annotations

import pytest
from torch import nn

import fusion_adapter as fa
from fusion_adapter import registry
from tests.tiny_models import TINY_SPEC, TinySide, TinyTracker


@pytest.fixture
def fresh_registry(monkeypatch):
    """A side-branch registry with no built-ins and a controllable plugin list."""
    reg = registry.side_branch_registry(builtins_module="fusion_adapter")
    plugins: list = []
    monkeypatch.setattr(registry.metadata, "entry_points", lambda group: [p for p in plugins if p.group == group])
    return reg, plugins


class FakeEntryPoint:
    def __init__(self, name, obj, group="fusion_adapter.side_branches"):
        self.name, self.obj, self.group, self.value = name, obj, group, f"plugin:{name}"

    def load(self):
        if isinstance(self.obj, Exception):
            raise self.obj
        return self.obj


def test_register_list_get_create(fresh_registry):
    reg, _ = fresh_registry
    reg.register("tiny_side", TinySide)
    reg.register("tiny_side_wide", lambda: TinySide(12))
    assert reg.list() == ["tiny_side", "tiny_side_wide"]
    assert reg.list("*wide") == ["tiny_side_wide"]
    assert isinstance(reg.create("tiny_side", channels=3), TinySide)


def test_decorator_registration(fresh_registry):
    reg, _ = fresh_registry

    @reg.register("decorated")
    def make() -> nn.Module:
        return TinySide()

    assert reg.get("decorated") is make


def test_unknown_names_list_close_matches(fresh_registry):
    reg, _ = fresh_registry
    reg.register("trans2seg_tiny", TinySide)
    with pytest.raises(KeyError, match="did you mean 'trans2seg_tiny'"):
        reg.get("trans2seg_tnyi")


def test_re_registering_needs_override(fresh_registry):
    reg, _ = fresh_registry
    reg.register("x", TinySide)
    with pytest.raises(ValueError, match="override=True"):
        reg.register("x", lambda: TinySide(2))
    reg.register("x", lambda: TinySide(2), override=True)
    assert reg.create("x").conv.out_channels == 2


@pytest.mark.parametrize("name", ["Upper", "", "has space", "-lead"])
def test_bad_names_are_refused(fresh_registry, name):
    reg, _ = fresh_registry
    with pytest.raises(ValueError, match="invalid side branch name"):
        reg.register(name, TinySide)


def test_factories_must_build_modules(fresh_registry):
    reg, _ = fresh_registry
    with pytest.raises(TypeError, match="callable"):
        reg.register("not_callable", 3)
    reg.register("returns_int", lambda: 3)
    with pytest.raises(TypeError, match="not an nn.Module"):
        reg.create("returns_int")


def test_plugins_are_discovered_lazily_and_broken_ones_warn(fresh_registry):
    reg, plugins = fresh_registry
    plugins.append(FakeEntryPoint("plugin_side", TinySide))
    plugins.append(FakeEntryPoint("broken_side", ImportError("no module named depthnet")))
    with pytest.warns(RuntimeWarning, match="broken_side.*depthnet"):
        names = reg.list()
    assert names == ["plugin_side"]


def test_tracker_bindings_are_validated():
    with pytest.raises(TypeError, match="fa.HookSpec"):
        fa.TrackerBinding(hook_spec="feature_extractor", feature_dim=8, feature_stride=8, build_network=TinyTracker)
    with pytest.raises(ValueError, match="feature_dim"):
        fa.TrackerBinding(hook_spec=TINY_SPEC, feature_dim=0, feature_stride=8, build_network=TinyTracker)
    with pytest.raises(TypeError, match="expected a fa.TrackerBinding"):
        fa.register_tracker("not_a_binding", TinyTracker)
    with pytest.raises(TypeError, match="does not implement fa.Objective"):
        fa.TrackerBinding(hook_spec=TINY_SPEC, feature_dim=8, feature_stride=8, build_network=TinyTracker, objective=3)


def test_a_generic_binding_registers_any_module_with_a_hookspec():
    binding = fa.TrackerBinding(hook_spec=TINY_SPEC, feature_dim=8, feature_stride=8, build_network=TinyTracker)
    fa.register_tracker("my_tiny_tracker", binding)
    try:
        assert "my_tiny_tracker" in fa.trackers.list("my_*")
        assert fa.trackers.get("my_tiny_tracker") is binding
        assert isinstance(fa.trackers.create("my_tiny_tracker"), TinyTracker)
    finally:
        fa.trackers.unregister("my_tiny_tracker")
    assert "my_tiny_tracker" not in fa.trackers.list()


def test_both_decorators_register_the_decorated_factory_and_return_it():
    @fa.register_tracker("decorated_tracker", hook_spec=TINY_SPEC, feature_dim=8, feature_stride=8)
    def build(checkpoint=None) -> nn.Module:
        return TinyTracker()

    @fa.register_side_branch("decorated_side")
    def make_side() -> nn.Module:
        return TinySide()

    try:
        assert build().__class__ is TinyTracker and make_side().__class__ is TinySide  # returned unchanged
        binding = fa.trackers.get("decorated_tracker")
        assert binding.build_network is build and binding.feature_dim == 8
        assert fa.side_branches.get("decorated_side") is make_side
        assert isinstance(fa.trackers.create("decorated_tracker"), TinyTracker)
    finally:
        fa.trackers.unregister("decorated_tracker")
        fa.side_branches.unregister("decorated_side")
    with pytest.raises(TypeError, match="needs the binding's fields"):
        fa.register_tracker("no_fields")


def test_side_branch_registration_through_the_public_function():
    fa.register_side_branch("tiny_side_public", TinySide)
    try:
        assert isinstance(fa.side_branches.create("tiny_side_public"), TinySide)
    finally:
        fa.side_branches.unregister("tiny_side_public")


def test_every_built_in_builder_takes_checkpoint_pretrained_and_overrides():
    """The builder contract of docs/trackers.md: ``(checkpoint=None, pretrained=False, **overrides)``, so a recipe or
    script can build any registered tracker the same way; ``pretrained`` without bundled weights says so."""
    import inspect

    for name in fa.trackers.list():
        parameters = inspect.signature(fa.trackers.get(name).build_network).parameters
        assert parameters["checkpoint"].default is None and parameters["pretrained"].default is False, name
        assert any(p.kind is inspect.Parameter.VAR_KEYWORD for p in parameters.values()), name
    with pytest.raises(FileNotFoundError, match="no bundled weights for 'dimp50'.*pass checkpoint=PATH"):
        fa.trackers.create("dimp50", pretrained=True)
